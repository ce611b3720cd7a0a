"""PettingZoo module of the built-in ``surveillance`` scenario (MPE convention).

The case study of Sec. VI, eq. (30): surveillance robot r3 visits A and B and
returns to base C, then attack robots r1 and r2 visit (A, B) and (C, C) forever, staying
connected and out of the danger zone O (three unicycles).
See ``cbf-envs show surveillance`` for the map and :class:`cbf_envs.parallel.LassoParallelEnv`
for the spaces, rewards and episode end. ``parallel_env()`` is the ``ParallelEnv``,
``env()`` the AEC env (with ``OrderEnforcingWrapper``), ``raw_env()`` the AEC env
without it. Keyword arguments go to :class:`~cbf_envs.parallel.LassoParallelEnv`.
"""

from cbf_envs.parallel import module_api

__all__ = ["parallel_env", "env", "raw_env"]

SCENARIO = "surveillance"
parallel_env, env, raw_env = module_api(SCENARIO)
