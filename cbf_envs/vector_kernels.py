"""Compiled kernels of the batched env (:mod:`cbf_envs.vector`): B envs x N robots.

One call of :func:`step_batch` does the whole step of every env of the batch: the
action's clip and scaling into the input limits (:func:`shields.jit.clip_saturate`'s
robot body :func:`shields.dynkernels.clip_one`), the dynamics (the unicycle's exact step,
:func:`shields.jit.unicycle_advance`'s robot body :func:`shields.dynkernels.advance_one`,
or ``p + u dt``), the arena wall, the evaluation of every proposition
(:func:`shields.rowkernels.table_values_metric` on the :class:`shields.fast.RowSet`
row table of :class:`cbf_envs.task.Task`: the quadratic rows' compact form and the
point rows of shapes with a kernel of their own, a rectangle's say), the task's cost,
switching, stall counter and potential (:meth:`cbf_envs.task.Task.update`), the default
``"lasso"`` reward (:class:`cbf_envs.rewards.LassoReward`) and the observation
(:func:`cbf_envs.kernels.encode`), plus the resets of the envs flagged for one. Every
formula is the single env's own kernel: the task, reward and wall are
:mod:`cbf_envs.task_kernels` (which ``Task.update``, ``LassoReward`` and
``Simulation.step`` call for a batch of one), the rest the :mod:`shields.jit` /
:mod:`cbf_envs.kernels` kernels the single env calls, compiled inline here (same
source, same arithmetic), so a batch of B envs follows B single envs to the last bit
(``tests/test_vector.py``, ``tests/test_task_kernels.py``).

A unicycle's heading enters the input limits, the dynamics and the observation as its
sine and cosine: the batch keeps them (``BatchState.sc``, computed once when the heading
changes, at a reset or a step) instead of computing them three times a step, the same
``math.sin`` / ``math.cos`` values the single env computes at each use, so the same bits.

Inputs are grouped in named bundles (``NamedTuple`` of arrays, which numba takes as
typed tuples): :class:`WorldRows` (the propositions' rows), :class:`DynParams`,
:class:`~cbf_envs.task_kernels.TaskTables` (the task's own: per objective the
selections of ``Sigma_i``, ``Gamma_i`` and the lasso potential's literals, the
successor), :class:`RewardParams`,
:class:`ObsTables` (per objective: the template and the affine entries) and
:class:`BatchState` (the per-env arrays the kernel reads and writes). Per-objective
tables of different lengths are padded to the longest, with a count per objective.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from cbf_envs import kernels, task_kernels
from cbf_envs.task_kernels import TaskTables
from shields import jit, rowkernels
from shields.dynkernels import advance_one, clip_one
from shields.jit import kernel
from shields.threads import default_chunks, pieces

__all__ = ["info_arrays", "WorldRows", "DynParams", "TaskTables", "RewardParams", "ObsTables",
           "BatchState", "step_batch", "step_range", "default_chunks"]


class WorldRows(NamedTuple):
    """Every proposition's row (and the collision rows) in RowSet row-table form (the
    quadratic rows' compact form ``C, bz, sidx, kc, ns``; the point rows ``ri, pf``, empty
    when every row is quadratic), with the metric plan (``midx``, ``inv``, ``sc``: rows
    whose metric follows from ``h``) and the connectivity rows whose metric does not
    (``conn``: row, i, j, delta1, delta2).
    """

    C: np.ndarray
    bz: np.ndarray
    sidx: np.ndarray
    kc: np.ndarray
    ns: int
    midx: np.ndarray
    inv: np.ndarray
    sc: np.ndarray
    conn: np.ndarray
    n_props: int
    k: int
    ri: np.ndarray
    pf: np.ndarray


class DynParams(NamedTuple):
    """The dynamics and the action mapping (``Dynamics`` attributes of the same names)."""

    uni: bool
    inv_a: float
    prm: np.ndarray
    hinv: np.ndarray
    l: float
    dt: float
    scale: float  # max_speed: velocity = scale * clip(a, -1, 1)
    arena: np.ndarray  # (xmin, xmax, ymin, ymax): the physical wall


class RewardParams(NamedTuple):
    """:class:`cbf_envs.rewards.LassoReward`'s constants and ``D`` (``Task.lasso_bound``)."""

    bonus: float
    shaping: float
    discount: float
    cost_weight: float
    time_penalty: float
    D: float
    terminate_on_violation: bool
    max_steps: int


