"""CBF rows of ``shields.cbf``: Proposition 2's time bound, Corollary 1, ZCBF invariance."""

import math

import numpy as np
import pytest

from shields.barriers import Connectivity, Disc, Ellipse
from shields.cbf import (
    class_k,
    composite_fcbf_rows,
    discrete_margin,
    fcbf_rows,
    goal_rows,
    zcbf_rows,
)
from shields.dynamics import SingleIntegrator, Unicycle
from shields.shield import CBFQP, SafetyTerm

# -- row algebra -------------------------------------------------------------------------


def test_zcbf_rows_encode_eq4():
    h = np.array([0.5, -0.2])
    Lg = np.array([[1.0, 2.0], [0.0, -1.0]])
    G, hq = zcbf_rows(h, Lg, alpha=2.0, Lf=np.array([0.1, 0.0]), margin=np.array([0.01, 0.0]))
    np.testing.assert_array_equal(G, -Lg)
    np.testing.assert_allclose(hq, [0.1 + 1.0 - 0.01, -0.4])
    _, hc = zcbf_rows(h, Lg, alpha=2.0, kind="cubic")
    np.testing.assert_allclose(hc, 2.0 * h**3)


def test_fcbf_rows_encode_eq6():
    h = np.array([-0.25, 0.04, 0.0])
    G, hq = fcbf_rows(h, np.eye(3), gamma=0.3, rho=0.5)
    np.testing.assert_array_equal(G, -np.eye(3))
    np.testing.assert_allclose(hq, [-0.3 * 0.5, 0.3 * 0.2, 0.0])
    _, h0 = fcbf_rows(h[:2], np.eye(2)[:, :2], gamma=0.3, rho=0.0)  # eq. (12)
    np.testing.assert_allclose(h0, [-0.3, 0.3])


def test_class_k_unknown_kind_raises():
    with pytest.raises(ValueError, match="unknown class-K function 'exp'"):
        class_k(np.zeros(1), 1.0, "exp")


@pytest.mark.parametrize(
    "gamma, rho, msg",
    [(0.0, 0.5, "gamma must be > 0"), (0.1, 1.0, r"rho must be in \[0, 1\)"),
     (0.1, -0.1, r"rho must be in \[0, 1\)")],
)
def test_fcbf_rows_bad_parameters_raise(gamma, rho, msg):
    with pytest.raises(ValueError, match=msg):
        fcbf_rows(np.array([-1.0]), np.ones((1, 2)), gamma, rho)
    with pytest.raises(ValueError, match=msg):
        composite_fcbf_rows(np.array([-1.0]), np.ones((1, 2)), gamma, rho)


def test_composite_fcbf_rows_bad_weights_raise():
    with pytest.raises(ValueError, match="weights alpha_i must all be > 0"):
        composite_fcbf_rows(np.array([-1.0, -1.0]), np.eye(2), 0.1, 0.5, weights=[1.0, 0.0])


def test_goal_rows_unknown_formulation_raises():
    with pytest.raises(ValueError, match="unknown formulation 'joint'"):
        goal_rows(np.array([-1.0]), np.ones((1, 2)), 0.1, 0.5, formulation="joint")


def test_composite_fcbf_rows_split_bounded_and_unbounded():
    h = np.array([-0.2, -0.1, -0.3])
    Lg = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    G, hq = composite_fcbf_rows(h, Lg, 0.2, 0.5, weights=[2.0, 1.0, 1.0],
                                bounded=[True, True, False])
    assert G.shape == (2, 2)
    np.testing.assert_allclose(G[0], -(2.0 * Lg[0] + Lg[1]))  # eq. (10)
    assert hq[0] == pytest.approx(-0.2)  # gamma sign(min h)
    np.testing.assert_allclose(G[1], -Lg[2])  # eq. (11): FCBF of the unbounded one
    assert hq[1] == pytest.approx(-0.2 * math.sqrt(0.3))


def test_discrete_margin_scales_with_curvature_robots_speed_dt():
    m = discrete_margin(np.array([2.0, 4.0, 0.0]), np.array([1, 2, 1]), 0.2, 0.033)
    np.testing.assert_allclose(m, [0.5 * 2 * 0.04 * 0.033, 0.5 * 4 * 2 * 0.04 * 0.033, 0.0])


