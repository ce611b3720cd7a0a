"""``cbf-envs train --vec batched``: the SB3 vec env of :mod:`cbf_envs.vector`.

``gym.make_vec(id, num_envs, vectorization_mode="vector_entry_point")`` (every env of
the batch stepped by one compiled call), shielded by :class:`shields.VectorShieldWrapper`
and adapted to SB3 by :func:`cbf_envs.vector.to_sb3` (which also writes the
``info["episode"]`` statistics that ``Monitor`` writes for ``DummyVecEnv``).
Supports the joint mode with the env's own reward and ``stagger`` (the first episodes
cut as ``agents.curriculum.StaggeredStart`` does, in the adapter); the options that wrap single envs
(a reward other than the env's default, ``residual``, ``include_reach``) are refused with a
ValueError naming them (use ``--vec dummy`` for those).
"""

from __future__ import annotations

import gymnasium as gym

__all__ = ["make_batched_vec", "auto_vec", "compiled_vector"]


def compiled_vector(scenario) -> bool:
    """Whether ``scenario``'s id has the compiled batched env (not a loop over single envs,
    as ``RandomLasso-v0`` and ``TrapLasso-v0``, whose maps differ per env).
    """
    from agents.train import resolve_scenario
    from cbf_envs.vector import _looped

    entry = gym.spec(resolve_scenario(scenario)[0]).vector_entry_point
    return getattr(entry, "func", None) is not _looped


def auto_vec(mode: str, reward, residual, include_reach: bool, log=None,
             scenario=None) -> str:
    """``vec="auto"`` (the default of ``cbf-envs train``): ``"batched"`` where it supports
    the options (faster than ``DummyVecEnv`` at 16 envs: ``docs/notes/vecspeed.md``) and
    the scenario has the compiled batch, otherwise ``"dummy"``, with the reason logged.
    """
    looped = scenario is not None and not compiled_vector(scenario)
    bad = [name for name, on in (("mode='shared'", mode != "joint"),
                                 (f"reward={reward!r}", reward != "env"),
                                 ("residual", residual is not None),
                                 ("include_reach", include_reach),
                                 ("a map per env (loop mode)", looped)) if on]
    if not bad:
        return "batched"
    if log is None:
        import logging

        log = logging.getLogger("agents.train").info
    log(f"vec='auto': DummyVecEnv ({', '.join(bad)} is not batched)")
    return "dummy"


def make_batched_vec(scenario, shield, n_envs, seed, max_episode_steps, env_kwargs,
                     include_reach, correction_penalty, reward, residual=None, stagger=False):
    """``(SB3 VecEnv, 1)`` as ``agents.train._make_joint_vec`` returns."""
    from agents.train import resolve_scenario
    from cbf_envs.vector import to_sb3

    bad = [name for name, on in ((f"reward={reward!r}", reward != "env"),
                                 ("residual", residual is not None),
                                 ("include_reach", include_reach)) if on]
    if bad:
        raise ValueError(f"vec='batched' does not support {', '.join(bad)}: use vec='dummy'")
    env_id, kw = resolve_scenario(scenario)
    kw = {**kw, **(env_kwargs or {})}
    if max_episode_steps is not None:
        kw["max_episode_steps"] = int(max_episode_steps)
    vec = gym.make_vec(env_id, num_envs=int(n_envs), vectorization_mode="vector_entry_point",
                       **kw)
    if shield:
        from shields import VectorShieldWrapper

        vec = VectorShieldWrapper(vec, correction_penalty=correction_penalty)
    first = None
    if stagger and n_envs > 1:
        from agents.curriculum import stagger_lengths

        T = vec.unwrapped.max_episode_steps or max_episode_steps
        if T is None:
            raise ValueError("stagger needs a time limit: give max_episode_steps")
        first = list(stagger_lengths(int(T), int(n_envs)))
    venv = to_sb3(vec, first)
    venv.seed(seed)  # env k: reset(seed=seed + k) on the first reset
    return venv, 1
