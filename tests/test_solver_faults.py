"""Solver faults brake; only a proof of infeasibility moves down the ladder (issue 10,
points 2, 3 and the ladder part of 5).

The fault-injection matrix registers solvers through the public registry
(``shields.register_solver``) -- one that raises, one that returns NaN, one that returns
a vector of the wrong shape, one that returns a point off its rows, and one that proves
the hard QP infeasible and then raises on the rung below -- and selects them with the
scenario's ``[cbf] solver`` key, on every built-in scenario and a RandomLasso map,
under shielded adversarial and random actions and under Algorithm 2, with the compiled
kernels on and off. Every step: no exception; a step whose QP reached the solver
brakes (``fallback``, rung ``"fallback"``), ``info["shield"]["fault"]`` names the
fault, ``hard_infeasible`` is False (True only after a proof); cost 0 and no collision
all along (braking keeps a safe state safe).
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import cbf_envs
import shields
from agents.lasso_qp import LassoQPPolicy
from agents.policies import make_policy
from cbf_envs.env import LassoEnv
from cbf_envs.random_maps import random_scenario
from shields import (
    CBFQP,
    Disc,
    Ellipse,
    GoalSpec,
    QPSolver,
    SafetyTerm,
    ShieldWrapper,
    SingleIntegrator,
    Unicycle,
    register_solver,
    solve_ladder,
    unregister_solver,
)
from shields.qp import lower_rungs

SCENARIOS = ["surveillance", "corridor", "priority", "swarm10", "swarm20", "randomlasso"]
MODES = ["adversarial", "random", "algorithm2"]
STEPS = 100
_DAQP = QPSolver("daqp")


def _daqp_rows(P, q, G, h):
    """A correct solve of the row form (what a well-behaved user solver returns)."""
    n = len(q)
    u = _DAQP.solve(P, q, G, h, np.full(n, -np.inf), np.full(n, np.inf))
    return u  # None only on DAQP's proof of infeasibility


class Injector:
    """The solve functions handed to ``register_solver``; counts calls and faults.

    ``m`` is the number of inputs of the hard QP (2N): only the hard QP has exactly m
    unknowns (the lower rungs add slacks).
    """

    def __init__(self, kind: str, m: int):
        self.kind, self.m = kind, m
        self.calls = 0
        self.hard_calls = 0

    def __call__(self, P, q, G, h):
        self.calls += 1
        n = len(q)
        hard = n == self.m
        self.hard_calls += hard
        k = self.kind
        if k == "raise":
            return 1 / 0
        if k == "nan":
            return np.full(n, np.nan)
        if k == "shape":
            return np.zeros(n - 1)
        if k == "point":  # finite, the right shape, and 1 m/s off: beyond the speed rows
            return np.linalg.solve(P, -q) + 1.0
        if k == "relaxed_raise":  # proves the hard QP infeasible, then fails below it
            if hard:
                return None
            raise RuntimeError("backend down")
        if k == "none_hard":  # proves the hard QP infeasible, solves the rungs below
            return None if hard else _daqp_rows(P, q, G, h)
        raise AssertionError(k)


FAULTS = {  # kind -> the text info["shield"]["fault"] must contain
    "raise": "raised: ZeroDivisionError",
    "nan": "non-finite",
    "shape": "wrong shape",
    "point": "violates its rows by",
    "relaxed_raise": "raised: RuntimeError: backend down",
}
TOTALS = {"cases": 0, "faults": 0, "steps": 0} | {m: 0 for m in MODES + SCENARIOS}


def _scenario(name: str, solver: str):
    sc = (random_scenario(np.random.default_rng(7)) if name == "randomlasso"
          else cbf_envs.load_scenario(name))
    if name == "priority":  # start near the cusp of A and B: the solver is reached soon
        sc = dataclasses.replace(sc, starts=((0.0, 0.0),))
    return sc.with_cbf(solver=solver)


def _register(kind: str, n_robots: int) -> tuple[str, Injector]:
    name = f"test-fault-{kind}"
    inj = Injector(kind, 2 * n_robots)
    register_solver(name, inj, replace=name in shields.available_solvers())
    return name, inj


def _check_step(sinfo: dict, kind: str, reached: bool, where: str) -> None:
    if reached:  # this step's QP went to the solver
        assert sinfo["fallback"] and sinfo["rung"] == "fallback", (where, sinfo)
        assert FAULTS[kind] in sinfo["fault"], (where, sinfo["fault"])
        # only a proof says infeasible (relaxed_raise: the hard QP was proved so)
        assert sinfo["hard_infeasible"] == (kind == "relaxed_raise"), (where, sinfo)
        if kind == "relaxed_raise":
            assert sinfo["fault"].split(":")[0] in ("relaxed", "goal_relaxed"), sinfo
        assert "braking (u = 0)" in sinfo["message"]
    else:
        assert sinfo["fault"] == "" and sinfo["rung"] == "hard", (where, sinfo)


@pytest.mark.parametrize("kind", list(FAULTS))
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_fault_matrix(scenario, mode, kind, kernels):
    sc0 = _scenario(scenario, "daqp")
    name, inj = _register(kind, sc0.n)
    try:
        sc = _scenario(scenario, name)
        assert sc.cbf.solver == name
        env = LassoEnv(scenario=sc)
        assert env.sim.qp.solver.name == name
        if mode == "algorithm2":
            policy = LassoQPPolicy(env)
        else:
            env = ShieldWrapper(env)
            policy = make_policy(mode, env, 1)
        obs, _ = env.reset(seed=3)
        faults = 0
        for t in range(STEPS):
            before = inj.calls
            action = policy.predict(obs)[0]  # (Algorithm 2 solves here)
            if mode == "algorithm2":
                sinfo = policy.controller.last.info()
                reached = inj.calls > before
                obs, _, term, trunc, info = env.step(action)
            else:
                obs, _, term, trunc, info = env.step(action)
                sinfo = info["shield"]
                reached = inj.calls > before
            _check_step(sinfo, kind, reached, f"{scenario}/{mode} step {t}")
            faults += reached
            assert info["cost"] == 0.0, (t, info)
            assert not info["collision"], t
            if term or trunc:
                break
        TOTALS["cases"] += 1
        TOTALS["faults"] += faults
        TOTALS["steps"] += t + 1
        TOTALS[mode] += faults
        TOTALS[scenario] += faults
    finally:
        unregister_solver(name)


@pytest.mark.parametrize("scenario", ["surveillance", "swarm10", "swarm20"])
def test_proven_infeasible_hard_qp_still_goes_to_the_relaxed_rung(scenario, kernels):
    """A solver's own ``None`` is a proof: the relaxed rung (eq. (14)) is used."""
    sc0 = _scenario(scenario, "daqp")
    name, inj = _register("none_hard", sc0.n)
    try:
        env = ShieldWrapper(LassoEnv(scenario=_scenario(scenario, name)))
        policy = make_policy("adversarial", env, 1)
        obs, _ = env.reset(seed=3)
        relaxed = 0
        for _ in range(80):
            before = inj.hard_calls
            obs, _, term, trunc, info = env.step(policy.predict(obs)[0])
            s = info["shield"]
            if inj.hard_calls > before:
                assert s["rung"] == "relaxed" and s["hard_infeasible"], s
                assert s["fault"] == "" and not s["fallback"]
                assert "hard QP infeasible" in s["message"]
                relaxed += 1
            if term or trunc:
                break
        assert relaxed > 0
    finally:
        unregister_solver(name)


