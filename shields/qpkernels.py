"""Compiled kernels of the QP's first tries and its residual, on compressed rows (the
one implementation, re-exported by :mod:`shields.jit` and :mod:`shields.batch_csr`).

Rows ``G u <= h`` with ``G`` (R, m) as compressed rows ``rp`` (R + 1,), ``ci``, ``cv``
(:func:`to_csr`). The single shield (:class:`shields.problem.Problem`) passes its dense
matrix through :func:`dense_pattern` (``cv`` the matrix's own flat buffer, a view:
nothing is copied; an empty ``ci`` marks dense rows, which the row helpers
``_row_res`` / ``_row_sq`` / ``_row_step`` read with a plain loop, the arithmetic of a
dense row); the batched shield (:mod:`shields.batch_kernel`) passes its fixed sparsity
pattern (the zeros a dense row adds are exact, so the results are the same). The
paths, tests and arithmetic of each kernel are written once.

:func:`prefilter` / :func:`residual` -- :meth:`shields.problem.Problem.solve`'s first
tries: ``u_ref`` itself, the projection onto the one violated row or onto the box,
each checked against the stacked rows (``max_i (G u - h)_i``); :func:`cand_residual`
(the residual over a list of rows), :func:`row_l1`, :func:`all_finite`.
"""

from __future__ import annotations

import math

import numpy as np

from shields.jit import kernel

#: (``residual`` scans rows 0..R-1 directly: no candidate list)
_NO_CAND = np.zeros(0, dtype=np.intp)

__all__ = ["residual", "prefilter", "prefilter_norms", "all_finite", "cand_residual",
           "to_csr", "row_l1", "dense_pattern"]


def dense_pattern(R: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rp, ci)`` that make the kernels here read ``cv = G.reshape(-1)`` (a view of a
    C-ordered ``(R, m)`` matrix, ``m = len(u)``) as the dense rows of ``G``: empty
    ``ci`` (row ``i`` is ``cv[i m : (i + 1) m]``, every entry in column order, as a
    compressed row holding all of them would be read; a dense loop is about twice as
    fast on these short rows as an indexed one). ``rp = [0, m, 2m, ...]`` for callers
    that read the pattern.
    """
    return np.arange(R + 1, dtype=np.intp) * m, np.zeros(0, dtype=np.intp)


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


@kernel(inline="always")
def _row_res(rp, ci, cv, h, i, u):  # pragma: no cover - compiled
    """``G[i] . u - h[i]``, summed from ``-h[i]`` in column order (the dense order);
    empty ``ci``: dense rows (:func:`dense_pattern`).
    """
    s = -h[i]
    if ci.shape[0] == 0:
        m = u.shape[0]
        for j in range(m):
            s += cv[i * m + j] * u[j]
    else:
        for k in range(rp[i], rp[i + 1]):
            s += cv[k] * u[ci[k]]
    return s


@kernel(inline="always")
def _row_res_l1(rp, ci, cv, h, i, u):  # pragma: no cover - compiled
    """``(G[i] . u - h[i], |G[i]|_1)``: :func:`_row_res` and the row's 1-norm."""
    s = -h[i]
    a = 0.0
    if ci.shape[0] == 0:
        m = u.shape[0]
        for j in range(m):
            c = cv[i * m + j]
            s += c * u[j]
            a += abs(c)
    else:
        for k in range(rp[i], rp[i + 1]):
            s += cv[k] * u[ci[k]]
            a += abs(cv[k])
    return s, a


@kernel(inline="always")
def _row_sq(rp, ci, cv, i, m):  # pragma: no cover - compiled
    """``|G[i]|^2`` (``m`` columns; empty ``ci``: dense rows)."""
    k0, k1 = (i * m, i * m + m) if ci.shape[0] == 0 else (rp[i], rp[i + 1])
    gg = 0.0
    for k in range(k0, k1):
        gg += cv[k] * cv[k]
    return gg


@kernel(inline="always")
def _row_step(rp, ci, cv, i, f, u, out):  # pragma: no cover - compiled
    """``out = u - f G[i]`` (empty ``ci``: dense rows)."""
    m = u.shape[0]
    if ci.shape[0] == 0:
        for j in range(m):
            out[j] = u[j] - f * cv[i * m + j]
        return
    for j in range(m):
        out[j] = u[j]
    for k in range(rp[i], rp[i + 1]):
        out[ci[k]] = u[ci[k]] - f * cv[k]


