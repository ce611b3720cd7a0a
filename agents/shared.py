"""Parameter sharing: one policy for every robot, over the PettingZoo ParallelEnv.

``mode="shared"`` of :func:`agents.train.train`: ``cbf_envs.parallel_env`` (optionally
through ``shields.ParallelShieldWrapper``, which still projects the *joint* action with
one QP), turned into an SB3 vector env with SuperSuit's ``pettingzoo_env_to_vec_env_v1``
and ``concat_vec_envs_v1``: each robot is one slot of the vector env, acts on its own
observation and receives the team reward (or, with the env's ``agent_rewards="own"``,
its own part of the shaping).

A model trained this way acts on one robot's view. :class:`SharedPolicy` runs it on the
joint Gymnasium env (``cbf-envs evaluate``/``run --policy model.zip``): each robot's
view of the env's current state (:meth:`cbf_envs.env.LassoEnv.agent_observations`,
exactly the PettingZoo env's), one batched ``predict``, the actions concatenated in robot
order. The model carries its mode (``model.cbf_mode``, :func:`mark_mode`; older runs:
the ``mode`` of their ``config.json``).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from shields.wrappers import ParallelWrapper

__all__ = ["make_shared_vec", "SharedPolicy", "TerminalInfo", "mark_mode", "mode_of"]


def make_shared_vec(scenario, shield, n_envs, vec, seed, max_episode_steps, env_kwargs,
                     include_reach, correction_penalty, reward):
    """SuperSuit parameter-sharing vector env; returns (venv, agents_per_env)."""
    import cbf_envs

    factory = getattr(cbf_envs, "parallel_env", None)
    if factory is None:
        raise NotImplementedError(
            "mode='shared' needs the PettingZoo env cbf_envs.parallel_env, which this "
            "installation does not provide; use mode='joint'"
        )
    try:
        import supersuit as ss
    except ImportError as e:  # pragma: no cover - supersuit is in the train extra
        raise NotImplementedError("mode='shared' needs SuperSuit: pip install supersuit") from e
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.train_envs import env_reward_kwargs

    kw = env_reward_kwargs(dict(env_kwargs or {}), reward)
    if max_episode_steps is not None:
        kw["max_cycles"] = int(max_episode_steps)
    from agents.train import resolve_scenario

    _, skw = resolve_scenario(scenario)
    penv = factory(scenario=skw.get("scenario", scenario), **kw)
    if shield:
        from shields.wrappers import ParallelShieldWrapper

        penv = ParallelShieldWrapper(penv, include_reach=include_reach,
                                     correction_penalty=correction_penalty)
    n_agents = len(penv.possible_agents)
    venv = ss.pettingzoo_env_to_vec_env_v1(TerminalInfo(penv))
    venv = ss.concat_vec_envs_v1(
        venv, n_envs, num_cpus=n_envs if vec == "subproc" else 0,
        base_class="stable_baselines3",
    )
    with warnings.catch_warnings():  # SuperSuit's wrapper lacks render_mode; SB3 warns
        warnings.filterwarnings("ignore", message="The `render_mode` attribute")
        return VecMonitor(_seeded_supersuit(venv, int(seed))), n_agents


class TerminalInfo(ParallelWrapper):
    """Keep the last step's info of an episode where SuperSuit would lose it.

    SuperSuit's vector env resets a finished env inside ``step`` and merges the reset's
    infos over the step's (``{**step_info, **reset_info}``), so at a ``done`` slot SB3
    sees the new episode's ``cost``, ``stage``, ``prefix_done``, ``cycles``. This
    ParallelEnv wrapper copies every agent's info of the step that ends the episode into
    ``info["terminal_info"]`` (a key the reset has not), as SuperSuit does with
    ``terminal_observation``; :class:`agents.callbacks.SafetyCallback` reads it.
    """

    def step(self, actions):
        obs, rew, terms, truncs, infos = self.env.step(actions)
        if all(terms.get(a, False) or truncs.get(a, False) for a in infos):
            for info in infos.values():
                info["terminal_info"] = dict(info)
        return obs, rew, terms, truncs, infos


def _seeded_supersuit(venv, seed: int):
    """SuperSuit's SB3 wrapper forwards ``seed()`` to a ``ConcatVecEnv`` that has none;
    keep the seed and pass it to the next reset of the concatenated env (copy ``k`` gets
    ``seed + k``).
    """
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class SeededVecEnv(VecEnvWrapper):
        def __init__(self, inner):
            super().__init__(inner)
            self._pending: int | None = seed

        def seed(self, seed=None):
            self._pending = seed
            return [None] * self.num_envs

        def reset(self):
            if self._pending is None:
                return self.venv.reset()
            obs, self.venv.reset_infos = self.venv.venv.reset(seed=self._pending)
            self._pending = None
            return obs

        def step_wait(self):
            return self.venv.step_wait()

    return SeededVecEnv(venv)


def mark_mode(model, mode: str) -> None:
    """Store the training mode (``"joint"`` or ``"shared"``) on ``model`` (saved with it)."""
    if mode not in ("joint", "shared"):
        raise ValueError(f"mode must be 'joint' or 'shared', got {mode!r}")
    model.cbf_mode = mode


def mode_of(model, path: str | Path | None = None) -> str:
    """How ``model`` was trained: the mode saved in the model, else the ``mode`` of the
    run's ``config.json`` (beside ``path`` or one level up, for checkpoints), else
    ``"joint"``.
    """
    mode = getattr(model, "cbf_mode", None)
    if mode is None:
        from agents.run_files import run_config_value

        mode = run_config_value(path, "mode")
    return mode if mode in ("joint", "shared") else "joint"


class SharedPolicy:
    """A parameter-sharing model acting on the joint env ``env`` (module docstring).

    ``predict(obs)`` ignores the joint ``obs`` except as the state's joint encoding: the
    robots' views are computed from ``env.unwrapped``'s current state, so ``predict``
    must be called on the observation of that state (as ``evaluate`` and ``run`` do).
    """

    def __init__(self, model, env):
        base = env.unwrapped
        if not hasattr(base, "agent_observations"):
            raise ValueError(
                f"a shared-mode model acts on a cbf_envs LassoEnv (agent_observations); "
                f"{type(base).__name__} has none"
            )
        views = base.agent_observations()
        want = model.observation_space.shape
        if views.shape[1:] != tuple(want):
            raise ValueError(
                f"shared-mode model expects one robot's observation of shape {want}, this "
                f"env's robots see {views.shape[1:]} (trained on another scenario?)"
            )
        self.model, self.env = model, env
        self.observation_space, self.action_space = env.observation_space, env.action_space

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = False):
        base = self.env.unwrapped
        full = np.asarray(obs, dtype=np.float32).reshape(-1)
        views = base.agent_observations(full if full.shape == base.observation_space.shape
                                        else None)
        acts, _ = self.model.predict(views, deterministic=deterministic)
        return np.asarray(acts, dtype=np.float32).reshape(self.action_space.shape), state
