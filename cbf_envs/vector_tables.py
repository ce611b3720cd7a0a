"""The tables of the batched env's compiled step (:func:`compile_tables`).

:func:`compile_tables` reads a :class:`cbf_envs.env.LassoEnv`'s world rows, dynamics,
task, reward and observation into the named bundles of
:mod:`cbf_envs.vector_kernels` (:class:`WorldRows`, :class:`DynParams`, the task's own
:class:`~cbf_envs.task_kernels.TaskTables`, :class:`RewardParams`, :class:`ObsTables`)
that :func:`cbf_envs.vector_kernels.step_batch` takes, or returns None when the env's step
is not on the compiled form (see :mod:`cbf_envs.vector`).
"""

from __future__ import annotations

import numpy as np

from cbf_envs.env import LassoEnv
from cbf_envs.rewards import LassoReward
from cbf_envs.vector_kernels import (
    DynParams,
    ObsTables,
    RewardParams,
    WorldRows,
)

__all__ = ["compile_tables"]


def _pad(rows: list, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Rows of different lengths as one padded (K, L) array and the lengths (K,)."""
    L = max((len(r) for r in rows), default=0)
    out = np.zeros((len(rows), max(L, 1)), dtype=dtype)
    for k, r in enumerate(rows):
        out[k, : len(r)] = r
    return out, np.array([len(r) for r in rows], dtype=np.int64)


def compile_tables(env: LassoEnv, max_steps: int) -> tuple | None:
    """``(WorldRows, DynParams, TaskTables, RewardParams, ObsTables)`` of a
    :class:`LassoEnv`, or None when its step is not on the compiled form (see the
    module docstring).
    """
    if type(env.reward_fn) is not LassoReward:
        return None
    sim, task, ob = env.sim, env.sim.task, env.obs_builder
    dyn = sim.dynamics
    if not dyn.batched:  # (a model the batch kernel covers)
        return None
    w = task._world_h
    n = sim.n
    if not (w.compiled and w.k > 0):  # (every row in the row table: quadratic or point)
        return None
    midx, inv, sc, _ = w._metric_plan(task._n_props)
    conn, rest = w.metric_terms(task._n_props)  # the single env's connectivity table
    if rest:
        return None
    C, bz, sidx, kc, ns, ri, pf = w.table(2 * n + 2)
    wr = WorldRows(C, bz, sidx, kc, int(ns), midx, inv, sc, conn, int(task._n_props),
                   int(w.k), np.asarray(ri, np.int64), np.ascontiguousarray(pf, float))
    uni = dyn.has_heading  # the unicycle's exact step (else p' = p + u dt)
    dp = DynParams(uni, float(dyn._inv_a), np.asarray(dyn._head_prm, dtype=float),
                   np.asarray(dyn._head_inv, dtype=float),
                   float(dyn.projection_distance) if uni else 0.0, float(env.scenario.dt),
                   float(env.scenario.max_speed), np.array(env.scenario.arena, dtype=float))
    task.next_weight = env.reward_fn.next_weight
    tt = task.tables  # (the single env steps on them too: cbf_envs.task_kernels)
    rf = env.reward_fn
    rp = RewardParams(rf.bonus, rf.shaping, rf.discount, rf.cost_weight, rf.time_penalty,
                      float(task.lasso_bound), bool(env.terminate_on_violation), int(max_steps))
    plans = ob._plans
    ac, an = _pad([p[0] for p in plans], np.intp)
    av = _pad([p[1] for p in plans], float)[0]
    ak = _pad([p[2] for p in plans], float)[0]
    ai = _pad([p[3] for p in plans], np.intp)[0]
    ot = ObsTables(np.stack(ob._templates), ac, av, ak, ai, an, ob._met_idx, ob._cs_idx,
                   ob._lo, ob._hi)
    return wr, dp, tt, rp, ot