class ObsTables(NamedTuple):
    """:meth:`cbf_envs.observation.ObservationBuilder.encode`'s plans per objective."""

    tmpl: np.ndarray  # (K, size) float32
    aff_col: np.ndarray
    aff_val: np.ndarray
    aff_c: np.ndarray
    aff_idx: np.ndarray
    aff_n: np.ndarray
    met_idx: np.ndarray
    cs_idx: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


class BatchState(NamedTuple):
    """Per-env state and step outputs (B leading)."""

    x: np.ndarray       # (B, N, d)
    P: np.ndarray       # (B, N, 2)
    index: np.ndarray   # objective index (int64)
    cycles: np.ndarray
    prefix: np.ndarray  # bool
    armed: np.ndarray   # bool
    best: np.ndarray
    since: np.ndarray   # int64
    phi: np.ndarray     # Task.phi
    rphi: np.ndarray    # LassoReward._phi
    elapsed: np.ndarray  # steps since reset (TimeLimit)
    met: np.ndarray     # (B, n_props)
    h: np.ndarray       # (B, k)
    obs: np.ndarray     # (B, size) float32
    reward: np.ndarray
    term: np.ndarray
    trunc: np.ndarray
    cost_lit: np.ndarray
    cost_col: np.ndarray
    reached: np.ndarray
    viol: np.ndarray    # (B, max sigma) bool: literal j of Sigma_i violated
    bad: np.ndarray     # (B,) bool: a non-finite action entry (state unchanged)
    u: np.ndarray       # (B, N, 2) applied velocities
    sc: np.ndarray      # (B, N, 2) sin, cos of the headings x[..., 2] (a unicycle)


def _inlined(f):
    """The kernel ``f`` (of :mod:`shields.jit`) compiled again from its own source,
    ``inline="always"``, for step_range: the same function and arithmetic (bit for bit:
    no fast-math), without the ~0.1 us per env of a compiled call with array arguments
    (references counted, arguments passed).
    """
    return kernel(inline="always")(getattr(f, "py_func", f))


_values_metric = _inlined(rowkernels.table_values_metric)
_rows_values_metric = _inlined(jit.rows_values_metric)
_nid_points = _inlined(jit.nid_points)
_connectivity_metric = _inlined(rowkernels.connectivity_metric)


# -- the steps of step_range (inlined; they take arrays, not the bundles: an inlined
# call that received a bundle of arrays cost ~0.05 us per array, measured when the loop
# still counted references, where that cost went; step_envs does not, not re-measured) --
@kernel(inline="always")
def world_eval(C, bz, sidx, kc, ns, ri, pf, midx, inv, sc, conn, P, Pz, g, h,
               met):  # pragma: no cover - compiled
    """``h`` and the metric of every proposition at ``P`` (N, 2): ``Task.world`` (the row
    table's kernel where there are point rows, else the compact form's: the same values).
    """
    if pf.shape[0]:
        _values_metric(C, bz, sidx, kc, ns, ri, pf, P, Pz, g, h, midx, inv, sc, met)
    else:
        _rows_values_metric(C, bz, sidx, kc, ns, P, Pz, g, h, midx, inv, sc, met)
    _connectivity_metric(conn, P, met)


@kernel(inline="always")
def _points(uni, x, l, P, sc):  # pragma: no cover - compiled
    """The labelled points of the state ``x`` (``Dynamics.point``) and, for a unicycle,
    the headings' sin, cos ``sc``.
    """
    if uni:
        _nid_points(x, l, P)
        for a in range(x.shape[0]):
            sc[a, 0], sc[a, 1] = math.sin(x[a, 2]), math.cos(x[a, 2])
    else:
        for a in range(x.shape[0]):
            P[a, 0], P[a, 1] = x[a, 0], x[a, 1]


