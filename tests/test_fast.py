"""The fast shield path (``shields.fast`` rows, skip / closed form / DAQP) against a
reference solver on random instances, degenerate and infeasible ones included."""

import numpy as np
import pytest

from shields.barriers import (
    Barrier,
    Connectivity,
    Disc,
    Ellipse,
    Halfplane,
    PairDistance,
)
from shields.dynamics import SingleIntegrator, Unicycle
from shields.fast import RowSet
from shields.qp import QPSolver, residual
from shields.shield import CBFQP, GoalSpec, SafetyTerm

qpsolvers = pytest.importorskip("qpsolvers")
REF = "quadprog" if "quadprog" in qpsolvers.available_solvers else "cvxopt"


def reference_solve(qp, x, u_nom, safety, goal=None):
    """The same QP, from the separate arrays, by a reference solver (tight tolerances)."""
    lb, ub, Gh, hh, Gs, hs, _w, _n = qp._build(x, safety, goal)
    G, h = np.vstack([Gh, Gs]), np.concatenate([hh, hs])
    u_ref = np.zeros(len(lb)) if u_nom is None else np.asarray(u_nom, float).reshape(-1)
    s = QPSolver(f"qpsolvers:{REF}", tol=1e-7)
    return s.solve(2 * np.eye(len(lb)), -2 * u_ref, G, h, lb, ub), (G, h, lb, ub)


def random_world(rng, n, kind):
    dyn = SingleIntegrator(max_speed=0.2) if kind == "si" else Unicycle(max_speed=0.2)
    P = rng.uniform(-0.9, 0.9, size=(n, 2))
    x = P if kind == "si" else dyn.state_from_point(P, rng.uniform(-np.pi, np.pi, n))
    P = dyn.point(x)
    terms = []
    for _ in range(rng.integers(1, 5)):
        i = int(rng.integers(n))
        c = P[i] + rng.normal(scale=0.3, size=2)
        b = Disc(i, c, 0.1 + rng.uniform(0, 0.2)) if rng.random() < 0.5 else Ellipse(
            i, c, rng.uniform(0.1, 0.3, 2), rng.uniform(0, 3))
        if b.value(P)[0] < 0:  # keep the obstacle's complement: safe now
            b = b.negated()
        terms.append(SafetyTerm(b, rng.uniform(0.5, 10)))
    if n >= 2:
        terms.append(SafetyTerm(Connectivity(0, 1, 0.3, 4.0)))
        d = np.min(np.linalg.norm(P[:, None] - P[None], axis=2) + 9 * np.eye(n))
        terms.append(SafetyTerm(PairDistance.all_pairs(n, 0.5 * d), 1e4))
    return dyn, x, terms


@pytest.mark.parametrize("kind", ["si", "uni"])
@pytest.mark.parametrize("n", [1, 3, 8, 10])  # 10 > SMALL_TEAM: vectorised paths
def test_fast_path_matches_reference_solver_on_random_instances(kind, n, kernels):
    rng = np.random.default_rng(n + (0 if kind == "si" else 100))
    paths = set()
    for _ in range(40):
        dyn, x, terms = random_world(rng, n, kind)
        qp = CBFQP(dyn, 0.033, arena=[-1.0, 1.0, -1.0, 1.0])
        u_nom = rng.normal(scale=0.15, size=(n, 2))
        res = qp.project(x, u_nom, terms)
        u_ref, (G, h, lb, ub) = reference_solve(qp, x, u_nom, terms)
        if res.rung != "hard":
            assert u_ref is None  # the fast path only leaves the hard rung when it must
            continue
        paths.add(res.qp.extra["path"])
        assert residual(G, h, lb, ub, res.u.reshape(-1)) <= 1e-8
        assert u_ref is not None
        np.testing.assert_allclose(res.u.reshape(-1), u_ref, atol=1e-6)
    assert "solver" in paths or "closed_form" in paths


