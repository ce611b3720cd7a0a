"""Rewards as a named component of the env: a small registry, the lasso reward, yours.

:class:`~cbf_envs.env.LassoEnv` (and through it the PettingZoo env and every registered
id) takes ``reward=``: a registered name (``"lasso"``, the default, ``"geodesic"`` or
``"progress"``),
a callable, or a class. After every step the env calls

``reward(env, events, P) -> float``

with ``env`` the :class:`~cbf_envs.env.LassoEnv`, ``events`` the step's
:class:`~cbf_envs.task.StepEvents` (``cost``, ``cost_literals``, ``cost_collision``,
``switched``, ``reached_index``, ``previous_index`` -- the objective in force during the
step --, ``cycle_completed``, ``prefix_completed``, ``violated``) and ``P`` the labelled
points (N, 2) after the step (``env.sim.task`` is already in the new objective). An
object with a ``reset(env)`` method gets it called at every ``env.reset`` (after the
robots are placed), so it can keep the potential of the last state; one with
``per_agent(env, events, P) -> (N,) array`` gives the PettingZoo env's
``agent_rewards="own"`` its per-robot rewards. A class is instantiated with no
arguments; a name is looked up in the registry, whose factories take the env (and read
its ``bonus``, ``shaping``, ``discount``, ``cost_weight``, ``time_penalty``).

Add one with :func:`register_reward`::

    def my_factory(env):
        return lambda env, events, P: -events.cost + 5.0 * events.switched
    cbf_envs.rewards.register_reward("mine", my_factory)
    gym.make("cbf_envs/Surveillance-v0", reward="mine")

Built-ins:

* ``"lasso"`` (:class:`LassoReward`): a completion reward per objective reached, a
  per-step time penalty, the cost, and potential-based shaping with a potential over the
  whole lasso that stays valid across objective switches and covers idle robots.
* ``"geodesic"`` (:class:`cbf_envs.geodesic.GeodesicReward`): ``"lasso"`` with every
  positive region goal literal measured by the geodesic distance around the unsafe
  regions (a grid shortest path) instead of the straight line; for maps with walls
  between a robot and its goal (TrapLasso). Needs scipy.
* ``"progress"`` (:class:`ProgressReward`): the progress reward that
  ``agents.train.ProgressReward`` computed by wrapping the env (undiscounted progress on
  the objective in force before the step; not potential-based).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from cbf_envs import task_kernels

__all__ = [
    "LassoReward",
    "ProgressReward",
    "register_reward",
    "make_reward",
    "available_rewards",
]

_REGISTRY: dict[str, Callable[[Any], Any]] = {}


def register_reward(name: str, factory: Callable[[Any], Any]) -> None:
    """Register ``factory(env) -> reward`` under ``name`` (``reward=name`` in the env)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"reward name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise ValueError(f"reward factory for {name!r} must be callable, got {factory!r}")
    _REGISTRY[name] = factory


def available_rewards() -> list[str]:
    """The registered reward names."""
    return sorted(_REGISTRY)


def make_reward(spec: Any, env: Any) -> Any:
    """The reward object for ``spec``: a registered name, a class (instantiated with no
    arguments) or a callable ``reward(env, events, P) -> float`` (used as is).
    """
    if isinstance(spec, str):
        if spec not in _REGISTRY:
            raise ValueError(
                f"unknown reward {spec!r}: use one of {available_rewards()}, a callable "
                "reward(env, events, P) -> float, or register_reward(name, factory)"
            )
        return _REGISTRY[spec](env)
    if isinstance(spec, type):
        spec = spec()
    if not callable(spec):
        raise ValueError(
            f"reward must be a name ({available_rewards()}), a class or a callable "
            f"reward(env, events, P) -> float; got {spec!r}"
        )
    return spec


