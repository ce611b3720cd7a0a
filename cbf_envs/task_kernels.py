"""The compiled arithmetic of the task, the lasso reward and the arena wall: one
implementation, for the single env and the batched env alike.

A single :class:`cbf_envs.env.LassoEnv` is the batch of one of these kernels: its
:meth:`cbf_envs.task.Task.update` is one call of :func:`task_step` on the task's own
:class:`TaskTables` and state, :class:`cbf_envs.rewards.LassoReward` one call of
:func:`lasso_reward`, :meth:`cbf_envs.sim.Simulation.step`'s wall one call of
:func:`wall_stop`; the batched env's compiled step
(:func:`cbf_envs.vector_kernels.step_range`) calls the same functions once per env.
So a batch of B envs follows B single envs to the last bit by construction
(``tests/test_vector.py``), and each formula exists once (``tests/test_task_kernels.py``
checks both envs go through these functions, and each against its readable
definition). They are :func:`shields.jit.kernel` functions taking arrays and scalars, compiled
``inline="always"`` (inlined into the batched step: a compiled call with array arguments
costs ~0.1 us per env; from Python the same dispatchers are called, typed per argument
at ~0.06 us per array, so the tables are a few stacked arrays); ``NUMBA_DISABLE_JIT=1``
runs them as Python.

:class:`TaskTables` (per objective ``i``, padded to the longest row ``L``):

* ``sel_idx`` (K, 3, L) intp / ``sel_sign`` (K, 3, L): the proposition index and sign
  (+1 / -1) of literal ``j`` of ``Sigma_i`` (row :data:`SIG`), of ``Gamma_i``
  (:data:`GAM`) and of the lasso potential (:data:`LP`); ``sel_n`` (K, 3) their counts;
* ``lp_w`` (K, L): the lasso potential's weight of literal ``j`` (1, or ``next_weight``);
* ``succ`` (K, 3) int64: the next objective, whether reaching ``i`` completes a cycle,
  whether it completes the prefix;
* ``stall_steps``, ``diag`` (the arena diagonal: the potential's clip), ``tol`` (a
  literal is violated below ``-tol``), ``n_props`` (rows of ``h`` past it are pairs).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from cbf_envs import kernels
from shields.jit import kernel

__all__ = ["TaskTables", "SIG", "GAM", "LP", "literal_cost", "collision_cost",
           "lasso_potential", "task_step", "lasso_phi", "lasso_reward", "wall_stop"]

SIG, GAM, LP = 0, 1, 2  # rows of TaskTables.sel_idx / sel_sign / sel_n


class TaskTables(NamedTuple):
    """The task's per-objective tables (module docstring)."""

    sel_idx: np.ndarray
    sel_sign: np.ndarray
    lp_w: np.ndarray
    sel_n: np.ndarray
    succ: np.ndarray
    stall_steps: int
    diag: float
    tol: float
    n_props: int


@kernel(inline="always")
def literal_cost(sel_idx, sel_sign, sel_n, i, tol, h, viol):  # pragma: no cover - compiled
    """Number of literals of ``Sigma_i`` with ``h < -tol`` (``viol[j]``: literal ``j`` is)."""
    cl = 0.0
    for j in range(sel_n[i, SIG]):
        bad = h[sel_idx[i, SIG, j]] * sel_sign[i, SIG, j] < -tol
        viol[j] = bad
        if bad:
            cl += 1.0
    return cl


@kernel(inline="always")
def collision_cost(h, n_props):  # pragma: no cover - compiled
    """Number of robot pairs closer than the collision distance (pair rows of ``h`` below
    ``-1e-9``).
    """
    cc = 0.0
    for r in range(n_props, h.shape[0]):
        if h[r] < -1e-9:
            cc += 1.0
    return cc


@kernel(inline="always")
def lasso_potential(sel_idx, sel_sign, lp_w, sel_n, i, diag, met):  # pragma: no cover
    """``phi_i = sum_lit w_lit * clip(d_lit, -diag, 0)`` over the lasso potential's
    literals of objective ``i`` (:meth:`cbf_envs.task.Task.lasso_potential`).
    """
    lo = -diag
    out = 0.0
    for j in range(sel_n[i, LP]):
        v = met[sel_idx[i, LP, j]] * sel_sign[i, LP, j]
        if v < 0.0:
            out += lp_w[i, j] * (v if v > lo else lo)
    return out