@pytest.mark.parametrize("mode", ["jit", "python"])
def test_rowset_matches_barrier_evaluate_and_metric(mode):
    """The one row path (the row kernels, compiled or run as Python) agrees with each
    barrier's own evaluate / metric."""
    import shields.jit

    if mode == "jit" and not shields.jit.ENABLED:
        pytest.skip("compiled kernels are off")
    on = mode == "jit"
    rng = np.random.default_rng(3)
    P = rng.uniform(-1, 1, size=(4, 2))
    bars: list[Barrier] = [
        Disc(0, [0.1, 0.2], 0.3), Ellipse(1, [0.0, -0.1], [0.4, 0.2], 0.7),
        Disc(2, [0.5, 0.5], 0.2).negated(), Ellipse(3, [0.2, 0.0], [0.3, 0.1], 2.0).negated(),
        Connectivity(0, 2, 0.3, 0.05), Connectivity(1, 3, -0.2, 0.1).negated(),
        PairDistance.all_pairs(4, 0.2), Halfplane(1, [1.0, 2.0], 0.3),
    ]
    rows = RowSet(bars, kernels=on)
    m = 8
    G = np.zeros((rows.k + 2, m))
    buf = np.zeros(G.size + 1)
    Gv = buf[: G.size].reshape(G.shape)
    h = rows.fill(RowSet.padded(P), Gv, buf, 2, -1.0)
    hs = np.concatenate([b.evaluate(P)[0] for b in bars])
    Js = np.vstack([b.evaluate(P)[1].reshape(b.k, m) for b in bars])
    np.testing.assert_allclose(h, hs, atol=1e-14)
    np.testing.assert_allclose(rows.values(P), hs, atol=1e-14)
    np.testing.assert_allclose(Gv[2:], -Js, atol=1e-14)
    assert np.all(Gv[:2] == 0)
    goal = [Disc(0, [0.1, 0.2], 0.3), Ellipse(1, [0.0, -0.1], [0.4, 0.2], 0.7),
            Disc(2, [0.5, 0.5], 0.2).negated(), Connectivity(0, 2, 0.3, 0.05)]
    mrows = RowSet(goal, metric=True, kernels=on)
    Jb = np.zeros(len(goal) * m + 1)
    Jm = Jb[:-1].reshape(len(goal), m)
    v = mrows.fill(RowSet.padded(P), Jm, Jb, 0, 1.0)
    np.testing.assert_allclose(v, [b.metric(P)[0][0] for b in goal], atol=1e-12)
    np.testing.assert_allclose(
        Jm, np.vstack([b.metric(P)[1].reshape(1, m) for b in goal]), atol=1e-12)
    np.testing.assert_allclose(mrows.values(P), v, atol=1e-12)
    assert rows.jit == on


def test_feasible_u_nom_is_returned_without_a_solve():
    qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033, arena=[-1, 1, -1, 1])
    x = np.array([[0.0, 0.0], [0.5, 0.0]])
    terms = [SafetyTerm(Disc(0, [0.3, 0.0], 0.1).negated()),
             SafetyTerm(PairDistance.all_pairs(2, 0.1))]
    u = np.array([[0.0, 0.1], [0.05, 0.0]])
    res = qp.project(x, u, terms)
    assert res.qp.extra["path"] == "skip" and res.rung == "hard"
    np.testing.assert_array_equal(res.u, u)
    assert not res.intervened


def test_u_nom_exactly_on_the_boundary_is_kept():
    """A row active with equality at u_nom: still feasible, u_nom returned unchanged."""
    qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033, discrete=False, tighten=0.0)
    x = np.array([[0.0, 0.0]])
    terms = [SafetyTerm(Halfplane(0, [1.0, 0.0], -0.05))]  # h = x + 0.05: -u_x <= 0.05
    u = np.array([[-0.05, 0.0]])
    res = qp.project(x, u, terms)
    assert res.qp.extra["path"] == "skip"
    np.testing.assert_array_equal(res.u, u)


def test_one_violated_row_uses_the_closed_form_and_agrees_with_solver():
    qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033, arena=[-1, 1, -1, 1])
    x = np.array([[0.0, 0.0]])
    terms = [SafetyTerm(Disc(0, [0.2, 0.0], 0.1).negated())]  # obstacle ahead
    u = np.array([[0.15, 0.02]])
    res = qp.project(x, u, terms)
    assert res.qp.extra["path"] == "closed_form"
    u_ref, (G, h, lb, ub) = reference_solve(qp, x, u, terms)
    np.testing.assert_allclose(res.u.reshape(-1), u_ref, atol=1e-7)
    assert residual(G, h, lb, ub, res.u.reshape(-1)) <= 1e-12
    daqp = QPSolver("daqp").solve(2 * np.eye(2), -2 * u.reshape(-1), G, h, lb, ub)
    np.testing.assert_allclose(res.u.reshape(-1), daqp, atol=1e-9)


def test_bound_violation_only_uses_the_box_projection():
    qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033)
    x = np.array([[0.0, 0.0]])
    res = qp.project(x, np.array([[0.19, 0.0]]), [])  # only the bound u_x <= 0.185
    assert res.qp.extra["path"] == "closed_form"
    np.testing.assert_allclose(res.u, [[0.2 * np.cos(np.pi / 8), 0.0]], atol=1e-12)


