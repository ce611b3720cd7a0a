"""The batched shield's tables: :class:`ShieldTables` (per objective, the compiled
problem's constants; :func:`compile_shield`), :class:`ShieldBatch` (per-env buffers;
:func:`new_batch`) and :func:`dense_rows` (an env's last fill as a dense matrix).

:func:`compile_shield` reads each objective's :class:`shields.problem.Problem` into
padded arrays in steps: the fixed sparsity pattern of its rows (:func:`_pattern`) and
the map of the fill kernels' flat placements onto it (:func:`_cv_maps`), the rows'
constants (:func:`_layout_tables`), the ZCBF rows' compact form
(:func:`_zcbf_tables`) and the body-collision rows (:func:`_body_tables`). The
compiled step that reads them is :mod:`shields.batch_kernel`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from shields.batch_csr import column_index
from shields.crosskernels import curvature_bounds

__all__ = ["ShieldTables", "ShieldBatch", "compile_shield", "new_batch", "dense_rows",
           "TablesPickle"]


class TablesPickle:
    """Pickling of an object whose compiled tables (``_tables``, in ``mode ==
    "batched"``) hold point rows' kernel codes, which are addresses in the process that
    built them: the tables are dropped when pickled and rebuilt where it loads by the
    class's ``_rebuild_tables()`` (from its rebuilt template or shield problem).
    """

    def __getstate__(self):
        d = self.__dict__.copy()
        if d.get("mode") == "batched":
            d["_tables"] = None
        return d

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self.mode == "batched":
            self._tables = self._rebuild_tables()


class ShieldTables(NamedTuple):
    """Per objective ``i`` of the env (rows padded): the compiled problem's constants.

    ``cv0[i, :nnz[i]]`` / ``hx0[i, :rows[i]]``: its nonzeros (compressed rows ``rp``,
    ``ci``; the constant ones as built, ``+-I`` and limit rows) and right-hand sides;
    ``K``, ``k0``: its general rows and the first ZCBF row; the ZCBF rows' row table:
    the quadratic rows' compact form ``C, bz, sidx, kc`` (``ns`` columns, ``nq`` rows) and
    the point rows of shapes with a kernel of their own (``ri, pf``: ``nq + npf`` rows),
    where their gradient entries go in ``cv`` (``cidx``, a dump slot for the unused ones)
    and ``margin``; the heading rows' positions ``com``; the body-collision rows and their
    positions ``bmap``.
    """

    cv0: np.ndarray
    nnz: np.ndarray
    hx0: np.ndarray
    rows: np.ndarray
    K: np.ndarray
    k0: np.ndarray
    C: np.ndarray      # (Kobj, L, 6): the compact form, with each row's kind (shields.quadform)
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
    ri: np.ndarray     # (Kobj, max nq + 3 kp) the row table's positions and point rows
    #                    (shields.rowkernels: ri[i, :nq + 3 npf]; none where npf[i] = 0)
    pf: np.ndarray     # (Kobj, max kp, width) the point rows' sign and parameters
    npf: np.ndarray    # (Kobj,) point rows (the ZCBF rows: nq + npf)
    cp: np.ndarray     # (Kobj, m + 1) the pattern by column (shields.batch_csr.column_index):
    cr: np.ndarray     # (Kobj, max nnz) the rows of column j at cr[i, cp[i, j]:cp[i, j + 1]]
    ck: np.ndarray     # (Kobj, max nnz) and their places in ci / cv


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
    warm_try: np.ndarray  # (B,) bool: warm-start the next solve (the last active set held)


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
    limits, a row off the row table).
    """
    probs = [qp._problem(x, terms, None) for terms in objectives]
    if any(p._jfill is None for p in probs):
        return None
    if len({p.kb for p in probs}) != 1:
        return None
    # _jfill: (uni, om, prm, box_hi, box_lo, walls, alpha, C, bz, sidx, kc, ns, idx, margin,
    #          buf, hx, K, k0, scratch)
    jf0 = probs[0]._jfill
    pats = [_pattern(p) for p in probs]
    maps = _cv_maps(probs, pats)
    dyn = qp.dynamics
    arena = qp._arena_arr if qp.arena is not None else np.zeros(0)
    return ShieldTables(
        **_layout_tables(probs, pats), **_zcbf_tables(probs, maps),
        uni=bool(jf0[0]), prm=np.asarray(jf0[2], float), box_hi=jf0[3], box_lo=jf0[4],
        walls=np.asarray(jf0[5], float), alpha=float(jf0[6]), **_body_tables(probs, maps),
        inv_a=float(dyn._inv_a), hinv=np.asarray(dyn._head_inv, float), scale=float(scale),
        dt=float(qp.dt), arena=np.asarray(arena, float), accept=float(qp.solver.tol),
        itol=float(qp.intervention_tol), max_iter=500, warm=bool(warm),
    )


