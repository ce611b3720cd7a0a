"""Batched envs: ``gym.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")``.

:class:`LassoVectorEnv` is a :class:`gymnasium.vector.VectorEnv` of ``B`` copies of a
:class:`cbf_envs.env.LassoEnv` whose whole step -- input limits, dynamics (the
unicycle's exact step), arena wall, propositions, the task's cost / switching / stall
counter / potential, the default ``"lasso"`` reward and the observation -- runs for the
whole batch in one compiled call (:func:`cbf_envs.vector_kernels.step_batch`). It
follows ``B`` single envs made by ``gym.make(id)`` and seeded alike exactly (same
trajectories, rewards, terminations, truncations at ``max_episode_steps`` as
``TimeLimit`` would, infos; ``tests/test_vector.py``).

Gymnasium 1.x conventions: batched spaces (``single_observation_space``,
``observation_space`` by :func:`gymnasium.vector.utils.batch_space`, same for actions);
autoreset ``AutoresetMode.NEXT_STEP`` (``metadata["autoreset_mode"]``: the step after an
episode ends resets that env, ignores its action and returns its first observation
with reward 0 and no termination); ``reset(seed=int)`` seeds env ``i`` with
``seed + i``, ``reset(seed=[...])`` one seed each; ``options={"stage": k | "random"}``
as the single env, ``options={"reset_mask": mask}`` resets only the masked envs;
``info`` as Gymnasium's vector envs build it (one array per key, ``info["_key"]`` the
mask of the envs that have it); ``render()`` (``render_mode="rgb_array"``) draws env 0.
With ``local_map=L`` the observation's ``local`` block (its tail) is written after the
compiled step by the single env's sampler over the whole batch.

The compiled step needs the default reward, every proposition on the row table
(discs, ellipses, the collision rows, shapes with a point kernel such as the rounded
rectangle; connectivity's metric is computed in the kernel). Anything else -- another
reward, other shapes, ``RandomLasso-v0`` and ``TrapLasso-v0`` whose maps differ per env
-- runs the same class over a loop of single envs (``mode == "loop"``, a
:class:`gymnasium.vector.SyncVectorEnv` inside), with the same API. Under
``NUMBA_DISABLE_JIT=1`` (the debugging and coverage mode) the batched step runs its
kernels as Python, on one thread.

:func:`to_sb3` turns any of them into a ``stable_baselines3`` ``VecEnv``.

The pieces: :mod:`cbf_envs.vector_env` (the class), :mod:`cbf_envs.vector_tables`
(:func:`compile_tables`), :mod:`cbf_envs.vector_kernels` (the compiled step); this
module -- the entry points (:func:`make_vector`, :func:`looped`, :func:`to_sb3`).
Every name is importable from ``cbf_envs.vector``.
"""

from __future__ import annotations

import importlib
from functools import partial
from typing import Any

import gymnasium as gym
from gymnasium.vector import VectorEnv

from cbf_envs.vector_env import LassoVectorEnv
from cbf_envs.vector_tables import compile_tables

__all__ = ["LassoVectorEnv", "make_vector", "looped", "to_sb3", "compile_tables"]


def make_vector(num_envs: int = 1, scenario: Any = "surveillance", **kwargs) -> LassoVectorEnv:
    """Vector entry point of ``cbf_envs/<Name>-v0`` and ``cbf_envs/Lasso-v0``."""
    return LassoVectorEnv(num_envs, scenario=scenario, **kwargs)


def _load(entry: str):
    mod, _, attr = entry.partition(":")
    return getattr(importlib.import_module(mod), attr)


def _looped(entry: str, num_envs: int = 1, max_episode_steps: int | None = None,
            **kwargs) -> LassoVectorEnv:
    def env_fn():
        env = _load(entry)(**kwargs)
        return gym.wrappers.TimeLimit(env, max_episode_steps) if max_episode_steps else env

    return LassoVectorEnv(num_envs, env_fn=env_fn, max_episode_steps=max_episode_steps,
                          render_mode=kwargs.get("render_mode"))


def looped(entry: str):
    """A vector entry point that loops over single envs of ``entry`` (``"module:attr"``):
    for envs whose maps differ per env (``RandomLasso-v0``, ``TrapLasso-v0``).
    """
    return partial(_looped, entry)


def to_sb3(vec: VectorEnv, first_lengths=None):
    """``stable_baselines3`` ``VecEnv`` over a Gymnasium vector env (see
    :class:`cbf_envs.sb3_vec.SB3VecAdapter`; SB3 is imported here, lazily).
    """
    from cbf_envs.sb3_vec import SB3VecAdapter

    return SB3VecAdapter(vec, first_lengths)