def test_duplicate_and_zero_rows_are_handled():
    qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033, arena=[-1, 1, -1, 1])
    x = np.array([[0.0, 0.0], [0.4, 0.0]])
    obst = Disc(0, [0.2, 0.0], 0.1).negated()
    terms = [SafetyTerm(obst), SafetyTerm(obst), SafetyTerm(Halfplane(1, [0.0, 0.0], -1.0)),
             SafetyTerm(PairDistance.all_pairs(2, 0.1))]  # duplicate; a zero row (h = 1)
    for u in ([[0.15, 0.0], [0.0, 0.0]], [[0.15, 0.05], [-0.15, 0.0]]):
        res = qp.project(x, np.array(u), terms)
        assert res.rung == "hard"
        u_ref, (G, h, lb, ub) = reference_solve(qp, x, u, terms)
        assert residual(G, h, lb, ub, res.u.reshape(-1)) <= 1e-8
        np.testing.assert_allclose(res.u.reshape(-1), u_ref, atol=1e-6)


def test_infeasible_rows_engage_the_relaxed_rung():
    """Inside an obstacle already (h < 0, rate demand beyond the speed limit)."""
    qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033)
    x = np.array([[0.0, 0.0]])
    terms = [SafetyTerm(Disc(0, [0.0, 0.0], 0.5).negated(), 2.0)]
    res = qp.project(x, np.array([[0.1, 0.0]]), terms)
    assert res.rung == "relaxed" and res.qp.hard_infeasible
    assert res.qp.max_slack > 0
    info = res.info()
    assert info["slack"] > 0 and set(info["slacks"]) == {"!disc"}


def test_conflicting_goal_rows_relax_the_goal_rate_instead_of_braking():
    """Goal rows that the speed limit cannot meet (and that pull apart): the goal rate is
    relaxed on the "goal_relaxed" rung (it used to brake); nothing else is relaxed."""
    qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033)
    x = np.array([[0.0, 0.0]])
    goal = GoalSpec([Disc(0, [1.0, 0.0], 0.1), Disc(0, [-1.0, 0.0], 0.1)], gamma=0.5,
                    formulation="individual")
    res = qp.project(x, None, [], goal)
    assert res.rung == "goal_relaxed" and not res.fallback and res.qp.hard_infeasible
    assert res.qp.goal_slack > 0 and res.info()["goal_slack"] == res.qp.goal_slack
    np.testing.assert_allclose(res.u, 0.0, atol=1e-9)  # symmetric pulls cancel


@pytest.mark.parametrize("formulation", ["composite", "individual"])
def test_goal_rows_match_reference(formulation):
    rng = np.random.default_rng(7)
    dyn = SingleIntegrator(max_speed=0.2)
    qp = CBFQP(dyn, 0.033, arena=[-1.6, 1.6, -1, 1])
    for _ in range(20):
        x = rng.uniform(-0.8, 0.8, size=(2, 2))
        goal = GoalSpec([Disc(0, [1.0, 0.5], 0.2), Ellipse(1, [1.0, -0.5], [0.2, 0.1], 0.3),
                         Connectivity(0, 1, 0.5, 1.0)], 0.05, 0.5, formulation)
        safety = [SafetyTerm(PairDistance.all_pairs(2, 0.05), 1e4)]
        res = qp.project(x, None, safety, goal)
        u_ref, (G, h, lb, ub) = reference_solve(qp, x, None, safety, goal)
        if u_ref is None:
            assert res.rung != "hard"
            continue
        assert res.rung == "hard"
        assert residual(G, h, lb, ub, res.u.reshape(-1)) <= 1e-8
        np.testing.assert_allclose(res.u.reshape(-1), u_ref, atol=1e-6)


def test_unicycle_omega_rows_match_limit_rows():
    dyn = Unicycle(max_speed=0.2)
    qp = CBFQP(dyn, 0.033)
    x = np.array([[0.0, 0.0, 0.3], [0.5, 0.1, -2.0]])
    prob = qp._problem(x, [], None)
    prob.fill(x, dyn.point(x))
    A, b = dyn.limit_rows(x)
    for i in range(2):
        for r in range(6):
            np.testing.assert_allclose(prob.G[6 * i + r, 2 * i : 2 * i + 2], A[i, 4 + r],
                                       atol=1e-15)
            assert prob.h[6 * i + r] == b[i, 4 + r]


