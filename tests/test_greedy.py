import numpy as np
import pytest

from agents import GreedyParallelPolicy, GreedyPolicy, make_policy
from agents.cli import main, run_scenario
from agents.greedy import DEFAULT_MARGIN, GreedyController
from cbf_envs.env import LassoEnv
from cbf_envs.parallel import parallel_env
from cbf_envs.scenario import scenario_from_dict
from shields.wrappers import ParallelShieldWrapper, ShieldWrapper


def _two_robots(spec: str, start1=(-1.0, 0.0)) -> dict:
    return {
        "name": "two", "dynamics": "single_integrator", "dt": 0.05, "max_steps": 400,
        "arena": [-1.6, 1.6, -1.0, 1.0], "max_speed": 0.2, "collision_distance": 0.0,
        "spec": spec,
        "robots": [{"name": "r1", "start": list(start1)}, {"name": "r2", "start": [1.0, 0.5]}],
        "regions": {
            "A": {"shape": "disc", "center": [0.0, 0.0], "radius": 0.2},
            "B": {"shape": "disc", "center": [1.0, -0.5], "radius": 0.2},
        },
    }


def test_greedy_heads_straight_for_the_goal_at_full_speed():
    env = LassoEnv("surveillance")
    env.reset(seed=0)
    a, state = GreedyPolicy(env).predict(None)
    assert state is None and a.dtype == np.float32 and a.shape == env.action_space.shape
    a = a.reshape(3, 2)
    P = env.sim.points()
    goal = np.asarray(env.scenario.regions["A"].center)  # R1: Gamma = {r3.A}
    to_goal = (goal - P[2]) / np.linalg.norm(goal - P[2])
    assert np.linalg.norm(a[2]) == pytest.approx(1.0, abs=1e-6)  # full speed
    assert a[2] == pytest.approx(to_goal, abs=1e-6)
    assert np.all(a[:2] == 0.0)  # r1, r2 have no goal in R1: they stay


def test_greedy_alone_reaches_a_single_integrator_goal_at_max_speed():
    env = LassoEnv(scenario_from_dict(_two_robots("F r1.A")))
    env.reset(seed=0)
    pol = GreedyPolicy(env)
    start = env.sim.points()[0].copy()
    steps, info = 0, {"reached": False}
    while not info["reached"] and steps < 200:
        _, _, _, _, info = env.step(pol.predict(None)[0])
        steps += 1
    # along x the input limit is the octagon's inradius, max_speed cos(pi/8) = 0.185 m/s
    speed = 0.2 * np.cos(np.pi / 8)
    dist = np.linalg.norm(env.sim.points()[0] - start)
    assert info["reached"] and steps == int(np.ceil(0.8 / (speed * 0.05)))  # 0.8 m to A
    assert dist == pytest.approx(steps * speed * 0.05, rel=1e-6)  # straight, at the limit
    assert np.all(env.sim.points()[1] == [1.0, 0.5])  # r2 idle: it stayed


def test_greedy_negative_goal_literal_heads_away():
    env = LassoEnv(scenario_from_dict(_two_robots("F !r1.A", start1=(0.05, 0.0))))
    env.reset(seed=0)
    a = GreedyPolicy(env).predict(None)[0].reshape(2, 2)
    assert a[0] == pytest.approx([1.0, 0.0], abs=1e-6)  # straight out of A, away from centre


def test_greedy_preposition_moves_idle_robots_to_their_next_goal():
    env = LassoEnv("surveillance")
    env.reset(seed=0)
    a = GreedyPolicy(env, preposition=True).predict(None)[0].reshape(3, 2)
    P, reg = env.sim.points(), env.scenario.regions
    # R1 names only r3; r1 and r2 head for their goals of R4 = {r1.A, r2.B}
    for i, region in ((0, "A"), (1, "B"), (2, "A")):
        d = np.asarray(reg[region].center) - P[i]
        assert a[i] == pytest.approx(d / np.linalg.norm(d), abs=1e-6)
    assert np.all(GreedyPolicy(env).predict(None)[0].reshape(3, 2)[:2] == 0.0)


def test_greedy_reads_through_wrappers_and_has_a_parallel_variant():
    env = LassoEnv("surveillance")
    env.reset(seed=0)
    joint = GreedyPolicy(env).predict(None)[0]
    assert np.array_equal(GreedyPolicy(ShieldWrapper(env)).predict(None)[0], joint)
    assert np.array_equal(make_policy("greedy", env).predict(None)[0], joint)
    for penv in (parallel_env("surveillance"), ParallelShieldWrapper(parallel_env("surveillance"))):
        penv.reset(seed=0)
        acts, _ = GreedyParallelPolicy(penv).predict(None)
        assert list(acts) == ["r1", "r2", "r3"]
        assert np.array_equal(np.concatenate([acts[a] for a in acts]), joint)
        penv.step(acts)


