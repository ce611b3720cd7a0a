"""A batched PettingZoo-style parallel API: ``B`` copies of the parallel env stepped
together, every value a batch (the convention of batched multi-agent simulators such as
VMAS: a dict per agent of arrays with the env axis first).

:class:`LassoParallelVectorEnv` wraps a :class:`cbf_envs.vector.LassoVectorEnv` (or a
vector wrapper round one, e.g. ``shields.VectorShieldWrapper`` for the batched shield)
and speaks in agents: ``reset`` returns ``({agent: (B, D) obs}, {agent: info})``,
``step({agent: (B, 2) action})`` returns the observations, ``{agent: (B,)}`` rewards,
terminations and truncations, and the infos. Each agent's observation is exactly
:class:`cbf_envs.parallel.LassoParallelEnv`'s (the same
:meth:`~cbf_envs.observation.ObservationBuilder.agent_views`, clipped to the same
bounds), its reward the team reward (``agent_rewards="team"``), and an env's episode ends
for all its agents at once, as in the parallel env. The vector env's conventions hold:
``reset(seed=s)`` seeds env ``b`` with ``s + b``, and an env whose episode ended is reset
by the next ``step`` (``AutoresetMode.NEXT_STEP``: its actions are ignored, it returns
the first observation with reward 0). ``agents`` is always every agent. The info of a
step is the vector env's (arrays with ``_key`` masks), the same dict for every agent.

``parallel_vector_env(scenario, num_envs)`` builds one on the batched env;
``tests/test_parallel_vector.py`` checks it against ``B`` parallel envs seeded alike,
with and without the shields.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

__all__ = ["LassoParallelVectorEnv", "parallel_vector_env"]


class LassoParallelVectorEnv:
    """``B`` parallel envs of one map, batched (see the module docstring).

    Parameters
    ----------
    vec : gymnasium.vector.VectorEnv
        A :class:`cbf_envs.vector.LassoVectorEnv`, or a vector wrapper round one (its
        ``unwrapped``).
    """

    metadata = {"render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, vec):
        from cbf_envs.vector_env import LassoVectorEnv

        base = vec.unwrapped
        if not isinstance(base, LassoVectorEnv):
            raise TypeError(f"LassoParallelVectorEnv needs a LassoVectorEnv (or a vector "
                            f"wrapper round one), got {type(base).__name__}")
        self.vec, self._base = vec, base
        self.num_envs = base.num_envs
        single = base.template if base.template is not None else base.envs[0].unwrapped
        self._single = single
        sc = single.scenario
        self.possible_agents: list[str] = list(sc.robots)
        self.agents: list[str] = list(self.possible_agents)
        name = "".join(c if c.isalnum() else "_" for c in sc.name.lower()) or "lasso"
        self.metadata = {**type(self).metadata, "name": f"{name}_v0"}
        self._lo, self._hi = single._agent_bounds()
        self.observation_spaces = {a: spaces.Box(self._lo, self._hi, dtype=np.float32)
                                   for a in self.possible_agents}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
                              for a in self.possible_agents}
        self.state_space = single.observation_space
        self._full = None

    def observation_space(self, agent: str) -> spaces.Box:
        """One env's observation space of ``agent`` (the same object on every call)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        """One env's action space of ``agent`` (the same object on every call)."""
        return self.action_spaces[agent]

    def reset(self, seed: int | list | None = None, options: dict[str, Any] | None = None):
        full, info = self.vec.reset(seed=seed, options=options)
        return self._views(full), {a: info for a in self.possible_agents}

    def step(self, actions: dict[str, Any]):
        full, rew, term, trunc, info = self.vec.step(self.joint_action(actions))
        agents = self.possible_agents
        return (self._views(full), {a: rew.copy() for a in agents},
                {a: term.copy() for a in agents}, {a: trunc.copy() for a in agents},
                {a: info for a in agents})

    def joint_action(self, actions: dict[str, Any]) -> np.ndarray:
        """The vector env's joint action ``(B, 2N)`` float32 from ``{agent: (B, 2)}``."""
        if not isinstance(actions, dict):
            raise TypeError(f"step() takes a dict {{agent: (B, 2) action}}, got "
                            f"{type(actions).__name__}")
        unknown = sorted(set(actions) - set(self.possible_agents))
        missing = [a for a in self.possible_agents if a not in actions]
        if unknown or missing:
            raise ValueError(f"step() needs an action for every agent {self.possible_agents}"
                             f"; missing {missing}, unknown {unknown}")
        B = self.num_envs
        out = np.empty((B, 2 * len(self.possible_agents)), dtype=np.float32)
        for i, a in enumerate(self.possible_agents):
            v = np.asarray(actions[a], dtype=np.float32)
            if v.shape not in ((B, 2), (2 * B,)):
                raise ValueError(f"the action of {a!r} must have shape ({B}, 2) (one per "
                                 f"env), got {v.shape}")
            out[:, 2 * i: 2 * i + 2] = v.reshape(B, 2)
        return out

    def _views(self, full: np.ndarray) -> dict[str, np.ndarray]:
        self._full = full
        if self._base.mode == "loop":  # (maps may differ per env: each its own builder)
            v = np.stack([e.unwrapped.agent_observations(full[b])
                          for b, e in enumerate(self._base.envs)])
        else:
            v = np.clip(self._single.obs_builder.agent_views(full, self._base.points),
                        self._lo, self._hi)
        v = np.ascontiguousarray(np.moveaxis(v, -2, 0))  # (N, B, D): one block per agent
        return {a: v[i] for i, a in enumerate(self.possible_agents)}

    def state(self) -> np.ndarray:
        """The joint observations ``(B, D)`` of the last reset or step (``state_space``
        per env), for centralised critics.
        """
        if self._full is None:
            raise RuntimeError("state() before reset(); call reset() first")
        return self._full.copy()

    def render(self):
        """The vector env's frame (env 0, ``render_mode="rgb_array"``)."""
        return self.vec.render()

    def close(self) -> None:
        self.vec.close()


def parallel_vector_env(scenario="surveillance", num_envs: int = 1,
                        max_cycles: int | None = None, **kwargs) -> LassoParallelVectorEnv:
    """:class:`LassoParallelVectorEnv` on ``LassoVectorEnv(num_envs, scenario, ...)``
    (``max_cycles``: the episode length, as the parallel env's; the other keywords as
    ``LassoEnv``'s). Shielded: ``LassoParallelVectorEnv(shields.VectorShieldWrapper(
    LassoVectorEnv(num_envs, scenario)))``.
    """
    from cbf_envs.vector_env import LassoVectorEnv

    if kwargs.get("agent_rewards", "team") != "team":
        raise ValueError("the batched parallel env gives every agent the team reward "
                         "(agent_rewards='team'); for agent_rewards='own' use "
                         "cbf_envs.parallel_env")
    kwargs.pop("agent_rewards", None)
    return LassoParallelVectorEnv(LassoVectorEnv(num_envs, scenario,
                                                 max_episode_steps=max_cycles, **kwargs))
