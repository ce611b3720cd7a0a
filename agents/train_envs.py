"""The environments of SB3 training: a scenario name resolved to its Gymnasium id, one
(shielded, residual) env (:func:`make_env`), and the joint mode's vector env
(:func:`_make_joint_vec`: staggered, monitored, dummy / subprocess / batched).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import gymnasium as gym


# -- environments ------------------------------------------------------------------------
def resolve_scenario(scenario: str) -> tuple[str, dict[str, Any]]:
    """Gymnasium id and kwargs for ``scenario``: a built-in name, a TOML path or
    ``"random"`` (``cbf_envs/RandomLasso-v0``). Raises ``ValueError`` otherwise.
    """
    import cbf_envs  # noqa: F401  (registers the ids)
    from cbf_envs.registration import env_id
    from cbf_envs.scenario import builtin_scenarios

    s = str(scenario)
    if s == "random":
        return "cbf_envs/RandomLasso-v0", {}
    if s == "trap":  # issue 12: maps where local controllers deadlock
        return "cbf_envs/TrapLasso-v0", {}
    if s in builtin_scenarios():
        return env_id(s), {}
    p = Path(s)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise ValueError(f"scenario file {s!r} does not exist")
        return "cbf_envs/Lasso-v0", {"scenario": str(p.resolve())}
    raise ValueError(
        f"unknown scenario {s!r}: use a built-in name ({', '.join(builtin_scenarios())}), "
        "a TOML path, 'random' or 'trap'"
    )


TRAIN_REWARDS = ("env", "progress", "geodesic")
"""Training rewards: ``"env"`` is the env's own default (``"lasso"``); the others are the
env's registered rewards of that name (:mod:`cbf_envs.rewards`)."""


def env_reward_kwargs(kw: dict[str, Any], reward: str) -> dict[str, Any]:
    """``kw`` with the env's ``reward=`` for the training reward ``reward``."""
    if reward not in TRAIN_REWARDS:
        raise ValueError(f"reward must be one of {list(TRAIN_REWARDS)}, got {reward!r}")
    if reward != "env":  # the env computes it (cbf_envs.rewards)
        kw.setdefault("reward", reward)
    return kw


def make_env(
    scenario: str,
    shield: bool = True,
    max_episode_steps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    include_reach: bool = False,
    correction_penalty: float = 0.0,
    render_mode: str | None = None,
    reward: str = "env",
    residual: str | None = None,
) -> gym.Env:
    """One Gymnasium env for ``scenario`` (see :func:`resolve_scenario`), shielded if asked.

    ``max_episode_steps`` overrides the registry's time limit (for a TOML path it can
    only shorten the scenario's ``max_steps``); ``env_kwargs`` go to the env (e.g.
    ``bonus``, ``shaping``, ``discount``, ``cost_weight``, ``check`` for RandomLasso);
    ``reward`` is ``"env"`` (the env's own reward, ``cbf_envs.rewards``), ``"progress"``
    (the env's ``reward="progress"``, :class:`cbf_envs.rewards.ProgressReward`) or
    ``"geodesic"`` (:class:`cbf_envs.geodesic.GeodesicReward`);
    ``residual`` names a nominal controller (:data:`agents.residual.NOMINALS`) whose
    action is added to the agent's before the shield (:class:`agents.residual.ResidualAction`).
    """
    env_id, kw = resolve_scenario(scenario)
    kw = env_reward_kwargs({**kw, **(env_kwargs or {})}, reward)
    if render_mode is not None:
        kw["render_mode"] = render_mode
    if max_episode_steps is not None:
        env = gym.make(env_id, max_episode_steps=int(max_episode_steps), **kw)
    else:
        env = gym.make(env_id, **kw)
    if shield:
        from shields.wrappers import ShieldWrapper

        env = ShieldWrapper(env, include_reach=include_reach,
                            correction_penalty=correction_penalty)
    if residual is not None:
        from agents.residual import ResidualAction

        env = ResidualAction(env, residual)
    return env



def _curriculum_env(first_length=None, seed=None, **kwargs) -> gym.Env:
    """:func:`make_env` with :class:`agents.curriculum.StaggeredStart`, monitored."""
    from stable_baselines3.common.monitor import Monitor

    from agents.curriculum import StaggeredStart

    env = make_env(**kwargs)
    if first_length is not None:
        env = StaggeredStart(env, first_length)
    if seed is not None:
        env.action_space.seed(seed)
    return Monitor(env)


def _make_joint_vec(scenario, shield, n_envs, vec, seed, max_episode_steps, env_kwargs,
                    include_reach, correction_penalty, reward, residual=None, stagger=False):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from agents.curriculum import stagger_lengths

    if vec == "batched":  # one compiled step for all envs (agents/batched.py)
        from agents.batched import make_batched_vec

        return make_batched_vec(scenario, shield, n_envs, seed, max_episode_steps, env_kwargs,
                                include_reach, correction_penalty, reward, residual, stagger)

    first: list[int | None] = [None] * n_envs
    if stagger and n_envs > 1:
        env_id, kw = resolve_scenario(scenario)
        T = max_episode_steps or gym.spec(env_id).max_episode_steps
        if T is None:  # Lasso-v0 (a TOML path): the scenario's own max_steps
            from cbf_envs.scenario import load_scenario

            T = load_scenario(kw["scenario"]).max_steps
        first = list(stagger_lengths(int(T), n_envs))
    fns = [
        functools.partial(
            _curriculum_env, first_length=first[k], seed=seed + k, scenario=scenario, shield=shield,
            max_episode_steps=max_episode_steps, env_kwargs=env_kwargs,
            include_reach=include_reach, correction_penalty=correction_penalty, reward=reward,
            residual=residual,
        )
        for k in range(n_envs)
    ]
    cls = SubprocVecEnv if vec == "subproc" else DummyVecEnv
    venv = cls(fns)
    venv.seed(seed)  # env k: reset(seed=seed + k) on the first reset
    return venv, 1