class LassoReward:
    r"""The default reward: ``reward="lasso"``.

    .. math::

        r = (b + C)\,[\text{reached}] + \gamma_s \Phi(s') - \Phi(s) - c_t - w_c\,\text{cost}

    * ``b = bonus`` (default 10) and the completion value ``C = shaping * D``: paid on every
      step that reaches an objective;
    * ``c_t = time_penalty`` (default 0.01) every step;
    * ``cost = info["cost"]`` (violated literals of ``Sigma_i`` plus robot pairs in
      collision), times ``w_c = cost_weight`` (default 1);
    * the potential of the product state (robots ``x``, objective ``i``)

      ``Phi(x, i) = shaping * (D + phi_i(x))``, in ``[0, shaping * D]``,

      with ``phi_i`` the lasso potential of :meth:`cbf_envs.task.Task.lasso_potential`
      (m, ``<= 0``: the clipped shortfalls of the goal literals of ``Gamma_i`` and, with
      weight ``next_weight = 0.5``, of every idle robot's literals in its next goal) and
      ``D = Task.lasso_bound`` its bound (``diag`` times the largest weight sum of an
      objective). ``gamma_s = discount`` (default 1).

    The step's arithmetic is :func:`cbf_envs.task_kernels.lasso_reward` (the batched env's
    kernel, called for a batch of one).

    The shaping term ``gamma_s Phi(s') - Phi(s)`` is exactly potential-based (Ng et al.
    1999) on the product of the state and the objective index (the env's Markov state),
    for the discount ``gamma_s`` (set it to the learner's gamma for exact invariance under
    that discount); equivalently, with ``gamma_s = 1``, it is the lasso-level potential
    ``C * (objectives completed) + shaping * phi_i(x)``. What this buys:

    * **reaching an objective is rewarded**: on a switching step
      ``r >= b + C - shaping * D + shaping * |phi_i(s)| - w_c cost - c_t = b - c_t - w_c
      cost`` (as ``Phi(s') >= 0`` and ``Phi(s) <= shaping * D``), > 0 without a cost;
    * **idling never is**: with ``s' = s`` the shaping is ``(gamma_s - 1) Phi(s) <= 0``, so
      ``r <= -c_t < 0``;
    * **faster is better**: the undiscounted return over a horizon telescopes to
      ``(b + C) * (objectives reached) + Phi(s_T) - Phi(s_0) - c_t T - w_c * sum cost``;
      ``|Phi(s_T) - Phi(s_0)| <= C``, so over the same horizon one more completed objective
      outweighs any difference of potential, and between two runs that reach the same
      state, the one with fewer steps has the higher return.
    """

    def __init__(self, bonus: float = 10.0, shaping: float = 10.0, discount: float = 1.0,
                 cost_weight: float = 1.0, time_penalty: float = 0.01,
                 next_weight: float = 0.5):
        self.bonus, self.shaping, self.discount = float(bonus), float(shaping), float(discount)
        self.cost_weight, self.time_penalty = float(cost_weight), float(time_penalty)
        self.next_weight = float(next_weight)
        for k in ("bonus", "shaping", "cost_weight", "time_penalty", "next_weight"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"LassoReward: {k} must be finite and >= 0, got {v!r}")
        if not (0.0 < self.discount <= 1.0):
            raise ValueError(f"LassoReward: discount must be in (0, 1], got {self.discount!r}")
        self._phi = 0.0
        self._phi_agent = np.zeros(0)

    @classmethod
    def from_env(cls, env) -> LassoReward:
        return cls(env.bonus, env.shaping, env.discount, env.cost_weight,
                   getattr(env, "time_penalty", 0.01))

    # -- the potential --------------------------------------------------------------------
    def bound(self, env) -> float:
        """``D`` (m) of the env's task."""
        task = env.sim.task
        task.next_weight = self.next_weight
        return task.lasso_bound

    def completion(self, env) -> float:
        """``C = shaping * D``."""
        return self.shaping * self.bound(env)

    def potential(self, env, P: np.ndarray | None = None, index: int | None = None) -> float:
        """``Phi(x, i) = shaping * (D + phi_i(x))`` at the points ``P`` (default: now)."""
        task = env.sim.task
        task.next_weight = self.next_weight
        P = env.sim.points() if P is None else P
        return task_kernels.lasso_phi(self.shaping, task.lasso_bound,
                                      task.lasso_potential(P, index))

    def agent_potentials(self, env, P: np.ndarray | None = None) -> np.ndarray:
        """Per robot ``j``: ``shaping * (D_j + phi_i^j(x))``, ``phi_i^j`` its part of the lasso
        potential (:meth:`Task.lasso_shortfalls`), ``D_j`` the bound of that part.
        """
        task = env.sim.task
        task.next_weight = self.next_weight
        P = env.sim.points() if P is None else P
        return self.shaping * (self._agent_bounds(task) + task.lasso_shortfalls(P))

    def _agent_bounds(self, task) -> np.ndarray:
        b = np.zeros(task.scenario.n)
        for i in range(len(task.objectives)):
            share = task._lasso_terms[i][3]
            b = np.maximum(b, task.diag * (task._lasso_weights(i) @ share if len(share) else 0))
        return b

    # -- the reward protocol --------------------------------------------------------------
    def reset(self, env) -> None:
        self._phi = self.potential(env)
        self._phi_agent = self.agent_potentials(env)

    def _shared(self, env, events) -> float:
        return (
            (self.bonus + self.completion(env)) * float(events.switched)
            - self.time_penalty
            - self.cost_weight * float(events.cost)
        )

    def __call__(self, env, events, P: np.ndarray) -> float:
        task = env.sim.task  # (inlined potential and completion: this runs every step)
        task.next_weight = self.next_weight  # (a no-op unless it changed)
        r, self._phi = task_kernels.lasso_reward(
            self.bonus, self.shaping, self.discount, self.cost_weight, self.time_penalty,
            task.lasso_bound, task.lasso_potential(P), self._phi, bool(events.switched),
            float(events.cost))
        return r

    def per_agent(self, env, events, P: np.ndarray) -> np.ndarray:
        """Robot ``j``: the shared terms in full (completion, time penalty, cost) plus the
        shaping of its own part of the potential, ``gamma_s Phi_j(s') - Phi_j(s)``.
        Each step's per-agent shaping is exactly potential-based as the team's is.
        """
        phi1 = self.agent_potentials(env, P)
        r = self._shared(env, events) + self.discount * phi1 - self._phi_agent
        self._phi_agent = phi1
        return r


