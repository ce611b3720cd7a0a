"""The batched shield's QP solver: Goldfarb-Idnani's dual active-set method on
compressed rows, and the first tries of :meth:`shields.problem.Problem.solve` on them.

``min ||u - r||^2 s.t. G u <= h`` with ``G`` (R, m) as compressed rows ``rp, ci, cv``
(:func:`to_csr`). :func:`csr_prefilter` is :func:`shields.jit.prefilter` on compressed
rows (``u = r`` itself, the one-row or box projection), and it leaves behind each row's
residual at ``r`` (``s0``); with the 1-norm of each row (``l1``, :func:`row_l1`) that is
what :func:`dual_qp` needs to skip rows. A row can only be violated at ``u`` if
``s0 + l1 * max|u - r| > 0``, so each iteration of :func:`dual_qp` scans the rows of a
candidate list (rebuilt when ``u`` moves further from ``r`` than the list allows),
not all ``R``; the rows it leaves out are provably satisfied (with a rounding margin
of ``1e-6 (1 + |h| + l1 |u|)``), so the iterates, the chosen rows and the result are
those of a full scan, bit for bit.

:func:`dual_qp` can also start from a guessed active set (``q0`` rows in ``act``, e.g.
the previous step's): it rebuilds their QR, solves the equality-constrained problem on
them and keeps the start only if every multiplier is positive (a dual-feasible start,
from which the method is exact as from the empty set). Otherwise it starts from the
one-entry rows (the speed box, axis limits) that ``r`` violates, one per column
(:func:`_axis_rows`: always dual feasible, and the answer for those coordinates unless
a general row moves them: on swarm20 with random actions half of the final active
rows, 6.5 iterations down to 3.7), and without any from ``u = r``. The result is the
same unique minimiser either way (to rounding).

All kernels are :func:`shields.jit.kernel`; :func:`solve_dense` runs :func:`dual_qp`
on a dense ``G`` (the tests compare it with DAQP). The compressed-row helpers
(:func:`to_csr`, :func:`csr_prefilter`, :func:`row_l1`, the residuals) live in
:mod:`shields.batch_csr` and are importable from here as before.
"""

from __future__ import annotations

import math

import numpy as np

from shields.batch_csr import (
    _row_dot,
    cand_residual,
    csr_prefilter,
    csr_residual,
    row_l1,
    to_csr,
)
from shields.jit import kernel

__all__ = ["to_csr", "dual_qp", "csr_residual", "cand_residual", "csr_prefilter", "row_l1",
           "solve_dense",
           "QPScratch"]

_MARGIN = 1e-6  # rounding margin of a skipped row (see the module docstring)


@kernel(inline="always")
def _candidates(s0, l1, h, rad, unorm, cand):  # pragma: no cover - compiled
    """Rows that may be violated within ``max|u - r| <= rad`` (ascending); their count."""
    nc = 0
    for i in range(h.shape[0]):
        if not (s0[i] + l1[i] * rad <= -_MARGIN * (1.0 + abs(h[i]) + l1[i] * unorm)):
            cand[nc] = i
            nc += 1
    return nc


@kernel(inline="always")
def _most_violated(rp, ci, cv, h, u, cand, nc):  # pragma: no cover - compiled
    """``(row, nan)``: the most violated candidate row (-1: none; the first of equals)."""
    p = -1
    vmax = 0.0
    for c in range(nc):
        i = cand[c]
        s = -h[i]
        for k in range(rp[i], rp[i + 1]):
            s += cv[k] * u[ci[k]]
        if s > 1e-12 * (1.0 + abs(h[i])) and s > vmax:
            vmax = s
            p = i
        elif s != s:
            return p, True
    return p, False


@kernel(inline="always")
def _project(Qt, q, gp, z, w, m):  # pragma: no cover - compiled
    """``w = Q^T g``, ``z = g - Q w`` (modified Gram-Schmidt, twice); returns ``|z|^2``."""
    for j in range(m):
        z[j] = gp[j]
    for k in range(q):
        w[k] = 0.0
    for _rep in range(2):
        for k in range(q):
            d = 0.0
            for j in range(m):
                d += Qt[k, j] * z[j]
            w[k] += d
            for j in range(m):
                z[j] -= d * Qt[k, j]
    zz = 0.0
    for j in range(m):
        zz += z[j] * z[j]
    return zz


@kernel(inline="always")
def _back_solve(Rm, w, q):  # pragma: no cover - compiled
    """``w = Rm^{-1} w`` (upper triangular, first ``q`` rows)."""
    for k in range(q - 1, -1, -1):
        s = w[k]
        for kk in range(k + 1, q):
            s -= Rm[k, kk] * w[kk]
        w[k] = s / Rm[k, k]


