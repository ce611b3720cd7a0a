"""The batched CBF-QP shield: every env's QP in one compiled call, and its QP solver.

:func:`shield_batch` does, for each env ``b`` of a batch, what
:meth:`shields.shield.CBFQP.project` and ``ShieldWrapper`` do for one: the nominal
velocity from the action (:func:`shields.jit.clip_saturate`), the rows of the current
objective's compiled :class:`shields.problem.Problem` at the env's state
(:func:`shields.jit.shield_fill`, :func:`shields.jit.body_fill`), the first tries of
:meth:`Problem.solve` (:func:`shields.jit.prefilter`: ``u_nom`` itself, the one-row or
box projection), and, for the envs whose rows bind, :func:`dual_qp`, a Goldfarb-Idnani
dual active-set method for ``min ||u - u_ref||^2 s.t. G u <= h`` (bounds as rows), with
the same acceptance check as the single shield (:meth:`shields.qp.QPSolver.accept_tol`
on the rows' residual); then the pre-filter cost (:func:`shields.jit.crossed`) and the
shielded action. An env whose compiled solve fails (infeasible, not converged, or
off its rows) is flagged: :class:`VectorShieldWrapper` sends it through the single
shield (``CBFQP.project``: the configured solver, then the relaxed, goal-relaxed and
braking rungs) for that env only, so every env gets what ``ShieldWrapper`` gives it.

Inputs come as named bundles: :class:`ShieldTables` (per objective of the env: the
compact rows, their placement in the problem's matrix, margins; padded to the longest)
and :class:`ShieldBatch` (per-env buffers and outputs).

**Batched shield protocol** (what :class:`VectorShieldWrapper` needs of a vector env,
``cbf_envs.vector.LassoVectorEnv`` provides it): ``shield_qp`` (the
:class:`~shields.shield.CBFQP`), ``shield_objectives()`` (per objective index, its
list of :class:`~shields.shield.SafetyTerm`), ``shield_batch_state()`` ->
``(x (B, N, d), P (B, N, 2), stage (B,), autoreset (B,))``, ``action_scale`` (m/s of
a unit action) and the single envs' ``velocity_from_action`` mapping (clip to
``[-1, 1]``, times ``action_scale``, into the input limits). A vector env without it
(one that loops over single envs) is shielded env by env through ``ShieldWrapper``'s
logic.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import gymnasium as gym
import numpy as np

from shields import jit
from shields.jit import kernel
from shields.shield import InfoDict
from shields.wrappers import _Core

__all__ = ["dual_qp", "to_csr", "solve_dense", "ShieldTables", "ShieldBatch", "compile_shield",
           "shield_batch", "run_shield",
           "VectorShieldWrapper"]

_CLOSED_FORM_TOL = 1e-12  # as shields.problem


# -- the QP solver ------------------------------------------------------------------------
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


@kernel
def dual_qp(rp, ci, cv, h, r, u, act, lam, Q, Rm, z, w, gp, rw, max_iter):  # pragma: no cover
    """``min ||u - r||^2`` s.t. ``G u <= h`` (``G`` (R, m) as compressed rows
    ``rp, ci, cv``, :func:`to_csr`) by Goldfarb-Idnani's dual active-set method with the
    Hessian ``2 I``: start at ``u = r`` (the unconstrained minimiser), add the most
    violated row, step in the null space of the active rows while their multipliers
    stay >= 0 (dropping one that reaches 0). The active rows' QR (``Q``, ``Rm``,
    modified Gram-Schmidt, twice) is extended on an add and rebuilt on a drop.

    Writes ``u``; returns ``(status, iterations)``: 0 solved (no row violated by more
    than ``1e-12 (1 + |h_i|)``), 1 infeasible (a violated row is a non-negative
    combination of the active ones: no step exists), 2 iteration limit.
    Scratch: ``act`` (m + 1,) intp, ``lam`` (m + 1,), ``Q`` (m, m + 1), ``Rm``
    (m + 1, m + 1), ``z``, ``gp`` (m,), ``w``, ``rw`` (m + 1,).
    """
    R = h.shape[0]
    m = u.shape[0]
    for j in range(m):
        u[j] = r[j]
    q = 0
    it = 0
    while it < max_iter:
        it += 1
        p = -1  # the most violated row
        vmax = 0.0
        for i in range(R):
            s = -h[i]
            for k in range(rp[i], rp[i + 1]):
                s += cv[k] * u[ci[k]]
            if s > 1e-12 * (1.0 + abs(h[i])) and s > vmax:
                vmax = s
                p = i
            elif s != s:
                return 1, it
        if p < 0:
            return 0, it
        for j in range(m):
            gp[j] = 0.0
        for k in range(rp[p], rp[p + 1]):
            gp[ci[k]] = cv[k]
        lam_p = 0.0
        while True:
            # w = Q^T g_p, z = g_p - Q w (twice, for orthogonality)
            for j in range(m):
                z[j] = gp[j]
            for k in range(q):
                w[k] = 0.0
            for _rep in range(2):
                for k in range(q):
                    d = 0.0
                    for j in range(m):
                        d += Q[j, k] * z[j]
                    w[k] += d
                    for j in range(m):
                        z[j] -= d * Q[j, k]
            zz = 0.0
            gg = 0.0
            for j in range(m):
                zz += z[j] * z[j]
                gg += gp[j] * gp[j]
            for k in range(q):  # (the R column of p if it is added)
                rw[k] = w[k]
            for k in range(q - 1, -1, -1):  # multiplier direction: Rm^{-1} w
                s = w[k]
                for kk in range(k + 1, q):
                    s -= Rm[k, kk] * w[kk]
                w[k] = s / Rm[k, k]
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
                return 1, it
            for k in range(q):
                lam[k] -= t * w[k]
            lam_p += t
            if not dep:
                for j in range(m):
                    u[j] -= t * z[j]
            if t2 <= t1:  # full step: p joins the active set
                nz = math.sqrt(zz)
                for j in range(m):
                    Q[j, q] = z[j] / nz
                for k in range(q):
                    Rm[k, q] = rw[k]
                    Rm[q, k] = 0.0
                Rm[q, q] = nz
                act[q] = p
                lam[q] = lam_p
                q += 1
                break
            for k in range(kdrop, q - 1):  # drop kdrop; rebuild the QR of the rest
                act[k] = act[k + 1]
                lam[k] = lam[k + 1]
            q -= 1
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
                            d += Q[j, kk] * z[j]
                        Rm[kk, k] += d
                        for j in range(m):
                            z[j] -= d * Q[j, kk]
                nz = 0.0
                for j in range(m):
                    nz += z[j] * z[j]
                nz = math.sqrt(nz)
                if not nz > 1e-300:
                    return 1, it
                Rm[k, k] = nz
                for j in range(m):
                    Q[j, k] = z[j] / nz
            it += 1
            if it >= max_iter:
                return 2, it
    return 2, it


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
def csr_prefilter(rp, ci, cv, h, K, u_ref, lb, ub, tol, out):  # pragma: no cover - compiled
    """:func:`shields.jit.prefilter` on compressed rows (same paths, same arithmetic
    order: the zeros a dense row adds are exact).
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


