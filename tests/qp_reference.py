"""Shared references of the shield tests: DAQP as the reference minimiser, a warm and a
cold batched shield (not a test module)."""

from ctypes import c_int

import numpy as np


def daqp_minimiser(G, h, r):
    """``(x, flag)``: DAQP's ``argmin ||u - r||^2`` s.t. ``G u <= h`` (flag 1: optimal).

    Each row is scaled to unit norm first (the same feasible set): DAQP's primal
    tolerance is absolute, so a row of norm 4e-4 violated by 4e-7 (1 mm along its normal)
    would pass as satisfied and DAQP return the unconstrained ``r`` (hypothesis found
    one: seed 5480 of the dual-QP review test).
    """
    import daqp

    m = G.shape[1]
    G, h = np.asarray(G, float), np.asarray(h, float)
    n = np.linalg.norm(G, axis=1)
    s = np.where(n > 0, 1.0 / np.where(n > 0, n, 1.0), 1.0)
    x, _, flag, _ = daqp.solve(2.0 * np.eye(m), -2.0 * r, np.ascontiguousarray(G * s[:, None]),
                               h * s, -1e30 * np.ones(len(h)), np.zeros(len(h), dtype=c_int))
    return x, flag


def warm_and_cold(B, scenario, max_episode_steps, seed):
    """Two batched shields on ``B`` envs of ``scenario``, reset with ``seed``: the first
    warm-starts its dual QP from the last active set, the second solves cold."""
    from cbf_envs.vector import LassoVectorEnv
    from shields import VectorShieldWrapper

    envs = [VectorShieldWrapper(LassoVectorEnv(B, scenario, max_episode_steps=max_episode_steps))
            for _ in range(2)]
    envs[1]._tables = envs[1]._tables._replace(warm=False)
    for v in envs:
        v.reset(seed=seed)
    return envs
