"""PettingZoo module of the built-in ``surveillance`` scenario (MPE convention).

The case study of Sec. VI, eq. (30): surveillance robot r3 visits A and B and
returns to base C, then attack robots r1 and r2 visit (A, B) and (C, C) forever, staying
connected and out of the danger zone O (three unicycles).
See ``cbf-envs show surveillance`` for the map and :class:`cbf_envs.parallel.LassoParallelEnv`
for the spaces, rewards and episode end. ``parallel_env()`` is the ``ParallelEnv``,
``env()`` the AEC env (with ``OrderEnforcingWrapper``), ``raw_env()`` the AEC env
without it. Keyword arguments go to :class:`~cbf_envs.parallel.LassoParallelEnv`.
"""

from __future__ import annotations

from cbf_envs import parallel as _parallel

__all__ = ["parallel_env", "env", "raw_env"]

SCENARIO = "surveillance"


def parallel_env(**kwargs) -> _parallel.LassoParallelEnv:
    """The ``ParallelEnv`` of ``surveillance``."""
    return _parallel.parallel_env(SCENARIO, **kwargs)


def env(**kwargs):
    """The AEC env of ``surveillance`` (``parallel_to_aec``, with ``OrderEnforcingWrapper``)."""
    return _parallel.env(SCENARIO, **kwargs)


def raw_env(**kwargs):
    """The AEC env of ``surveillance`` without ``OrderEnforcingWrapper``."""
    return _parallel.raw_env(SCENARIO, **kwargs)