# -- Proposition 2 (FCBF time bound) -----------------------------------------------------


def min_norm_fcbf(G, hq):
    """Analytic min ||u||^2 s.t. one row G u <= hq."""
    a, b = G[0], hq[0]
    return np.zeros_like(a) if b >= 0 else b * a / (a @ a)


@pytest.mark.parametrize("rho", [0.0, 0.25, 0.5, 0.75])
@pytest.mark.parametrize("use_metric", [False, True])
def test_fcbf_reaches_goal_by_proposition2_time(rho, use_metric):
    """Single integrator, no input limits: the min-norm FCBF controller reaches the disc
    at T = |h(x0)|^(1-rho) / (gamma (1-rho)) (tight, since h_dot = gamma |h|^rho)."""
    goal = Disc(0, [0.8, 0.3], 0.2)
    gamma, dt = 0.4, 1e-3
    P = np.array([[-0.6, -0.4]])
    fun = goal.metric if use_metric else goal.evaluate
    h0 = fun(P)[0][0]
    assert h0 < 0
    T = abs(h0) ** (1 - rho) / (gamma * (1 - rho))
    t = 0.0
    while fun(P)[0][0] < 0:
        h, J = fun(P)
        G, hq = fcbf_rows(h, J.reshape(1, 2), gamma, rho)
        u = min_norm_fcbf(G, hq)
        assert G @ u <= hq + 1e-12
        P = P + u.reshape(1, 2) * dt
        t += dt
        assert t < 2 * T, "goal not reached within twice the bound"
    assert t == pytest.approx(T, rel=0.02)
    # Forward invariance of Gamma after T: the controller brakes on the boundary.
    h, J = fun(P)
    assert np.all(min_norm_fcbf(*fcbf_rows(h, J.reshape(1, 2), gamma, rho)) == 0.0)


