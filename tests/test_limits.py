"""Input limits over the whole step, the Robotarium's limits, and goal rows the limits
can deliver (issue 10 points 4-5, issue 14 point 1).

Inside a step the exact unicycle holds the point velocity ``u``: with
``psi = theta - atan2(u)``, ``tan(psi(t)/2) = tan(psi0/2) exp(-|u| t / l)``,
``v = |u| cos psi``, ``omega = -(|u| / l) sin psi``; :func:`inside_step` samples that
closed form densely, so the checks below see the peaks between the samples.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbf_envs.scenario import load_scenario, scenario_from_dict
from cbf_envs.sim import Simulation
from shields.barriers import Disc, Ellipse
from shields.dynamics import ROBOTARIUM, Unicycle, robotarium_unicycle
from shields.shield import CBFQP, SafetyTerm

DT = 0.033
SUB = 50  # sub-samples per step


def inside_step(th0, u, l, dt=DT, sub=SUB):
    """``(v, omega)`` of shape (..., sub + 1) along the exact steps from headings
    ``th0`` (...) with point velocities ``u`` (..., 2) held for ``dt``."""
    th0 = np.asarray(th0, dtype=float)[..., None]
    u = np.asarray(u, dtype=float)
    speed = np.hypot(u[..., 0], u[..., 1])[..., None]
    phi = np.arctan2(u[..., 1], u[..., 0])[..., None]
    psi0 = np.mod(th0 - phi + np.pi, 2 * np.pi) - np.pi
    tau = np.linspace(0.0, dt, sub + 1)
    psi = 2.0 * np.arctan(np.tan(0.5 * psi0) * np.exp(-speed * tau / l))
    return speed * np.cos(psi), -(speed / l) * np.sin(psi)


def wheels(v, w, r=ROBOTARIUM["wheel_radius"], L=ROBOTARIUM["base_length"]):
    """rps ``_uni_to_diff``: (left, right) wheel speeds, rad/s."""
    return (v - 0.5 * L * w) / r, (v + 0.5 * L * w) / r


def boundary_inputs(rng, dyn, x, count):
    """Inputs on the boundary of each robot's limit polytope (gauge 1), random
    directions, at the headings of ``x`` (N, 3): (count, N, 2)."""
    ang = rng.uniform(-np.pi, np.pi, (count, x.shape[0]))
    d = np.stack([np.cos(ang), np.sin(ang)], -1)
    out = np.empty_like(d)
    for c in range(count):
        out[c] = d[c] / dyn.gauge(x, d[c])[:, None]
    return out


# -- the polytope covers the step -------------------------------------------------------
@pytest.mark.parametrize("make", [
    lambda: Unicycle(max_speed=0.2, dt=DT),
    lambda: Unicycle(max_speed=0.2, dt=DT, max_angular_speed=2.0),
    lambda: robotarium_unicycle(DT),
    # odd but valid: the point far ahead (k = L / 2l < 1: step_wheel_rows' Cauchy-Schwarz
    # branch, the speed octagon kept inscribed), and a speed cap above the wheels' b
    lambda: robotarium_unicycle(DT, projection_distance=0.12),
    lambda: Unicycle(max_speed=0.3, dt=DT, max_angular_speed=2.0,
                     wheel_radius=ROBOTARIUM["wheel_radius"],
                     base_length=ROBOTARIUM["base_length"],
                     max_wheel_speed=ROBOTARIUM["max_wheel_velocity"]),
])
def test_every_input_of_the_limit_polytope_keeps_omega_and_wheels_over_the_step(make):
    """Any ``u`` with ``A(theta) u <= b`` keeps ``|omega(t)| <= max_angular_speed`` (and
    the wheels) for every ``t`` in the step, not only at ``t = 0``."""
    dyn = make()
    rng = np.random.default_rng(4)
    x = np.column_stack([np.zeros((400, 2)), rng.uniform(-np.pi, np.pi, 400)])
    U = boundary_inputs(rng, dyn, x, 20)  # (20, 400, 2)
    A, b = dyn.limit_rows(x)
    assert np.all(np.einsum("nkj,cnj->cnk", A, U) <= b + 1e-12)
    v, w = inside_step(np.broadcast_to(x[:, 2], U.shape[:2]), U, dyn.projection_distance)
    assert np.abs(w).max() <= dyn.max_angular_speed * (1 + 1e-9)
    if dyn.max_wheel_speed:
        wl, wr = wheels(v, w)
        assert max(np.abs(wl).max(), np.abs(wr).max()) <= dyn.max_wheel_speed * (1 + 1e-9)
    assert np.all(np.hypot(U[..., 0], U[..., 1]) <= dyn.max_speed * (1 + 1e-12))


def test_the_wheel_rows_need_their_turn_margin_and_leave_straight_driving_its_speed():
    """The wheel rows sit at the sample heading (``shields.unicycle.step_wheel_rows``):
    without their margin for the heading's turn (``w = k``) boundary inputs overshoot the
    wheels inside the step; with it, straight ahead and back keep ``b`` = 0.1986 m/s of
    the Robotarium's 0.2 (the rows at the arc's ends allowed 0.1777)."""
    dyn = robotarium_unicycle(DT)
    k = 0.5 * dyn.base_length / dyn.projection_distance
    assert dyn._wk > k
    loose = robotarium_unicycle(DT)
    loose._wk = k
    loose._head_prm_[1] = k
    loose._bind_limits()
    rng = np.random.default_rng(4)
    x = np.column_stack([np.zeros((400, 2)), rng.uniform(-np.pi, np.pi, 400)])
    U = boundary_inputs(rng, loose, x, 20)
    v, w = inside_step(np.broadcast_to(x[:, 2], U.shape[:2]), U, loose.projection_distance)
    wl, wr = wheels(v, w)
    assert max(np.abs(wl).max(), np.abs(wr).max()) > 1.05 * dyn.max_wheel_speed
    th = rng.uniform(-np.pi, np.pi, 50)
    xs = np.column_stack([np.zeros((50, 2)), th])
    ahead = 10.0 * np.column_stack([np.cos(th), np.sin(th)])
    for sign in (1.0, -1.0):
        speed = np.linalg.norm(dyn.saturate(xs, sign * ahead), axis=1)
        np.testing.assert_allclose(speed, 0.2 * (1 - 0.5 * (3.6 * DT) ** 2), rtol=1e-9)


def test_the_sample_instant_limit_alone_lets_omega_grow_inside_the_step():
    """Why the rows above are needed: backing up at the old sample-instant bound
    ``|omega(0)| = max_angular_speed`` ends the step above it (the issue's 3.695)."""
    dyn = Unicycle(max_speed=0.2)  # dt = 0: limits at the sample instants only
    th = np.array([0.0])
    # facing +x, u backwards-left: v < 0, |omega(0)| = 3.6
    q = dyn.projection_distance * dyn.max_angular_speed
    u = np.array([[-math.sqrt(max(0.185**2 - q**2, 0.0)) * 0.999, q]])
    assert dyn.gauge(np.array([[0.0, 0.0, 0.0]]), u)[0] <= 1.0 + 1e-12
    _, w = inside_step(th, u, dyn.projection_distance)
    assert np.abs(w).max() > dyn.max_angular_speed * 1.01
    whole = Unicycle(max_speed=0.2, dt=DT)
    assert whole.gauge(np.array([[0.0, 0.0, 0.0]]), u)[0] > 1.0  # refused (scaled down)


def test_robotarium_constants_and_wheel_speeds():
    dyn = robotarium_unicycle(DT)
    assert dyn.max_wheel_speed == pytest.approx(12.5)
    assert dyn.wheel_radius == 0.016 and dyn.base_length == 0.105
    assert dyn.max_speed == 0.2 and dyn.max_angular_speed == 3.6  # min(3.6, 3.636)
    assert dyn.arena_margin == dyn.projection_distance
    x = np.array([[0.0, 0.0, 0.3]])
    u = np.array([[0.1, -0.05]])
    v, w = dyn.native_inputs(x, u)[0]
    np.testing.assert_allclose(dyn.wheel_speeds(x, u)[0], wheels(v, w), rtol=1e-14)
    with pytest.raises(ValueError, match="wheel"):
        Unicycle(wheel_radius=0.016)
    with pytest.raises(ValueError, match="dt"):
        Unicycle(dt=-1.0)


def test_scenario_limits_key():
    sc = load_scenario("surveillance")
    assert sc.limits == "robotarium"
    dyn = sc.make_dynamics()
    assert dyn.dt == sc.dt and dyn.max_wheel_speed > 0 and dyn.body_collision
    d = sc.to_dict()
    assert d["limits"] == "robotarium"
    d["limits"] = "ideal"
    ideal = scenario_from_dict(d)
    assert ideal.make_dynamics().max_wheel_speed == 0 and ideal.make_dynamics().dt == sc.dt
    d["limits"] = "robotarium2"
    with pytest.raises(ValueError, match="limits"):
        scenario_from_dict(d)
    d["limits"], d["arena"] = "robotarium", [-2.0, 1.6, -1.0, 1.0]
    with pytest.raises(ValueError, match="inside the Robotarium"):
        scenario_from_dict(d)
    d["dynamics"], d["arena"] = "single_integrator", [-1.6, 1.6, -1.0, 1.0]
    d["robots"] = [{"name": r["name"], "start": r["start"][:2]} for r in d["robots"]]
    with pytest.raises(ValueError, match="limits"):
        scenario_from_dict(d)


# -- runs on surveillance ---------------------------------------------------------------
RUNS = [("adversarial", True, 1500), ("random", True, 1500), ("baseline", False, 3000)]


@pytest.fixture(scope="module")
def runs():
    from agents.cli import run_scenario

    return {(p, s): run_scenario("surveillance", p, shield=s, steps=n, seed=3)
            for p, s, n in RUNS}


@pytest.mark.parametrize("policy, shield, steps", RUNS)
def test_surveillance_runs_keep_omega_and_wheels_inside_every_step(runs, policy, shield, steps):
    traj = runs[(policy, shield)]["traj"]
    dyn = runs[(policy, shield)]["scenario"].make_dynamics()
    X, U = traj["states"][:-1], traj["actions"]
    assert len(U) == steps
    v, w = inside_step(X[..., 2], U, dyn.projection_distance)
    assert np.abs(w).max() <= dyn.max_angular_speed * (1 + 1e-9)
    wl, wr = wheels(v, w)
    assert max(np.abs(wl).max(), np.abs(wr).max()) <= ROBOTARIUM["max_wheel_velocity"] * (
        1 + 1e-9)


@pytest.mark.parametrize("policy, shield, steps", RUNS)
def test_surveillance_runs_keep_centres_apart_and_inside_the_arena(runs, policy, shield, steps):
    """rps's checks at every sample: centres > 0.11 m apart (PyPI), the points 0.025 m
    ahead of them > 0.135 m apart (upstream), centres inside its boundaries."""
    res = runs[(policy, shield)]
    X = res["traj"]["states"]
    R = ROBOTARIUM
    for off, dist in ((0.0, R["robot_diameter"]),
                      (R["collision_offset"], R["collision_diameter"])):
        B = X[..., :2] + off * np.stack([np.cos(X[..., 2]), np.sin(X[..., 2])], -1)
        for i in range(B.shape[1]):
            for j in range(i + 1, B.shape[1]):
                dmin = np.linalg.norm(B[:, i] - B[:, j], axis=1).min()
                assert dmin > dist, (off, i, j, dmin)
    x0, x1, y0, y1 = R["boundaries"]
    assert np.all((X[..., 0] >= x0) & (X[..., 0] <= x1) & (X[..., 1] >= y0) & (X[..., 1] <= y1))
    if shield:
        assert res["cost"] == 0


def test_surveillance_baseline_keeps_its_task_results(runs):
    res = runs[("baseline", False)]
    assert res["rungs"] == {"hard": 3000}
    rep = res["report"]
    assert rep.prefix_done_step == 879 and rep.cycles >= 1  # (877 with the arc wheel rows)


def test_body_rows_hold_with_robots_pushed_together():
    """Two Robotarium unicycles driven head-on (the shield between): centres stay more
    than 0.11 m apart, offset points more than 0.135 m, the rows' margin covers the
    heading change inside each step."""
    dyn = robotarium_unicycle(DT)
    qp = CBFQP(dyn, DT, arena=ROBOTARIUM["boundaries"])
    rng = np.random.default_rng(0)
    worst = np.inf
    for trial in range(6):
        x = np.array([[-0.15, 0.0, rng.uniform(-np.pi, np.pi)],
                      [0.15, 0.01 * trial, rng.uniform(-np.pi, np.pi)]])
        for _ in range(150):
            P = dyn.point(x)
            toward = np.array([P[1] - P[0], P[0] - P[1]])
            toward += rng.normal(scale=0.05, size=(2, 2))
            r = qp.project(x, 0.2 * toward / np.linalg.norm(toward, axis=1)[:, None], [])
            assert r.rung == "hard"
            x = dyn.step(x, dyn.saturate(x, r.u), DT)
            c = x[:, :2]
            q = c + 0.025 * np.stack([np.cos(x[:, 2]), np.sin(x[:, 2])], 1)
            assert np.linalg.norm(c[0] - c[1]) > ROBOTARIUM["robot_diameter"]
            assert np.linalg.norm(q[0] - q[1]) > ROBOTARIUM["collision_diameter"]
            worst = min(worst, np.linalg.norm(c[0] - c[1]))
    assert worst < 0.22  # they were pressed together (the rows kept them apart)


# -- goal rows the limits can deliver ---------------------------------------------------
def one_robot(dynamics, start, region, max_steps=1500):
    """One robot, ``F r1.G``; ``dynamics`` "unicycle-robotarium": the Robotarium's limits."""
    dynamics, _, limits = dynamics.partition("-")
    d = {"limits": limits or "ideal",
        "name": "goal", "dynamics": dynamics, "dt": DT, "max_steps": max_steps,
        "arena": [-1.6, 1.6, -1.0, 1.0], "max_speed": 0.2, "collision_distance": 0.0,
        "spec": "F r1.G", "robots": [{"name": "r1", "start": list(start)}],
        "regions": {"G": region},
    }
    return scenario_from_dict(d)


def reach(sc):
    """Algorithm 2 (Simulation.qp_control) until the goal: (step or None, rungs)."""
    sim = Simulation(sc, record=False)
    rungs = {}
    for t in range(sc.max_steps):
        r = sim.qp_control()
        rungs[r.rung] = rungs.get(r.rung, 0) + 1
        sim.step(r.u)
        if sim.task.prefix_done:
            return t + 1, rungs
    return None, rungs


@pytest.mark.parametrize("angle", [0.2, 0.0])
def test_issue_ellipse_goal_is_reached_on_the_hard_rung(angle):
    """The issue's map: braked forever after 192 hard steps."""
    sc = one_robot("single_integrator", (-1.2, 0.3),
                   {"shape": "ellipse", "center": [1.0, -0.1], "axes": [0.3, 0.225],
                    "angle": angle})
    step, rungs = reach(sc)
    assert step is not None and set(rungs) == {"hard"}, rungs


@pytest.mark.parametrize("dynamics, aspect", [
    (d, a) for d in ("single_integrator", "unicycle") for a in (1.0, 2.0, 3.0, 5.0)
] + [("unicycle-robotarium", 1.0), ("unicycle-robotarium", 5.0)])
def test_ellipse_goals_of_every_aspect_and_rotation_are_reached_from_all_around(
        dynamics, aspect):
    a = 0.3
    failures = []
    for angle in (0.0, 0.2, math.pi / 4, math.pi / 2, 2.5):
        region = {"shape": "ellipse", "center": [0.1, 0.0], "axes": [a, a / aspect],
                  "angle": angle}
        for k in range(8):
            ang = 2 * math.pi * k / 8
            start = [0.1 + 0.85 * math.cos(ang), 0.75 * math.sin(ang)]
            if dynamics.startswith("unicycle"):
                start.append(ang + 0.5)  # facing away-ish: the robot has to turn
            step, rungs = reach(one_robot(dynamics, start, region))
            if step is None or set(rungs) != {"hard"}:
                failures.append((angle, k, step, rungs))
    assert not failures


def test_ellipse_unsafe_set_keeps_the_discrete_time_guarantee():
    """An ellipse of aspect 5 as the unsafe set, nominal input straight through it:
    ``h(x') >= (1 - alpha dt) h(x)`` at every step, on the hard rung."""
    for dyn in (Unicycle(max_speed=0.2, dt=DT), robotarium_unicycle(DT)):
        for angle in (0.0, 0.7, math.pi / 2):
            bar = Ellipse(0, [0.0, 0.0], [0.3, 0.06], angle)
            qp = CBFQP(dyn, DT, alpha=1.0)
            for y in (0.0, 0.03):
                x = np.array([[-0.6, y, 0.0]])
                h = bar.value(dyn.point(x))[0]
                for _ in range(120):
                    r = qp.project(x, np.array([[0.2, 0.0]]), [SafetyTerm(bar.negated())])
                    assert r.rung == "hard"
                    x = dyn.step(x, dyn.saturate(x, r.u), DT)
                    h1 = -bar.value(dyn.point(x))[0]
                    assert h1 >= (1 - DT) * -h - 1e-9
                    h = -h1


def test_goal_metric_has_the_sign_of_h():
    """The env's shaping and observation read the metric: same sign as h, same zero set."""
    rng = np.random.default_rng(2)
    P = rng.uniform(-1.5, 1.5, (2000, 1, 2))
    for bar in (Ellipse(0, [0.1, -0.2], [0.5, 0.1], 0.7), Disc(0, [0.3, 0.0], 0.2),
                Ellipse(0, [0.0, 0.0], [0.3, 0.225], 0.2).negated()):
        for p in P:
            h = bar.value(p)[0]
            m = bar.metric(p)[0][0]
            assert np.sign(h) == np.sign(m)