@kernel  # (not inlined: inside prefilter this block slowed its row loop 4x, measured)
def _one_row(rp, ci, cv, i, r, u, out):  # pragma: no cover - compiled
    """The projection ``out = u - r G[i] / |G[i]|^2`` onto row ``i`` (residual ``r``
    at ``u``); False where it does not exist (a zero or non-finite row).
    """
    gg = _row_sq(rp, ci, cv, i, u.shape[0])
    if not (gg > 1e-300 and math.isfinite(r)):
        return False
    _row_step(rp, ci, cv, i, r / gg, u, out)
    return True


@kernel
def row_l1(rp, cv, l1):  # pragma: no cover - compiled
    """The 1-norm of every compressed row (for ``dual_qp``'s row skipping)."""
    for i in range(l1.shape[0]):
        a = 0.0
        for k in range(rp[i], rp[i + 1]):
            a += abs(cv[k])
        l1[i] = a


@kernel(inline="always")
def _max_res(rp, ci, cv, h, u, cand, nc, direct):  # pragma: no cover - compiled
    """``max (G u - h)`` over rows ``0..nc-1`` (``direct``) or ``cand[:nc]``; NaN if a
    row is NaN.
    """
    res = -np.inf
    for c in range(nc):
        s = _row_res(rp, ci, cv, h, c if direct else cand[c], u)
        if s != s:
            return s
        if s > res:
            res = s
    return res


@kernel
def cand_residual(rp, ci, cv, h, u, cand, nc):  # pragma: no cover - compiled
    """:func:`residual` over the rows ``cand[:nc]`` (ascending); with ``dual_qp``'s
    last list, ``max(res, 0)`` is the full residual's (the other rows are negative).
    """
    return _max_res(rp, ci, cv, h, u, cand, nc, False)


@kernel
def residual(rp, ci, cv, h, u):  # pragma: no cover - compiled
    """``max_i (G u - h)_i`` over the ``len(h)`` rows (NaN if a row is NaN)."""
    return _max_res(rp, ci, cv, h, u, _NO_CAND, h.shape[0], True)


@kernel(inline="always")
def _prefilter(rp, ci, cv, h, K, u_ref, tol, out, s0, l1, norms):  # pragma: no cover
    """``(path, residual)`` of the first tries for ``min ||u - u_ref||^2`` s.t.
    ``G u <= h``, whose first ``K`` rows are general rows and the last ``2m`` the bounds
    ``u <= ub``, ``-u <= -lb`` (``+I``, ``-I``: ``ub = h[K:K+m]``, ``lb = -h[K+m:]``):
    0 = ``u_ref`` meets every row; 1 = the closed-form point written to ``out`` -- the
    projection onto the one violated row, or with only bound rows violated the box
    clip ``min(max(u_ref, lb), ub)`` -- meets them to ``tol``; 2 = neither (call the
    solver). A NaN row counts as violated. Also each row's residual at ``u_ref``
    (``s0``) and, with ``norms`` (a constant of each caller: the branch compiles away),
    its 1-norm (``l1``, :func:`row_l1`'s, in the same pass): what ``dual_qp`` needs.
    """
    R = h.shape[0]
    m = u_ref.shape[0]
    imax = 0
    rmax = -np.inf
    nv = 0
    kv = 0
    for i in range(R):
        if norms:
            s, a = _row_res_l1(rp, ci, cv, h, i, u_ref)
            l1[i] = a
        else:
            s = _row_res(rp, ci, cv, h, i, u_ref)
        s0[i] = s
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
        if not _one_row(rp, ci, cv, imax, rmax, u_ref, out):
            return 2, 0.0
    elif kv == 0:
        for j in range(m):
            out[j] = min(max(u_ref[j], -h[K + m + j]), h[K + j])
    else:
        return 2, 0.0
    res = residual(rp, ci, cv, h, out)
    if res <= tol:
        return 1, max(res, 0.0)
    return 2, 0.0


@kernel
def prefilter(rp, ci, cv, h, K, u_ref, tol, out, s0):  # pragma: no cover - compiled
    """:func:`_prefilter` (the single shield's: no row norms)."""
    return _prefilter(rp, ci, cv, h, K, u_ref, tol, out, s0, s0, False)


@kernel
def prefilter_norms(rp, ci, cv, h, K, u_ref, tol, out, s0, l1):  # pragma: no cover - compiled
    """:func:`_prefilter` with each row's 1-norm into ``l1`` (the batched QP's)."""
    return _prefilter(rp, ci, cv, h, K, u_ref, tol, out, s0, l1, True)


@kernel
def all_finite(a):  # pragma: no cover - compiled
    """Whether every entry of the flat array ``a`` is finite."""
    for j in range(a.shape[0]):
        if not math.isfinite(a[j]):
            return False
    return True
