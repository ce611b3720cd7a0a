"""Compiled kernels of the QP's first tries (re-exported by :mod:`shields.jit`).

:func:`prefilter` / :func:`residual` -- :meth:`shields.problem.Problem.solve`'s first
tries: ``u_ref`` itself, the projection onto the one violated row or onto the box, each
checked against the stacked rows; :func:`all_finite`.
"""

from __future__ import annotations

import math

import numpy as np

from shields.jit import kernel

__all__ = ["residual", "prefilter", "all_finite"]


@kernel
def residual(Gx, hx, u):  # pragma: no cover - compiled
    """``max_i (Gx u - hx)_i`` (NaN if a row is NaN)."""
    R, m = Gx.shape
    res = -np.inf
    for i in range(R):
        s = -hx[i]
        for j in range(m):
            s += Gx[i, j] * u[j]
        if s != s:
            return s
        if s > res:
            res = s
    return res


@kernel
def prefilter(Gx, hx, K, u_ref, lb, ub, tol, out):  # pragma: no cover - compiled
    """``(path, residual)``: 0 = ``u_ref`` meets every row; 1 = the closed-form point
    (half-space or box projection) written to ``out`` meets them to ``tol``; 2 = neither
    (call the solver). Rows are ``Gx u <= hx`` (bounds included as ``+-I`` rows; the
    first ``K`` are general rows). A NaN row counts as violated.
    """
    R, m = Gx.shape
    imax = 0
    rmax = -np.inf
    nv = 0
    kv = 0
    for i in range(R):
        s = -hx[i]
        for j in range(m):
            s += Gx[i, j] * u_ref[j]
        if not (s <= 0.0):
            nv += 1
            if i < K:
                kv += 1
            if s != s:  # NaN: first one wins, as argmax does
                if rmax == rmax:
                    rmax = s
                    imax = i
                continue
        if s > rmax:
            rmax = s
            imax = i
    if nv == 0:
        for j in range(m):
            out[j] = u_ref[j]
        return 0, 0.0
    if nv == 1:
        gg = 0.0
        for j in range(m):
            gg += Gx[imax, j] * Gx[imax, j]
        if not (gg > 1e-300 and math.isfinite(rmax)):
            return 2, 0.0
        f = rmax / gg
        for j in range(m):
            out[j] = u_ref[j] - f * Gx[imax, j]
    elif kv == 0:
        for j in range(m):
            out[j] = min(max(u_ref[j], lb[j]), ub[j])
    else:
        return 2, 0.0
    res = residual(Gx, hx, out)
    if res <= tol:
        return 1, max(res, 0.0)
    return 2, 0.0


@kernel
def all_finite(a):  # pragma: no cover - compiled
    """Whether every entry of the flat array ``a`` is finite."""
    for j in range(a.shape[0]):
        if not math.isfinite(a[j]):
            return False
    return True