class ProgressReward:
    """``reward="progress"``: ``bonus * [reached] + shaping * (phi_i(s') - phi_i(s))
    - cost_weight * cost``, with ``phi_i`` minus the summed distance (m) of the goal
    literals of the objective ``i`` in force *before* the step (``Task.potential``).
    The reward of ``agents.train.ProgressReward`` (before collisions counted in
    ``cost``), now computed by the env. Not potential-based: it pays progress
    undiscounted and never charges the next objective's distance; idling earns 0.
    """

    def __init__(self, bonus: float = 10.0, shaping: float = 10.0, cost_weight: float = 1.0):
        self.bonus, self.shaping, self.cost_weight = float(bonus), float(shaping), float(
            cost_weight)
        self._phi = 0.0

    @classmethod
    def from_env(cls, env) -> ProgressReward:
        return cls(env.bonus, env.shaping, env.cost_weight)

    def reset(self, env) -> None:
        self._phi = env.sim.task.potential(env.sim.points())

    def __call__(self, env, events, P: np.ndarray) -> float:
        task = env.sim.task
        phi1 = task.potential(P, events.previous_index)
        r = (self.bonus * float(events.switched) + self.shaping * (phi1 - self._phi)
             - self.cost_weight * float(events.cost))
        self._phi = task.potential(P)  # under the objective now in force
        return float(r)


def _geodesic(env):
    from cbf_envs.geodesic import GeodesicReward  # (needs scipy; imported when asked)

    return GeodesicReward.from_env(env)


register_reward("lasso", LassoReward.from_env)
register_reward("progress", ProgressReward.from_env)
register_reward("geodesic", _geodesic)