def test_fcbf_time_bound_holds_under_qp_with_larger_demand():
    """Any input in U_Gamma (not only the min-norm one) meets the bound: here the QP
    tracks a nominal input that also pushes sideways."""
    from shields.qp import QPSolver, solve_ladder

    goal = Disc(0, [0.5, 0.0], 0.1)
    gamma, rho, dt = 0.3, 0.5, 1e-3
    P = np.array([[-0.5, 0.2]])
    h0 = goal.metric(P)[0][0]
    T = abs(h0) ** (1 - rho) / (gamma * (1 - rho))
    solver = QPSolver("daqp")
    big = np.full(2, 100.0)
    t = 0.0
    while goal.metric(P)[0][0] < 0:
        h, J = goal.metric(P)
        G, hq = fcbf_rows(h, J.reshape(1, 2), gamma, rho)
        res = solve_ladder(solver, np.array([0.0, 0.3]), -big, big, G, hq,
                           np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        assert res.rung == "hard"
        P = P + res.u.reshape(1, 2) * dt
        t += dt
    assert t <= T * 1.02


# -- Corollary 1 ------------------------------------------------------------------------


def goal_setup():
    """Three goal literals on two robots (two on robot 0: an intersection of discs)."""
    return [
        Disc(0, [0.6, 0.4], 0.3),
        Ellipse(0, [0.7, 0.5], [0.4, 0.2], angle=0.5),
        Disc(1, [-0.5, -0.3], 0.25),
    ]


def sample_outside_union(rng, terms, n):
    out = []
    while len(out) < n:
        P = rng.uniform(-1.2, 1.2, size=(2, 2))
        if all(t.value(P)[0] < 0 for t in terms):
            out.append(P)
    return out


def stacked(terms, P):
    hs, Js = zip(*(t.metric(P) for t in terms), strict=True)
    return np.concatenate(hs), np.vstack([J.reshape(1, -1) for J in Js])


@pytest.mark.parametrize("weights", [[1.0, 1.0, 1.0], [0.5, 0.3, 0.2], [0.2, 0.2, 0.6],
                                     [3.0, 0.1, 0.4]])
def test_corollary1_individual_set_inside_composite_set(weights):
    """x outside the union of goals, sum alpha_i >= 1: U_individual (eq. (12)) is a
    subset of U_composite (eq. (10))."""
    terms = goal_setup()
    gamma = 0.15
    rng = np.random.default_rng(10)
    checked = 0
    for P in sample_outside_union(rng, terms, 40):
        h, Lg = stacked(terms, P)
        Gi, hi = fcbf_rows(h, Lg, gamma, rho=0.0)
        Gc, hc = composite_fcbf_rows(h, Lg, gamma, 0.5, weights=np.array(weights))
        U = rng.uniform(-1.0, 1.0, size=(4000, 4))
        inside = np.all(U @ Gi.T <= hi, axis=1)
        assert inside.any()
        assert np.all(U[inside] @ Gc.T <= hc + 1e-12)
        checked += inside.sum()
    assert checked > 1000


def test_corollary1_composite_set_strictly_larger():
    """Moving only one robot towards its goal satisfies the composite row, not eq. (12)."""
    terms = goal_setup()
    gamma = 0.15
    rng = np.random.default_rng(11)
    for P in sample_outside_union(rng, terms, 20):
        h, Lg = stacked(terms, P)
        u = np.zeros(4)
        u[2:] = 2.0 * gamma * Lg[2, 2:] / (Lg[2, 2:] @ Lg[2, 2:])  # robot 1 only
        Gi, hi = fcbf_rows(h, Lg, gamma, rho=0.0)
        Gc, hc = composite_fcbf_rows(h, Lg, gamma, 0.5)
        assert np.all(Gc @ u <= hc)
        assert not np.all(Gi @ u <= hi)


def test_corollary1_needs_weights_summing_to_one():
    """With sum alpha_i < 1 an input of the individual set can leave the composite set."""
    terms = goal_setup()
    gamma = 0.15
    P = sample_outside_union(np.random.default_rng(12), terms, 1)[0]
    h, Lg = stacked(terms, P)
    # Lg_i u = gamma for each i: exactly on every row of eq. (12).
    u = np.linalg.lstsq(Lg, np.full(3, gamma), rcond=None)[0]
    np.testing.assert_allclose(Lg @ u, gamma, atol=1e-12)
    Gi, hi = fcbf_rows(h, Lg, gamma, rho=0.0)
    assert np.all(Gi @ u <= hi + 1e-12)
    Gc, hc = composite_fcbf_rows(h, Lg, gamma, 0.5, weights=np.array([0.3, 0.3, 0.3]))
    assert np.any(Gc @ u > hc + 1e-6)


# -- ZCBF forward invariance under the QP ------------------------------------------------


OBSTACLE = np.array([0.1, -0.3])


def invariance_world(kind):
    dyn = SingleIntegrator(max_speed=0.2) if kind == "single_integrator" else Unicycle(
        max_speed=0.2, projection_distance=0.05)
    safety = [
        SafetyTerm(Disc(0, [0.0, 0.0], 0.9), 1.0),  # robot 0 stays inside (concave)
        SafetyTerm(Disc(1, OBSTACLE, 0.2).negated(), 1.0),  # robot 1 avoids an obstacle
        SafetyTerm(Connectivity(0, 1, delta1=0.2, delta2=0.09), 1.0),  # stay connected
    ]
    P0 = np.array([[-0.3, 0.1], [-0.3, -0.1]])
    x0 = dyn.state_from_point(P0, np.array([0.3, -1.0])) if kind == "unicycle" else P0
    return dyn, safety, x0


def run_invariance(kind, steps, discrete, seed, nominal="random"):
    dt = 0.033
    dyn, safety, x = invariance_world(kind)
    qp = CBFQP(dyn, dt, alpha=1.0, arena=[-1.6, 1.6, -1.0, 1.0], discrete=discrete)
    rng = np.random.default_rng(seed)
    hmin = {t.barrier.names[0]: np.inf for t in safety}
    rungs = set()
    u_nom = rng.normal(size=(2, 2))
    for k in range(steps):
        if nominal == "random" and k % 40 == 0:  # persistent pushes reach the boundaries
            u_nom = rng.normal(size=(2, 2)) * 0.3
            if k % 80 == 0:  # every other block, drive robot 1 at the obstacle
                d = OBSTACLE - dyn.point(x)[1]
                u_nom[1] += 0.3 * d / np.linalg.norm(d)
        elif nominal == "outward":  # slide along the stay-inside boundary, pushing out
            p = dyn.point(x)[0]
            r = p / np.linalg.norm(p)
            u_nom = np.array([0.3 * r + 0.3 * np.array([-r[1], r[0]]), [0.0, 0.0]])
        P = dyn.point(x)
        res = qp.project(x, u_nom, safety)
        rungs.add(res.rung)
        h_before = [t.barrier.value(P)[0] for t in safety]
        x = dyn.step(x, res.u, dt)
        P1 = dyn.point(x)
        for t, hb in zip(safety, h_before, strict=True):
            h1 = t.barrier.value(P1)[0]
            name = t.barrier.names[0]
            hmin[name] = min(hmin[name], h1)
            if discrete:  # the discrete-time ZCBF condition h' >= (1 - alpha dt) h
                assert h1 >= (1 - dt) * hb - 1e-12, (k, name, hb, h1)
    return hmin, rungs


@pytest.mark.parametrize("kind", ["single_integrator", "unicycle"])
@pytest.mark.parametrize("seed", [0, 1])
def test_cbfqp_keeps_zcbf_sets_forward_invariant(kind, seed):
    hmin, rungs = run_invariance(kind, 2500, discrete=True, seed=seed)
    assert rungs == {"hard"}
    for name, v in hmin.items():
        assert v >= 0.0, f"{name} dipped to {v}"
    # Every boundary was actually approached (the test exercises each constraint).
    assert max(hmin.values()) < 0.05, hmin


@pytest.mark.parametrize("kind", ["single_integrator", "unicycle"])
def test_cbfqp_without_discrete_margin_dips_below_zero_on_concave_set(kind):
    """With ``discrete=False`` the continuous-time row lets the concave stay-inside set
    dip below zero by O((v dt)^2 / (alpha dt)) -- the reason for the margin."""
    hmin, _ = run_invariance(kind, 600, discrete=False, seed=0, nominal="outward")
    for name in ("disc", "conn"):
        assert hmin[name] < -1e-4, hmin
        assert hmin[name] > -5e-3  # small: of the order v^2 dt / alpha = 1.3e-3 m^2
    hmin_d, rungs = run_invariance(kind, 600, discrete=True, seed=0, nominal="outward")
    assert rungs == {"hard"}
    assert min(hmin_d.values()) >= 0.0, hmin_d


@pytest.mark.parametrize("kind", ["linear", "cubic"])
def test_zcbf_rows_state_the_rows_the_shield_fills(kind, kernels):
    """shields.cbf.zcbf_rows is the statement of production's ZCBF rows: the compiled
    problem's filled rows (shields.jit.shield_fill_table; the RowSet's compact rows or its
    own, ``kernels``) equal it at random states, for both class-K functions."""
    from cbf_envs.scenario import load_scenario
    from cbf_envs.sim import Simulation
    from shields import CBFQP
    from shields.cbf import discrete_margin

    sc = load_scenario("surveillance_rect")
    sim = Simulation(sc, record=False)
    rng = np.random.default_rng(0)
    for _ in range(1):
        qp = CBFQP(sim.dynamics, sc.dt, sc.cbf.alpha, kind, arena=sc.arena)
        for i in range(len(sim.task.objectives)):
            terms = sim.task.safety_terms(i)
            for _ in range(10):
                x = sim.x + rng.normal(scale=0.05, size=sim.x.shape)
                P = sim.dynamics.point(x)
                prob = qp.compile(x, terms)
                prob.fill(x, P)
                k0 = prob.kg + prob.kl
                bars = [t.barrier for t in terms]  # (in their order, every shape)
                h = np.concatenate([b.value(P) for b in bars])
                Lg = np.concatenate([b.evaluate(P)[1].reshape(b.k, -1) for b in bars])
                curv = np.concatenate([b.curvature for b in bars])
                rpr = np.concatenate([b.robots_per_row for b in bars])
                margin = discrete_margin(curv, rpr, sim.dynamics.max_speed, sc.dt) + qp.tighten
                G, hq = zcbf_rows(h, Lg, sc.cbf.alpha, kind, margin=margin)
                np.testing.assert_allclose(prob.G[k0 : k0 + prob.ks], G, atol=1e-12)
                np.testing.assert_allclose(prob.h[k0 : k0 + prob.ks], hq, atol=1e-12)