def solve_dense(G: np.ndarray, h: np.ndarray, r: np.ndarray, max_iter: int = 500):
    """:func:`dual_qp` on a dense ``G`` (R, m): ``(u, status)`` (status 0: solved)."""
    G = np.ascontiguousarray(G, dtype=float)
    h = np.ascontiguousarray(h, dtype=float)
    r = np.ascontiguousarray(r, dtype=float)
    R, m = G.shape
    rp, ci, cv = np.empty(R + 1, np.intp), np.empty(R * m, np.intp), np.empty(R * m)
    to_csr(G, rp, ci, cv)
    u = np.empty(m)
    st, _ = dual_qp(rp, ci, cv, h, r, u, np.empty(m + 1, np.intp), np.empty(m + 1),
                    np.empty((m, m + 1)), np.empty((m + 1, m + 1)), np.empty(m),
                    np.empty(m + 1), np.empty(m), np.empty(m + 1), int(max_iter))
    return u, int(st)


# -- bundles -------------------------------------------------------------------------------
class ShieldTables(NamedTuple):
    """Per objective ``i`` of the env (rows padded): the compiled problem's constants.

    ``buf0[i, :nbuf[i]]`` / ``hx0[i, :rows[i]]``: its matrix buffer and right-hand sides
    as built (``+-I`` rows, constant limit rows); ``K``, ``k0``: its general rows and
    the first ZCBF row; the ZCBF rows' compact form ``C, bz, sidx, kc`` (``ns`` columns,
    ``nq`` rows), placement ``idx`` and ``margin``; the body-collision rows.
    """

    buf0: np.ndarray
    nbuf: np.ndarray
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
    idx: np.ndarray
    nidx: np.ndarray
    margin: np.ndarray
    uni: bool
    om_idx: np.ndarray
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
    inv_a: float
    hinv: np.ndarray
    scale: float
    dt: float
    arena: np.ndarray  # the raw arena of CBFQP.would_violate (empty: none)
    accept: float      # the solver's tol (QPSolver.accept_tol)
    itol: float        # intervention tol (m/s)
    max_iter: int
    rp: np.ndarray     # (Kobj, max rows + 1): the fixed sparsity pattern, compressed rows
    ci: np.ndarray     # (Kobj, max nnz) column of each structural nonzero
    pos: np.ndarray    # (Kobj, max nnz) its flat position in the problem's buffer