def test_changed_term_recompiles_the_problem():
    qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033)
    x = np.array([[0.0, 0.0]])
    terms = [SafetyTerm(Disc(0, [0.2, 0.0], 0.1).negated())]
    r1 = qp.project(x, np.array([[0.15, 0.0]]), terms)
    terms[0] = SafetyTerm(Disc(0, [-0.2, 0.0], 0.1).negated())
    r2 = qp.project(x, np.array([[0.15, 0.0]]), terms)
    assert r1.intervened and not r2.intervened


def test_every_kind_of_change_recompiles_and_nothing_else_does():
    qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033)
    x = np.zeros((2, 2))
    terms = [SafetyTerm(Disc(0, [0.2, 0.0], 0.1).negated())]
    goal = GoalSpec([Disc(1, [0.5, 0.0], 0.1)])
    prob = qp._problem(x, terms, goal)
    assert qp._problem(x, terms, goal) is prob  # unchanged: reused
    changes = [
        lambda: terms.append(SafetyTerm(Disc(1, [0.0, 0.3], 0.1).negated())),
        lambda: setattr(terms[0], "weight", 5.0),
        lambda: setattr(terms[0], "barrier", Disc(0, [0.3, 0.0], 0.1).negated()),
        lambda: goal.terms.append(Disc(0, [0.0, 0.5], 0.1)),
        lambda: setattr(goal, "terms", [Disc(1, [0.6, 0.0], 0.1)]),
        lambda: setattr(goal, "gamma", 0.2),
        lambda: setattr(goal, "formulation", "individual"),
    ]
    for change in changes:
        change()
        new = qp._problem(x, terms, goal)
        assert new is not prob
        assert qp._problem(x, terms, goal) is new
        prob = new
    assert qp._problem(np.zeros((3, 2)), terms, goal) is not prob  # another team size


def test_would_violate_matches_the_step():
    """Fresh, and reusing the h of a projection just made at the same state."""
    rng = np.random.default_rng(5)
    seen = set()
    for _ in range(60):
        dyn, x, terms = random_world(rng, 3, "uni")
        qp = CBFQP(dyn, 0.033, arena=[-1.0, 1.0, -1.0, 1.0])
        u = rng.normal(scale=0.5, size=(3, 2))
        if rng.random() < 0.5:  # robot 0 at 3 mm from the right wall
            P = dyn.point(x)
            P[0, 0] = 0.997
            x = dyn.state_from_point(P, x[:, 2])
        us = dyn.saturate(x, u)
        P0 = dyn.point(x)
        P1 = dyn.point(dyn.step(x, us, 0.033))
        want = bool(any(
            np.any((t.barrier.value(P0) >= 0) & (t.barrier.value(P1) < 0)) for t in terms
        ) or np.any((np.abs(P0) <= 1.0) & (np.abs(P1) > 1.0)))
        assert qp.would_violate(x, u, terms) == want
        ctx = qp.project(x, us, terms).context  # the projection's points and h, reused
        assert ctx.x is x and ctx.problem.ks == len(ctx.h)
        assert qp.would_violate(x, us, terms, saturated=True, context=ctx) == want
        seen.add(want)
    assert seen == {True, False}


def test_values_metric_matches_the_metric_of_every_row():
    """RowSet.values_metric (the kernel derives disc / ellipse metrics from h; the rest,
    connectivity and half-planes, are evaluated by their own) equals each barrier's
    metric."""
    rng = np.random.default_rng(11)
    bars: list[Barrier] = [
        Disc(0, [0.1, 0.2], 0.3), Ellipse(1, [0.0, -0.1], [0.4, 0.2], 0.7),
        Disc(2, [0.5, 0.5], 0.2).negated(), Ellipse(3, [0.2, 0.0], [0.3, 0.1], 2.0).negated(),
        Connectivity(0, 2, 0.3, 0.05), Halfplane(1, [1.0, 2.0], 0.3),
        Connectivity(1, 3, -0.2, 0.1).negated(), Disc(3, [-0.4, 0.1], 0.5),
    ]
    rows = RowSet(bars + [PairDistance.all_pairs(4, 0.2)])
    k = sum(b.k for b in bars)
    for _ in range(50):
        P = rng.uniform(-1, 1, size=(4, 2))
        m = rows.values_metric(P, k)[0]
        np.testing.assert_allclose(m, [b.metric(P)[0][0] for b in bars], atol=1e-9)
    discs = RowSet(bars[:4])  # every row derived from h: no second evaluation
    P = rng.uniform(-1, 1, size=(4, 2))
    np.testing.assert_allclose(discs.values_metric(P, discs.k)[0],
                               RowSet(bars[:4], metric=True).values(P), atol=1e-12)
