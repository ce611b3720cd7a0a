"""The batched shield's compiled step (:func:`shield_range`).

For each env ``b`` of a range, :func:`shield_range` does what
:meth:`shields.shield.CBFQP.project` and ``ShieldWrapper`` do for one env, in four
inlined steps:

1. :func:`_nominal` -- the nominal velocity from the action
   (:func:`shields.jit.clip_saturate`);
2. :func:`_fill` -- the rows of the current objective's compiled
   :class:`shields.problem.Problem` at the env's state, by the single shield's kernels
   (:func:`shields.jit.shield_fill_table`: the quadratic rows' compact form and the point
   rows of shapes with a kernel of their own; :func:`shields.jit.body_fill`), written
   straight
   into the problem's compressed rows (the fixed sparsity pattern: the kernels' flat
   placements are mapped to positions in ``cv``, so no dense matrix is written);
3. :func:`_solve` -- the first tries of :meth:`Problem.solve`
   (:func:`shields.qpkernels.prefilter_norms`: ``u_nom`` itself, the one-row or box
   projection) and, where rows bind, :func:`shields.batch_qp.dual_qp` (warm-started
   from the env's active set of the previous step when its objective is the same),
   with the single shield's acceptance check (``QPSolver.accept_tol`` on the
   residual);
4. the pre-filter cost (:func:`shields.crosskernels.crossed_skipping`: the single shield's
   check without the rows the pre-filter's residuals prove positive) and the action.

An env whose compiled solve fails (infeasible, not converged, off its rows) or whose
action is not finite gets ``path = -1``: :class:`shields.batch.VectorShieldWrapper`
sends it through the single shield's ladder. Inputs are the named bundles
:class:`ShieldTables` (per objective of the env, padded to the longest) and
:class:`ShieldBatch` (per-env buffers and outputs), built in :mod:`shields.batch_tables`
(:func:`compile_shield`, :func:`new_batch`; importable from here as before);
:func:`run_shield` calls the kernel with their fields flattened, in one or more ranges
of envs (on numba's threads: :func:`shields.threads.pieces`).
"""

from __future__ import annotations

import math

import numpy as np

from shields import jit
from shields.batch_qp import cand_residual, dual_qp, qp_scratch
from shields.batch_tables import (
    ShieldBatch,
    ShieldTables,
    compile_shield,
    dense_rows,
    new_batch,
)
from shields.crosskernels import crossed_quad, crossed_skipping, crossed_walls
from shields.jit import kernel
from shields.qpkernels import prefilter_norms
from shields.threads import pieces

__all__ = ["ShieldTables", "ShieldBatch", "compile_shield", "new_batch", "shield_range",
           "run_shield", "dense_rows"]

_CLOSED_FORM_TOL = 1e-12  # as shields.problem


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
def _hmax(hx, K):  # pragma: no cover - compiled
    """``max(1, |hx[:K]|)``: the scale of the acceptance check (as ``QPSolver``'s)."""
    hmax = 1.0
    for k in range(K):
        if abs(hx[k]) > hmax:
            hmax = abs(hx[k])
    return hmax


@kernel(inline="always")
def _qp(rp, ci, cv, cols, hx, K, un, u, warm, act_b, nact, qs, max_iter,
        accept):  # pragma: no cover - compiled
    """:func:`shields.batch_qp.dual_qp` (warm-started from ``act_b[:nact]`` when ``warm``)
    and the single shield's acceptance check: ``(ok, residual, iterations, active rows
    kept, the last active set held)``. The last: every row of ``act_b[:nact]`` is in the
    new active set, so a warm start from it would likely have been kept; the caller
    tries the next warm start only then (with i.i.d. actions a warm start was tried in
    93 % of swarm20's solves and kept in none; with a policy's correlated actions the
    active set holds and the warm start pays, ``docs/notes/vecqp.md``). ``qs.s0``,
    ``qs.l1``: the rows' residuals and 1-norms, from the pre-filter's pass.
    """
    act, rows = qs.act, qs.cand
    q0 = nact if warm else 0
    for k in range(q0):
        act[k] = act_b[k]
    st, it, q, nc = dual_qp(rp, ci, cv, cols[0], cols[1], cols[2], hx, un, u, qs, q0,
                            max_iter)
    res = cand_residual(rp, ci, cv, hx, u, rows, nc)  # (= csr_residual's, clipped at 0)
    if st != 0 or not (res <= accept or res <= accept * _hmax(hx, K)):  # (_hmax >= 1)
        return False, 0.0, it, 0, True
    held = True
    for k in range(nact):
        found = False
        for kk in range(q):
            if act[kk] == act_b[k]:
                found = True
                break
        if not found:
            held = False
            break
    for k in range(q):
        act_b[k] = act[k]
    return True, max(res, 0.0), it, q, held