class ShieldBatch(NamedTuple):
    """Per-env buffers and outputs (B leading)."""

    buf: np.ndarray     # (B, max nbuf)
    hx: np.ndarray      # (B, max rows)
    u: np.ndarray       # (B, m) the shielded velocity
    u_nom: np.ndarray   # (B, m)
    path: np.ndarray    # 0 skip, 1 closed form, 2 compiled solver, -1 single shield
    corr: np.ndarray
    pre: np.ndarray     # bool: pre_filter_cost
    res: np.ndarray     # residual
    action: np.ndarray  # (B, m) float32
    last: np.ndarray    # objective whose layout buf holds (-1: none)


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


def compile_shield(qp, x: np.ndarray, objectives: list, scale: float) -> ShieldTables | None:
    """:class:`ShieldTables` of a :class:`~shields.shield.CBFQP` for the safety terms of
    each objective at states shaped like ``x`` (N, d), or None where a problem is not
    on the compiled form (``Problem._jfill`` is None: non-linear ``alpha``, other limits).
    """
    if not jit.ENABLED:
        return None
    probs = [qp._problem(x, terms, None) for terms in objectives]
    if any(p._jfill is None for p in probs):
        return None
    kbs = {p.kb for p in probs}
    if len(kbs) != 1:
        return None
    p0 = probs[0]
    jf = [p._jfill for p in probs]
    # _jfill: (uni, om, prm, box_hi, box_lo, walls, alpha, C, bz, sidx, kc, ns, idx, margin,
    #          buf, hx, K, k0, scratch)
    buf0, nbuf = _pad2([p.buf for p in probs])
    hx0, rows = _pad2([p.hx for p in probs])
    Cs = [np.asarray(j[7], dtype=float) for j in jf]
    C = _pad3(Cs, 5)
    bz, _ = _pad2([j[8] for j in jf])
    sidx, _ = _pad2([j[9] for j in jf], np.intp)
    kc, nq = _pad2([j[10] for j in jf])
    idx, nidx = _pad2([j[12] for j in jf], np.intp)
    margin, _ = _pad2([j[13] for j in jf])
    if p0.kb:
        body = (p0.bI.astype(np.intp), p0.bJ.astype(np.intp), p0.b_beta, p0.b_ratio,
                p0.b_dist, p0.b_margin)
    else:
        body = (np.zeros(0, np.intp), np.zeros(0, np.intp)) + (np.zeros(0),) * 4
    pats = [_pattern(p) for p in probs]
    rp, _ = _pad2([a for a, _, _ in pats], np.intp)
    ci, _ = _pad2([c for _, c, _ in pats], np.intp)
    pos, _ = _pad2([q for _, _, q in pats], np.intp)
    dyn = qp.dynamics
    arena = qp._arena_arr if qp.arena is not None else np.zeros(0)
    return ShieldTables(
        buf0, nbuf, hx0, rows, np.array([p.K for p in probs], np.int64),
        np.array([p.kg + p.kl for p in probs], np.int64), C,
        np.array([c.shape[0] for c in Cs], np.int64), bz, kc, nq,
        np.array([j[11] for j in jf], np.int64), sidx, idx, nidx, margin,
        bool(jf[0][0]), np.asarray(jf[0][1], np.intp), np.asarray(jf[0][2], float),
        jf[0][3], jf[0][4], np.asarray(jf[0][5], float), float(jf[0][6]), *body,
        float(dyn._inv_a), np.asarray(dyn._head_inv, float), float(scale), float(qp.dt),
        np.asarray(arena, float), float(qp.solver.tol), float(qp.intervention_tol), 500,
        rp, ci, pos,
    )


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
    return ShieldBatch(np.zeros((B, tb.buf0.shape[1])), np.zeros((B, tb.hx0.shape[1])),
                       np.zeros((B, m)), np.zeros((B, m)), np.zeros(B, np.int64),
                       np.zeros(B), np.zeros(B, bool), np.zeros(B),
                       np.zeros((B, m), np.float32), np.full(B, -1, np.int64))


