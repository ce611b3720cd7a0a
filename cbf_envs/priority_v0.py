"""PettingZoo module of the built-in ``priority`` scenario (MPE convention).

Sec. IV-B: the goal C lies inside both unsafe regions A and B, so the relaxed QP of
eq. (14) enters the lighter-weighted one (one single integrator).
See ``cbf-envs show priority`` for the map and :class:`cbf_envs.parallel.LassoParallelEnv`
for the spaces, rewards and episode end. ``parallel_env()`` is the ``ParallelEnv``,
``env()`` the AEC env (with ``OrderEnforcingWrapper``), ``raw_env()`` the AEC env
without it. Keyword arguments go to :class:`~cbf_envs.parallel.LassoParallelEnv`.
"""

from __future__ import annotations

from cbf_envs import parallel as _parallel

__all__ = ["parallel_env", "env", "raw_env"]

SCENARIO = "priority"


def parallel_env(**kwargs) -> _parallel.LassoParallelEnv:
    """The ``ParallelEnv`` of ``priority``."""
    return _parallel.parallel_env(SCENARIO, **kwargs)


def env(**kwargs):
    """The AEC env of ``priority`` (``parallel_to_aec``, with ``OrderEnforcingWrapper``)."""
    return _parallel.env(SCENARIO, **kwargs)


def raw_env(**kwargs):
    """The AEC env of ``priority`` without ``OrderEnforcingWrapper``."""
    return _parallel.raw_env(SCENARIO, **kwargs)