@kernel(inline="always")
def _correction(u, un):  # pragma: no cover - compiled
    c = 0.0
    for j in range(u.shape[0]):
        c += (u[j] - un[j]) * (u[j] - un[j])
    return math.sqrt(c)


@kernel(inline="always")
def _copy(dst, src):  # pragma: no cover - compiled
    """``dst[:] = src`` as a loop (numba's slice copy allocates a temporary where the two
    may overlap, which a kernel without reference counting cannot do).
    """
    for j in range(dst.shape[0]):
        dst[j] = src[j]


@kernel(inline="always")
def _scratch(tb, m):  # pragma: no cover - compiled
    """The scratch of :func:`shield_range` for ``m`` velocity entries (one set per range):
    points, bounds, candidate, the ZCBF values ``h0`` (every row of the row table), the
    quadratic rows' values and entries, :func:`_qp`'s arrays and the body rows' matrix.
    """
    L = max(tb.kc.shape[1], 1)
    Rx = tb.hx0.shape[1]
    qs = qp_scratch(m, Rx)
    return (np.empty(m + 2), np.empty(m), np.empty(m), np.empty(m),
            np.empty(max(tb.margin.shape[1], 1)), np.empty(L), np.empty(max(tb.bz.shape[1], 1)),
            qs, np.zeros((max(tb.K.max(), 1), m)))


@kernel
def shield_range(tb, sb, X, Pts, stage, A, skip, b0, b1):  # pragma: no cover - compiled
    """Shield every env ``b0 <= b < b1`` (not ``skip[b]``) with the flat action ``A[b]``:
    see the module docstring. ``sb.path[b] = -1`` marks an env left to the single shield.
    The scratch of one range (:func:`_scratch`), then :func:`shield_envs`.
    """
    shield_envs(tb, sb, X, Pts, stage, A, skip, b0, b1, _scratch(tb, A.shape[1]))


@kernel(counted=False)  # (no reference counts on the per-env views: shields.jit.kernel)
def shield_envs(tb, sb, X, Pts, stage, A, skip, b0, b1, scratch):  # pragma: no cover
    """The loop of :func:`shield_range` over its envs, on its ``scratch`` (this kernel
    allocates nothing).
    """
    m = A.shape[1]
    n = m // 2
    Pz, lo, hi, cand, h0, hq, g, qs, Gb = scratch
    s0 = qs.s0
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
            _copy(cv[:nz], tb.cv0[i, :nz])
            _copy(hx, tb.hx0[i, :R])
            sb.last[b], sb.nact[b] = i, 0
        C, bz, sidx, kc = (tb.C[i, : tb.nC[i], : ns + 2], tb.bz[i, : nq * ns],
                           tb.sidx[i, : nq * ns], tb.kc[i, :nq])
        npf = tb.npf[i]
        ks, ri = nq + npf, tb.ri[i, : nq + 3 * npf if npf else 0]  # (ZCBF rows, row table)
        jit.shield_fill_table(P, x, tb.uni, tb.com[i], tb.prm, tb.box_hi, tb.box_lo, tb.walls,
                              tb.alpha, C, bz, sidx, kc, ns, tb.cidx[i, : tb.nidx[i]],
                              tb.margin[i, :ks], cv, hx, K, tb.k0[i], Pz, ri, tb.pf[i, :npf],
                              h0[:ks], lo, hi, False)
        if tb.bI.shape[0]:
            _body_rows(x, P, tb.bI, tb.bJ, tb.b_beta, tb.b_ratio, tb.b_dist, tb.b_margin,
                       tb.alpha, Gb, hx, K, tb.bmap[i], cv)
        rp, ci = tb.rp[i], tb.ci[i]
        path, res = prefilter_norms(rp, ci, cv, hx, K, un, _CLOSED_FORM_TOL, cand, s0,
                                    qs.l1[: hx.shape[0]])  # (and the rows' 1-norms)
        if path == 2:
            ok, res, sb.iters[b], sb.nact[b], sb.warm_try[b] = _qp(
                rp, ci, cv, (tb.cp[i], tb.cr[i], tb.ck[i]), hx, K, un, u,
                tb.warm and sb.warm_try[b], sb.act[b], sb.nact[b], qs, tb.max_iter, tb.accept)
            if not ok:
                sb.path[b] = -1
                continue
        else:
            _copy(u, cand)
        sb.path[b], sb.res[b] = path, res
        sb.corr[b] = _correction(u, un) if path != 0 else 0.0
        # the pre-filter cost at the nominal (the rows the pre-filter proved positive
        # skipped): quadratic rows inline; with point rows the whole check out of line
        sb.pre[b] = path != 0 and (
            crossed_quad(C, bz, sidx, kc, ns, ri, P, un2, tb.dt, h0[:ks], Pz, hq[:nq],
                         g[: nq * ns], s0, hx, tb.k0[i], tb.cq[i])
            or crossed_walls(P, un2, tb.dt, tb.arena) if npf == 0 else
            crossed_skipping(C, bz, sidx, kc, ns, ri, tb.pf[i, :npf], P, un2, tb.dt, h0[:ks],
                             tb.arena, Pz, hq[:nq], g[: nq * ns], s0, hx, tb.k0[i], tb.cq[i]))
        for j in range(m):
            sb.action[b, j] = min(max(u[j] * inv, -1.0), 1.0)