@kernel
def shield_batch(tb, sb, X, Pts, stage, A, skip):  # pragma: no cover - compiled
    """Shield every env ``b`` (not ``skip[b]``) with the flat action ``A[b]``: see the
    module docstring. ``sb.path[b] = -1`` marks an env left to the single shield.
    """
    B, m = A.shape
    n = m // 2
    Pz = np.empty(m + 2)
    lo, hi = np.empty(m), np.empty(m)
    h0 = np.empty(max(tb.kc.shape[1], 1))
    cand = np.empty(m)
    act = np.empty(m + 1, np.intp)
    lam = np.empty(m + 1)
    Q, Rm = np.empty((m, m + 1)), np.empty((m + 1, m + 1))
    z, w, gp = np.empty(m), np.empty(m + 1), np.empty(m)
    cv = np.empty(tb.pos.shape[1])
    rw = np.empty(m + 1)
    hq = np.empty(max(tb.kc.shape[1], 1))
    g = np.empty(max(tb.bz.shape[1], 1))
    inv = 1.0 / tb.scale
    for b in range(B):
        if skip[b]:
            sb.path[b] = 0
            continue
        x, P = X[b], Pts[b]
        un = sb.u_nom[b]
        un2 = un.reshape(n, 2)
        if jit.clip_saturate(A[b], 1.0, tb.scale, x, tb.uni, tb.inv_a, tb.prm, tb.hinv,
                             un2) < 0:
            sb.path[b] = -1  # non-finite action: the single shield brakes and says so
            continue
        i = stage[b]
        nb, R, K, k0 = tb.nbuf[i], tb.rows[i], tb.K[i], tb.k0[i]
        buf, hx = sb.buf[b, :nb], sb.hx[b, :R]
        if sb.last[b] != i:  # the objective's constant entries (its layout) once
            buf[:] = tb.buf0[i, :nb]
            hx[:] = tb.hx0[i, :R]
            sb.last[b] = i
        ns, nq = tb.ns[i], tb.nq[i]
        C = tb.C[i, : tb.nC[i], : ns + 1]
        bz = tb.bz[i, : nq * ns]
        sidx = tb.sidx[i, : nq * ns]
        kc = tb.kc[i, :nq]
        jit.shield_fill(P, x, tb.uni, tb.om_idx, tb.prm, tb.box_hi, tb.box_lo, tb.walls,
                        tb.alpha, C, bz, sidx, kc, ns, tb.idx[i, : tb.nidx[i]],
                        tb.margin[i, :nq], buf, hx, K, k0, Pz, h0[:nq], lo, hi)
        Gx = buf[: R * m].reshape(R, m)
        if tb.bI.shape[0]:
            jit.body_fill(x, P, tb.bI, tb.bJ, tb.b_beta, tb.b_ratio, tb.b_dist, tb.b_margin,
                          tb.alpha, Gx, hx, K - tb.bI.shape[0])
        rp, ci, pos = tb.rp[i], tb.ci[i], tb.pos[i]
        for k in range(rp[R]):  # the structural nonzeros (the zeros a dense product adds
            cv[k] = buf[pos[k]]  # are exact: same sums as jit.prefilter / jit.residual)
        path, res = csr_prefilter(rp, ci, cv, hx, K, un, lo, hi, _CLOSED_FORM_TOL, cand)
        u = sb.u[b]
        if path == 2:
            st, _ = dual_qp(rp, ci, cv, hx, un, u, act, lam, Q, Rm, z, w, gp, rw, tb.max_iter)
            hmax = 1.0
            for k in range(K):
                if abs(hx[k]) > hmax:
                    hmax = abs(hx[k])
            res = csr_residual(rp, ci, cv, hx, u)
            if st != 0 or not (res <= tb.accept * hmax):
                sb.path[b] = -1
                continue
            res = max(res, 0.0)
        else:
            for j in range(m):
                u[j] = cand[j]
        sb.path[b] = path
        sb.res[b] = res
        c = 0.0
        if path != 0:
            for j in range(m):
                c += (u[j] - un[j]) * (u[j] - un[j])
        sb.corr[b] = math.sqrt(c)
        if path == 0:
            sb.pre[b] = False
        else:
            sb.pre[b] = jit.crossed(C, bz, sidx, kc, ns, P, un2, tb.dt, h0[:nq], tb.arena,
                                    Pz, hq[:nq], g[: nq * ns])
        for j in range(m):
            sb.action[b, j] = min(max(u[j] * inv, -1.0), 1.0)