def test_greedy_rejects_bad_margin():
    env = LassoEnv("surveillance")
    with pytest.raises(ValueError, match="margin must be"):
        GreedyController(env.sim, margin=-1.0)


def test_greedy_with_shield_completes_surveillance_on_the_hard_rung():
    res = run_scenario("surveillance", "greedy", shield=True)
    ref = run_scenario("surveillance", "baseline", shield=False)["report"]
    rep = res["report"]
    # Algorithm 2: prefix at step 879, 3 cycles; greedy + shield: 678 and 7 (Robotarium
    # limits with the wheel rows of 2026-12-25: 877 / 747 with the earlier rows; 698 and
    # 8 before the Robotarium limits)
    assert rep.prefix_done_step is not None and rep.prefix_done_step < ref.prefix_done_step
    assert ref.cycles >= 3 and rep.cycles >= 2 * ref.cycles
    assert res["cost"] == 0 and res["collisions"] == 0
    assert res["shield_rungs"] == {"hard": 6000}


def test_greedy_alone_is_unsafe_on_surveillance():
    res = run_scenario("surveillance", "greedy", shield=False, steps=3000)
    assert res["report"].prefix_done_step is not None and res["cost"] > 0


def test_cli_run_and_evaluate_greedy(capsys):
    assert main(["run", "surveillance", "--policy", "greedy", "--shield", "--steps", "300"]) == 0
    assert "policy greedy + shield" in capsys.readouterr().out
    assert main(["evaluate", "surveillance", "--policy", "greedy-preposition", "--shield",
                 "--episodes", "1", "--steps", "100"]) == 0
    assert "greedy-preposition" in capsys.readouterr().out


def _two_discs(spec: str, starts, conn=None) -> dict:
    d = _two_robots(spec)
    d["robots"] = [{"name": n, "start": list(p)} for n, p in zip(("r1", "r2"), starts, strict=True)]
    d["collision_distance"] = 0.1
    if conn is not None:
        d["propositions"] = {"conn": {"kind": "connectivity", "robots": ["r1", "r2"],
                                      "delta1": conn[0], "delta2": conn[1]}}
    return d


def test_greedy_lookahead_aims_at_the_entry_point_towards_the_next_goal():
    """r1 heads for A with B next: it aims at A's point that minimises the way in plus
    the way on to B, not at A's centre."""
    sc = scenario_from_dict(_two_robots("GF r1.A & GF r1.B", start1=(0.0, 0.8)))
    env = LassoEnv(sc)
    env.reset(seed=0)
    sim = env.sim
    P = sim.points()
    plain = GreedyController(sim, preposition=True).control()[0]
    ahead = GreedyController(sim, preposition=True, lookahead=True).control()[0]
    c, r = np.asarray(sc.regions["A"].center), sc.regions["A"].radius
    cb, rb = np.asarray(sc.regions["B"].center), sc.regions["B"].radius
    th = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    Q = c + (r - DEFAULT_MARGIN - 0.003) * np.stack([np.cos(th), np.sin(th)], axis=1)
    q = Q[np.argmin(np.linalg.norm(Q - P[0], axis=1) + np.linalg.norm(Q - cb, axis=1) - rb)]
    want = (q - P[0]) / np.linalg.norm(q - P[0]) * sc.max_speed
    assert ahead == pytest.approx(want, abs=2e-3 * sc.max_speed)
    assert plain == pytest.approx((c - P[0]) / np.linalg.norm(c - P[0]) * sc.max_speed)
    assert np.linalg.norm(ahead - plain) > 0.05 * sc.max_speed


def test_greedy_separation_spreads_the_aims_of_robots_bound_for_one_disc():
    spec = "GF (r1.A & r2.A) & GF (r1.B & r2.B)"
    sc = scenario_from_dict(_two_discs(spec, [(-1.0, 0.05), (-1.0, -0.05)]))
    env = LassoEnv(sc)
    env.reset(seed=0)
    sim = env.sim
    P = sim.points()
    c = np.asarray(sc.regions["A"].center)

    def aims(sep):
        ctl = GreedyController(sim, preposition=True, lookahead=True, separation=sep)
        u = ctl.control()
        for i in range(2):  # each robot moves straight at its aim point
            d = ctl.aims[i] - P[i]
            assert u[i] == pytest.approx(d / np.linalg.norm(d) * sc.max_speed)
            assert np.linalg.norm(ctl.aims[i] - c) < sc.regions["A"].radius - DEFAULT_MARGIN
        return ctl.aims[0], ctl.aims[1]

    close, apart = aims(0.0), aims(0.25)
    assert np.linalg.norm(close[0] - close[1]) < 0.1
    assert np.linalg.norm(apart[0] - apart[1]) >= 0.25