@kernel(parallel=True)
def shield_range_flat(  # pragma: no cover - compiled
        tb_cv0, tb_nnz, tb_hx0, tb_rows, tb_K, tb_k0, tb_C, tb_nC, tb_bz, tb_kc, tb_nq,
        tb_ns, tb_sidx, tb_cidx, tb_nidx, tb_margin, tb_uni, tb_com, tb_prm, tb_box_hi,
        tb_box_lo, tb_walls, tb_alpha, tb_bI, tb_bJ, tb_b_beta, tb_b_ratio, tb_b_dist,
        tb_b_margin, tb_bmap, tb_inv_a, tb_hinv, tb_scale, tb_dt, tb_arena, tb_accept,
        tb_itol, tb_max_iter, tb_warm, tb_rp, tb_ci, tb_cq, tb_ri, tb_pf, tb_npf, tb_cp, tb_cr,
        tb_ck, sb_cv, sb_hx,
        sb_u, sb_u_nom, sb_path,
        sb_corr, sb_pre, sb_res, sb_action, sb_last, sb_act, sb_nact, sb_iters, sb_warm_try, X,
        Pts, stage, A, skip, b0, b1, n=1,
):
    """shield_range with the bundles' fields as arguments (see :func:`run_shield`), over
    ``n`` contiguous pieces of ``[b0, b1)`` on numba's threads (``n <= 1``: serial, no
    thread is woken).
    """
    tb = ShieldTables(tb_cv0, tb_nnz, tb_hx0, tb_rows, tb_K, tb_k0, tb_C, tb_nC, tb_bz, tb_kc,
                      tb_nq, tb_ns, tb_sidx, tb_cidx, tb_nidx, tb_margin, tb_uni, tb_com,
                      tb_prm, tb_box_hi, tb_box_lo, tb_walls, tb_alpha, tb_bI, tb_bJ,
                      tb_b_beta, tb_b_ratio, tb_b_dist, tb_b_margin, tb_bmap, tb_inv_a,
                      tb_hinv, tb_scale, tb_dt, tb_arena, tb_accept, tb_itol, tb_max_iter,
                      tb_warm, tb_rp, tb_ci, tb_cq, tb_ri, tb_pf, tb_npf, tb_cp, tb_cr,
                      tb_ck)
    sb = ShieldBatch(sb_cv, sb_hx, sb_u, sb_u_nom, sb_path, sb_corr, sb_pre, sb_res, sb_action,
                     sb_last, sb_act, sb_nact, sb_iters, sb_warm_try)
    if n <= 1:
        shield_range(tb, sb, X, Pts, stage, A, skip, b0, b1)
        return
    for c in jit.prange(n):  # (each piece: its own scratch, its own envs)
        shield_range(tb, sb, X, Pts, stage, A, skip, b0 + c * (b1 - b0) // n,
                     b0 + (c + 1) * (b1 - b0) // n)


def run_shield(tb: ShieldTables, sb: ShieldBatch, X, Pts, stage, A, skip,
               chunks: int = 1) -> None:
    """:func:`shield_range` over the whole batch, called with the bundles' fields
    flattened (numba types a tuple of arrays argument by argument in Python at every
    call, hundreds of microseconds for these bundles; arrays as arguments take its fast
    path); ``chunks > 1``: that many pieces on numba's threads, in the same compiled call
    (:func:`shields.threads.pieces` decides when that is safe).
    """
    shield_range_flat(*tb, *sb, X, Pts, stage, A, skip, 0, A.shape[0], pieces(chunks))