def _cv_maps(probs: list, pats: list) -> list[np.ndarray]:
    """Per problem: the position in ``cv`` of every flat entry of its stacked ``Gx``
    (entries off the sparsity pattern: the dump slot, index ``L`` = the longest pattern).
    """
    L = max(len(pos) for _, _, pos in pats)  # the dump slot of cv: index L
    maps = []
    for p, (_, _, pos) in zip(probs, pats, strict=True):
        inv = np.full(p.buf.size, L, np.intp)
        inv[pos] = np.arange(len(pos))
        maps.append(inv)
    return maps


def _layout_tables(probs: list, pats: list) -> dict:
    """The rows' constant nonzeros and right-hand sides, their counts and the pattern."""
    cv0, nnz = _pad2([p.buf[pos] for p, (_, _, pos) in zip(probs, pats, strict=True)])
    hx0, rows = _pad2([p.hx for p in probs])
    rp, _ = _pad2([a for a, _, _ in pats], np.intp)
    ci, _ = _pad2([c for _, c, _ in pats], np.intp)
    cols = [column_index(a, c, p.m) for p, (a, c, _) in zip(probs, pats, strict=True)]
    cp, cr, ck = (_pad2([c[k] for c in cols], np.intp)[0] for k in range(3))
    return dict(cv0=cv0, nnz=nnz, hx0=hx0, rows=rows, K=np.array([p.K for p in probs], np.int64),
                k0=np.array([p.kg + p.kl for p in probs], np.int64), rp=rp, ci=ci, cp=cp,
                cr=cr, ck=ck)


def _zcbf_tables(probs: list, maps: list) -> dict:
    """The ZCBF rows' compact form, where their entries go in ``cv`` (``cidx``; the
    heading rows' ``com``), their margins and curvature bounds (``cq``).
    """
    jf = [p._jfill for p in probs]
    m = probs[0].m
    Cs = [np.asarray(j[7], dtype=float) for j in jf]
    bz, _ = _pad2([j[8] for j in jf])
    sidx, _ = _pad2([j[9] for j in jf], np.intp)
    kc, nq = _pad2([j[10] for j in jf])
    cidx, nidx = _pad2([inv[np.asarray(j[12], np.intp)] for j, inv in zip(jf, maps,
                                                                          strict=True)], np.intp)
    margin, _ = _pad2([j[13] for j in jf])
    com, _ = _pad2([inv[np.asarray(j[1], np.intp)] for j, inv in zip(jf, maps, strict=True)],
                   np.intp)
    cq = _pad2([curvature_bounds(C, j[8], j[9], len(j[10]), j[11], m)
                for C, j in zip(Cs, jf, strict=True)])[0]
    ri, _ = _pad2([p.point_rows[0] for p in probs], np.int64)
    pfs = [np.asarray(p.point_rows[1], dtype=float) for p in probs]
    pf = _pad3(pfs, max(a.shape[1] for a in pfs))
    return dict(C=_pad3(Cs, 6), nC=np.array([c.shape[0] for c in Cs], np.int64), bz=bz, kc=kc,
                nq=nq, ns=np.array([j[11] for j in jf], np.int64), sidx=sidx, cidx=cidx,
                nidx=nidx, margin=margin, com=com, cq=cq,
                ri=ri, pf=pf, npf=np.array([a.shape[0] for a in pfs], np.int64))


def _body_tables(probs: list, maps: list) -> dict:
    """The body-collision rows (the same in every objective) and, per objective, the
    ``cv`` positions of each row's four columns (``bmap``).
    """
    p0, m = probs[0], probs[0].m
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
    names = ("bI", "bJ", "b_beta", "b_ratio", "b_dist", "b_margin")
    return dict(zip(names, body, strict=True), bmap=bmap)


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
                       np.zeros(B, np.int64), np.ones(B, bool))


def dense_rows(tb: ShieldTables, sb: ShieldBatch, b: int, i: int):
    """``(G, h)`` (dense, all rows) of env ``b``'s last fill for objective ``i``."""
    R, m = int(tb.rows[i]), sb.u.shape[1]
    G = np.zeros((R, m))
    rp, ci = tb.rp[i], tb.ci[i]
    for r in range(R):
        G[r, ci[rp[r]: rp[r + 1]]] = sb.cv[b, rp[r]: rp[r + 1]]
    return G, sb.hx[b, :R].copy()
