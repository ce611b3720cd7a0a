"""PettingZoo module of the built-in ``corridor`` scenario (MPE convention).

Fig. 1 / eq. (9): r1 reaches A and r2 reaches B, then both the base C, staying
connected through a low-connectivity corridor (two single integrators).
See ``cbf-envs show corridor`` for the map and :class:`cbf_envs.parallel.LassoParallelEnv`
for the spaces, rewards and episode end. ``parallel_env()`` is the ``ParallelEnv``,
``env()`` the AEC env (with ``OrderEnforcingWrapper``), ``raw_env()`` the AEC env
without it. Keyword arguments go to :class:`~cbf_envs.parallel.LassoParallelEnv`.
"""

from __future__ import annotations

from cbf_envs import parallel as _parallel

__all__ = ["parallel_env", "env", "raw_env"]

SCENARIO = "corridor"


def parallel_env(**kwargs) -> _parallel.LassoParallelEnv:
    """The ``ParallelEnv`` of ``corridor``."""
    return _parallel.parallel_env(SCENARIO, **kwargs)


def env(**kwargs):
    """The AEC env of ``corridor`` (``parallel_to_aec``, with ``OrderEnforcingWrapper``)."""
    return _parallel.env(SCENARIO, **kwargs)


def raw_env(**kwargs):
    """The AEC env of ``corridor`` without ``OrderEnforcingWrapper``."""
    return _parallel.raw_env(SCENARIO, **kwargs)