@kernel
def shield_batch_flat(  # pragma: no cover - compiled
        tb_buf0, tb_nbuf, tb_hx0, tb_rows, tb_K, tb_k0, tb_C, tb_nC, tb_bz, tb_kc, tb_nq,
        tb_ns, tb_sidx, tb_idx, tb_nidx, tb_margin, tb_uni, tb_om_idx, tb_prm, tb_box_hi,
        tb_box_lo, tb_walls, tb_alpha, tb_bI, tb_bJ, tb_b_beta, tb_b_ratio, tb_b_dist,
        tb_b_margin, tb_inv_a, tb_hinv, tb_scale, tb_dt, tb_arena, tb_accept, tb_itol,
        tb_max_iter, tb_rp, tb_ci, tb_pos, sb_buf, sb_hx, sb_u, sb_u_nom, sb_path, sb_corr,
        sb_pre, sb_res, sb_action, sb_last, X, Pts, stage, A, skip,
):
    """shield_batch with the bundles' fields as arguments (see shields.batch.run_shield)."""
    return shield_batch(ShieldTables(tb_buf0, tb_nbuf, tb_hx0, tb_rows, tb_K, tb_k0, tb_C,
        tb_nC, tb_bz, tb_kc, tb_nq, tb_ns, tb_sidx, tb_idx, tb_nidx, tb_margin, tb_uni,
        tb_om_idx, tb_prm, tb_box_hi, tb_box_lo, tb_walls, tb_alpha, tb_bI, tb_bJ, tb_b_beta,
        tb_b_ratio, tb_b_dist, tb_b_margin, tb_inv_a, tb_hinv, tb_scale, tb_dt, tb_arena,
        tb_accept, tb_itol, tb_max_iter, tb_rp, tb_ci, tb_pos), ShieldBatch(sb_buf, sb_hx,
        sb_u, sb_u_nom, sb_path, sb_corr, sb_pre, sb_res, sb_action, sb_last), X, Pts, stage,
        A, skip)