@kernel(inline="always")
def _rebuild_qr(rp, ci, cv, act, q, Qt, Rm, z, m):  # pragma: no cover - compiled
    """The QR of the active rows ``act[:q]`` (``G_A^T = Q Rm``); False if dependent."""
    for k in range(q):
        a = act[k]
        for j in range(m):
            z[j] = 0.0
        for kk in range(rp[a], rp[a + 1]):
            z[ci[kk]] = cv[kk]
        for kk in range(k + 1):
            Rm[k, kk] = 0.0
        for kk in range(k):
            Rm[kk, k] = 0.0
        for _rep in range(2):
            for kk in range(k):
                d = 0.0
                for j in range(m):
                    d += Qt[kk, j] * z[j]
                Rm[kk, k] += d
                for j in range(m):
                    z[j] -= d * Qt[kk, j]
        nz = 0.0
        for j in range(m):
            nz += z[j] * z[j]
        nz = math.sqrt(nz)
        if not nz > 1e-300:
            return False
        Rm[k, k] = nz
        for j in range(m):
            Qt[k, j] = z[j] / nz
    return True


@kernel(inline="always")
def _warm_start(rp, ci, cv, h, r, u, act, q0, lam, Qt, Rm, z, w, m):  # pragma: no cover
    """``u``, ``lam`` of the equality-constrained problem on ``act[:q0]``
    (``u = r - G_A^T lam``, ``G_A G_A^T lam = G_A r - h_A``); the size of the active set
    kept (0: the start is not dual feasible, ``u = r``).
    """
    if q0 <= 0 or q0 > m or not _rebuild_qr(rp, ci, cv, act, q0, Qt, Rm, z, m):
        return 0
    for k in range(q0):  # Rm^T y = G_A r - h_A (forward), then Rm lam = y (back)
        a = act[k]
        s = _row_dot(rp, ci, cv, a, r) - h[a]
        for kk in range(k):
            s -= Rm[kk, k] * w[kk]
        w[k] = s / Rm[k, k]
    for k in range(q0):
        lam[k] = w[k]
    _back_solve(Rm, lam, q0)
    for k in range(q0):
        if not lam[k] > 0.0:
            return 0
    for j in range(m):  # u = r - Q Rm lam = r - Q w
        s = r[j]
        for k in range(q0):
            s -= Qt[k, j] * w[k]
        u[j] = s
    return q0


@kernel(inline="always")
def _add_row(rp, ci, cv, h, u, p, act, lam, Qt, Rm, z, w, gp, rw, q, it,
             max_iter):  # pragma: no cover - compiled
    """Goldfarb-Idnani's step for the violated row ``p``: partial steps (each dropping
    the active row whose multiplier reaches 0, and rebuilding the QR) until the full
    step that makes ``p`` active. Returns ``(code, q, it)``: code 0 added, 1 infeasible,
    2 iteration limit.
    """
    m = u.shape[0]
    for j in range(m):
        gp[j] = 0.0
    for k in range(rp[p], rp[p + 1]):
        gp[ci[k]] = cv[k]
    lam_p = 0.0
    while True:
        zz = _project(Qt, q, gp, z, w, m)
        gg = 0.0
        for j in range(m):
            gg += gp[j] * gp[j]
        for k in range(q):  # (the R column of p if it is added)
            rw[k] = w[k]
        _back_solve(Rm, w, q)  # multiplier direction
        t1 = np.inf  # partial step: the first active multiplier to reach 0
        kdrop = -1
        for k in range(q):
            if w[k] > 1e-14 and lam[k] / w[k] < t1:
                t1 = lam[k] / w[k]
                kdrop = k
        dep = zz <= 1e-20 * max(gg, 1e-300)
        s = -h[p]
        for j in range(m):
            s += gp[j] * u[j]
        t2 = np.inf if dep else s / zz
        t = min(t1, t2)
        if t == np.inf:
            return 1, q, it
        for k in range(q):
            lam[k] -= t * w[k]
        lam_p += t
        if not dep:
            for j in range(m):
                u[j] -= t * z[j]
        if t2 <= t1:  # full step: p joins the active set
            nz = math.sqrt(zz)
            for j in range(m):
                Qt[q, j] = z[j] / nz
            for k in range(q):
                Rm[k, q] = rw[k]
                Rm[q, k] = 0.0
            Rm[q, q] = nz
            act[q] = p
            lam[q] = lam_p
            return 0, q + 1, it
        for k in range(kdrop, q - 1):  # drop kdrop; rebuild the QR of the rest
            act[k] = act[k + 1]
            lam[k] = lam[k + 1]
        q -= 1
        if not _rebuild_qr(rp, ci, cv, act, q, Qt, Rm, z, m):
            return 1, q, it
        it += 1
        if it >= max_iter:
            return 2, q, it


@kernel(inline="always")
def _axis_rows(rp, ci, s0, act, z, m):  # pragma: no cover - compiled
    """The rows of one entry (a bound, an axis limit) that ``r`` violates
    (``s0 > 0``), the first per column, into ``act``; their count.

    On distinct columns their equality-constrained minimiser is ``r`` moved onto each
    row, with multipliers ``s0 / c^2 > 0``: always a dual-feasible start. ``z``: scratch.
    """
    for j in range(m):
        z[j] = 0.0
    q = 0
    for i in range(s0.shape[0]):
        if rp[i + 1] - rp[i] == 1 and s0[i] > 0.0 and z[ci[rp[i]]] == 0.0:
            z[ci[rp[i]]] = 1.0
            act[q] = i
            q += 1
    return q


