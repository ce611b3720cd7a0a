"""The environments of RLlib training: the shielded PettingZoo env of one env runner
(:func:`make_parallel_env`), RLlib's env creator (:func:`make_env`), and each robot's
observation rebuilt from the Gymnasium env's joint one (:func:`agent_observations`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

INSTALL_HINT = "pip install -e '.[rllib]'"
ENV_NAME = "cbf_envs_parallel"


def require_ray():
    """Import and return ``ray``; ``ImportError`` naming the ``rllib`` extra if missing."""
    try:
        import ray
        import ray.rllib  # noqa: F401
    except ImportError as e:
        raise ImportError(f"the RLlib engine needs Ray RLlib: {INSTALL_HINT} ({e})") from e
    return ray


# -- environments ------------------------------------------------------------------------
def make_parallel_env(
    scenario: str,
    shield: bool = True,
    max_cycles: int | None = None,
    reward: str = "progress",
    include_reach: bool = False,
    correction_penalty: float = 0.0,
    env_kwargs: dict[str, Any] | None = None,
):
    """The PettingZoo env of one env runner: shielded, with the training reward."""
    import cbf_envs
    from agents.train import resolve_scenario
    from agents.train_envs import env_reward_kwargs

    kw = env_reward_kwargs(dict(env_kwargs or {}), reward)
    env_id, skw = resolve_scenario(scenario)
    if env_id in ("cbf_envs/RandomLasso-v0", "cbf_envs/TrapLasso-v0"):
        raise ValueError(
            "the RLlib engine trains on one scenario (a built-in name or a TOML path); "
            f"{scenario!r} ({env_id.split('/')[1]}) draws a map per reset, which its env "
            "runners do not seed yet: use --engine sb3 (--mode shared trains on its "
            "PettingZoo env there)"
        )
    if max_cycles is not None:
        kw["max_cycles"] = int(max_cycles)
    penv = cbf_envs.parallel_env(scenario=skw.get("scenario", scenario), **kw)
    if shield:
        from shields.wrappers import ParallelShieldWrapper

        penv = ParallelShieldWrapper(penv, include_reach=include_reach,
                                     correction_penalty=correction_penalty)
    return penv


def make_env(config: dict[str, Any]):
    """RLlib env creator: ``ParallelPettingZooEnv`` of :func:`make_parallel_env` (config =
    its keyword arguments; RLlib's ``EnvContext`` extras are ignored).
    """
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    keys = ("scenario", "shield", "max_cycles", "reward", "include_reach",
            "correction_penalty", "env_kwargs")
    return ParallelPettingZooEnv(make_parallel_env(**{k: config[k] for k in keys if k in config}))


def agent_observations(lasso_env, joint_obs: np.ndarray) -> dict[str, np.ndarray]:
    """Each robot's PettingZoo observation, from a ``LassoEnv`` and its joint observation
    (what ``LassoParallelEnv`` gives its agents in the same state).
    """
    b, sim = lasso_env.obs_builder, lasso_env.sim
    lo, hi = b.agent_bounds()
    P = sim.points()
    full = np.asarray(joint_obs)
    return {
        a: np.clip(b.encode_agent(i, sim.x, P, full), lo, hi).astype(np.float32)
        for i, a in enumerate(lasso_env.scenario.robots)
    }