@kernel(inline="always")
def _saturate(a, scale, uni, inv_a, prm, hinv, sc, u):  # pragma: no cover - compiled
    """``Dynamics.clip_saturate`` of the flat action ``a`` into ``u`` (N, 2) at the
    headings of ``sc`` (:func:`shields.jit.clip_saturate` robot by robot, on the sines
    and cosines the step keeps); -1 where an entry is not finite.
    """
    code = 0
    for r in range(u.shape[0]):
        sn, cs = (sc[r, 0], sc[r, 1]) if uni else (0.0, 0.0)
        u[r, 0], u[r, 1], c = clip_one(a[2 * r], a[2 * r + 1], 1.0, scale, sn, cs, uni,
                                       inv_a, prm, hinv)
        if c < 0:
            code = -1
    return code


@kernel(inline="always")
def _advance(uni, x, u, dt, l, arena, sc, P):  # pragma: no cover - compiled
    """``Simulation.step``'s dynamics and wall, in place on ``x``, ``P`` and the headings'
    sin, cos ``sc`` (:func:`shields.jit.unicycle_advance` robot by robot).
    """
    n = x.shape[0]
    if uni:
        for a in range(n):
            x[a, 0], x[a, 1], th, P[a, 0], P[a, 1] = advance_one(
                x[a, 0], x[a, 1], x[a, 2], sc[a, 0], sc[a, 1], u[a, 0], u[a, 1], dt, l)
            x[a, 2] = th
            sc[a, 0], sc[a, 1] = math.sin(th), math.cos(th)
    else:
        for a in range(n):
            x[a, 0] = x[a, 0] + u[a, 0] * dt
            x[a, 1] = x[a, 1] + u[a, 1] * dt
            P[a, 0], P[a, 1] = x[a, 0], x[a, 1]
    if kernels.outside(P, arena):  # the wall stops the labelled point
        task_kernels.wall_stop(uni, l, arena, x, P)


@kernel(inline="always")
def _observe(ot_tmpl, ot_aff_col, ot_aff_val, ot_aff_c, ot_aff_idx, ot_aff_n, ot_met_idx,
             ot_cs_idx, ot_lo, ot_hi, i, P, met, x, sc, uni, prog, prefix, lp, D, phi,
             out):  # pragma: no cover - compiled
    """:func:`cbf_envs.kernels.encode` of objective ``i`` with its progress entries."""
    prog[0] = 1.0 if prefix else 0.0
    prog[1] = 1.0 + lp / D if D > 0 else 1.0
    prog[2] = phi
    na = ot_aff_n[i]
    kernels.encode(ot_tmpl[i], ot_aff_col[i, :na], ot_aff_val[i, :na], ot_aff_c[i, :na],
                   ot_aff_idx[i, :na], ot_met_idx, uni, ot_cs_idx, ot_lo, ot_hi, P, met, x,
                   sc, prog, out)


def step_batch(wr, dp, tt, rp, ot, st, A, reset, chunks=1, only_reset=False):
    """Step every env ``b`` with the flat action ``A[b]`` (2N,), or reset it where
    ``reset[b]`` (``st.x[b]`` and the task fields already hold the start: the kernel
    computes the points, potentials and observation; reward 0, no termination).
    ``only_reset``: the envs not flagged are left as they are (``reset(options=
    {"reset_mask": mask})``), not stepped.
    ``chunks > 1`` cuts the batch into that many contiguous ranges stepped on numba's
    threads in the same compiled call (:func:`shields.threads.pieces`; each env is
    independent, the result does not depend on ``chunks``); 1 steps them serially. The
    kernel is called with the bundles' fields flattened (numba types a tuple of arrays
    slowly, an array fast).
    """
    step_range_flat(*wr, *dp, *tt, *rp, *ot, *st, A, reset, 0, A.shape[0], pieces(chunks),
                    only_reset)


@kernel
def step_range(wr, dp, tt, rp, ot, st, A, reset, b0, b1,
               only_reset=False):  # pragma: no cover - compiled
    """:func:`step_batch` of the envs ``b0 <= b < b1`` (serial): the scratch of one range
    (the padded points, the progress entries, the gradient entries), then
    :func:`step_envs`.
    """
    n = st.x.shape[1]
    step_envs(wr, dp, tt, rp, ot, st, A, reset, b0, b1, only_reset, np.empty(2 * n + 2),
              np.empty(3), np.empty(max(wr.bz.shape[0] + 2 * wr.pf.shape[0], 1)))


