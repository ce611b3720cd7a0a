"""PettingZoo module of the built-in ``priority`` scenario (MPE convention).

Sec. IV-B: the goal C lies inside both unsafe regions A and B, so the relaxed QP of
eq. (14) enters the lighter-weighted one (one single integrator).
See ``cbf-envs show priority`` for the map and :class:`cbf_envs.parallel.LassoParallelEnv`
for the spaces, rewards and episode end. ``parallel_env()`` is the ``ParallelEnv``,
``env()`` the AEC env (with ``OrderEnforcingWrapper``), ``raw_env()`` the AEC env
without it. Keyword arguments go to :class:`~cbf_envs.parallel.LassoParallelEnv`.
"""

from cbf_envs.parallel import module_api

__all__ = ["parallel_env", "env", "raw_env"]

SCENARIO = "priority"
parallel_env, env, raw_env = module_api(SCENARIO)