def test_fault_matrix_counts():
    """The counts of the matrix above (run after it in file order)."""
    if TOTALS["cases"] == 0:
        pytest.skip("the matrix did not run in this session")
    print(f"\nfault matrix: {TOTALS['cases']} cases, {TOTALS['steps']} steps, "
          f"{TOTALS['faults']} faults injected (" +
          ", ".join(f"{m} {TOTALS[m]}" for m in MODES + SCENARIOS) + "), 0 failures")
    assert TOTALS["faults"] > TOTALS["cases"]
    # every mode and every scenario had faults injected (the solver was reached)
    assert all(TOTALS[m] > 0 for m in MODES + SCENARIOS), TOTALS


# -- the registry ---------------------------------------------------------------------
def test_registry_lists_builtins_and_registered_names():
    names = shields.available_solvers()
    assert names[:2] == ["daqp", "piqp"]
    assert any(n.startswith("qpsolvers:") for n in names)
    register_solver("test-reg", _daqp_rows)
    try:
        assert "test-reg" in shields.available_solvers()
        with pytest.raises(ValueError, match="already registered.*replace=True"):
            register_solver("test-reg", _daqp_rows)
        # selected by name everywhere a backend name is accepted
        qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033, solver="test-reg")
        assert qp.solver.name == "test-reg"
        sc = cbf_envs.scenario_from_dict(_with_solver("test-reg"))
        assert sc.cbf.solver == "test-reg"
    finally:
        unregister_solver("test-reg")
    assert "test-reg" not in shields.available_solvers()
    with pytest.raises(ValueError, match="unknown QP solver 'test-reg'"):
        QPSolver("test-reg")