@kernel(counted=False)  # (no reference counts on the per-env views: shields.jit.kernel)
def step_envs(wr, dp, tt, rp, ot, st, A, reset, b0, b1, only_reset, Pz, prog,
              g):  # pragma: no cover - compiled
    """The loop of :func:`step_range` over its envs, on the scratch ``Pz``, ``prog``,
    ``g`` it allocates (this kernel allocates nothing).
    """
    for b in range(b0, b1):
        if only_reset and not reset[b]:
            continue
        x, P, u, met, h, sc = st.x[b], st.P[b], st.u[b], st.met[b], st.h[b], st.sc[b]
        st.reached[b], st.term[b], st.trunc[b], st.bad[b] = False, False, False, False
        if reset[b]:
            _points(dp.uni, x, dp.l, P, sc)
        elif _saturate(A[b], dp.scale, dp.uni, dp.inv_a, dp.prm, dp.hinv, sc, u) < 0:
            st.bad[b] = True
            continue
        else:
            _advance(dp.uni, x, u, dp.dt, dp.l, dp.arena, sc, P)
        world_eval(wr.C, wr.bz, wr.sidx, wr.kc, wr.ns, wr.ri, wr.pf, wr.midx, wr.inv, wr.sc,
                   wr.conn, P, Pz, g, h, met)
        i0 = st.index[b]  # -- Task.update, LassoReward (task_kernels: the single env's)
        (i, st.armed[b], st.best[b], st.since[b], phi, lp, cl, cc, switched, cycle,
         prefix) = task_kernels.task_step(tt.sel_idx, tt.sel_sign, tt.lp_w, tt.sel_n, tt.succ,
                                          tt.diag, tt.tol, tt.n_props, h, met, i0,
                                          st.armed[b], st.best[b], st.since[b], reset[b],
                                          st.viol[b])
        st.index[b], st.phi[b], st.reached[b] = i, phi, switched
        st.cycles[b] += cycle
        st.prefix[b] = st.prefix[b] or prefix
        st.cost_lit[b], st.cost_col[b] = (0.0 if reset[b] else cl), cc
        if reset[b]:
            st.reward[b], st.elapsed[b] = 0.0, 0
            st.rphi[b] = task_kernels.lasso_phi(rp.shaping, rp.D, lp)
        else:
            st.reward[b], st.rphi[b] = task_kernels.lasso_reward(
                rp.bonus, rp.shaping, rp.discount, rp.cost_weight, rp.time_penalty, rp.D, lp,
                st.rphi[b], switched, cl + cc)
            st.term[b] = rp.terminate_on_violation and cl + cc > 0
            st.elapsed[b] += 1
            st.trunc[b] = rp.max_steps > 0 and st.elapsed[b] >= rp.max_steps
        _observe(ot.tmpl, ot.aff_col, ot.aff_val, ot.aff_c, ot.aff_idx, ot.aff_n, ot.met_idx,
                 ot.cs_idx, ot.lo, ot.hi, i, P, met, x, sc, dp.uni, prog, st.prefix[b], lp, rp.D,
                 phi, st.obs[b, : ot.tmpl.shape[1]])  # (a local map: the tail, after)


