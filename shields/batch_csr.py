"""Compressed rows for the batched shield's QP (:mod:`shields.batch_qp`).

``G`` (R, m) as compressed rows ``rp`` (R + 1,), ``ci``, ``cv`` (:func:`to_csr`); a
row's dot product (:func:`_row_dot`) and 1-norm (:func:`row_l1`); the residual
``max_i (G u - h)_i`` over all rows (:func:`csr_residual`) or a candidate list
(:func:`cand_residual`); :func:`csr_prefilter`, :func:`shields.jit.prefilter` on
compressed rows (``u = r`` itself, the one-row or box projection), which leaves each
row's residual at ``r`` behind for :func:`shields.batch_qp.dual_qp`. All kernels are
:func:`shields.jit.kernel`.
"""

from __future__ import annotations

import math

import numpy as np

from shields.jit import kernel

__all__ = ["to_csr", "csr_residual", "cand_residual", "csr_prefilter", "row_l1"]


@kernel
def to_csr(G, rp, ci, cv):  # pragma: no cover - compiled
    """The nonzeros of the dense ``G`` (R, m) as compressed rows ``rp`` (R + 1,), ``ci``,
    ``cv`` (room for R * m). The rows here touch at most two robots (4 of 2N columns).
    """
    R, m = G.shape
    k = 0
    for i in range(R):
        rp[i] = k
        for j in range(m):
            v = G[i, j]
            if v != 0.0:
                ci[k] = j
                cv[k] = v
                k += 1
    rp[R] = k


@kernel(inline="always")
def _row_dot(rp, ci, cv, i, u):  # pragma: no cover - compiled
    """``G[i] . u`` on compressed rows."""
    s = 0.0
    for k in range(rp[i], rp[i + 1]):
        s += cv[k] * u[ci[k]]
    return s


@kernel
def row_l1(rp, cv, l1):  # pragma: no cover - compiled
    """The 1-norm of every compressed row (for :func:`dual_qp`'s row skipping)."""
    for i in range(l1.shape[0]):
        a = 0.0
        for k in range(rp[i], rp[i + 1]):
            a += abs(cv[k])
        l1[i] = a


@kernel
def cand_residual(rp, ci, cv, h, u, cand, nc):  # pragma: no cover - compiled
    """:func:`csr_residual` over the rows ``cand[:nc]`` (ascending); with :func:`dual_qp`'s
    last list, ``max(res, 0)`` is the full residual's (the other rows are negative).
    """
    res = -np.inf
    for c in range(nc):
        i = cand[c]
        s = -h[i]
        for k in range(rp[i], rp[i + 1]):
            s += cv[k] * u[ci[k]]
        if s != s:
            return s
        if s > res:
            res = s
    return res


@kernel
def csr_residual(rp, ci, cv, h, u):  # pragma: no cover - compiled
    """``max_i (G u - h)_i`` on compressed rows (NaN if a row is NaN): jit.residual."""
    res = -np.inf
    for i in range(h.shape[0]):
        s = -h[i]
        for k in range(rp[i], rp[i + 1]):
            s += cv[k] * u[ci[k]]
        if s != s:
            return s
        if s > res:
            res = s
    return res


@kernel
def csr_prefilter(rp, ci, cv, h, K, u_ref, lb, ub, tol, out, s0):  # pragma: no cover
    """:func:`shields.jit.prefilter` on compressed rows (same paths, same arithmetic
    order: the zeros a dense row adds are exact); also each row's residual at ``u_ref``
    (``s0``, for :func:`dual_qp`).
    """
    R = h.shape[0]
    m = u_ref.shape[0]
    imax = 0
    rmax = -np.inf
    nv = 0
    kv = 0
    for i in range(R):
        s = -h[i]
        for k in range(rp[i], rp[i + 1]):
            s += cv[k] * u_ref[ci[k]]
        s0[i] = s
        if not (s <= 0.0):
            nv += 1
            if i < K:
                kv += 1
            if s != s:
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
        for k in range(rp[imax], rp[imax + 1]):
            gg += cv[k] * cv[k]
        if not (gg > 1e-300 and math.isfinite(rmax)):
            return 2, 0.0
        f = rmax / gg
        for j in range(m):
            out[j] = u_ref[j]
        for k in range(rp[imax], rp[imax + 1]):
            out[ci[k]] = u_ref[ci[k]] - f * cv[k]
    elif kv == 0:
        for j in range(m):
            out[j] = min(max(u_ref[j], lb[j]), ub[j])
    else:
        return 2, 0.0
    res = csr_residual(rp, ci, cv, h, out)
    if res <= tol:
        return 1, max(res, 0.0)
    return 2, 0.0