def _with_solver(name: str) -> dict:
    d = cbf_envs.load_scenario("surveillance").to_dict()
    d["cbf"] = {"solver": name}
    return d


@pytest.mark.parametrize("bad", ["", " x", "a b", 3, None])
def test_register_solver_refuses_bad_names(bad):
    with pytest.raises(ValueError, match="solver name must be a non-empty string"):
        register_solver(bad, _daqp_rows)


@pytest.mark.parametrize("tol", [0.0, -1e-8, float("nan"), float("inf")])
def test_qp_solver_refuses_a_tolerance_that_is_not_positive_and_finite(tol):
    """The accepted residual is ``tol * max(1, |h|)``: zero, negative or NaN would refuse
    every solve (or, compiled, accept by another rule); a clear error instead."""
    with pytest.raises(ValueError, match="tol must be a positive finite number"):
        QPSolver("daqp", tol=tol)


def test_register_solver_refuses_non_callables():
    with pytest.raises(TypeError, match=r"solve must be callable solve\(P, q, G, h\)"):
        register_solver("test-not-callable", 3)


def test_replacing_a_builtin_and_unregistering_restores_it():
    register_solver("daqp", lambda P, q, G, h: None, replace=True)
    try:
        assert QPSolver("daqp").solve(2 * np.eye(1), np.zeros(1), np.zeros((0, 1)),
                                      np.zeros(0), -np.ones(1), np.ones(1)) is None
    finally:
        unregister_solver("daqp")
    u = QPSolver("daqp").solve(2 * np.eye(1), np.zeros(1), np.zeros((0, 1)), np.zeros(0),
                               -np.ones(1), np.ones(1))
    np.testing.assert_allclose(u, [0.0])
    with pytest.raises(ValueError, match="not a solver registered with"):
        unregister_solver("daqp")


def test_user_solver_gets_bounds_as_rows_and_its_answer_is_used():
    seen = {}

    def solve(P, q, G, h):
        seen["G"], seen["h"] = G.copy(), h.copy()
        return _daqp_rows(P, q, G, h)

    register_solver("test-rows", solve)
    try:
        s = QPSolver("test-rows")
        G, h = np.array([[1.0, 1.0]]), np.array([0.5])
        u = s.solve(2 * np.eye(2), np.array([-2.0, -2.0]), G, h, np.array([-1.0, -np.inf]),
                    np.array([1.0, 0.1]))
    finally:
        unregister_solver("test-rows")
    # the general row, then ub rows (+I, finite ones), then lb rows (-I, finite ones)
    np.testing.assert_array_equal(seen["G"], [[1, 1], [1, 0], [0, 1], [-1, 0]])
    np.testing.assert_array_equal(seen["h"], [0.5, 1.0, 0.1, 1.0])
    np.testing.assert_allclose(u, [0.4, 0.1], atol=1e-9)
    assert s.last_fault == "" and not s.last_infeasible


def test_cli_solver_flag_selects_a_registered_solver(capsys):
    from agents.cli import main

    inj = Injector("raise", 6)
    register_solver("test-cli", inj)
    try:
        rc = main(["run", "surveillance", "--policy", "adversarial", "--shield",
                   "--steps", "40", "--solver", "test-cli"])
    finally:
        unregister_solver("test-cli")
    assert rc == 0, capsys.readouterr().err
    assert inj.calls > 0  # the run used it (and braked; nothing raised)


# -- the backends' own verdicts ---------------------------------------------------------
def test_daqp_only_its_infeasible_flag_is_a_proof(monkeypatch):
    s = QPSolver("daqp")
    args = (2 * np.eye(2), np.zeros(2), np.array([[1.0, 0.0]]), np.array([-0.5]),
            -np.ones(2), np.ones(2))
    for flag, proof in ((-1, True), (-2, False), (-3, False), (-4, False), (-5, False),
                        (-6, False), (-7, False), (0, False)):
        monkeypatch.setattr(s._impl.daqp, "solve",
                            lambda *a, _f=flag, **k: (np.zeros(2), 0.0, _f, {}))
        assert s.solve(*args) is None
        assert s.last_infeasible == proof, flag
        assert bool(s.last_fault) == (not proof), flag
        if not proof:
            assert f"daqp exitflag {flag}" in s.last_fault


