"""PettingZoo module of the built-in ``corridor`` scenario (MPE convention).

Fig. 1 / eq. (9): r1 reaches A and r2 reaches B, then both the base C, staying
connected through a low-connectivity corridor (two single integrators).
See ``cbf-envs show corridor`` for the map and :class:`cbf_envs.parallel.LassoParallelEnv`
for the spaces, rewards and episode end. ``parallel_env()`` is the ``ParallelEnv``,
``env()`` the AEC env (with ``OrderEnforcingWrapper``), ``raw_env()`` the AEC env
without it. Keyword arguments go to :class:`~cbf_envs.parallel.LassoParallelEnv`.
"""

from cbf_envs.parallel import module_api

__all__ = ["parallel_env", "env", "raw_env"]

SCENARIO = "corridor"
parallel_env, env, raw_env = module_api(SCENARIO)
