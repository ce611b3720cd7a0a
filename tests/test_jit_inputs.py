"""Bad input on the kernel path: a clear error or the same safe outcome as the numpy
twins, never an out-of-bounds access (the compiled kernels do not check bounds)."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from cbf_envs.env import LassoEnv
from shields.barriers import Disc, PairDistance
from shields.dynamics import SingleIntegrator, Unicycle
from shields.fast import RowSet
from shields.shield import CBFQP, GoalSpec, SafetyTerm

DT = 0.033


def _qp(dyn=None):
    return CBFQP(dyn or SingleIntegrator(max_speed=0.2), DT, arena=(-1, 1, -1, 1))


def test_points_of_the_wrong_team_size_are_refused(kernels):
    q = _qp()
    x = np.zeros((3, 2))
    x[:, 0] = [0.0, 0.3, 0.6]
    terms = [SafetyTerm(Disc(0, [0.5, 0.5], 0.1).negated())]
    for bad in (np.zeros((4, 2)), np.zeros((500, 2)), np.zeros((3, 3))):
        with pytest.raises(ValueError, match=r"points must be the labelled points of x"):
            q.project(x, np.zeros((3, 2)), terms, points=bad)
    res = q.project(x, np.zeros((3, 2)), terms, points=x.tolist())  # a list is fine
    assert res.rung == "hard"


def test_actions_of_the_wrong_length_are_refused(kernels):
    env = LassoEnv("surveillance")
    env.reset(seed=0)
    for size in (5, 7, 20_000):
        with pytest.raises(ValueError, match=r"2 entries per robot, 6 for 3 robots"):
            env.velocity_from_action(np.full(size, 0.5))
    with pytest.raises(ValueError, match=r"2 entries per robot"):
        Unicycle().clip_saturate(np.zeros((3, 3)), np.zeros(8), 0.2)


def test_would_violate_refuses_a_flat_u(kernels):
    q = _qp()
    x = np.zeros((2, 2))
    x[1, 0] = 0.5
    x.flags.writeable = False
    terms = [SafetyTerm(PairDistance.all_pairs(2, 0.1))]
    q.project(x, np.zeros((2, 2)), terms)
    with pytest.raises(ValueError, match=r"u must have shape \(2, 2\)"):
        q.would_violate(x, np.zeros(4), terms)


@pytest.mark.parametrize("robot", [2, 5, 100_000])
def test_a_barrier_on_a_robot_outside_the_team_is_refused(robot, kernels):
    q = _qp()
    x = np.zeros((2, 2))
    x[1, 0] = 0.5
    terms = [SafetyTerm(Disc(robot, [0.5, 0.5], 0.1).negated())]
    with pytest.raises(ValueError, match=rf"refers to robot {robot}, but the team has 2"):
        q.project(x, np.zeros((2, 2)), terms)


def test_one_rowset_serves_teams_of_several_sizes(kernels):
    rows = RowSet([Disc(0, [0.1, 0.0], 0.3), PairDistance.all_pairs(1, 0.1)])
    for n in (1, 50, 3, 2000):
        P = np.zeros((n, 2))
        P[:, 0] = np.arange(n) * 0.01
        met, h = rows.values_metric(P, 1)
        np.testing.assert_allclose(h, rows.values(P), atol=1e-14)
        np.testing.assert_allclose(met, [0.3 - 0.1], atol=1e-12)


@pytest.mark.parametrize("with_rows", [False, True])
def test_a_non_finite_state_brakes(with_rows, kernels):
    """A NaN position (no row, or one, on that robot; walls on): the braking fallback,
    as the numpy twins give it, never ``u_nom`` passed through."""
    q = _qp()
    x = np.array([[np.nan, 0.0], [0.5, 0.0]])
    terms = [SafetyTerm(Disc(0, [0.5, 0.5], 0.1).negated())] if with_rows else []
    res = q.project(x, np.full((2, 2), 0.05), terms)
    assert res.rung == "fallback" and res.fallback
    np.testing.assert_array_equal(res.u, 0.0)


def test_a_non_finite_state_gives_non_finite_goal_rows(kernels):
    """The FCBF rows of a NaN point stay NaN (they are not read as 'at the centre')."""
    q = _qp()
    x = np.array([[np.nan, 0.0], [0.5, 0.0]])
    goal = GoalSpec([Disc(0, [0.5, 0.5], 0.1)], formulation="individual")
    prob = q._problem(x, [], goal)
    prob.fill(x, x)
    assert np.isnan(prob.h[0]) and np.isnan(prob.G[0, :2]).all()


def test_would_violate_with_an_infinite_u_warns_nothing(kernels):
    q = _qp(Unicycle(max_speed=0.2))
    x = np.array([[0.0, 0.0, 0.3], [0.5, 0.0, -1.0]])
    x.flags.writeable = False
    terms = [SafetyTerm(PairDistance.all_pairs(2, 0.1))]
    q.project(x, np.zeros((2, 2)), terms)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for bad in (np.inf, np.nan):
            u = np.zeros((2, 2))
            u[1, 0] = bad
            assert q.would_violate(x, u, terms, saturated=False)


def test_single_integrator_saturate_needs_no_state(kernels):
    u = np.array([[0.5, 0.0], [0.01, 0.0]])
    out = SingleIntegrator(max_speed=0.2).saturate(None, u)
    assert np.abs(out).max() <= 0.2 + 1e-12 and out[1, 0] == 0.01


def test_import_works_where_numba_cannot_cache():
    """No writable place for numba's disk cache: the kernels compile without it."""
    env = dict(os.environ, NUMBA_CACHE_LOCATOR_CLASSES="ZipCacheLocator")
    code = ("import numpy as np, shields.jit as J; "
            "from shields.dynamics import SingleIntegrator; "
            "u = SingleIntegrator().clip_saturate(np.zeros((1, 2)), np.ones(2), 0.2); "
            "print(J.ENABLED, u.round(6).tolist())")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] in ("True", "False")
    assert "0.130656" in out.stdout  # 0.2 cos(pi/8) / sqrt(2): the octagon's corner


def test_a_unicycle_step_with_inputs_for_another_team_is_refused(kernels):
    x = np.zeros((3, 3))
    with pytest.raises(ValueError):
        Unicycle().step(x, np.zeros((2, 2)), DT)
    with pytest.raises(ValueError):
        Unicycle().advance(x, np.zeros((2, 2)), DT)


def test_observation_of_points_for_another_team_is_refused(kernels):
    env = LassoEnv("surveillance")
    env.reset(seed=0)
    x = np.asarray(env.sim.x)
    with pytest.raises((ValueError, IndexError)):
        env.obs_builder.encode(x, np.zeros((2, 2)))
    with pytest.raises((ValueError, IndexError)):
        env.obs_builder.encode(x[:2], np.asarray(env.sim.points())[:2])