def test_piqp_only_primal_infeasible_is_a_proof():
    import piqp

    s = QPSolver("piqp")
    G, h = np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0])
    assert s.solve(2 * np.eye(2), np.zeros(2), G, h, np.full(2, -5.0), np.full(2, 5.0)) is None
    assert s.last_infeasible and not s.last_fault

    class Stub:
        def __init__(self, status):
            self.status = status

        def __call__(self, *a, **k):
            return self

        settings = type("S", (), {})()

        def setup(self, **k):
            pass

        def update(self, **k):
            pass

        def solve(self):
            return self.status

    for status in (piqp.PIQP_MAX_ITER_REACHED, piqp.PIQP_NUMERICS, piqp.PIQP_DUAL_INFEASIBLE):
        s._impl.solver = None
        s._impl.piqp = type("M", (), {"DenseSolver": Stub(status),
                                      "PIQP_SOLVED": piqp.PIQP_SOLVED,
                                      "PIQP_PRIMAL_INFEASIBLE": piqp.PIQP_PRIMAL_INFEASIBLE})
        assert s.solve(2 * np.eye(2), np.zeros(2), G, h, -np.ones(2), np.ones(2)) is None
        assert s.last_fault.startswith("piqp status") and not s.last_infeasible


def test_qpsolvers_backend_without_a_proof_faults():
    """cvxopt (through qpsolvers) reports no reason: its failure is a fault (brake)."""
    if "qpsolvers:cvxopt" not in shields.available_solvers():
        pytest.skip("cvxopt not installed")
    s = QPSolver("qpsolvers:cvxopt")
    G, h = np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0])
    assert s.solve(2 * np.eye(2), np.zeros(2), G, h, np.full(2, -5.0), np.full(2, 5.0)) is None
    assert s.last_fault and not s.last_infeasible and not s.proves_infeasibility


# -- the generic ladder (solve_ladder / lower_rungs) -----------------------------------
def _ladder(solver, n_goal=1, goal=1.5):
    """Goal row u0 >= goal (hard for safety; 1.5 is beyond the limit |u0| <= 1), soft
    rows u0 <= 0.2 and u1 <= 0.8."""
    lb, ub = -np.ones(2), np.ones(2)
    Gh, hh = np.array([[-1.0, 0.0]]), np.array([-goal])
    Gs, hs = np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([0.2, 0.8])
    return solve_ladder(solver, np.zeros(2), lb, ub, Gh, hh, Gs, hs, np.ones(2),
                        ("a", "b"), n_goal=n_goal)


@pytest.mark.parametrize("kind", ["raise", "nan", "shape", "point"])
def test_solve_ladder_faults_brake_without_claiming_infeasibility(kind):
    name, inj = _register(kind, 1)
    try:
        res = _ladder(QPSolver(name))
    finally:
        unregister_solver(name)
    assert res.rung == "fallback" and not res.hard_infeasible
    assert FAULTS[kind] in res.fault and inj.calls == 1
    np.testing.assert_array_equal(res.u, 0.0)


def test_solve_ladder_fault_on_a_lower_rung_brakes():
    name, inj = _register("relaxed_raise", 1)
    try:
        res = _ladder(QPSolver(name))
        lb, ub = -np.ones(2), np.ones(2)
        res2 = solve_ladder(QPSolver(name), np.zeros(2), lb, ub, np.array([[-1.0, 0.0]]),
                            np.array([-1.5]), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                            n_goal=1)  # no ZCBF rows: straight to goal_relaxed
    finally:
        unregister_solver(name)
    assert res.rung == "fallback" and res.hard_infeasible
    assert res.fault == "relaxed: raised: RuntimeError: backend down"
    assert res2.rung == "fallback" and res2.fault.startswith("goal_relaxed: raised")