@kernel(inline="always")
def goal_potential(sel_idx, sel_sign, sel_n, i, met):  # pragma: no cover - compiled
    """``(Phi, min)`` of objective ``i``'s goal literals: ``Phi = sum min(d_lit, 0)`` and the
    smallest ``d_lit`` (``inf`` without goal literals) -- :meth:`Task.potential`.
    """
    ng = sel_n[i, GAM]
    return kernels.neg_sum_min(met, sel_idx[i, GAM, :ng], sel_sign[i, GAM, :ng])


@kernel(inline="always")
def task_step(sel_idx, sel_sign, lp_w, sel_n, succ, diag, tol, n_props, h, met, i, armed,
              best, since, reset, viol):  # pragma: no cover - compiled
    """:meth:`cbf_envs.task.Task.update` at the new world ``(h, met)`` for a task at
    objective ``i`` (``armed``, the best potential ``best`` and the steps ``since`` it):
    the cost under objective ``i``, then Algorithm 2's switch if ``Gamma_i`` holds (at
    most one per step; a suffix of one objective counts a new visit only after leaving
    its goal), the stall counter (an improvement of the best potential by 1 mm resets
    it), the goal potential and the lasso potential of the objective now in force.
    ``reset``: the start of an episode (no switch, the stall counter starts afresh).

    Returns ``(i, armed, best, since, phi, lp, cost_literals, cost_collision, switched,
    cycle_completed, prefix_completed)``.
    """
    cl = literal_cost(sel_idx, sel_sign, sel_n, i, tol, h, viol)
    cc = collision_cost(h, n_props)
    phi, low = goal_potential(sel_idx, sel_sign, sel_n, i, met)
    switched = cycle = prefix = False
    if reset:
        best, since = -np.inf, 0
    else:
        holds = sel_n[i, GAM] > 0 and low >= 0
        if not holds:
            armed = True
        if holds and armed:
            nx = int(succ[i, 0])
            cycle, prefix = bool(succ[i, 1] != 0), bool(succ[i, 2] != 0)
            armed = bool(nx != i)
            i = nx
            switched = True
            best, since = -np.inf, 0
            phi = goal_potential(sel_idx, sel_sign, sel_n, i, met)[0]
        if phi > best + 1e-3:
            best, since = phi, 0
        else:
            since += 1
    lp = lasso_potential(sel_idx, sel_sign, lp_w, sel_n, i, diag, met)
    return i, armed, best, since, phi, lp, cl, cc, switched, cycle, prefix


@kernel(inline="always")
def lasso_phi(shaping, D, lp):  # pragma: no cover - compiled
    """``Phi(x, i) = shaping * (D + phi_i(x))``: :class:`LassoReward`'s potential."""
    return shaping * (D + lp)


@kernel(inline="always")
def lasso_reward(bonus, shaping, discount, cost_weight, time_penalty, D, lp, phi0, switched,
                 cost):  # pragma: no cover - compiled
    """:class:`cbf_envs.rewards.LassoReward` of one step: ``(r, Phi(s'))`` with
    ``r = (b + shaping D) [switched] + discount Phi(s') - Phi(s) - c_t - w_c cost``,
    ``Phi(s') =`` :func:`lasso_phi` of the new lasso potential ``lp``, ``phi0 = Phi(s)``.
    """
    phi1 = lasso_phi(shaping, D, lp)
    r = discount * phi1 - phi0 - time_penalty
    if switched:
        r += bonus + shaping * D
    if cost:
        r -= cost_weight * cost
    return r, phi1


@kernel(inline="always")
def wall_stop(uni, l, arena, x, P):  # pragma: no cover - compiled
    """The arena wall of ``Simulation.step``, in place: every labelled point of ``P``
    (N, 2) clipped into ``arena = (xmin, xmax, ymin, ymax)`` and the state ``x`` moved
    with it (the unicycle's ``(x, y) = P - l (cos theta, sin theta)``, heading kept; else
    ``x = P``).
    """
    for a in range(P.shape[0]):
        P[a, 0] = min(max(P[a, 0], arena[0]), arena[1])
        P[a, 1] = min(max(P[a, 1], arena[2]), arena[3])
        if uni:
            x[a, 0] = P[a, 0] - l * math.cos(x[a, 2])
            x[a, 1] = P[a, 1] - l * math.sin(x[a, 2])
        else:
            x[a, 0], x[a, 1] = P[a, 0], P[a, 1]
