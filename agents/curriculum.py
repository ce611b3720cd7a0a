"""Training episodes that reach the suffix: staggered resets, stage draws, the horizon's gamma.

Three things stop an agent from ever learning the suffix of a lasso (issue 11): episodes
cut before the first suffix cycle, vector envs that all reset on the same step (every
PPO batch then sees one stage of the task), and a discount whose horizon is shorter
than one objective. This module holds the pieces :func:`agents.train.train` uses
against them:

* :class:`StaggeredStart` truncates the *first* episode of vector env ``k`` of ``K``
  after ``T (K - k) / K`` steps (``T`` the training episode length), so afterwards the
  envs' episodes are offset by ``T / K`` steps from each other and a rollout batch
  covers ``K`` different parts of the lasso. The cut is a truncation
  (``truncated=True``), which SB3 bootstraps like a time limit.
* ``random_stage=True`` of :func:`agents.train.train` (``--random-stage``) passes the
  env's ``start_stage="random"``: every training episode starts where Algorithm 2's
  reference rollout was when a uniformly drawn objective became current
  (:mod:`cbf_envs.stages`), drawn from each env's own seeded ``np_random``, so the
  vector envs also start in different objectives.
* :func:`horizon_gamma` is ``gamma = 1 - 1 / L`` with ``L`` the mean number of steps per
  objective of a reference rollout (greedy + shield): the discount's effective horizon
  ``1 / (1 - gamma)`` is then one objective, so the bonus for reaching the current goal
  is discounted by ``gamma^L ~ e^-1`` instead of ``0.99^L``. On surveillance
  greedy + shield switches objective every 338 steps on average (17 switches in 6000
  steps with the Robotarium limits; 293 before them): ``horizon_gamma("surveillance")``
  = 0.9970, so ``DEFAULT_GAMMA = 0.997`` (SAC's default; ``--gamma auto``); 0.99
  (horizon 100 steps) discounts one objective's bonus by 0.99^338 = 0.03. PPO's default
  is 0.99 all the same: with its other defaults it learned the prefix from scratch in 4
  of 5 seeds (docs/results.md, "Standard PPO settings"; the shaping's potential counts
  completed objectives, so the discounted learner is pulled along the lasso anyway).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

__all__ = ["DEFAULT_GAMMA", "StaggeredStart", "horizon_gamma", "stagger_lengths"]

#: ``1 - 1/338``, rounded: one surveillance objective of greedy + shield (338 steps).
DEFAULT_GAMMA = 0.997


def stagger_lengths(episode_steps: int, n_envs: int) -> list[int]:
    """First-episode lengths ``T (K - k) / K`` of envs ``k = 0 .. K-1`` (env 0: the full
    ``T``); equal offsets ``T / K`` between consecutive envs afterwards.
    """
    if episode_steps < 1 or n_envs < 1:
        raise ValueError(
            f"episode_steps and n_envs must be >= 1, got {episode_steps}, {n_envs}"
        )
    return [max(1, round(episode_steps * (n_envs - k) / n_envs)) for k in range(n_envs)]


class StaggeredStart(gym.Wrapper):
    """Truncate the first episode after ``first_length`` steps (module docstring).

    ``info["staggered"]`` is True on the step that cut it.
    """

    def __init__(self, env: gym.Env, first_length: int):
        super().__init__(env)
        if int(first_length) < 1:
            raise ValueError(f"first_length must be >= 1, got {first_length}")
        self.first_length = int(first_length)
        self._left: int | None = self.first_length
        self._episodes = 0

    def reset(self, **kwargs):
        self._episodes += 1
        if self._episodes > 1:
            self._left = None
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        if self._left is not None:
            self._left -= 1
            if self._left <= 0 and not (term or trunc):
                trunc = True
                info = dict(info)
                info["staggered"] = True
            if term or trunc:
                self._left = None
        return obs, r, term, trunc, info


def horizon_gamma(scenario: str, steps: int | None = None, shield: bool = True) -> dict:
    """``gamma = 1 - 1 / L`` from one greedy rollout of ``scenario`` (module docstring).

    Returns ``{"gamma", "steps_per_objective", "switches", "steps"}``; raises
    ``ValueError`` when the rollout reaches no objective (no horizon to measure).
    """
    from agents.greedy import GreedyPolicy
    from agents.train import make_env

    env = make_env(scenario, shield=shield, max_episode_steps=steps)
    pol = GreedyPolicy(env)
    env.reset(seed=0)
    n = switches = last = 0
    gaps = []
    done = False
    while not done:
        _, _, term, trunc, info = env.step(pol.predict(None)[0])
        n += 1
        done = term or trunc
        if info["reached"]:
            switches += 1
            gaps.append(n - last)
            last = n
    env.close()
    if not gaps:
        raise ValueError(
            f"the greedy rollout of {scenario!r} reached no objective in {n} steps: "
            "give gamma explicitly"
        )
    L = float(np.mean(gaps))
    return {"gamma": 1.0 - 1.0 / L, "steps_per_objective": L, "switches": switches, "steps": n}