def test_goal_beyond_the_limits_relaxes_the_goal_rate_not_a_safety_row():
    """The goal row alone is infeasible (u0 >= 1.5 with |u0| <= 1): eq. (14), which keeps
    goal rows hard, is infeasible too; the goal rate is relaxed with the ZCBF rows hard."""
    res = _ladder(QPSolver("daqp"))
    assert res.rung == "goal_relaxed" and res.hard_infeasible and not res.fault
    assert "relaxed QP infeasible" in res.message and "goal rate relaxed" in res.message
    np.testing.assert_array_equal(res.slack, 0.0)  # no ZCBF row relaxed
    assert res.u[0] <= 0.2 + 1e-9  # the soft (ZCBF) row held: certified safe
    assert res.u[0] == pytest.approx(0.2, abs=1e-6)  # as far toward the goal as allowed
    assert res.goal_slack == pytest.approx(1.3, abs=1e-3)
    old = _ladder(QPSolver("daqp"), n_goal=0)  # goal rows not marked: braking, as before
    assert old.rung == "fallback"


def test_goal_conflicting_with_safety_still_uses_eq14():
    """A reachable goal that only safety forbids (the priority example, Sec. IV-B): the
    relaxed QP of eq. (14) is used, as in the paper, not the goal_relaxed rung."""
    res = _ladder(QPSolver("daqp"), goal=0.5)
    assert res.rung == "relaxed" and res.max_slack > 0
    assert res.u[0] >= 0.5 - 1e-9  # the goal row held


def test_safety_and_limits_infeasible_with_relax_off_brakes():
    lb, ub = -np.ones(1), np.ones(1)
    Gh, hh = np.array([[-1.0]]), np.array([-0.5])  # goal: u >= 0.5
    Gs, hs = np.array([[1.0], [-1.0]]), np.array([-0.3, -0.3])  # u <= -0.3, u >= 0.3
    res = lower_rungs(QPSolver("daqp"), "hard QP infeasible", 0.0, np.zeros(1), None, lb,
                      ub, Gh, hh, Gs, hs, np.ones(2), ("p", "q"), False, 1)
    assert res.rung == "fallback" and "goal-relaxed QP infeasible" in res.message
    assert res.fault == "" and res.hard_infeasible


# -- the goal_relaxed rung in the CBF-QP -------------------------------------------------
@pytest.mark.parametrize("dyn", [SingleIntegrator(max_speed=0.2),
                                 Unicycle(max_speed=0.2, max_angular_speed=3.6)],
                         ids=["single", "unicycle"])
@pytest.mark.parametrize("formulation", ["composite", "individual"])
def test_goal_row_beyond_the_input_limits_relaxes_the_goal_not_safety(dyn, formulation,
                                                                       kernels):
    """gamma = 2 m/s toward a goal while the robot can do 0.2 m/s, an obstacle beside
    the straight line. The goal rate is capped at what the input limits deliver
    (shields.problem), so the goal row alone stays feasible; at the obstacle the goal
    rate and the ZCBF row conflict. With the relaxed rung off (``relax=False``: safety
    never relaxed) the step keeps the ZCBF rows and the limits hard ("goal_relaxed"),
    never brakes, and the robot gets to the goal."""
    qp = CBFQP(dyn, 0.033, arena=[-2, 2, -2, 2], relax=False)
    goal = GoalSpec([Disc(0, [1.2, 0.0], 0.15)], gamma=2.0, formulation=formulation)
    obstacle = Disc(0, [0.3, 0.05], 0.2)
    safety = [SafetyTerm(obstacle.negated())]
    x = np.array([[-1.0, 0.0]]) if dyn.state_dim == 2 else np.array([[-1.0, 0.0, 0.0]])
    rungs = set()
    for t in range(800):
        res = qp.project(x, None, safety, goal)
        info = res.info()
        rungs.add(info["rung"])
        assert info["rung"] in ("hard", "goal_relaxed"), (t, info)
        assert not info["fallback"] and info["slack"] == 0.0 and info["fault"] == ""
        if info["rung"] == "goal_relaxed":
            assert info["hard_infeasible"] and info["goal_slack"] > 0
            assert "goal rate relaxed" in info["message"]
        x = dyn.step(x, dyn.saturate(x, res.u), 0.033)
        p = dyn.point(x)[0]
        assert np.hypot(*(p - [0.3, 0.05])) >= 0.2 - 1e-9, (t, p)  # never inside
        if np.hypot(*(p - [1.2, 0.0])) <= 0.15:
            break
    else:
        pytest.fail(f"goal not reached; rungs {rungs}, at {p}")
    assert "goal_relaxed" in rungs


