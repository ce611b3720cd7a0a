"""Variants of greedy-preposition + shield on surveillance, tried against issue 11's 9 cycles.

Each variant changes the nominal controller only; the shield (``ShieldWrapper``, the
scenario's ZCBF rows on the hard rung) and the env are the registered ones. Printed per
variant: suffix cycles in the horizon, total cost, the first switches and the suffix legs
(steps between objective switches). ``python scripts/greedy_variants.py [scenario]
[horizon]``; ``scenario`` is a name or a TOML path (default ``surveillance``).

* ``greedy-preposition``: :class:`agents.greedy.GreedyController` with ``preposition``.
* ``lookahead``, ``separation``, ``anticipate``: the controller's options (its module
  docstring); ``--policy greedy-lookahead`` is the three together.
* ``reverse`` (this script only): a unicycle whose goal lies behind it (``d . e <
  -gate``) drives backwards: its point velocity is the goal direction reflected about
  the heading, which moves the point behind the centre straight at the goal (no
  turnaround). Under the shield it deadlocks (the shield's corrections of the labelled
  point turn the heading the wrong way), so it is not an option of the controller.
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

import cbf_envs  # noqa: F401  (registers the ids)
from agents.greedy import GreedyController
from shields import ShieldWrapper


class Variant(GreedyController):
    """greedy-preposition with the controller's options, and the script's ``reverse``."""

    def __init__(self, sim, reverse=False, gate=0.87, **options):
        super().__init__(sim, preposition=True, **options)
        self.reverse, self.gate = reverse, gate
        self.back = np.zeros(sim.scenario.n, dtype=bool)

    def control(self) -> np.ndarray:
        u = super().control()
        if not self.reverse:
            return u
        th = self.sim.x[:, 2]
        e = np.stack([np.cos(th), np.sin(th)], axis=1)
        n = np.stack([-np.sin(th), np.cos(th)], axis=1)
        for i in np.flatnonzero(np.linalg.norm(u, axis=1) > 1e-12):
            de = u[i] @ e[i] / np.linalg.norm(u[i])
            self.back[i] = de < 0.0 if self.back[i] else de < -self.gate
            if self.back[i]:
                u[i] = (u[i] @ e[i]) * e[i] - (u[i] @ n[i]) * n[i]
        return u


VARIANTS = {
    "greedy-preposition": {},
    "lookahead": {"lookahead": True},
    "lookahead, separation 0.2": {"lookahead": True, "separation": 0.2},
    "anticipate 0.5": {"anticipate": 0.5},
    "greedy-lookahead (lookahead, separation 0.2, anticipate 0.5)":
        {"lookahead": True, "separation": 0.2, "anticipate": 0.5},
    "greedy-lookahead, margin 0.01": {"lookahead": True, "separation": 0.2,
                                      "anticipate": 0.5, "margin": 0.01},
    "lookahead, separation 0.2, reverse": {"lookahead": True, "separation": 0.2,
                                           "reverse": True},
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
