"""The batched shield's QP solver: Goldfarb-Idnani's dual active-set method on
compressed rows, and the first tries of :meth:`shields.problem.Problem.solve` on them.

``min ||u - r||^2 s.t. G u <= h`` with ``G`` (R, m) as compressed rows ``rp, ci, cv``
(:func:`to_csr`) and the same rows by column ``cp, cr, ck`` (:func:`column_index`).
:func:`csr_prefilter` is :func:`shields.jit.prefilter` on compressed rows (``u = r``
itself, the one-row or box projection), and it leaves behind each row's residual at
``r`` (``s0``) and the 1-norm of each row (``l1``, as :func:`row_l1`): what
:func:`dual_qp` needs to skip rows.

**Row skipping.** Row ``i``'s residual at ``u`` is ``s0_i + sum_k G_ik (u_k - r_k)``, so
with a radius ``rc_k >= |u_k - r_k|`` per column it is at most ``bnd_i = s0_i + sum_k
|G_ik| rc_k``. Each iteration scans only the candidate rows, those whose ``bnd`` is above
``-1e-6 (1 + |h_i| + l1_i unorm)`` (a rounding margin; ``unorm`` bounds ``|u|``); the
others are provably satisfied. A column's radius starts at 0 and grows (to twice the
distance, at least 1e-3) when ``u`` leaves it; then only the rows of that column are
updated (``cp, cr, ck``), and rows that may now be violated join the list. The margins
are recomputed, in one pass over the rows, only when a radius outgrows ``unorm``'s
allowance. The shield's rows touch at most four columns, and only the columns of
binding rows move: on swarm20 (40 columns, 370 rows) the list holds about 22 rows
against about 150 with one radius for all columns. The most violated row is the
largest residual, the lowest index among equals, as a full scan in row order picks;
so the iterates, the chosen rows and the result are a full scan's, bit for bit. The
active rows' QR runs on the columns they touch (:mod:`shields.batch_qr`).

:func:`dual_qp` can also start from a guessed active set (``q0`` rows in ``act``, e.g.
the previous step's): it rebuilds their QR, solves the equality-constrained problem on
them and keeps the start only if every multiplier is positive (a dual-feasible start,
from which the method is exact as from the empty set). Otherwise it starts from the
rows that ``r`` violates on pairwise disjoint columns, the most violated first
(:func:`_disjoint_rows`: on disjoint columns each row's projection is independent of
the others, with multiplier ``s0 / |g|^2 > 0``, so the start is always dual feasible;
it holds the violated speed-box and axis-limit rows and the pair rows of robots no
other chosen row touches: on swarm20 B = 64 with random actions 5.2 rows, and 4.0
iterations per solve down to 1.7, against the one-entry rows alone; its QR, multipliers
and point in closed form, :func:`shields.batch_qr.disjoint_start`), and without any
from ``u = r``. The result is the same unique minimiser either way (to rounding).

All kernels are :func:`shields.jit.kernel`; :func:`solve_dense` runs :func:`dual_qp`
on a dense ``G`` (the tests compare it with DAQP). The compressed-row helpers
(:func:`to_csr`, :func:`column_index`, :func:`csr_prefilter`, :func:`row_l1`, the
residuals) live in :mod:`shields.batch_csr` and are importable from here as before.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from shields.batch_csr import (  # noqa: F401 (_row_dot: importable from here as before)
    _row_dot,
    cand_residual,
    column_index,
    csr_prefilter,
    csr_residual,
    row_l1,
    to_csr,
)
from shields.batch_qr import (
    add_cols,
    back_solve,
    disjoint_start,
    project,
    rebuild_qr,
    warm_start,
)
from shields.jit import kernel

__all__ = ["to_csr", "dual_qp", "csr_residual", "cand_residual", "csr_prefilter", "row_l1",
           "solve_dense", "QPScratch"]

_MARGIN = 1e-6  # rounding margin of a skipped row (see the module docstring)
_RC_MIN = 1e-3  # the smallest radius of a column that moved


class QPScratch(NamedTuple):
    """Scratch arrays of :func:`dual_qp` for ``m`` variables and ``R`` rows
    (:meth:`alloc`): the active set and its QR, the rows' residuals at ``r`` and 1-norms
    (inputs), the candidate list and the row-skipping state (see the module docstring).
    """

    act: np.ndarray   # (m + 1,) intp: the active rows
    lam: np.ndarray   # (m + 1,): their multipliers
    Qt: np.ndarray    # (m + 1, m): Q transposed
    Rm: np.ndarray    # (m + 1, m + 1)
    z: np.ndarray     # (m,)
    w: np.ndarray     # (m + 1,)
    gp: np.ndarray    # (m,)
    rw: np.ndarray    # (m + 1,)
    s0: np.ndarray    # (R,): each row's residual at r (input)
    l1: np.ndarray    # (R,): each row's 1-norm (input)
    cand: np.ndarray  # (R,) intp: the candidate rows
    bnd: np.ndarray   # (R,): each row's bound at the columns' radii
    thr: np.ndarray   # (R,): its skipping threshold
    inc: np.ndarray   # (R,) bool: in the candidate list
    rc: np.ndarray    # (m,): the columns' radii
    sc: np.ndarray    # (m,) intp: the columns the active rows touch (ascending)
    ins: np.ndarray   # (m,) bool: in sc

    @staticmethod
    def alloc(m: int, R: int) -> QPScratch:
        """Fresh scratch for ``m`` variables and ``R`` rows (:func:`qp_scratch`)."""
        return qp_scratch(m, R)


@kernel(inline="always")
def qp_scratch(m, R):  # pragma: no cover - compiled
    """A fresh :class:`QPScratch` for ``m`` variables and ``R`` rows (also inside the
    compiled shield, one per range of envs).
    """
    return QPScratch(np.zeros(m + 1, np.intp), np.empty(m + 1), np.empty((m + 1, m)),
                     np.empty((m + 1, m + 1)), np.empty(m), np.empty(m + 1), np.empty(m),
                     np.empty(m + 1), np.empty(R), np.empty(R), np.empty(R, np.intp),
                     np.empty(R), np.empty(R), np.zeros(R, np.bool_), np.empty(m),
                     np.empty(m, np.intp), np.zeros(m, np.bool_))


@kernel(inline="always")
def _thresholds(h, l1, unorm, bnd, thr, inc, cand):  # pragma: no cover - compiled
    """Every row's skipping threshold for ``|u| <= unorm``; the candidate list anew
    (ascending) and its length.
    """
    nc = 0
    for i in range(h.shape[0]):
        t = -_MARGIN * (1.0 + abs(h[i]) + l1[i] * unorm)
        thr[i] = t
        b = not (bnd[i] <= t)
        inc[i] = b
        if b:
            cand[nc] = i
            nc += 1
    return nc


@kernel(inline="always")
def _radii(u, r, rc, dr, cap):  # pragma: no cover - compiled
    """Grow the radius of every column that ``u`` left (``dr``: by how much, else 0):
    ``(grown, past cap, NaN)``.
    """
    grown = past = False
    for j in range(u.shape[0]):
        d = abs(u[j] - r[j])
        if d <= rc[j]:
            dr[j] = 0.0
            continue
        if d != d:
            return grown, past, True
        nr = max(2.0 * d, _RC_MIN)
        dr[j] = nr - rc[j]
        rc[j] = nr
        grown = True
        past = past or not nr <= cap
    return grown, past, False


@kernel(inline="always")
def _widen(cp, cr, ck, cv, dr, bnd, thr, inc, cand, nc, test):  # pragma: no cover
    """Raise the bounds of the rows of every column whose radius grew by ``dr``; with
    ``test``, rows that may now be violated join ``cand``. The list's new length.
    """
    for j in range(dr.shape[0]):
        dj = dr[j]
        if dj > 0.0:
            for kk in range(cp[j], cp[j + 1]):
                i = cr[kk]
                b = bnd[i] + abs(cv[ck[kk]]) * dj
                bnd[i] = b
                if test and not inc[i] and not (b <= thr[i]):
                    inc[i] = True
                    cand[nc] = i
                    nc += 1
    return nc


@kernel(inline="always")
def _most_violated(rp, ci, cv, h, u, cand, nc):  # pragma: no cover - compiled
    """``(row, nan)``: the most violated candidate row (-1: none; the lowest index of
    equals, as a scan in row order).
    """
    p = -1
    vmax = 0.0
    for c in range(nc):
        i = cand[c]
        s = -h[i]
        for k in range(rp[i], rp[i + 1]):
            s += cv[k] * u[ci[k]]
        if s > 1e-12 * (1.0 + abs(h[i])) and (s > vmax or (s == vmax and i < p)):
            vmax = s
            p = i
        elif s != s:
            return p, True
    return p, False


@kernel(inline="always")
def _disjoint_rows(rp, ci, cv, h, s0, act, cand, used, m):  # pragma: no cover - compiled
    """The rows that ``r`` violates (``s0 > 1e-12 (1 + |h|)``, the violation test of
    :func:`_most_violated`) on pairwise disjoint columns, into ``act``: the most violated
    first (the lowest index among equals), each kept if it touches no column of the rows
    kept before it and is not all zero; their count. ``cand``: scratch; ``used``: the
    columns' flags (scratch, float).

    On disjoint columns the rows' equality-constrained minimiser is ``r`` moved onto each
    row on its own, with multipliers ``s0 / |g|^2 > 0``: always a dual-feasible start.
    """
    nv = 0
    for i in range(s0.shape[0]):
        si = s0[i]
        if si > 1e-12 * (1.0 + abs(h[i])):
            pos = nv  # (insertion by s0, descending; rows come in ascending order)
            while pos > 0 and s0[cand[pos - 1]] < si:
                cand[pos] = cand[pos - 1]
                pos -= 1
            cand[pos] = i
            nv += 1
    for j in range(m):
        used[j] = 0.0
    q = 0
    for c in range(nv):
        i = cand[c]
        free = True
        gg = 0.0
        for k in range(rp[i], rp[i + 1]):
            gg += cv[k] * cv[k]
            if used[ci[k]] != 0.0:
                free = False
                break
        if not (free and gg > 1e-200):
            continue
        for k in range(rp[i], rp[i + 1]):
            used[ci[k]] = 1.0
        act[q] = i
        q += 1
    return q


@kernel(inline="always")
def _add_row(rp, ci, cv, h, u, p, qs, q, ns, it, max_iter):  # pragma: no cover - compiled
    """Goldfarb-Idnani's step for the violated row ``p``: partial steps (each dropping
    the active row whose multiplier reaches 0, and rebuilding the QR) until the full
    step that makes ``p`` active. Returns ``(code, q, ns, it)``: code 0 added, 1
    infeasible, 2 iteration limit.
    """
    act, lam, Qt, Rm, z, w, gp, rw, sc = qs.act, qs.lam, qs.Qt, qs.Rm, qs.z, qs.w, qs.gp, \
        qs.rw, qs.sc
    ns = add_cols(rp, ci, p, sc, ns, qs.ins, Qt, q)
    for jj in range(ns):
        gp[sc[jj]] = 0.0
    for k in range(rp[p], rp[p + 1]):
        gp[ci[k]] = cv[k]
    lam_p = 0.0
    while True:
        zz = project(Qt, q, gp, z, w, sc, ns)
        gg = 0.0
        s = -h[p]
        for jj in range(ns):
            j = sc[jj]
            gg += gp[j] * gp[j]
            s += gp[j] * u[j]
        for k in range(q):  # (the R column of p if it is added)
            rw[k] = w[k]
        back_solve(Rm, w, q)  # multiplier direction
        t1 = np.inf  # partial step: the first active multiplier to reach 0
        kdrop = -1
        for k in range(q):
            if w[k] > 1e-14 and lam[k] / w[k] < t1:
                t1 = lam[k] / w[k]
                kdrop = k
        dep = zz <= 1e-20 * max(gg, 1e-300)
        t2 = np.inf if dep else s / zz
        t = min(t1, t2)
        if t == np.inf:
            return 1, q, ns, it
        for k in range(q):
            lam[k] -= t * w[k]
        lam_p += t
        if not dep:
            for jj in range(ns):
                u[sc[jj]] -= t * z[sc[jj]]
        if t2 <= t1:  # full step: p joins the active set
            nz = math.sqrt(zz)
            for jj in range(ns):
                Qt[q, sc[jj]] = z[sc[jj]] / nz
            for k in range(q):
                Rm[k, q] = rw[k]
                Rm[q, k] = 0.0
            Rm[q, q] = nz
            act[q] = p
            lam[q] = lam_p
            return 0, q + 1, ns, it
        for k in range(kdrop, q - 1):  # drop kdrop; rebuild the QR of the rest
            act[k] = act[k + 1]
            lam[k] = lam[k + 1]
        q -= 1
        if not rebuild_qr(rp, ci, cv, act, q, Qt, Rm, z, w, sc, ns):
            return 1, q, ns, it
        it += 1
        if it >= max_iter:
            return 2, q, ns, it


@kernel
def dual_qp(rp, ci, cv, cp, cr, ck, h, r, u, qs, q0, max_iter):  # pragma: no cover - compiled
    """``min ||u - r||^2`` s.t. ``G u <= h`` by Goldfarb-Idnani's dual active-set method
    with the Hessian ``2 I``: start at ``u = r`` (or at the warm start ``qs.act[:q0]``,
    see the module docstring), add the most violated row, step in the null space of the
    active rows while their multipliers stay >= 0 (dropping one that reaches 0). The
    active rows' QR (:mod:`shields.batch_qr`) is extended on an add and rebuilt on a
    drop. ``rp, ci, cv``: the rows; ``cp, cr, ck``: the same by column
    (:func:`column_index`); ``qs``: a :class:`QPScratch` whose ``s0``, ``l1`` hold each
    row's residual at ``r`` (:func:`csr_prefilter`) and gradient 1-norm (:func:`row_l1`).

    Writes ``u`` and the final active set ``qs.act[:q]``; returns ``(status, iterations,
    q, nc)`` (``qs.cand[:nc]``: the last candidate list, which holds every row that is
    not provably satisfied at ``u``): status 0 solved (no row violated by more than
    ``1e-12 (1 + |h_i|)``), 1 infeasible (a violated row is a non-negative combination
    of the active ones: no step exists), 2 iteration limit.
    """
    m = u.shape[0]
    act, rc, dr = qs.act, qs.rc, qs.z
    q, ns = warm_start(rp, ci, cv, h, r, u, act, q0, qs.lam, qs.Qt, qs.Rm, qs.z, qs.w,
                       qs.sc, qs.ins) if q0 > 0 else (0, 0)
    if q == 0:  # else: the rows violated at r on disjoint columns (dual feasible)
        q, ns = disjoint_start(rp, ci, cv, r, qs.s0, u, act,
                               _disjoint_rows(rp, ci, cv, h, qs.s0, act, qs.cand, qs.z, m),
                               qs.lam, qs.Qt, qs.Rm, qs.sc, qs.ins)
    rnorm = 0.0
    for j in range(m):
        rnorm = max(rnorm, abs(r[j]))
        rc[j] = 0.0
    for i in range(h.shape[0]):
        qs.bnd[i] = qs.s0[i]
    cap = -1.0  # the radius the thresholds allow (none yet)
    nc = 0
    it = 0
    while it < max_iter:
        it += 1
        grown, past, nan = _radii(u, r, rc, dr, cap)
        if nan:
            return 1, it, q, nc
        if grown:
            nc = _widen(cp, cr, ck, cv, dr, qs.bnd, qs.thr, qs.inc, qs.cand, nc, not past)
        if past or cap < 0.0:  # thresholds for a larger |u| (or the first), the list anew
            cap = 0.0
            for j in range(m):
                cap = max(cap, 2.0 * rc[j])
            nc = _thresholds(h, qs.l1, rnorm + cap, qs.bnd, qs.thr, qs.inc, qs.cand)
        p, nan = _most_violated(rp, ci, cv, h, u, qs.cand, nc)
        if nan:
            return 1, it, q, nc
        if p < 0:
            return 0, it, q, nc
        code, q, ns, it = _add_row(rp, ci, cv, h, u, p, qs, q, ns, it, max_iter)
        if code:
            return code, it, q, nc
    return 2, it, q, nc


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
    s = QPScratch.alloc(m, R)
    s.s0[:] = G @ r - h
    s.l1[:] = np.abs(G).sum(axis=1)
    q0 = 0
    if warm is not None:
        warm = np.asarray(warm, dtype=np.intp)[: m]
        s.act[: len(warm)] = warm
        q0 = len(warm)
    u = np.empty(m)
    st, it, q, _ = dual_qp(rp, ci, cv, *column_index(rp, ci, m), h, r, u, s, q0,
                           int(max_iter))
    if full:
        return u, int(st), int(it), s.act[:q].copy()
    return u, int(st)