# -- alpha * dt (point 1) ---------------------------------------------------------------
@pytest.mark.parametrize("alpha, dt", [(100.0, 0.033), (1.0, 2.0), (30.0, 1 / 30), (2.0, 0.5)])
def test_cbfqp_refuses_alpha_dt_of_one_or_more(alpha, dt):
    with pytest.raises(ValueError) as e:
        CBFQP(SingleIntegrator(), dt, alpha)
    msg = str(e.value)
    assert f"{alpha:g}" in msg and f"{dt:g}" in msg and "must be < 1" in msg
    assert "h(x') >= (1 - alpha dt) h(x)" in msg and "lower alpha below 1/dt" in msg
    assert shields.alpha_dt_error(alpha, dt) == msg


def test_cbfqp_accepts_alpha_dt_below_one_and_any_cubic_alpha():
    CBFQP(SingleIntegrator(), 0.033, 30.0)  # alpha dt = 0.99
    CBFQP(SingleIntegrator(), 0.033, 100.0, "cubic")
    assert shields.alpha_dt_error(100.0, 0.033, "cubic") == ""
    assert shields.alpha_dt_error(1.0, 0.033) == ""


def test_gym_ids_still_build_under_the_registry():
    env = gym.make("cbf_envs/Surveillance-v0")
    assert env.unwrapped.sim.qp.solver.name == "daqp"


def test_issue_ellipse_goal_is_reached_instead_of_braking_forever(kernels):
    """The reproduction of issue 10 point 5: from (-1.2, 0.3) to the ellipse at
    (1.0, -0.1), axes (0.3, 0.225), angle 0.2, Algorithm 2's QP used to brake for good
    after 192 hard steps; the goal_relaxed rung keeps it moving (whatever the goal
    function's gradient norm) and it gets there."""
    dyn = SingleIntegrator(max_speed=0.2)
    qp = CBFQP(dyn, 0.033, arena=[-1.6, 1.6, -1, 1])
    goal_set = Ellipse(0, (1.0, -0.1), (0.3, 0.225), 0.2)
    goal = GoalSpec([goal_set], gamma=0.15)
    x = np.array([[-1.2, 0.3]])
    for t in range(3000):
        res = qp.project(x, None, [], goal)
        assert not res.fallback, (t, res.info()["message"])
        x = dyn.step(x, dyn.saturate(x, res.u), 0.033)
        if goal_set.value(x)[0] >= 0:
            break
    else:
        pytest.fail(f"not reached; at {x}")


@pytest.mark.parametrize("ret, fault", [
    (np.zeros((2, 1)), "wrong shape (2, 1) for 2 unknowns"),
    (np.zeros(3), "wrong shape (3,) for 2 unknowns"),
    (0.0, "wrong shape () for 2 unknowns"),
    ("ab", "not a vector of floats"),
    ([np.inf, 0.0], "non-finite"),
    (np.array([0.0, 5.0]), "violates its rows by 4.0e+00"),
])
def test_qpsolver_names_each_fault(ret, fault):
    register_solver("test-ret", lambda P, q, G, h: ret, replace=True)
    try:
        s = QPSolver("test-ret")
        u = s.solve(2 * np.eye(2), np.zeros(2), np.zeros((0, 2)), np.zeros(0), -np.ones(2),
                    np.ones(2))
    finally:
        unregister_solver("test-ret")
    assert u is None and not s.last_infeasible
    assert s.last_fault.startswith(fault), s.last_fault
    assert s.last_error == f"solver fault: {s.last_fault}"


def test_int_list_answer_is_a_float_vector_for_the_kernels(kernels):
    """A user solver may answer with a list of ints: the kernels get float64 (no numba
    TypingError), and the point is accepted when it meets its rows."""
    register_solver("test-ints", lambda P, q, G, h: [0] * len(q), replace=True)
    try:
        qp = CBFQP(SingleIntegrator(max_speed=0.2), 0.033, solver="test-ints")
        x = np.array([[0.0, 0.0], [0.5, 0.0]])
        terms = [SafetyTerm(Disc(0, [0.0, 0.3], 0.2).negated())]
        # u_nom beyond the speed box and into the disc: the prefilter cannot settle it
        res = qp.project(x, np.array([[0.3, 0.3], [0.3, -0.3]]), terms)
    finally:
        unregister_solver("test-ints")
    assert res.qp.extra.get("path") == "solver" and res.rung == "hard"
    np.testing.assert_array_equal(res.u, 0.0)
    assert res.u.dtype == np.float64


