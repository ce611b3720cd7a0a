"""SB3 callbacks: the cost signal and the shield's interventions as TensorBoard scalars.

:class:`SafetyCallback` reads ``info`` of every environment step (the ``cbf_envs``
contract: ``cost``, ``stage``, ``cycles``, ``prefix_done`` and, under a shield,
``shield``) and logs, at the end of every rollout that has seen at least ``log_every``
environment steps since the last log:

==============================  ===========================================================
scalar                          meaning
==============================  ===========================================================
``safety/cost``                 mean ``info["cost"]`` per environment step in the window
``safety/cost_total``           cumulative cost over all of training so far
``shield/intervention_rate``    fraction of steps whose action the shield changed
``shield/mean_correction``      mean ``||u - u_nom||`` (m/s) per step
``shield/fallback_rate``        fraction of steps on the braking rung (not certified)
``shield/relaxed_rate``         fraction of steps with a relaxed safety row (slack > 0)
``task/stage``                  mean current objective index over the window's steps
``task/cycles``                 mean suffix cycles at the end of the window's episodes
``task/prefix_done_rate``       fraction of the window's episodes that finished the prefix
==============================  ===========================================================

The running totals stay on the callback (``total_cost``, ``interventions``, ...) so a
test can assert that shielded training never left the safe set, and :meth:`summary`
returns them with the logged history (written to ``metrics.json`` by
:func:`agents.train.train`).

With parameter sharing (``agents_per_env > 1``) the vector env has one slot per agent;
every agent of an environment carries the same joint ``info``, so only the first slot
of each environment is counted. At a ``done`` slot the info of the step that ended the
episode is read from ``info["terminal_info"]`` when present (SuperSuit merges the next
episode's reset info over it; :class:`agents.shared.TerminalInfo` keeps it).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["CriticWarmup", "SafetyCallback"]


class _Window:
    """Sums over the steps and episodes since the last log."""

    def __init__(self) -> None:
        self.steps = 0
        self.cost = 0.0
        self.interventions = 0
        self.correction = 0.0
        self.fallbacks = 0
        self.relaxed = 0
        self.stage = 0.0
        self.episodes = 0
        self.prefix_done = 0
        self.cycles = 0
        self.ep_cost = 0.0


class SafetyCallback(BaseCallback):
    """Log cost, shield and task scalars; keep running totals (module docstring).

    Parameters
    ----------
    log_every : int
        Least number of environment steps (summed over environments) between logs.
    agents_per_env : int
        Slots of the vector env per environment (1 for the joint env).
    verbose : int
    """

    def __init__(self, log_every: int = 2048, agents_per_env: int = 1, verbose: int = 0):
        super().__init__(verbose)
        if log_every < 1 or agents_per_env < 1:
            raise ValueError(
                f"log_every and agents_per_env must be >= 1, got {log_every}, {agents_per_env}"
            )
        self.log_every = int(log_every)
        self.agents_per_env = int(agents_per_env)
        self.total_cost = 0.0
        self.total_steps = 0
        self.interventions = 0
        self.correction_sum = 0.0
        self.fallbacks = 0
        self.relaxed = 0
        self.pre_filter_cost = 0
        self.collisions = 0
        self.episodes = 0
        self.prefix_done_episodes = 0
        self.cycles_sum = 0
        self.episode_log: list[dict[str, Any]] = []
        self.history: list[dict[str, float]] = []
        self._win = _Window()
        self._ep_cost: np.ndarray | None = None
        self._t0 = time.perf_counter()

    # -- SB3 hooks ----------------------------------------------------------------------
    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()

    def _on_step(self) -> bool:
        infos = self.locals.get("infos", [])
        dones = self.locals.get("dones", np.zeros(len(infos), dtype=bool))
        k = self.agents_per_env
        if self._ep_cost is None:
            self._ep_cost = np.zeros(len(infos) // k + 1)
        w = self._win
        for e, i in enumerate(range(0, len(infos), k)):
            info = infos[i]
            if bool(dones[i]) and "terminal_info" in info:  # (SuperSuit: agents.shared)
                info = info["terminal_info"]
            cost = float(info.get("cost", 0.0))
            w.steps += 1
            w.cost += cost
            self.total_steps += 1
            self.total_cost += cost
            self._ep_cost[e] += cost
            w.stage += float(info.get("stage", 0))
            self.collisions += int(bool(info.get("collision", False)))
            sh = info.get("shield")
            if sh is not None:
                inter = int(bool(sh.get("intervened", False)))
                fb = int(bool(sh.get("fallback", False)))
                rel = int(float(sh.get("slack", 0.0)) > 0)
                corr = float(sh.get("correction_norm", 0.0))
                w.interventions += inter
                w.fallbacks += fb
                w.relaxed += rel
                w.correction += corr
                self.interventions += inter
                self.fallbacks += fb
                self.relaxed += rel
                self.correction_sum += corr
                self.pre_filter_cost += int(bool(sh.get("pre_filter_cost", False)))
            if bool(dones[i]):
                pd = bool(info.get("prefix_done", False))
                cyc = int(info.get("cycles", 0))
                w.episodes += 1
                w.prefix_done += int(pd)
                w.cycles += cyc
                self.episodes += 1
                self.prefix_done_episodes += int(pd)
                self.cycles_sum += cyc
                ep = info.get("episode", {})
                self.episode_log.append({
                    "timesteps": int(self.num_timesteps),
                    "prefix_done": pd,
                    "cycles": cyc,
                    "stage": int(info.get("stage", 0)),
                    "cost": float(self._ep_cost[e]),
                    "return": float(ep.get("r", np.nan)),
                    "length": int(ep.get("l", 0)),
                })
                self._ep_cost[e] = 0.0
        return True

    def _on_rollout_end(self) -> None:
        if self._win.steps >= self.log_every:
            self._flush()

    def _on_training_end(self) -> None:
        if self._win.steps:
            self._flush()

    # -- logging ------------------------------------------------------------------------
    def _flush(self) -> None:
        w = self._win
        n = max(w.steps, 1)
        row: dict[str, float] = {
            "timesteps": float(self.num_timesteps),
            "wall_seconds": time.perf_counter() - self._t0,
            "safety/cost": w.cost / n,
            "safety/cost_total": self.total_cost,
            "shield/intervention_rate": w.interventions / n,
            "shield/mean_correction": w.correction / n,
            "shield/fallback_rate": w.fallbacks / n,
            "shield/relaxed_rate": w.relaxed / n,
            "task/stage": w.stage / n,
        }
        if w.episodes:
            row["task/cycles"] = w.cycles / w.episodes
            row["task/prefix_done_rate"] = w.prefix_done / w.episodes
        for key, value in row.items():
            if key not in ("timesteps", "wall_seconds"):
                self.logger.record(key, value)
        self.history.append(row)
        self._win = _Window()

    def summary(self) -> dict[str, Any]:
        """Totals over all of training, JSON-able (what ``metrics.json`` holds)."""
        n = max(self.total_steps, 1)
        return {
            "total_cost": self.total_cost,
            "steps": self.total_steps,
            "interventions": self.interventions,
            "intervention_rate": self.interventions / n,
            "mean_correction": self.correction_sum / n,
            "fallbacks": self.fallbacks,
            "relaxed": self.relaxed,
            "pre_filter_cost_steps": self.pre_filter_cost,
            "collision_steps": self.collisions,
            "episodes": self.episodes,
            "prefix_done_episodes": self.prefix_done_episodes,
            "mean_cycles": self.cycles_sum / max(self.episodes, 1),
            "history": self.history,
            "episode_log": self.episode_log,
        }


class CriticWarmup(BaseCallback):
    """Train only the value function for the first ``steps`` timesteps (PPO / A2C-style
    policies with ``mlp_extractor.value_net``), then everything.

    Fine-tuning a pretrained actor (``train(init=...)``, e.g. a cloned policy) with a
    fresh or mismatched critic lets the first updates follow noisy advantages away from
    it. While warming, every parameter outside the critic (``mlp_extractor.value_net``,
    ``value_net``) has ``requires_grad`` off, so Adam leaves it exactly as it was; the
    switch happens before the first update after ``steps``.
    """

    def __init__(self, steps: int):
        super().__init__()
        if int(steps) < 1:
            raise ValueError(f"critic warm-up needs steps >= 1, got {steps!r}")
        self.steps = int(steps)
        self._frozen: list = []

    def _critic(self) -> set[int]:
        pol = self.model.policy
        keep = list(pol.mlp_extractor.value_net.parameters()) + list(
            pol.value_net.parameters())
        return {id(p) for p in keep}

    def _on_training_start(self) -> None:
        if self.model.num_timesteps >= self.steps:
            return
        critic = self._critic()
        self._frozen = [p for p in self.model.policy.parameters()
                        if id(p) not in critic and p.requires_grad]
        for p in self._frozen:
            p.requires_grad_(False)

    def _on_rollout_end(self) -> None:  # (called just before the update of this rollout)
        if not self._frozen:
            return
        if self.model.num_timesteps > self.steps:
            for p in self._frozen:
                p.requires_grad_(True)
            self._frozen = []

    def _on_training_end(self) -> None:
        for p in self._frozen:  # (a run shorter than the warm-up: leave it trainable)
            p.requires_grad_(True)
        self._frozen = []

    def _on_step(self) -> bool:
        return True