@kernel
def dual_qp(rp, ci, cv, h, r, u, act, lam, Qt, Rm, z, w, gp, rw, s0, l1, cand, q0,
            max_iter):  # pragma: no cover - compiled
    """``min ||u - r||^2`` s.t. ``G u <= h`` by Goldfarb-Idnani's dual active-set method
    with the Hessian ``2 I``: start at ``u = r`` (or at the warm start ``act[:q0]``, see
    the module docstring), add the most violated row, step in the null space of the
    active rows while their multipliers stay >= 0 (dropping one that reaches 0). The
    active rows' QR (``Qt`` = Q transposed, ``Rm``; modified Gram-Schmidt, twice) is
    extended on an add and rebuilt on a drop. ``s0``, ``l1``: each row's residual at
    ``r`` (:func:`csr_prefilter`) and gradient 1-norm (:func:`row_l1`), ``cand`` (R,)
    scratch.

    Writes ``u`` and the final active set ``act[:q]``; returns ``(status, iterations,
    q, nc)`` (``cand[:nc]``: the last candidate list, which holds every row that is not
    provably satisfied at ``u``): status 0 solved (no row violated by more than
    ``1e-12 (1 + |h_i|)``), 1 infeasible (a violated row is a non-negative combination
    of the active ones: no step exists), 2 iteration limit. Scratch: ``act`` (m + 1,)
    intp, ``lam`` (m + 1,), ``Qt`` (m + 1, m), ``Rm`` (m + 1, m + 1), ``z``, ``gp``
    (m,), ``w``, ``rw`` (m + 1,).
    """
    m = u.shape[0]
    q = _warm_start(rp, ci, cv, h, r, u, act, q0, lam, Qt, Rm, z, w, m)
    if q == 0:  # else: the axis rows violated at r (always a dual-feasible start)
        q = _warm_start(rp, ci, cv, h, r, u, act, _axis_rows(rp, ci, s0, act, z, m), lam,
                        Qt, Rm, z, w, m)
    if q == 0:
        for j in range(m):
            u[j] = r[j]
    rnorm = 0.0
    for j in range(m):
        rnorm = max(rnorm, abs(r[j]))
    rad = -1.0
    nc = 0
    it = 0
    while it < max_iter:
        it += 1
        d = 0.0
        for j in range(m):
            d = max(d, abs(u[j] - r[j]))
        if not d <= rad:  # u left the candidates' radius (or is NaN): new list
            rad = max(2.0 * d, 1e-3)
            nc = _candidates(s0, l1, h, rad, rnorm + rad, cand)
        p, nan = _most_violated(rp, ci, cv, h, u, cand, nc)
        if nan:
            return 1, it, q, nc
        if p < 0:
            return 0, it, q, nc
        code, q, it = _add_row(rp, ci, cv, h, u, p, act, lam, Qt, Rm, z, w, gp, rw, q, it,
                               max_iter)
        if code:
            return code, it, q, nc
    return 2, it, q, nc


class QPScratch:
    """Scratch arrays of :func:`dual_qp` for ``m`` variables and ``R`` rows."""

    def __init__(self, m: int, R: int):
        self.act = np.zeros(m + 1, np.intp)
        self.lam = np.empty(m + 1)
        self.Qt = np.empty((m + 1, m))
        self.Rm = np.empty((m + 1, m + 1))
        self.z, self.w, self.gp, self.rw = np.empty(m), np.empty(m + 1), np.empty(m), \
            np.empty(m + 1)
        self.s0, self.l1, self.cand = np.empty(R), np.empty(R), np.empty(R, np.intp)


def solve_dense(G: np.ndarray, h: np.ndarray, r: np.ndarray, max_iter: int = 500,
                warm=None, full: bool = False):
    """:func:`dual_qp` on a dense ``G`` (R, m): ``(u, status)`` (status 0: solved).
    ``warm``: rows of a guessed active set (the warm start); ``full=True`` returns
    ``(u, status, iterations, active rows)``.
    """
    G = np.ascontiguousarray(G, dtype=float)
    h = np.ascontiguousarray(h, dtype=float)
    r = np.ascontiguousarray(r, dtype=float)
    R, m = G.shape
    rp, ci, cv = np.empty(R + 1, np.intp), np.empty(R * m, np.intp), np.empty(R * m)
    to_csr(G, rp, ci, cv)
    s = QPScratch(m, R)
    s.s0[:] = G @ r - h
    s.l1[:] = np.abs(G).sum(axis=1)
    q0 = 0
    if warm is not None:
        warm = np.asarray(warm, dtype=np.intp)[: m]
        s.act[: len(warm)] = warm
        q0 = len(warm)
    u = np.empty(m)
    st, it, q, _ = dual_qp(rp, ci, cv, h, r, u, s.act, s.lam, s.Qt, s.Rm, s.z, s.w, s.gp,
                           s.rw, s.s0, s.l1, s.cand, q0, int(max_iter))
    if full:
        return u, int(st), int(it), s.act[:q].copy()
    return u, int(st)