def test_issue_reproduction_daqp_raising_on_the_hard_qp_brakes(monkeypatch):
    """Issue 10 point 2 as filed: ``daqp.solve`` patched to raise only for the hard QP;
    800 shielded adversarial surveillance steps used to give cost 740, 521 collision
    steps, rung "relaxed", hard_infeasible True."""
    import daqp

    real = daqp.solve
    n_inputs = 2 * cbf_envs.load_scenario("surveillance").n
    calls = {"hard": 0}

    def flaky(H, f, *a, **k):
        if len(f) == n_inputs:
            calls["hard"] += 1
            raise RuntimeError("hard QP exploded")
        return real(H, f, *a, **k)

    monkeypatch.setattr(daqp, "solve", flaky)
    env = ShieldWrapper(gym.make("cbf_envs/Surveillance-v0", max_episode_steps=800))
    policy = make_policy("adversarial", env, 0)
    obs, _ = env.reset(seed=0)
    cost = collisions = braked = 0
    for _ in range(800):
        before = calls["hard"]
        obs, _, term, trunc, info = env.step(policy.predict(obs)[0])
        s = info["shield"]
        cost += info["cost"]
        collisions += info["collision"]
        assert s["rung"] != "relaxed" and not s["hard_infeasible"]
        if calls["hard"] > before:
            assert s["fallback"] and s["fault"] == "raised: RuntimeError: hard QP exploded"
            braked += 1
        if term or trunc:
            break
    assert cost == 0 and collisions == 0 and braked > 0


def test_raw_answer_never_raises():
    register_solver("test-raw", lambda P, q, G, h: 1 / 0, replace=True)
    try:
        assert QPSolver("test-raw").raw(2 * np.eye(1), np.zeros(1), np.zeros((0, 1)),
                                        np.zeros(0), -np.ones(1), np.ones(1)) is None
    finally:
        unregister_solver("test-raw")
    u = QPSolver("daqp").raw(2 * np.eye(1), np.zeros(1), np.zeros((0, 1)), np.zeros(0),
                             -np.ones(1), np.ones(1))
    np.testing.assert_allclose(u, [0.0])


def test_cli_run_with_alpha_dt_of_two_exits_2_naming_both(tmp_path, capsys):
    """Issue 10 point 1 as filed (dt = 2.0 in surveillance): the run refuses, one line."""
    from importlib.resources import files

    from agents.cli import main

    src = (files("cbf_envs") / "scenarios" / "surveillance.toml").read_text()
    assert "\ndt = 0.033" in src
    path = tmp_path / "dt2.toml"
    path.write_text(src.replace("\ndt = 0.033", "\ndt = 2.0"))
    rc = main(["run", str(path), "--policy", "adversarial", "--shield", "--steps", "10"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err
    assert "alpha * dt = 1 * 2 = 2 must be < 1" in err


def test_solver_fault_is_a_shield_error_and_the_ladder_takes_a_named_bundle():
    """ShieldError is the base of the backend faults; the rungs take a LadderQP."""
    import time

    from shields import ShieldError, SolverFault
    from shields.qp import LadderQP, ladder_rungs, lower_rungs, make_solver

    assert issubclass(SolverFault, ShieldError)
    solver = make_solver("daqp")
    m = 2
    # u_x <= -1 and u_x >= 1 (hard); a soft row u_y <= -1 with the box |u| <= 2
    qp = LadderQP(np.zeros(m), np.full(m, -2.0), np.full(m, 2.0),
                  np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0]),
                  np.array([[0.0, 1.0]]), np.array([-1.0]), np.ones(1), ("s",), True, None, 1)
    a = ladder_rungs(solver, "hard QP infeasible", time.perf_counter(), qp)
    b = lower_rungs(solver, "hard QP infeasible", time.perf_counter(), qp.u_ref, None,
                    qp.lb, qp.ub, qp.G_hard, qp.h_hard, qp.G_soft, qp.h_soft, qp.weights,
                    qp.soft_names, True, 1)
    assert a.rung == b.rung == "goal_relaxed" and np.allclose(a.u, b.u)
