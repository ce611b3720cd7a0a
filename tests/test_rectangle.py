"""shape = "rectangle" (cbf_envs/shapes/rectangle.py): barrier, compiled kernel, loader,
goal and unsafe set under the shield, rendering and plotting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbf_envs.scenario import ScenarioError, scenario_from_dict
from cbf_envs.shapes.rectangle import Rectangle, RoundedRectangle, rect_point
from cbf_envs.sim import Simulation
from shields import jit
from shields.barriers import Negated


def rect_dict(spec, rect, dynamics="single_integrator", start=(-1.0, 0.0), **extra):
    d = {
        "name": "rect", "dt": 0.033, "dynamics": dynamics, "spec": spec,
        "arena": [-1.6, 1.6, -1.0, 1.0], "max_speed": 0.2, "collision_distance": 0.0,
        "robots": [{"name": "r1", "start": list(start)}],
        "regions": {"O": {"shape": "rectangle", **rect}},
    }
    return d | extra


RECTS = [
    RoundedRectangle(0, (0.1, -0.2), (0.6, 0.3), 0.4, 0.05),
    RoundedRectangle(1, (-0.3, 0.2), (0.2, 0.5), -1.1, 0.1),  # (rc = half the width)
    RoundedRectangle(0, (0.0, 0.0), (0.4, 0.4), 0.0, 0.2),  # a disc of radius 0.2
    RoundedRectangle(1, (0.5, 0.5), (0.8, 0.2), 2.0, 0.001),
]


def test_rectangle_numpy_twin_matches_kernel_and_finite_differences():
    rng = np.random.default_rng(0)
    for b in RECTS:
        for neg in (False, True):
            t = Negated(b) if neg else b
            kr = t.kernel_rows()
            assert kr.fn is rect_point
            for _ in range(200):
                P = rng.uniform(-1, 1, (2, 2))
                for metric in (False, True):
                    v, J = t.metric(P) if metric else t.evaluate(P)
                    h, gx, gy = rect_point(kr.prm[0], *P[kr.rob[0]], metric)
                    h, g = kr.sgn * h, kr.sgn[0] * np.array([gx, gy])
                    np.testing.assert_allclose(h, v, atol=1e-12)
                    np.testing.assert_allclose(g, J[0, b.robot], atol=1e-12)
                    assert not J[0, 1 - b.robot].any()
                    if metric:  # |grad m| = 1 (a.e.)
                        assert abs(np.linalg.norm(g) - 1) < 1e-12
                    # finite differences of the value
                    e = 1e-6
                    for c in range(2):
                        Q = P.copy()
                        Q[b.robot, c] += e
                        vq = t.metric(Q)[0] if metric else t.value(Q)
                        Q[b.robot, c] -= 2 * e
                        vm = t.metric(Q)[0] if metric else t.value(Q)
                        fd = (vq - vm)[0] / (2 * e)
                        if abs(fd - g[c]) > 1e-4:  # only on a kink of the metric
                            assert metric
    # the zero sets agree: h >= 0 iff m >= 0
    for b in RECTS:
        for _ in range(500):
            P = rng.uniform(-1, 1, (2, 2))
            assert (b.value(P)[0] >= 0) == (b.metric(P)[0][0] >= 0)


def test_rectangle_curvature_bounds_hold_for_discrete_steps():
    """h(p + d) >= h(p) + grad h . d - (curvature / 2) |d|^2 with curvature 2 for h and
    0 for -h: the bound the discrete-time margin uses, corners included."""
    rng = np.random.default_rng(1)
    for b in RECTS:
        assert b.curvature[0] == 2.0 and b.neg_curvature[0] == 0.0
        for t, c in ((b, 2.0), (Negated(b), 0.0)):
            for _ in range(3000):
                P = rng.uniform(-1, 1, (2, 2))
                d = rng.normal(size=2) * rng.choice([1e-3, 1e-2, 0.1])
                h, J = t.evaluate(P)
                Q = P.copy()
                Q[b.robot] += d
                assert t.value(Q)[0] >= h[0] + J[0, b.robot] @ d - c / 2 * d @ d - 1e-12


def test_rectangle_loader_keys_bounds_and_round_trip():
    sc = scenario_from_dict(rect_dict("G !r1.O", {"center": [0.2, 0.0], "size": [0.6, 0.3],
                                                  "angle": 0.5, "corner_radius": 0.05}))
    reg = sc.regions["O"]
    assert isinstance(reg.geometry, Rectangle) and reg.size == (0.6, 0.3)
    assert sc.to_dict()["regions"]["O"] == {"shape": "rectangle", "center": [0.2, 0.0],
                                            "size": [0.6, 0.3], "angle": 0.5,
                                            "corner_radius": 0.05}
    assert reg.contains((0.2, 0.0)) and not reg.contains((0.6, 0.0))
    d = scenario_from_dict(rect_dict("G !r1.O", {"center": [0, 0], "size": [0.01, 0.5]}))
    assert d.regions["O"].corner_radius == 0.005  # the default, capped at min(size) / 2
    bad = [
        ({"center": [0, 0]}, r"missing key 'size'"),
        ({"center": [0, 0], "size": [0.3]}, r"'size' must be a list of 2 numbers"),
        ({"center": [0, 0], "size": [0.3, 0.0]}, r"'size' = 0 is out of bounds: it must be in "
                                                 r"\[0.002, 200\] m"),
        ({"center": [0, 0], "size": [0.3, 0.2], "corner_radius": 0.2},
         r"'corner_radius' = 0.2 must be at most half the shorter side, 0.1 m"),
        ({"center": [0, 0], "size": [0.3, 0.2], "corner_radius": 0},
         r"'corner_radius' = 0 is out of bounds"),
        ({"center": [0, 0], "size": [0.3, 0.2], "radius": 1},
         r"unknown key\(s\) \['radius'\] for a rectangle"),
        ({"center": [9, 0], "size": [0.3, 0.2]}, r"entirely outside the arena"),
    ]
    for rect, msg in bad:
        with pytest.raises(ScenarioError, match=msg):
            scenario_from_dict(rect_dict("G !r1.O", rect))


@pytest.mark.parametrize("dynamics", ["single_integrator", "unicycle"])
def test_rectangle_unsafe_set_is_never_entered_by_a_shielded_adversary(dynamics):
    rects = [{"center": [0.0, 0.0], "size": [0.8, 0.3], "angle": 0.3, "corner_radius": 0.01},
             {"center": [0.1, 0.1], "size": [0.3, 0.6], "angle": -0.8, "corner_radius": 0.15}]
    alpha_dt = 0.033
    for rect in rects:
        for k in range(6):
            a = 2 * math.pi * k / 6
            start = [0.9 * math.cos(a), 0.7 * math.sin(a)]
            sim = Simulation(scenario_from_dict(rect_dict("G !r1.O", rect, dynamics, start)),
                             record=False)
            bar = sim.task.safety_terms()[0].barrier
            h = bar.value(sim.points())[0]
            for _ in range(250):
                P = sim.points()
                u_nom = (np.asarray(rect["center"]) - P) * 50.0  # straight at the centre
                res = sim.qp.project(sim.x, u_nom, sim.task.safety_terms(), points=P)
                assert res.rung == "hard"
                sim.step(res.u)
                h1 = bar.value(sim.points())[0]
                assert h1 >= 0 and h1 >= (1 - alpha_dt) * h - 1e-12
                h = h1
            assert h < 0.05  # the adversary did press against the boundary


def test_rectangle_goal_reached_by_algorithm2_from_starts_all_around_on_the_hard_rung():
    rect = {"center": [0.1, 0.0], "size": [0.5, 0.2], "angle": 0.6, "corner_radius": 0.02}
    for k in range(8):
        a = 2 * math.pi * k / 8 + 0.1
        start = [1.2 * math.cos(a), 0.8 * math.sin(a)]
        sim = Simulation(scenario_from_dict(rect_dict("F r1.O", rect, "unicycle", start)),
                         record=False)
        for _ in range(900):
            res = sim.qp_control()
            assert res.rung == "hard"
            if sim.step(res.u).prefix_completed:
                break
        else:
            pytest.fail(f"start {start}: goal rectangle not reached in 900 steps")
        assert sim.scenario.regions["O"].contains(sim.points()[0])


@pytest.mark.skipif(not jit.ENABLED, reason="the compiled kernels are off")
def test_rectangle_rows_stay_on_the_compiled_path(monkeypatch):
    import gymnasium as gym

    import cbf_envs  # noqa: F401
    from agents import LassoQPPolicy
    from shields import ShieldWrapper

    d = rect_dict("G !r1.O & F r1.A & F r2.A",
                  {"center": [0.0, 0.0], "size": [0.5, 0.3], "angle": 0.2})
    d["robots"].append({"name": "r2", "start": [-1.0, 0.6]})
    d["collision_distance"] = 0.15
    d["regions"]["A"] = {"shape": "rectangle", "center": [1.0, 0.0], "size": [0.4, 0.6]}
    sc = scenario_from_dict(d)
    env = ShieldWrapper(gym.make("cbf_envs/Lasso-v0", scenario=sc))
    env.reset(seed=0)
    base = env.unwrapped
    prob = base.sim.qp._problem(base.sim.x, base.sim.task.safety_terms(), None)
    assert prob.srows.compiled and prob.srows.kp and prob.jrows is not None

    def slow(*a, **k):
        raise AssertionError("a rectangle row fell back to the numpy path")

    for m in ("evaluate", "value", "metric", "metric_value"):
        monkeypatch.setattr(RoundedRectangle, m, slow)
    policy = LassoQPPolicy(base)
    for t in range(60):
        a = env.action_space.sample() if t % 2 else policy.predict(None)[0]
        _, _, term, trunc, info = env.step(a)
        assert info["cost"] == 0
        if term or trunc:
            break


def test_rectangle_renders_and_plots(tmp_path):
    import imageio.v3 as iio

    from cbf_envs.plot import plot_run
    from cbf_envs.render import Renderer
    from cbf_envs.task import Task

    rect = {"center": [0.2, 0.1], "size": [0.6, 0.3], "angle": 0.5, "corner_radius": 0.05}
    sc = scenario_from_dict(rect_dict("G !r1.O & F r1.O2", rect,
                                      regions={"O": {"shape": "rectangle", **rect},
                                               "O2": {"shape": "rectangle",
                                                      "center": [-0.5, -0.5],
                                                      "size": [0.3, 0.3]}}))
    poly = sc.regions["O"].geometry.outline()  # the drawn outline is the zero set of h
    bar = sc.regions["O"].barrier(0, "_")
    assert max(abs(bar.value(p[None])[0]) for p in poly) < 1e-12
    r = Renderer(sc, size=(320, 200))
    img = r.frame(sc.initial_state(), [], 0, Task(sc))
    r.close()
    assert img.shape == (200, 320, 3)
    # the unsafe rectangle is drawn red (its hatch/edge) and differs from the empty arena
    red = (img[..., 0] > 150) & (img[..., 1] < 120) & (img[..., 2] < 120)
    assert red.sum() > 50
    sim = Simulation(sc)
    for _ in range(5):
        sim.step(sim.qp_control().u)
    out = plot_run(sc, sim.trajectory(), None, tmp_path / "rect.png")
    png = iio.imread(out)
    assert png.ndim == 3 and png.shape[0] > 100


def test_shape_distance_is_the_barrier_metric_or_a_lower_bound():
    """The planner's distance (``Shape.distance``): exact for discs and rectangles (the
    barrier's own metric), a lower bound of the Euclidean distance outside an ellipse.
    """
    from cbf_envs.shapes.disc import Disc
    from cbf_envs.shapes.ellipse import Ellipse

    rng = np.random.default_rng(4)
    pts = rng.uniform(-1.0, 1.0, (400, 2))
    for shape in (Rectangle((0.1, -0.2), (0.6, 0.3), 0.4, 0.05),
                  Rectangle((0.0, 0.1), (0.2, 0.9), -1.0, 0.1), Disc((0.2, 0.1), 0.3)):
        b = shape.barrier(0, "O")
        ref = np.array([b.metric(p[None])[0][0] for p in pts])
        np.testing.assert_allclose(shape.distance(pts), ref, atol=1e-12)
        assert shape.distance(pts.reshape(20, 20, 2)).shape == (20, 20)
    e = Ellipse((0.1, 0.0), (0.5, 0.2), 0.7)
    inside = np.array([e.contains(p) for p in pts])
    d = e.distance(pts)
    assert np.array_equal(d > 0, inside)
    # outside: the distance to a dense sample of the boundary is at least the value
    t = np.linspace(0, 2 * np.pi, 4000)
    co, si = np.cos(0.7), np.sin(0.7)
    bd = np.stack([0.5 * np.cos(t), 0.2 * np.sin(t)], 1) @ np.array([[co, si], [-si, co]])
    bd += (0.1, 0.0)
    true = np.min(np.linalg.norm(pts[:, None] - bd[None], axis=2), axis=1)
    assert np.all(-d[~inside] <= true[~inside] + 1e-3)
    assert Rectangle((0, 0), (0.6, 0.3)).inradius() == 0.15


def test_planner_detours_around_a_rectangle_wall_to_a_rectangle_goal():
    """A rectangle as goal and as unsafe set on the planner reference's path: the wall
    stands between the start and the goal, the plan goes around it, and the planner
    tracked through the shield reaches the goal with zero cost.
    """
    from cbf_envs.planner import plan_lasso
    from cbf_envs.trap_maps import reference_solves

    d = rect_dict("G !r1.W & F r1.O", {"center": [0.9, 0.0], "size": [0.3, 0.3]},
                  start=(-0.9, 0.0))
    d["regions"]["W"] = {"shape": "rectangle", "center": [0.0, 0.0], "size": [0.1, 1.2],
                         "angle": 0.0, "corner_radius": 0.03}
    sc = scenario_from_dict(d)
    ok, why, plans = plan_lasso(sc)
    assert ok, why
    path = np.asarray(plans[0]["r1"])
    assert np.max(np.abs(path[:, 1])) > 0.6  # around the wall, whose ends are at |y| = 0.6
    wall = sc.regions["W"].geometry
    assert np.all(wall.distance(path) < 0)
    solved, why = reference_solves(sc, 3000)
    assert solved, why