@kernel(parallel=True)
def step_range_flat(  # pragma: no cover - compiled
        wr_C, wr_bz, wr_sidx, wr_kc, wr_ns, wr_midx, wr_inv, wr_sc, wr_conn, wr_n_props, wr_k,
        wr_ri, wr_pf,
        dp_uni, dp_inv_a, dp_prm, dp_hinv, dp_l, dp_dt, dp_scale, dp_arena, tt_sel_idx,
        tt_sel_sign, tt_lp_w, tt_sel_n, tt_succ, tt_stall_steps, tt_diag, tt_tol, tt_n_props,
        rp_bonus, rp_shaping, rp_discount, rp_cost_weight, rp_time_penalty, rp_D,
        rp_terminate_on_violation, rp_max_steps, ot_tmpl, ot_aff_col, ot_aff_val, ot_aff_c,
        ot_aff_idx, ot_aff_n, ot_met_idx, ot_cs_idx, ot_lo, ot_hi, st_x, st_P, st_index,
        st_cycles, st_prefix, st_armed, st_best, st_since, st_phi, st_rphi, st_elapsed, st_met,
        st_h, st_obs, st_reward, st_term, st_trunc, st_cost_lit, st_cost_col, st_reached,
        st_viol, st_bad, st_u, st_sc, A, reset, b0, b1, n=1, only_reset=False,
):
    """step_range with the bundles' fields as arguments (see step_batch: a numba call types
    arrays fast, a tuple of arrays slowly); the bundles are rebuilt inside. ``n > 1``:
    ``n`` contiguous pieces of ``[b0, b1)`` on numba's threads; ``only_reset`` as
    step_batch's.
    """
    w = WorldRows(wr_C, wr_bz, wr_sidx, wr_kc, wr_ns, wr_midx, wr_inv, wr_sc, wr_conn,
                  wr_n_props, wr_k, wr_ri, wr_pf)
    d = DynParams(dp_uni, dp_inv_a, dp_prm, dp_hinv, dp_l, dp_dt, dp_scale, dp_arena)
    t = TaskTables(tt_sel_idx, tt_sel_sign, tt_lp_w, tt_sel_n, tt_succ, tt_stall_steps,
                   tt_diag, tt_tol, tt_n_props)
    r = RewardParams(rp_bonus, rp_shaping, rp_discount, rp_cost_weight, rp_time_penalty, rp_D,
                     rp_terminate_on_violation, rp_max_steps)
    o = ObsTables(ot_tmpl, ot_aff_col, ot_aff_val, ot_aff_c, ot_aff_idx, ot_aff_n, ot_met_idx,
                  ot_cs_idx, ot_lo, ot_hi)
    s = BatchState(st_x, st_P, st_index, st_cycles, st_prefix, st_armed, st_best, st_since,
                   st_phi, st_rphi, st_elapsed, st_met, st_h, st_obs, st_reward, st_term,
                   st_trunc, st_cost_lit, st_cost_col, st_reached, st_viol, st_bad, st_u, st_sc)
    if n <= 1:
        step_range(w, d, t, r, o, s, A, reset, b0, b1, only_reset)
        return
    for c in jit.prange(n):  # (each piece: its own scratch, its own envs)
        step_range(w, d, t, r, o, s, A, reset, b0 + c * (b1 - b0) // n,
                   b0 + (c + 1) * (b1 - b0) // n, only_reset)


@kernel
def info_arrays(cost_lit, cost_col, reset, index, since, stall, has_goal, prefix, cycles,
                reached, viol, last_index, L):  # pragma: no cover - compiled
    """The arrays of the vector ``info`` of the last kernel call, fresh, in one pass:
    ``f`` (3, B) = cost, cost_literals, cost_collision (0 where ``reset``); ``i`` (2, B)
    = stage, cycles; ``m`` (4, B) = prefix_done, reached, stalled (``since >= stall``
    with a goal in the objective), collision (``cost_col > 0``); and, for the envs with
    a literal cost, ``rows`` and ``codes = (last_index << L) | mask`` (``mask`` bit ``j``:
    literal ``j < L`` of ``Sigma_{last_index}`` violated; ``L`` = 0: no codes).
    """
    B = cost_lit.shape[0]
    f = np.empty((3, B))
    i = np.empty((2, B), np.int64)
    m = np.empty((4, B), np.bool_)
    rows = np.empty(B, np.int64)
    codes = np.empty(B, np.int64)
    nr = 0
    for b in range(B):
        cl, cc = cost_lit[b], cost_col[b]
        if reset[b]:
            cl, cc = 0.0, 0.0
        f[0, b], f[1, b], f[2, b] = cl + cc, cl, cc
        k = index[b]
        i[0, b], i[1, b] = k, cycles[b]
        m[0, b], m[1, b] = prefix[b], reached[b]
        m[2, b] = since[b] >= stall and has_goal[k]
        m[3, b] = cost_col[b] > 0
        if cl > 0:
            c = 0
            for j in range(L):
                if viol[b, j]:
                    c |= 1 << j
            rows[nr] = b
            codes[nr] = (last_index[b] << L) | c
            nr += 1
    return f, i, m, rows[:nr], codes[:nr]

