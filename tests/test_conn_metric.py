"""The connectivity metric has one compiled implementation (issue 13 point 1).

``shields.rowkernels.connectivity_metric`` is what the single env's world evaluation
(``RowSet.values_metric``) and the batched env's (``vector_kernels.world_eval``, an
inline compile of the same Python source) call; it equals the readable definition,
``Connectivity.metric_value``, on random points.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import cbf_envs  # noqa: F401
from cbf_envs import vector_kernels
from shields import fast, rowkernels
from shields.pairbarriers import Connectivity

coord = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(pts=st.lists(coord, min_size=6, max_size=6), d1=st.floats(-1.0, 1.0),
       d2=st.floats(1e-4, 0.5))
def test_kernel_equals_metric_value(pts, d1, d2):
    P = np.array(pts, dtype=float).reshape(3, 2)
    for i, j in ((0, 1), (2, 0)):
        c = Connectivity(i, j, d1, d2)
        met = np.full(4, np.nan)
        rowkernels.connectivity_metric(np.array([[2.0, i, j, d1, d2]]), P, met)
        assert np.isnan(met[[0, 1, 3]]).all()  # only its own row is written
        np.testing.assert_allclose(met[2], c.metric_value(P)[0], rtol=0, atol=1e-12)


def test_batched_world_eval_compiles_the_same_source():
    f = vector_kernels._connectivity_metric
    assert getattr(f, "py_func", f) is getattr(rowkernels.connectivity_metric, "py_func",
                                               rowkernels.connectivity_metric)
    we = vector_kernels.world_eval
    src = getattr(we, "py_func", we).__code__.co_names
    assert "_connectivity_metric" in src and "hypot" not in src


def test_single_env_world_goes_through_the_kernel(monkeypatch):
    calls = []
    real = rowkernels.connectivity_metric

    def spy(conn, P, met):
        calls.append(conn.copy())
        return real(conn, P, met)

    monkeypatch.setattr(fast._rk, "connectivity_metric", spy)
    env = gym.make("cbf_envs/Surveillance-v0")
    env.reset(seed=0)
    task = env.unwrapped.sim.task
    calls.clear()
    P = env.unwrapped.sim.points() + 0.01  # a fresh point set: not served from a cache
    met = task.world(P)[0]
    assert len(calls) == 1 and calls[0].shape == (1, 5)  # surveillance: one conn row
    row = int(calls[0][0, 0])
    conn = next(b for b in task._world_h.barriers if type(b) is Connectivity)
    np.testing.assert_allclose(met[row], conn.metric_value(P)[0], rtol=0, atol=1e-12)
    env.close()
