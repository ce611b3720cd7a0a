"""Variants of greedy-preposition + shield on surveillance, tried against issue 11's 9 cycles.

Each variant changes the nominal controller only; the shield (``ShieldWrapper``, the
scenario's ZCBF rows on the hard rung) and the env are the registered ones. Printed per
variant: suffix cycles in the horizon, total cost, the first switches and the suffix legs
(steps between objective switches). ``python scripts/greedy_variants.py [scenario]
[horizon]``; ``scenario`` is a name or a TOML path (default ``surveillance``).

* ``greedy-preposition``: :class:`agents.GreedyController` as shipped.
* ``look``: a robot heading for a disc aims at the point of the disc (``margin`` inside)
  that minimises the distance to it plus the distance on to its next goal disc, instead
  of the centre; a robot sharing its goal disc with one already aiming keeps ``sep`` m
  from that robot's aim point.
* ``anticipate``: every safety barrier of kind ``kinds`` whose distance-like metric is
  under ``rho`` m adds ``kappa (1 - metric / rho)`` times its unit gradient to the moving
  robots' directions (a potential field that closes up before the connectivity neck
  instead of letting the shield slow the robots there).
* ``reverse``: a unicycle whose goal lies behind it (``d . e < -gate``) drives backwards:
  its point velocity is the goal direction reflected about the heading, which moves the
  point behind the centre straight at the goal (no turnaround).
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

import cbf_envs  # noqa: F401  (registers the ids)
from agents.greedy import GreedyController
from shields import ShieldWrapper


class Variant(GreedyController):
    """greedy-preposition with the optional changes of the module docstring."""

    def __init__(self, sim, look=False, sep=0.0, kappa=0.0, rho=0.1,
                 kinds=("Connectivity",), reverse=False, gate=0.87):
        super().__init__(sim, preposition=True)
        self.look, self.sep, self.kappa, self.rho = look, sep, kappa, rho
        self.kinds, self.reverse, self.gate = kinds, reverse, gate
        self.back = np.zeros(sim.scenario.n, dtype=bool)

    def _goals(self, i: int) -> list[str]:
        """Region names robot ``i``'s positive goal literals name, current objective on."""
        task, name, out, k = self.sim.task, self.sim.scenario.robots[i], [], self.sim.task.index
        for _ in range(2 * len(task.objectives)):
            out += [lit.region for lit in task.objectives[k].gamma
                    if lit.positive and lit.robot == name]
            k = task.lasso.next_index(k)
        return out

    def _look(self, u: np.ndarray, P: np.ndarray) -> np.ndarray:
        reg, speed, aims = self.sim.scenario.regions, self.sim.scenario.max_speed, []
        th = np.linspace(0.0, 2 * np.pi, 360, endpoint=False)
        ring = np.stack([np.cos(th), np.sin(th)], axis=1)
        for i in np.flatnonzero(np.linalg.norm(u, axis=1) > 1e-12):
            goals = self._goals(i)
            if len(goals) < 2 or not all(hasattr(reg[g], "radius") for g in goals[:2]):
                continue
            (c, r), (cn, rn) = ((np.asarray(reg[g].center, float), reg[g].radius)
                                for g in goals[:2])
            Q = c + (r - self.margin - 0.003) * ring
            cost = np.linalg.norm(Q - P[i], axis=1) + np.maximum(
                np.linalg.norm(Q - cn, axis=1) - rn, 0.0)
            for q, g in aims:
                if g == goals[0]:
                    cost += 10.0 * (np.linalg.norm(Q - q, axis=1) < self.sep)
            q = Q[np.argmin(cost)]
            aims.append((q, goals[0]))
            u[i] = (q - P[i]) / max(np.linalg.norm(q - P[i]), 1e-12) * speed
        return u

    def _anticipate(self, u: np.ndarray, P: np.ndarray) -> np.ndarray:
        add = np.zeros_like(u)
        for term in self.sim.task.safety_terms():
            if self.kinds and type(term.barrier).__name__ not in self.kinds:
                continue
            m, J = term.barrier.metric(P)
            for k in np.flatnonzero(m < self.rho):
                add += (1.0 - m[k] / self.rho) * J[k]
        d = u / self.sim.scenario.max_speed + self.kappa * add
        nd = np.linalg.norm(d, axis=1, keepdims=True)
        moving = (np.linalg.norm(u, axis=1, keepdims=True) > 1e-12) & (nd > 1e-12)
        return np.where(moving, d / np.maximum(nd, 1e-12) * self.sim.scenario.max_speed, u)

    def _reverse(self, u: np.ndarray) -> np.ndarray:
        th = self.sim.x[:, 2]
        e = np.stack([np.cos(th), np.sin(th)], axis=1)
        n = np.stack([-np.sin(th), np.cos(th)], axis=1)
        for i in np.flatnonzero(np.linalg.norm(u, axis=1) > 1e-12):
            de = u[i] @ e[i] / np.linalg.norm(u[i])
            self.back[i] = de < 0.0 if self.back[i] else de < -self.gate
            if self.back[i]:
                u[i] = (u[i] @ e[i]) * e[i] - (u[i] @ n[i]) * n[i]
        return u

    def control(self) -> np.ndarray:
        u, P = super().control(), self.sim.points()
        if self.look:
            u = self._look(u, P)
        if self.kappa > 0:
            u = self._anticipate(u, P)
        if self.reverse:
            u = self._reverse(u)
        return u


VARIANTS = {
    "greedy-preposition": {},
    "look": {"look": True},
    "look, sep 0.2": {"look": True, "sep": 0.2},
    "anticipate conn (kappa 0.5, rho 0.1)": {"kappa": 0.5},
    "anticipate all (kappa 0.5, rho 0.1)": {"kappa": 0.5, "kinds": ()},
    "look, sep 0.2, anticipate conn": {"look": True, "sep": 0.2, "kappa": 0.5},
    "look, sep 0.2, reverse": {"look": True, "sep": 0.2, "reverse": True},
}


def roll(scenario: str, horizon: int, **options) -> tuple[int, float, list[int]]:
    """Cycles, total cost and objective-switch steps of one shielded episode."""
    env = ShieldWrapper(gym.make("cbf_envs/Lasso-v0", scenario=scenario,
                                 max_episode_steps=horizon))
    _, info = env.reset(seed=0)
    base = env.unwrapped
    ctl, stage, cost, switches = Variant(base.sim, **options), info["stage"], 0.0, []
    for t in range(1, horizon + 1):
        _, _, term, trunc, info = env.step(base.action_from_velocity(ctl.control()))
        cost += info["cost"]
        if info["stage"] != stage:
            switches.append(t)
            stage = info["stage"]
        if term or trunc:
            break
    return info["cycles"], cost, switches


def main(scenario: str = "surveillance", horizon: int = 6000) -> None:
    """Roll every variant of :data:`VARIANTS` and print one line each."""
    for name, options in VARIANTS.items():
        cycles, cost, sw = roll(scenario, horizon, **options)
        legs = np.diff(sw)[3:].tolist()
        print(f"{name}: {cycles} cycles, cost {cost:g}, switches {sw[:4]}, suffix legs "
              f"{legs[:8]}{' ...' if len(legs) > 8 else ''}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "surveillance",
         int(sys.argv[2]) if len(sys.argv) > 2 else 6000)