def test_greedy_anticipation_closes_up_before_the_connectivity_row_binds():
    """Near the edge of the connectivity set the two robots' directions tilt towards
    each other; far from it they are the plain greedy directions."""
    spec = "GF (r1.A & r2.B) & G conn"
    sc = scenario_from_dict(_two_discs(spec, [(-1.0, 0.12), (-1.0, -0.12)], conn=(1.0, 0.06)))
    env = LassoEnv(sc)
    env.reset(seed=0)
    sim = env.sim
    plain = GreedyController(sim, preposition=True).control()
    near = GreedyController(sim, preposition=True, anticipate=0.5,
                            anticipate_range=0.2).control()
    assert near[0, 1] < plain[0, 1] and near[1, 1] > plain[1, 1]  # r1 down, r2 up
    np.testing.assert_allclose(np.linalg.norm(near, axis=1), sc.max_speed)
    far = GreedyController(sim, preposition=True, anticipate=0.5,
                           anticipate_range=1e-6).control()
    np.testing.assert_allclose(far, plain)


@pytest.mark.parametrize("option, value", [("separation", -0.1), ("anticipate", float("nan")),
                                           ("anticipate_range", 0.0), ("margin", np.inf)])
def test_greedy_rejects_bad_options(option, value):
    env = LassoEnv("surveillance")
    with pytest.raises(ValueError, match=option):
        GreedyController(env.sim, **{option: value})


def test_greedy_lookahead_with_shield_does_nine_surveillance_cycles_on_the_hard_rung():
    """issue 11's nominal: 9 suffix cycles in 6000 steps (the 9th at step 5992; greedy-
    preposition + shield does 8), cost 0, every step on the hard rung."""
    res = run_scenario("surveillance", "greedy-lookahead", shield=True)
    assert res["report"].cycles >= 9
    assert res["cost"] == 0 and res["collisions"] == 0
    assert res["shield_rungs"] == {"hard": 6000}


_GOAL_SHAPES = {"disc": {"radius": 0.2}, "ellipse": {"axes": [0.25, 0.18]},
                "rectangle": {"size": [0.4, 0.3], "angle": 0.3}}
_UNSAFE_SHAPES = {"disc": {"radius": 0.15}, "ellipse": {"axes": [0.2, 0.12], "angle": 0.5},
                  "rectangle": {"size": [0.25, 0.25]}}


@pytest.mark.parametrize("dynamics", ["single_integrator", "unicycle"])
@pytest.mark.parametrize("unsafe", list(_UNSAFE_SHAPES))
@pytest.mark.parametrize("goal", list(_GOAL_SHAPES))
def test_greedy_lookahead_with_shield_on_every_shape_and_dynamics(goal, unsafe, dynamics):
    """Each shape as goal and as unsafe set, each dynamics: greedy-lookahead + shield
    never enters O (which the way to A grazes: the shield acts) and completes suffix
    cycles; lookahead aims only where both goals are discs, elsewhere its first action
    is plain greedy-preposition's. (A, and its entry point towards B, lie above O's top,
    so no face of O has the way there as its normal: a head-on face is a deadlock for
    every local controller here, Algorithm 2 included. Measured with a rectangle O and
    disc goals: with B below A the entry point falls level with O's left face and
    greedy-lookahead deadlocks where greedy does not; with A level with O, greedy and
    Algorithm 2 deadlock and greedy-lookahead, aiming off-axis, does not.)"""
    d = _two_robots("G !r1.O & GF r1.A & GF r1.B", start1=(-1.2, 0.1))
    d["dynamics"], d["max_steps"] = dynamics, 1500
    d["robots"] = d["robots"][:1]
    if dynamics == "unicycle":
        d["robots"][0]["start"] = [-1.2, 0.1, 0.0]
    d["regions"] = {
        "O": {"shape": unsafe, "center": [-0.5, 0.1], **_UNSAFE_SHAPES[unsafe]},
        "A": {"shape": goal, "center": [0.3, 0.35], **_GOAL_SHAPES[goal]},
        "B": {"shape": goal, "center": [1.1, 0.6], **_GOAL_SHAPES[goal]},
    }
    env = ShieldWrapper(LassoEnv(scenario_from_dict(d)))
    env.reset(seed=0)
    first = make_policy("greedy-lookahead", env).predict(None)[0]
    plain = make_policy("greedy-preposition", env).predict(None)[0]
    assert (np.abs(first - plain).max() > 1e-3) == (goal == "disc")
    pol, cost, corrected = make_policy("greedy-lookahead", env), 0.0, 0
    for _ in range(1500):
        _, _, term, trunc, info = env.step(pol.predict(None)[0])
        cost += info["cost"]
        corrected += info["shield"]["intervened"]
        if term or trunc:
            break
    assert cost == 0.0 and corrected > 0
    assert env.unwrapped.sim.task.cycles >= 1