def run_shield(tb: ShieldTables, sb: ShieldBatch, X, Pts, stage, A, skip) -> None:
    """:func:`shield_batch` called with the bundles' fields flattened (numba types a tuple
    of arrays argument by argument in Python at every call, hundreds of microseconds for
    these bundles; arrays as arguments take its fast path).
    """
    shield_batch_flat(*tb, *sb, X, Pts, stage, A, skip)


# -- the wrapper ---------------------------------------------------------------------------
_PATHS = {0: "skip", 1: "closed_form", 2: "solver"}


class VectorShieldWrapper(gym.vector.VectorWrapper):
    """Batched ``ShieldWrapper``: ``step(actions)`` applies to every env the CBF-QP
    projection of its action, all envs in one compiled call (:func:`shield_batch`), the
    envs whose compiled solve fails through the single shield's ladder.

    ``info["shield"]`` is the vector form of ``ShieldWrapper``'s (each key an array over
    the envs, with its ``_key`` mask; an env that autoresets this step has none, as in
    ``SyncVectorEnv``), plus ``path`` (``"skip"``, ``"closed_form"``, ``"solver"``,
    ``"single"``: how the QP was solved). Same options as ``ShieldWrapper``.
    """

    def __init__(self, env: gym.vector.VectorEnv, include_reach: bool = False,
                 correction_penalty: float = 0.0):
        super().__init__(env)
        if include_reach:
            raise ValueError("VectorShieldWrapper: include_reach=True is not batched; wrap "
                             "the single envs in ShieldWrapper(include_reach=True) instead")
        if not 0 <= float(correction_penalty) < float("inf"):
            raise ValueError(f"correction_penalty must be >= 0 and finite, got "
                             f"{correction_penalty!r}")
        self.correction_penalty = float(correction_penalty)
        base = env.unwrapped
        self._base = base
        self._tables = None
        if hasattr(base, "shield_batch_state") and getattr(base, "mode", "") == "batched":
            x, P, _, _ = base.shield_batch_state()
            self._objectives = base.shield_objectives()
            self._qp = base.shield_qp
            self._tables = compile_shield(self._qp, x[0], self._objectives, base.action_scale)
            self._single_fn = base.single_velocity
            # the keys of info["shield"] are the single shield's (ShieldResult.info)
            xb = x[0].copy()
            xb.flags.writeable = False
            r0 = self._qp.project(xb, np.zeros((x.shape[1], 2)), self._objectives[0], None,
                                  points=P[0].copy())
            self._keys = [*r0.info().keys(), "pre_filter_cost", "path"]
        if self._tables is not None:
            B, m = env.num_envs, 2 * x.shape[1]
            self._sb = new_batch(self._tables, B, m)
            self.mode = "batched"
        else:
            envs = getattr(base, "envs", None)
            if not envs:
                raise TypeError("VectorShieldWrapper needs a vector env with the batched "
                                "shield protocol (cbf_envs.vector.LassoVectorEnv) or one "
                                "that holds its single envs in .envs")
            self._cores = [_Core(e.unwrapped, False, self.correction_penalty) for e in envs]
            self.mode = "loop"

    def step(self, actions):
        A = np.asarray(actions, dtype=float).reshape(self.num_envs, -1)
        if self.mode == "loop":
            return self._step_loop(A)
        base = self._base
        x, P, stage, skip = base.shield_batch_state()
        A = np.ascontiguousarray(A)
        sb = self._sb
        run_shield(self._tables, sb, x, P, stage, A, skip)
        single = np.flatnonzero(sb.path < 0)
        extra = {}
        for b in single:  # the single shield's ladder, for this env only
            xb = x[b].copy()
            xb.flags.writeable = False
            Pb = P[b].copy()
            Pb.flags.writeable = False
            extra[int(b)] = self._single(b, xb, Pb, A[b], int(stage[b]))
        obs, rew, term, trunc, info = self.env.step(sb.action.copy())
        info["shield"] = self._info(skip, extra)
        info["_shield"] = ~skip
        if self.correction_penalty:
            rew = rew - self.correction_penalty * np.where(skip, 0.0, info["shield"][
                "correction_norm"])
        return obs, rew, term, trunc, info

    def _single(self, b: int, x, P, a, stage: int) -> dict:
        """``ShieldWrapper``'s step of env ``b`` (``_Core.filter``) by the single shield."""
        qp, terms = self._qp, self._objectives[stage]
        u_nom = self._single_fn(x, a)
        res = qp.project(x, u_nom, terms, None, points=P)
        if res.qp.extra.get("path") == "skip" and not res.fallback:
            pre = False
        else:
            pre = qp.would_violate(x, u_nom, terms, saturated=True)
        info = res.info()
        info["pre_filter_cost"] = bool(pre)
        info["path"] = "single"
        u = res.u.reshape(-1)
        self._sb.action[b] = np.clip(u / self._tables.scale, -1.0, 1.0).astype(np.float32)
        return info

    def _info(self, skip: np.ndarray, extra: dict) -> dict:
        sb, B = self._sb, self.num_envs
        have = ~skip
        path = sb.path
        out = {
            "intervened": (sb.corr > self._tables.itol) & have,
            "correction_norm": np.where(have, sb.corr, 0.0),
            "slack": np.zeros(B),
            "slacks": np.empty(B, dtype=object),
            "fallback": np.zeros(B, bool),
            "rung": np.where(have, "hard", "").astype(object),
            "hard_infeasible": np.zeros(B, bool),
            "solve_seconds": np.zeros(B),
            "build_seconds": np.zeros(B),
            "message": np.full(B, "", dtype=object),
            "fault": np.full(B, "", dtype=object),
            "goal_slack": np.zeros(B),
            "pre_filter_cost": sb.pre & have,
            "path": np.array([_PATHS.get(int(p), "single") for p in path], dtype=object)
            if B <= 64 else np.choose(np.clip(path, 0, 2), ["skip", "closed_form", "solver"])
            .astype(object),
        }
        for b in range(B):
            out["slacks"][b] = {} if have[b] else None
        for b, inf in extra.items():
            for k, v in inf.items():
                if k in out:
                    out[k][b] = v
        out = {k: out[k] if k in out else np.zeros(B) for k in self._keys}
        for k in self._keys:
            out["_" + k] = have
        return out

    def _step_loop(self, A):
        env = self.env
        auto = env.unwrapped.autoreset_envs.copy()
        safe = np.zeros(A.shape, np.float32)
        sinfos = {}
        for b, core in enumerate(self._cores):
            if auto[b]:
                continue
            safe[b], sinfos[b] = core.filter(A[b])
        obs, rew, term, trunc, info = env.step(safe)
        vec: dict = {}
        for b, s in sinfos.items():
            vec = self.env.unwrapped._add_info(vec, {"shield": InfoDict(s)}, b)
            if self.correction_penalty:
                rew[b] -= self.correction_penalty * s["correction_norm"]
        info.update(vec)
        return obs, rew, term, trunc, info
