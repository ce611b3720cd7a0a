"""The batched shield's tables and its compiled step (:func:`shield_range`).

For each env ``b`` of a range, :func:`shield_range` does what
:meth:`shields.shield.CBFQP.project` and ``ShieldWrapper`` do for one env, in four
inlined steps:

1. :func:`_nominal` -- the nominal velocity from the action
   (:func:`shields.jit.clip_saturate`);
2. :func:`_fill` -- the rows of the current objective's compiled
   :class:`shields.problem.Problem` at the env's state, by the single shield's kernels
   (:func:`shields.jit.shield_fill`, :func:`shields.jit.body_fill`), written straight
   into the problem's compressed rows (the fixed sparsity pattern: the kernels' flat
   placements are mapped to positions in ``cv``, so no dense matrix is written);
3. :func:`_solve` -- the first tries of :meth:`Problem.solve`
   (:func:`shields.batch_qp.csr_prefilter`: ``u_nom`` itself, the one-row or box
   projection) and, where rows bind, :func:`shields.batch_qp.dual_qp` (warm-started
   from the env's active set of the previous step when its objective is the same),
   with the single shield's acceptance check (``QPSolver.accept_tol`` on the
   residual);
4. the pre-filter cost (:func:`shields.jit.crossed`) and the shielded action.

An env whose compiled solve fails (infeasible, not converged, off its rows) or whose
action is not finite gets ``path = -1``: :class:`shields.batch.VectorShieldWrapper`
sends it through the single shield's ladder. Inputs are the named bundles
:class:`ShieldTables` (per objective of the env, padded to the longest) and
:class:`ShieldBatch` (per-env buffers and outputs); :func:`run_shield` calls the kernel
with their fields flattened, in one or more ranges of envs (threads, see
:func:`shield_chunks`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from shields import jit
from shields.batch_qp import cand_residual, csr_prefilter, dual_qp, row_l1
from shields.jit import kernel

__all__ = ["ShieldTables", "ShieldBatch", "compile_shield", "new_batch", "shield_range",
           "run_shield", "dense_rows"]

_CLOSED_FORM_TOL = 1e-12  # as shields.problem


class ShieldTables(NamedTuple):
    """Per objective ``i`` of the env (rows padded): the compiled problem's constants.

    ``cv0[i, :nnz[i]]`` / ``hx0[i, :rows[i]]``: its nonzeros (compressed rows ``rp``,
    ``ci``; the constant ones as built, ``+-I`` and limit rows) and right-hand sides;
    ``K``, ``k0``: its general rows and the first ZCBF row; the ZCBF rows' compact form
    ``C, bz, sidx, kc`` (``ns`` columns, ``nq`` rows), where their gradient entries go
    in ``cv`` (``cidx``, a dump slot for the unused ones) and ``margin``; the heading rows'
    positions ``com``; the body-collision rows and their positions ``bmap``.
    """

    cv0: np.ndarray
    nnz: np.ndarray
    hx0: np.ndarray
    rows: np.ndarray
    K: np.ndarray
    k0: np.ndarray
    C: np.ndarray      # (Kobj, L, 5)
    nC: np.ndarray
    bz: np.ndarray
    kc: np.ndarray
    nq: np.ndarray
    ns: np.ndarray
    sidx: np.ndarray
    cidx: np.ndarray
    nidx: np.ndarray
    margin: np.ndarray
    uni: bool
    com: np.ndarray
    prm: np.ndarray
    box_hi: np.ndarray
    box_lo: np.ndarray
    walls: np.ndarray
    alpha: float
    bI: np.ndarray
    bJ: np.ndarray
    b_beta: np.ndarray
    b_ratio: np.ndarray
    b_dist: np.ndarray
    b_margin: np.ndarray
    bmap: np.ndarray   # (Kobj, kb, 4) cv positions of a body row's columns 2i, 2i+1, 2j, 2j+1
    inv_a: float
    hinv: np.ndarray
    scale: float
    dt: float
    arena: np.ndarray  # the raw arena of CBFQP.would_violate (empty: none)
    accept: float      # the solver's tol (QPSolver.accept_tol)
    itol: float        # intervention tol (m/s)
    max_iter: int
    warm: bool         # warm-start dual_qp from the previous step's active set
    rp: np.ndarray     # (Kobj, max rows + 1): the fixed sparsity pattern, compressed rows
    ci: np.ndarray     # (Kobj, max nnz) column of each structural nonzero
    cq: np.ndarray     # (Kobj, nq) ZCBF row r: its curvature bound ||C_r||_F times its robot
    #                    slots (-1: not a quadratic with gradient g, always evaluated)


class ShieldBatch(NamedTuple):
    """Per-env buffers and outputs (B leading)."""

    cv: np.ndarray      # (B, max nnz + 1) the rows' nonzeros (+ a dump slot)
    hx: np.ndarray      # (B, max rows)
    u: np.ndarray       # (B, m) the shielded velocity
    u_nom: np.ndarray   # (B, m)
    path: np.ndarray    # 0 skip, 1 closed form, 2 compiled solver, -1 single shield
    corr: np.ndarray
    pre: np.ndarray     # bool: pre_filter_cost
    res: np.ndarray     # residual
    action: np.ndarray  # (B, m) float32
    last: np.ndarray    # objective whose layout cv / hx hold (-1: none)
    act: np.ndarray     # (B, m + 1) the active set of the last compiled solve
    nact: np.ndarray    # (B,) its size (0: none to start from)
    iters: np.ndarray   # (B,) dual_qp iterations of the last step (0: not called)


def _pad3(mats: list[np.ndarray], cols: int) -> np.ndarray:
    L = max((a.shape[0] for a in mats), default=0)
    out = np.zeros((len(mats), max(L, 1), cols))
    for k, a in enumerate(mats):
        out[k, : a.shape[0], : a.shape[1]] = a
    return out


def _pad2(rows: list[np.ndarray], dtype=float) -> tuple[np.ndarray, np.ndarray]:
    L = max((len(r) for r in rows), default=0)
    out = np.zeros((len(rows), max(L, 1)), dtype=dtype)
    for k, r in enumerate(rows):
        out[k, : len(r)] = r
    return out, np.array([len(r) for r in rows], dtype=np.int64)


def compile_shield(qp, x: np.ndarray, objectives: list, scale: float,
                   warm: bool = True) -> ShieldTables | None:
    """:class:`ShieldTables` of a :class:`~shields.shield.CBFQP` for the safety terms of
    each objective at states shaped like ``x`` (N, d), or None where a problem is not
    on the compiled form (``Problem._jfill`` is None: non-linear ``alpha``, other
    limits; rows on their terms' own kernels).
    """
    if not jit.ENABLED:
        return None
    probs = [qp._problem(x, terms, None) for terms in objectives]
    if any(p._jfill is None or getattr(p.srows, "kern", None) for p in probs):
        return None
    if len({p.kb for p in probs}) != 1:
        return None
    p0 = probs[0]
    jf = [p._jfill for p in probs]
    # _jfill: (uni, om, prm, box_hi, box_lo, walls, alpha, C, bz, sidx, kc, ns, idx, margin,
    #          buf, hx, K, k0, scratch)
    pats = [_pattern(p) for p in probs]
    L = max(len(pos) for _, _, pos in pats)  # the dump slot of cv: index L
    maps = []
    for p, (_, _, pos) in zip(probs, pats, strict=True):
        inv = np.full(p.buf.size, L, np.intp)
        inv[pos] = np.arange(len(pos))
        maps.append(inv)
    cv0, nnz = _pad2([p.buf[pos] for p, (_, _, pos) in zip(probs, pats, strict=True)])
    hx0, rows = _pad2([p.hx for p in probs])
    Cs = [np.asarray(j[7], dtype=float) for j in jf]
    bz, _ = _pad2([j[8] for j in jf])
    sidx, _ = _pad2([j[9] for j in jf], np.intp)
    kc, nq = _pad2([j[10] for j in jf])
    cidx, nidx = _pad2([inv[np.asarray(j[12], np.intp)] for j, inv in zip(jf, maps,
                                                                          strict=True)], np.intp)
    margin, _ = _pad2([j[13] for j in jf])
    com, _ = _pad2([inv[np.asarray(j[1], np.intp)] for j, inv in zip(jf, maps, strict=True)],
                   np.intp)
    m = p0.m
    if p0.kb:
        body = (p0.bI.astype(np.intp), p0.bJ.astype(np.intp), p0.b_beta, p0.b_ratio,
                p0.b_dist, p0.b_margin)
        bmap = np.zeros((len(probs), p0.kb, 4), np.intp)
        for o, (p, inv) in enumerate(zip(probs, maps, strict=True)):
            r0 = p.K - p.kb
            for k, (i, j) in enumerate(zip(p.bI, p.bJ, strict=True)):
                cols = (2 * i, 2 * i + 1, 2 * j, 2 * j + 1)
                bmap[o, k] = [inv[(r0 + k) * m + c] for c in cols]
    else:
        body = (np.zeros(0, np.intp), np.zeros(0, np.intp)) + (np.zeros(0),) * 4
        bmap = np.zeros((len(probs), 0, 4), np.intp)
    rp, _ = _pad2([a for a, _, _ in pats], np.intp)
    ci, _ = _pad2([c for _, c, _ in pats], np.intp)
    dyn = qp.dynamics
    arena = qp._arena_arr if qp.arena is not None else np.zeros(0)
    return ShieldTables(
        cv0, nnz, hx0, rows, np.array([p.K for p in probs], np.int64),
        np.array([p.kg + p.kl for p in probs], np.int64), _pad3(Cs, 5),
        np.array([c.shape[0] for c in Cs], np.int64), bz, kc, nq,
        np.array([j[11] for j in jf], np.int64), sidx, cidx, nidx, margin,
        bool(jf[0][0]), com, np.asarray(jf[0][2], float),
        jf[0][3], jf[0][4], np.asarray(jf[0][5], float), float(jf[0][6]), *body, bmap,
        float(dyn._inv_a), np.asarray(dyn._head_inv, float), float(scale), float(qp.dt),
        np.asarray(arena, float), float(qp.solver.tol), float(qp.intervention_tol), 500,
        bool(warm), rp, ci, _pad2([_curvature(C, b, si, nq_, ns_, m)
                                   for C, b, si, nq_, ns_ in zip(
                                       Cs, [j[8] for j in jf], [j[9] for j in jf],
                                       [len(j[10]) for j in jf], [j[11] for j in jf],
                                       strict=True)])[0],
    )


def _curvature(C, bz, sidx, nq: int, ns: int, m: int) -> np.ndarray:
    """Per ZCBF row: ``||C_r||_F * (robot slots)``, the bound of ``|d^T C_r d| / |d|_inf^2``
    that :func:`_crossed` uses, where the row's polynomial is ``h = y^T C y / 2 + c.y + k``
    (``C_r`` symmetric, ``bz = c``: then its gradient is the row's ``g`` and
    ``h(y + d) = h + g.d + d^T C d / 2`` exactly); -1 where it is not.
    """
    out = np.full(nq, -1.0)
    for r in range(nq):
        blk = np.asarray(C[r * ns: (r + 1) * ns], dtype=float)
        lin, c = blk[:, :ns], blk[:, ns]
        if np.array_equal(lin, lin.T) and np.array_equal(np.asarray(bz[r * ns: (r + 1) * ns]),
                                                         c):
            slots = np.asarray(sidx[r * ns: (r + 1) * ns])
            out[r] = float(np.sqrt((lin ** 2).sum())) * int(np.count_nonzero(slots < m))
    return out


def _pattern(p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rp, ci, pos)``: every entry of a :class:`~shields.problem.Problem`'s stacked
    matrix ``Gx`` that a fill can make nonzero (its constant entries, the ZCBF and
    heading placements, the body-collision rows' robots), row by row, columns ascending.
    """
    R, m = p.Gx.shape
    nz = np.zeros(R * m, bool)
    nz[np.flatnonzero(p.buf[: R * m])] = True
    jf = p._jfill
    for ix in (jf[12], jf[1]):
        ix = np.asarray(ix, dtype=np.intp)
        nz[ix[ix < R * m]] = True
    if p.kb:
        r0 = p.K - p.kb
        for k, (i, j) in enumerate(zip(p.bI, p.bJ, strict=True)):
            for c in (2 * i, 2 * i + 1, 2 * j, 2 * j + 1):
                nz[(r0 + k) * m + c] = True
    M = nz.reshape(R, m)
    rp = np.concatenate([[0], np.cumsum(M.sum(axis=1))]).astype(np.intp)
    pos = np.flatnonzero(nz).astype(np.intp)
    return rp, (pos % m).astype(np.intp), pos


def new_batch(tb: ShieldTables, B: int, m: int) -> ShieldBatch:
    """Zeroed :class:`ShieldBatch` of ``B`` envs with ``m`` velocity entries."""
    return ShieldBatch(np.zeros((B, tb.cv0.shape[1] + 1)), np.zeros((B, tb.hx0.shape[1])),
                       np.zeros((B, m)), np.zeros((B, m)), np.zeros(B, np.int64),
                       np.zeros(B), np.zeros(B, bool), np.zeros(B),
                       np.zeros((B, m), np.float32), np.full(B, -1, np.int64),
                       np.zeros((B, m + 1), np.intp), np.zeros(B, np.int64),
                       np.zeros(B, np.int64))


def dense_rows(tb: ShieldTables, sb: ShieldBatch, b: int, i: int):
    """``(G, h)`` (dense, all rows) of env ``b``'s last fill for objective ``i``."""
    R, m = int(tb.rows[i]), sb.u.shape[1]
    G = np.zeros((R, m))
    rp, ci = tb.rp[i], tb.ci[i]
    for r in range(R):
        G[r, ci[rp[r]: rp[r + 1]]] = sb.cv[b, rp[r]: rp[r + 1]]
    return G, sb.hx[b, :R].copy()


# -- the steps of shield_range (inlined; they take arrays, not the bundles: an inlined
# call that receives a bundle of ~40 arrays still costs ~0.5 us per env in numba) ---------
@kernel(inline="always")
def _body_rows(x, P, bI, bJ, beta, ratio, dist, margin, alpha, Gb, hx, K, bm,
               cv):  # pragma: no cover - compiled
    """The body-collision rows (:func:`shields.jit.body_fill`) into ``hx`` and ``cv``."""
    kb = bI.shape[0]
    jit.body_fill(x, P, bI, bJ, beta, ratio, dist, margin, alpha, Gb, hx, K - kb)
    for k in range(kb):
        r, a, c = K - kb + k, 2 * bI[k], 2 * bJ[k]
        cv[bm[k, 0]] = Gb[r, a]
        cv[bm[k, 1]] = Gb[r, a + 1]
        cv[bm[k, 2]] = Gb[r, c]
        cv[bm[k, 3]] = Gb[r, c + 1]


@kernel(inline="always")
def _qp(rp, ci, cv, hx, K, un, u, warm, act_b, nact, qs, max_iter, accept):  # pragma: no cover
    """:func:`shields.batch_qp.dual_qp` (warm-started from ``act_b[:nact]``) and the
    single shield's acceptance check: ``(ok, residual, iterations, active rows kept)``.
    """
    act, lam, Qt, Rm, z, w, gp, rw, s0, l1, rows = qs
    row_l1(rp, cv, l1[: hx.shape[0]])
    q0 = nact if warm else 0
    for k in range(q0):
        act[k] = act_b[k]
    st, it, q, nc = dual_qp(rp, ci, cv, hx, un, u, act, lam, Qt, Rm, z, w, gp, rw, s0, l1,
                            rows, q0, max_iter)
    hmax = 1.0
    for k in range(K):
        if abs(hx[k]) > hmax:
            hmax = abs(hx[k])
    res = cand_residual(rp, ci, cv, hx, u, rows, nc)  # (= csr_residual's, clipped at 0)
    if st != 0 or not (res <= accept * hmax):
        return False, 0.0, it, 0
    for k in range(q):
        act_b[k] = act[k]
    return True, max(res, 0.0), it, q


@kernel(inline="always")
def _crossed(C, bz, sidx, kc, ns, P, un2, dt, h0, arena, Pz, hq, g, s0, hx, k0,
             cq):  # pragma: no cover - compiled
    """:func:`shields.jit.crossed` (the same answer): a ZCBF row whose value at
    ``P + u dt`` is provably positive from its value ``h0``, its slope along ``u`` (from the
    pre-filter's residual ``s0``: its matrix row is ``-g``) and its curvature bound ``cq``
    is not evaluated; the others are, one row each by :func:`shields.jit.rows_eval`;
    non-finite ``u`` and the arena walls by ``jit.crossed`` itself (on no rows).
    """
    n = P.shape[0]
    umax = 0.0
    for a in range(n):
        umax = max(umax, abs(un2[a, 0]), abs(un2[a, 1]))
    d2 = dt * dt * umax * umax
    ready = False
    for r in range(kc.shape[0]):
        if not h0[r] >= 0.0:
            continue
        if cq[r] >= 0.0:
            gu = -(s0[k0 + r] + hx[k0 + r])  # g . u
            low = h0[r] + dt * gu - 0.5 * cq[r] * d2
            tol = 1e-9 * (1.0 + abs(h0[r]) + abs(kc[r]) + dt * (abs(s0[k0 + r]) + abs(
                hx[k0 + r])) + cq[r] * d2)
            if low > tol:
                continue
        if not ready:
            for a in range(n):
                Pz[2 * a] = P[a, 0] + un2[a, 0] * dt
                Pz[2 * a + 1] = P[a, 1] + un2[a, 1] * dt
            Pz[2 * n] = 0.0
            Pz[2 * n + 1] = 1.0
            ready = True
        b = r * ns
        jit.rows_eval(C[b: b + ns], bz[b: b + ns], sidx[b: b + ns], kc[r: r + 1], ns, Pz,
                      hq[r: r + 1], g[b: b + ns])
        if hq[r] < 0.0:
            return True
    return jit.crossed(C, bz, sidx, kc[:0], ns, P, un2, dt, h0[:0], arena, Pz, hq, g)


@kernel(inline="always")
def _correction(u, un):  # pragma: no cover - compiled
    c = 0.0
    for j in range(u.shape[0]):
        c += (u[j] - un[j]) * (u[j] - un[j])
    return math.sqrt(c)


@kernel
def shield_range(tb, sb, X, Pts, stage, A, skip, b0, b1):  # pragma: no cover - compiled
    """Shield every env ``b0 <= b < b1`` (not ``skip[b]``) with the flat action ``A[b]``:
    see the module docstring. ``sb.path[b] = -1`` marks an env left to the single shield.
    """
    m = A.shape[1]
    n = m // 2
    Pz, lo, hi, cand = np.empty(m + 2), np.empty(m), np.empty(m), np.empty(m)
    L = max(tb.kc.shape[1], 1)
    h0, hq, g = np.empty(L), np.empty(L), np.empty(max(tb.bz.shape[1], 1))
    Rx = tb.hx0.shape[1]
    qs = (np.empty(m + 1, np.intp), np.empty(m + 1), np.empty((m + 1, m)),
          np.empty((m + 1, m + 1)), np.empty(m), np.empty(m + 1), np.empty(m), np.empty(m + 1),
          np.empty(Rx), np.empty(Rx), np.empty(Rx, np.intp))
    s0 = qs[8]
    Gb = np.zeros((max(tb.K.max(), 1), m))
    inv = 1.0 / tb.scale
    for b in range(b0, b1):
        sb.path[b], sb.iters[b] = 0, 0
        if skip[b]:
            sb.nact[b] = 0  # (an autoreset: a new episode)
            continue
        x, P, un, u = X[b], Pts[b], sb.u_nom[b], sb.u[b]
        un2 = un.reshape(n, 2)
        if jit.clip_saturate(A[b], 1.0, tb.scale, x, tb.uni, tb.inv_a, tb.prm, tb.hinv,
                             un2) < 0:
            sb.path[b], sb.nact[b] = -1, 0  # non-finite action: the single shield brakes
            continue
        i = stage[b]
        R, K, nq, ns, nz = tb.rows[i], tb.K[i], tb.nq[i], tb.ns[i], tb.nnz[i]
        cv, hx = sb.cv[b], sb.hx[b, :R]
        if sb.last[b] != i:  # the objective's constant entries (its layout) once
            cv[:nz], hx[:] = tb.cv0[i, :nz], tb.hx0[i, :R]
            sb.last[b], sb.nact[b] = i, 0
        C, bz, sidx, kc = (tb.C[i, : tb.nC[i], : ns + 1], tb.bz[i, : nq * ns],
                           tb.sidx[i, : nq * ns], tb.kc[i, :nq])
        jit.shield_fill(P, x, tb.uni, tb.com[i], tb.prm, tb.box_hi, tb.box_lo, tb.walls,
                        tb.alpha, C, bz, sidx, kc, ns, tb.cidx[i, : tb.nidx[i]],
                        tb.margin[i, :nq], cv, hx, K, tb.k0[i], Pz, h0[:nq], lo, hi)
        if tb.bI.shape[0]:
            _body_rows(x, P, tb.bI, tb.bJ, tb.b_beta, tb.b_ratio, tb.b_dist, tb.b_margin,
                       tb.alpha, Gb, hx, K, tb.bmap[i], cv)
        rp, ci = tb.rp[i], tb.ci[i]
        path, res = csr_prefilter(rp, ci, cv, hx, K, un, lo, hi, _CLOSED_FORM_TOL, cand, s0)
        if path == 2:
            ok, res, sb.iters[b], sb.nact[b] = _qp(rp, ci, cv, hx, K, un, u, tb.warm, sb.act[b],
                                                   sb.nact[b], qs, tb.max_iter, tb.accept)
            if not ok:
                sb.path[b] = -1
                continue
        else:
            u[:] = cand
        sb.path[b], sb.res[b] = path, res
        sb.corr[b] = _correction(u, un) if path != 0 else 0.0
        sb.pre[b] = path != 0 and _crossed(C, bz, sidx, kc, ns, P, un2, tb.dt, h0[:nq],
                                           tb.arena, Pz, hq[:nq], g[: nq * ns], s0, hx,
                                           tb.k0[i], tb.cq[i])
        for j in range(m):
            sb.action[b, j] = min(max(u[j] * inv, -1.0), 1.0)


@kernel
def shield_range_flat(  # pragma: no cover - compiled
        tb_cv0, tb_nnz, tb_hx0, tb_rows, tb_K, tb_k0, tb_C, tb_nC, tb_bz, tb_kc, tb_nq,
        tb_ns, tb_sidx, tb_cidx, tb_nidx, tb_margin, tb_uni, tb_com, tb_prm, tb_box_hi,
        tb_box_lo, tb_walls, tb_alpha, tb_bI, tb_bJ, tb_b_beta, tb_b_ratio, tb_b_dist,
        tb_b_margin, tb_bmap, tb_inv_a, tb_hinv, tb_scale, tb_dt, tb_arena, tb_accept,
        tb_itol, tb_max_iter, tb_warm, tb_rp, tb_ci, tb_cq, sb_cv, sb_hx, sb_u, sb_u_nom, sb_path,
        sb_corr, sb_pre, sb_res, sb_action, sb_last, sb_act, sb_nact, sb_iters, X, Pts, stage,
        A, skip, b0, b1,
):
    """shield_range with the bundles' fields as arguments (see :func:`run_shield`)."""
    return shield_range(ShieldTables(tb_cv0, tb_nnz, tb_hx0, tb_rows, tb_K, tb_k0, tb_C,
        tb_nC, tb_bz, tb_kc, tb_nq, tb_ns, tb_sidx, tb_cidx, tb_nidx, tb_margin, tb_uni,
        tb_com, tb_prm, tb_box_hi, tb_box_lo, tb_walls, tb_alpha, tb_bI, tb_bJ, tb_b_beta,
        tb_b_ratio, tb_b_dist, tb_b_margin, tb_bmap, tb_inv_a, tb_hinv, tb_scale, tb_dt,
        tb_arena, tb_accept, tb_itol, tb_max_iter, tb_warm, tb_rp, tb_ci, tb_cq),
        ShieldBatch(sb_cv, sb_hx, sb_u, sb_u_nom, sb_path, sb_corr, sb_pre, sb_res, sb_action,
                    sb_last, sb_act, sb_nact, sb_iters), X, Pts, stage, A, skip, b0, b1)


def run_shield(tb: ShieldTables, sb: ShieldBatch, X, Pts, stage, A, skip,
               chunks: int = 1) -> None:
    """:func:`shield_range` over the whole batch, called with the bundles' fields
    flattened (numba types a tuple of arrays argument by argument in Python at every
    call, hundreds of microseconds for these bundles; arrays as arguments take its fast
    path); ``chunks > 1``: that many ranges on threads (:func:`shields.threads.run_ranges`).
    """
    B = A.shape[0]
    if chunks <= 1 or B < 2:
        shield_range_flat(*tb, *sb, X, Pts, stage, A, skip, 0, B)
        return
    from shields.threads import run_ranges

    run_ranges(lambda b0, b1: shield_range_flat(*tb, *sb, X, Pts, stage, A, skip, b0, b1),
               B, chunks)
