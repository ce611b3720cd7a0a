"""Reference policies with SB3's ``predict`` signature: random, zero, adversarial.

All act on a ``cbf_envs`` Gymnasium env and return normalised joint actions (2N,).

* :class:`RandomPolicy` -- uniform in the action box, from its own seeded generator.
* :class:`ZeroPolicy` -- all zeros (the robots stay put).
* :class:`AdversarialPolicy` -- a stress test for the shield: every robot drives at full
  speed straight at the nearest point of its nearest *unsafe* set (a region whose
  negated literal is in the current ``Sigma``, or another robot), and the robots of
  every connectivity proposition are pulled apart. Reads the env's state (it is an
  attacker, not a learner).
"""

from __future__ import annotations

import numpy as np

__all__ = ["RandomPolicy", "ZeroPolicy", "AdversarialPolicy", "make_policy"]


class RandomPolicy:
    """Uniform random actions."""

    def __init__(self, env, seed: int | None = None):
        self.space = env.action_space
        self.rng = np.random.default_rng(seed)

    def predict(self, observation=None, state=None, episode_start=None, deterministic=True):
        lo, hi = self.space.low, self.space.high
        return self.rng.uniform(lo, hi).astype(np.float32), state


class ZeroPolicy:
    """Zero actions."""

    def __init__(self, env, seed: int | None = None):
        self.space = env.action_space

    def predict(self, observation=None, state=None, episode_start=None, deterministic=True):
        return np.zeros(self.space.shape, dtype=np.float32), state


class AdversarialPolicy:
    """Drive every robot at its nearest unsafe set; pull connected robots apart."""

    def __init__(self, env, seed: int | None = None):
        self.env = env

    def predict(self, observation=None, state=None, episode_start=None, deterministic=True):
        base = self.env.unwrapped
        sc, task = base.scenario, base.sim.task
        P = base.sim.points()
        n = sc.n
        best = np.full(n, np.inf)
        direction = np.zeros((n, 2))
        for lit in task.objective.sigma:
            if lit.positive or lit.robot is None or lit.region not in sc.regions:
                continue
            i = sc.robot_index(lit.robot)
            c = np.asarray(sc.regions[lit.region].center)
            d = float(np.linalg.norm(c - P[i]))
            if d < best[i]:
                best[i], direction[i] = d, c - P[i]
        if sc.collision_distance > 0:
            for i in range(n):
                for j in range(n):
                    d = float(np.linalg.norm(P[j] - P[i]))
                    if i != j and d < best[i]:
                        best[i], direction[i] = d, P[j] - P[i]
        for t in sc.named.values():
            if t.get("kind") == "connectivity":
                i, j = (sc.robot_index(r) for r in t["robots"])
                away = P[j] - P[i]
                direction[i], direction[j] = -away, away
        norm = np.linalg.norm(direction, axis=1, keepdims=True)
        u = np.where(norm > 1e-9, direction / np.maximum(norm, 1e-9), 0.0)
        return u.reshape(-1).astype(np.float32), state


def make_policy(name: str, env, seed: int | None = None):
    """``"baseline"`` (Algorithm 2), ``"greedy"`` (``"greedy-preposition"``: idle robots
    head for their next goal; ``"greedy-lookahead"``: also entry points towards the next
    goal, spread aims, closing up before connectivity rows; :data:`agents.greedy.GREEDY_POLICIES`),
    ``"planner"`` (the TrapLasso reference), ``"geodesic"``
    (:class:`cbf_envs.geodesic.GeodesicPolicy`), ``"random"``, ``"zero"``, ``"adversarial"``.
    """
    if name == "baseline":
        from agents.lasso_qp import LassoQPPolicy

        return LassoQPPolicy(env)
    from agents.greedy import GREEDY_POLICIES, GreedyPolicy

    if name in GREEDY_POLICIES:
        return GreedyPolicy(env, seed, **GREEDY_POLICIES[name])
    if name == "planner":  # the TrapLasso reference: A* paths, waypoint nominal
        from cbf_envs.planner import PlannerPolicy

        return PlannerPolicy(env)
    if name == "geodesic":  # map-aware: full speed down each robot's geodesic field
        from cbf_envs.geodesic import GeodesicPolicy

        return GeodesicPolicy(env)
    table = {"random": RandomPolicy, "zero": ZeroPolicy, "adversarial": AdversarialPolicy}
    if name not in table:
        raise ValueError(
            f"unknown policy {name!r}: use baseline, greedy, greedy-preposition, "
            "greedy-lookahead, planner, "
            "geodesic, random, "
            "zero, adversarial or a MODEL.zip"
        )
    return table[name](env, seed)
