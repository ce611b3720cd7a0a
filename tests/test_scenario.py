"""The scenario loader of ``cbf_envs.scenario``: built-ins, malformed input, a user TOML."""

import copy
import re

import numpy as np
import pytest

from agents.lasso_qp import LassoQPController
from cbf_envs.scenario import (
    Scenario,
    ScenarioError,
    builtin_scenarios,
    load_scenario,
    scenario_from_dict,
)
from cbf_envs.sim import Simulation
from cbf_envs.spec import Literal
from shields.barriers import Connectivity, Disc, Ellipse


def base_dict():
    """A small valid scenario (two single integrators, a goal, an obstacle, conn)."""
    return {
        "name": "tiny",
        "dynamics": "single_integrator",
        "dt": 0.033,
        "max_steps": 500,
        "arena": [-1.0, 1.0, -1.0, 1.0],
        "max_speed": 0.2,
        "collision_distance": 0.1,
        "spec": "F r1.A & G (!r1.O & !r2.O & conn)",
        "robots": [{"name": "r1", "start": [-0.5, 0.1]}, {"name": "r2", "start": [-0.5, -0.1]}],
        "regions": {
            "A": {"shape": "disc", "center": [0.5, 0.0], "radius": 0.15},
            "O": {"shape": "ellipse", "center": [0.0, 0.5], "axes": [0.2, 0.1], "angle": 0.3},
        },
        "propositions": {
            "conn": {"kind": "connectivity", "robots": ["r1", "r2"], "delta1": 0.0,
                     "delta2": 0.5},
        },
        "priority": {"!r1.O": 10.0},
    }


def test_builtin_scenarios_lists_the_shipped_files():
    assert {"surveillance", "corridor", "priority"} <= set(builtin_scenarios())


@pytest.mark.parametrize("name", builtin_scenarios())
def test_load_scenario_every_builtin_loads(name):
    sc = load_scenario(name)
    assert isinstance(sc, Scenario)
    assert sc.name == name and sc.source == f"builtin:{name}"
    assert sc.starts.shape == (sc.n, 3 if sc.dynamics_kind == "unicycle" else 2)
    lasso = sc.lasso()
    assert len(lasso.objectives) >= 1
    for prop in sc.spec.propositions():
        assert sc.barrier(prop).k == 1


@pytest.mark.parametrize("name", builtin_scenarios())
def test_scenario_to_dict_roundtrips(name):
    sc = load_scenario(name)
    again = scenario_from_dict(sc.to_dict(), source=sc.source)
    for f in ("name", "dynamics_kind", "dt", "max_steps", "arena", "max_speed",
              "collision_distance", "spec_text", "robots", "regions", "named", "priority",
              "cbf"):
        assert getattr(again, f) == getattr(sc, f), f
    np.testing.assert_array_equal(again.starts, sc.starts)


def test_scenario_from_dict_builds_barriers_of_propositions():
    sc = scenario_from_dict(base_dict())
    assert sc.robots == ("r1", "r2")
    assert isinstance(sc.barrier("r1.A"), Disc)
    assert isinstance(sc.barrier("r2.O"), Ellipse)
    conn = sc.barrier("conn")
    assert isinstance(conn, Connectivity) and (conn.i, conn.j) == (0, 1)
    assert sc.priority == {"!r1.O": 10.0}
    assert set(sc.propositions()) == {"r1.A", "r1.O", "r2.A", "r2.O", "conn"}
    with pytest.raises(ScenarioError, match="unknown proposition 'r3.A'"):
        sc.barrier("r3.A")


def test_scenario_defaults_apply():
    d = base_dict()
    for k in ("dt", "max_steps", "arena", "max_speed", "collision_distance", "dynamics"):
        del d[k]
    sc = scenario_from_dict(d)
    assert (sc.dt, sc.max_steps, sc.max_speed) == (0.033, 6000, 0.2)
    assert sc.arena == (-1.6, 1.6, -1.0, 1.0)
    assert sc.dynamics_kind == "single_integrator"
    assert sc.cbf.composite is True and sc.cbf.solver == "daqp"


def _set(path, value):
    """A mutator of base_dict(): set (or, with value DELETE, remove) a nested key."""
    def mutate(d):
        node = d
        for key in path[:-1]:
            node = node[key]
        if value is DELETE:
            del node[path[-1]]
        else:
            node[path[-1]] = value
    return mutate


DELETE = object()

MALFORMED = {  # case -> (mutation of base_dict(), message regex)
    "unknown_robot_in_spec": (
        _set(("spec",), "F r3.A & G conn"),
        r"spec uses unknown robot 'r3' in 'r3.A'; robots",
    ),
    "unknown_region_in_spec": (
        _set(("spec",), "F r1.Z"),
        r"spec uses unknown region 'Z' in 'r1.Z'; regions: \['A', 'O'\]",
    ),
    "unknown_named_proposition": (
        _set(("spec",), "G link"),
        r"'link', which is neither 'robot.region' nor a \[propositions\]",
    ),
    "start_outside_arena": (
        _set(("robots", 0, "start"), [1.5, 0.0]),
        r"robots\[0\]: start \[1.5, 0.0\] is outside the arena",
    ),
    "start_in_unsafe_set": (
        _set(("robots", 0, "start"), [0.0, 0.5]),
        r"start violates the safety literal !r1.O of G",
    ),
    "start_disconnected": (
        _set(("robots", 1, "start"), [0.5, -0.8]),
        r"start violates the safety literal conn of G",
    ),
    "overlapping_robots": (
        _set(("robots", 1, "start"), [-0.5, 0.05]),
        r"robots overlap at the start: dist\(r1,r2\) is closer than collision_distance = 0.1 m",
    ),
    "duplicate_robot": (
        _set(("robots", 1, "name"), "r1"),
        r"robots\[1\]: duplicate robot name 'r1'",
    ),
    "bad_shape": (
        _set(("regions", "A", "shape"), "square"),
        r"\[regions.A\]: unknown shape 'square'; use one of 'disc', 'ellipse'",
    ),
    "negative_radius": (
        _set(("regions", "A", "radius"), -0.1),
        r"\[regions.A\]: 'radius' must be > 0, got -0.1",
    ),
    "zero_ellipse_axis": (
        _set(("regions", "O", "axes"), [0.2, 0.0]),
        r"\[regions.O\]: 'axes' must both be > 0",
    ),
    "disc_with_axes": (
        _set(("regions", "A", "axes"), [0.1, 0.1]),
        r"\[regions.A\]: unknown key\(s\) \['axes'\] for a disc",
    ),
    "bad_center": (
        _set(("regions", "A", "center"), [0.5]),
        r"'center' must be a list of 2 numbers, got \[0.5\]",
    ),
    "unknown_dynamics": (
        _set(("dynamics",), "car"),
        r"unknown dynamics 'car'; use one of 'single_integrator', 'unicycle'",
    ),
    "missing_spec": (
        _set(("spec",), DELETE),
        r"missing key 'spec' \(an LTL_robotic formula string\)",
    ),
    "spec_outside_fragment": (
        _set(("spec",), "F r1.A | G conn"),
        r"<dict>: spec: .*'\|'",
    ),
    "unknown_top_level_key": (
        _set(("speed",), 0.3),
        r"unknown key\(s\) \['speed'\]; allowed:",
    ),
    "bad_priority_key": (
        _set(("priority",), {"r1.A &": 2.0}),
        r"\[priority\] key 'r1.A &' is not a literal",
    ),
    "priority_key_not_in_spec": (
        _set(("priority",), {"!r2.A": 2.0}),
        r"\[priority\] '!r2.A' is not a literal of the spec",
    ),
    "priority_weight_not_positive": (
        _set(("priority",), {"!r1.O": 0.0}),
        r"\[priority\] '!r1.O' must be a weight > 0, got 0.0",
    ),
    "connectivity_unknown_robot": (
        _set(("propositions", "conn", "robots"), ["r1", "r9"]),
        r"\[propositions.conn\]: 'robots' must name two robots"
        r" of \['r1', 'r2'\], got \['r1', 'r9'\]",
    ),
    "connectivity_same_robot": (
        _set(("propositions", "conn", "robots"), ["r1", "r1"]),
        r"'robots' must be two different robots",
    ),
    "connectivity_bad_delta2": (
        _set(("propositions", "conn", "delta2"), 0.0),
        r"'delta2' must be > 0, got 0.0",
    ),
    "connectivity_unknown_kind": (
        _set(("propositions", "conn", "kind"), "distance"),
        r"unknown kind 'distance'; supported: 'connectivity'",
    ),
    "negative_dt": (
        _set(("dt",), -0.01),
        r"'dt' must be > 0, got -0.01",
    ),
    "string_max_speed": (
        _set(("max_speed",), "fast"),
        r"'max_speed' must be a finite number, got 'fast'",
    ),
    "bool_max_steps": (
        _set(("max_steps",), True),
        r"'max_steps' must be a positive integer, got True",
    ),
    "inverted_arena": (
        _set(("arena",), [1.0, -1.0, -1.0, 1.0]),
        r"'arena' must be \[xmin, xmax, ymin, ymax\] with min < max",
    ),
    "no_robots": (
        _set(("robots",), []),
        r"needs at least one \[\[robots\]\] entry",
    ),
    "robot_name_not_identifier": (
        _set(("robots", 0, "name"), "robot 1"),
        r"name 'robot 1' must be an identifier",
    ),
    "cbf_unknown_key": (
        _set(("cbf",), {"gama": 0.1}),
        r"\[cbf\] unknown key\(s\) \['gama'\]",
    ),
    "cbf_bad_rho": (
        _set(("cbf",), {"rho": 1.0}),
        r"'rho' must be in \[0, 1\), got 1.0",
    ),
    "cbf_bad_gamma": (
        _set(("cbf",), {"gamma": -0.1}),
        r"'gamma' must be > 0, got -0.1",
    ),
    "cbf_bad_composite": (
        _set(("cbf",), {"composite": "yes"}),
        r"'composite' must be true or false",
    ),
    "priority_not_a_table": (
        _set(("priority",), ["!r1.O", 2.0]),
        r"\[priority\] must be a table of literal = weight",
    ),
    "propositions_not_a_table": (
        _set(("propositions",), 3),
        r"\[propositions\] must be a table of tables",
    ),
    "bad_reach_order": (
        _set(("reach_order",), [1]),
        r"'reach_order' must be a permutation of 0..0, got \[1\]",
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_scenario_from_dict_malformed_raises(case):
    mutate, msg = MALFORMED[case]
    d = copy.deepcopy(base_dict())
    mutate(d)
    with pytest.raises(ScenarioError, match=msg):
        scenario_from_dict(d)


def test_scenario_error_is_value_error():
    assert issubclass(ScenarioError, ValueError)


def test_scenario_unicycle_lookahead_point_outside_arena_raises():
    d = base_dict()
    d["dynamics"] = "unicycle"
    d["robots"][0]["start"] = [0.97, 0.1, 0.0]  # base inside, look-ahead point at x = 1.02
    with pytest.raises(ScenarioError, match=r"robot 'r1' starts outside the arena"):
        scenario_from_dict(d)
    d["robots"][0]["start"] = [0.97, 0.1, np.pi]  # facing inwards: fine
    d["robots"][1]["start"] = [0.97, -0.1, np.pi]
    assert scenario_from_dict(d).n == 2


def test_load_scenario_bad_toml_syntax_raises(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text('name = "broken"\nspec = "F r1.A\n')
    with pytest.raises(ScenarioError, match=r"broken.toml: not valid TOML"):
        load_scenario(p)


def test_load_scenario_missing_file_raises(tmp_path):
    msg = r"no scenario '.*nope.toml': not a built-in \(.*surveillance.*\)"
    with pytest.raises(ScenarioError, match=msg):
        load_scenario(tmp_path / "nope.toml")


def test_load_scenario_directory_raises(tmp_path):
    with pytest.raises(ScenarioError, match="is a directory; give a .toml file"):
        load_scenario(tmp_path)


def test_load_scenario_toml_message_names_the_file(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('spec = "F r1.A"\n[[robots]]\nname = "r1"\nstart = [0.0, 0.0]\n')
    with pytest.raises(ScenarioError, match=r"mine.toml: spec uses unknown region 'A'"):
        load_scenario(p)


USER_TOML = """
name = "user_visit"
dynamics = "unicycle"
dt = 0.033
max_steps = 2000
arena = [-1.6, 1.6, -1.0, 1.0]
max_speed = 0.2
collision_distance = 0.15
projection_distance = 0.05
spec = "F (r1.A & r2.A) & G (conn & !r1.O & !r2.O)"

[cbf]
gamma = 0.1
rho = 0.5
alpha = 1.0
composite = true

[[robots]]
name = "r1"
start = [-1.2, -0.5, 0.0]

[[robots]]
name = "r2"
start = [-1.2, -0.2, 0.0]

[regions.A]
shape = "disc"
center = [0.9, 0.3]
radius = 0.3

[regions.O]
shape = "ellipse"
center = [0.0, 0.0]
axes = [0.3, 0.15]
angle = 0.0

[propositions.conn]
kind = "connectivity"
robots = ["r1", "r2"]
delta1 = 0.5
delta2 = 0.1

[priority]
"!r1.O" = 1000.0
"!r2.O" = 1.0
"""


def test_user_toml_loads_and_reaches_first_objective(tmp_path):
    p = tmp_path / "user.toml"
    p.write_text(USER_TOML)
    sc = load_scenario(p)
    assert sc.name == "user_visit" and sc.source == str(p)
    assert sc.dynamics_kind == "unicycle" and sc.starts.shape == (2, 3)
    assert sc.priority == {"!r1.O": 1000.0, "!r2.O": 1.0}
    assert sc.cbf.gamma == 0.1
    sim = Simulation(sc)
    ctl = LassoQPController(sim)
    goal = sim.task.objective.gamma
    assert goal and not sim.task.holds(goal, sim.points())
    reached = None
    for k in range(sc.max_steps):
        ev = sim.step(ctl.control())
        assert ctl.last.rung == "hard"
        assert ev.cost == 0.0
        if ev.switched:
            reached = k
            break
    assert reached is not None, "first objective not reached within max_steps"
    assert ev.reached_index == 0
    P = sim.points()
    assert sim.task.holds(goal, P)
    assert all(sc.barrier("r1.A").value(P) >= 0) and all(sc.barrier("r2.A").value(P) >= 0)


@pytest.mark.parametrize(
    "cbf, message",
    [
        ({"stall_steps": 2.5}, "'stall_steps' must be a positive integer, got 2.5"),
        ({"stall_steps": 0}, "'stall_steps' must be a positive integer"),
        ({"solver": "gurobi"}, "'solver' 'gurobi' is not an installed QP backend"),
    ],
)
def test_scenario_cbf_values_checked_at_load(cbf, message):
    from cbf_envs.scenario import ScenarioError, load_scenario, scenario_from_dict

    d = load_scenario("priority").to_dict()
    d["cbf"].update(cbf)
    with pytest.raises(ScenarioError, match=message):
        scenario_from_dict(d)


# -- issue 10: bounds, alpha * dt, team size, names, unknown keys --------------------------
def _surveillance_text(old: str, new: str) -> str:
    from importlib import resources

    text = (resources.files("cbf_envs") / "scenarios" / "surveillance.toml").read_text()
    assert old in text
    return text.replace(old, new, 1)


def test_load_scenario_alpha_dt_at_least_one_raises(tmp_path):
    p = tmp_path / "dt2.toml"  # sed 's/^dt = 0.033/dt = 2.0/' surveillance.toml
    p.write_text(_surveillance_text("\ndt = 0.033\n", "\ndt = 2.0\n"))
    msg = (r"\[cbf\] alpha \* dt = 1 \* 2 = 2 must be < 1: the discrete-time guarantee "
           r"h\(x'\) >= \(1 - alpha dt\) h\(x\).*lower alpha below 0.5 1/s or dt to at most 0.5 s")
    with pytest.raises(ScenarioError, match=msg):
        load_scenario(p)
    p.write_text(_surveillance_text("\nalpha = 1.0\n", "\nalpha = 100\n"))
    with pytest.raises(ScenarioError, match=r"alpha \* dt = 100 \* 0.033 = 3.3 must be < 1"):
        load_scenario(p)


def test_scenario_alpha_dt_just_below_one_loads():
    d = base_dict()
    d["cbf"] = {"alpha": 30.0}  # 30 * 0.033 = 0.99
    assert scenario_from_dict(d).cbf.alpha == 30.0


def _robots(n):
    return [{"name": f"r{k + 1}", "start": [-0.95 + 0.12 * (k % 16), -0.95 + 0.12 * (k // 16)]}
            for k in range(n)]


BAD_INPUT = {  # case -> (mutation of base_dict(), message regex); each accepted or crashed before
    "ellipse_axis_tiny": (  # ZeroDivisionError
        _set(("regions", "O", "axes"), [1e-308, 0.1]),
        r"\[regions.O\]: 'axes' = 1e-308 is out of bounds: it must be in \[0.001, 100\] m",
    ),
    "ellipse_axis_huge": (  # OverflowError
        _set(("regions", "O", "axes"), [1e308, 0.1]),
        r"'axes' = 1e\+308 is out of bounds: it must be in \[0.001, 100\] m",
    ),
    "radius_huge": (
        _set(("regions", "A", "radius"), 1e308),
        r"\[regions.A\]: 'radius' = 1e\+308 is out of bounds: it must be in \[0.001, 100\] m",
    ),
    "collision_distance_huge": (
        _set(("collision_distance",), 1e308),
        r"'collision_distance' = 1e\+308 is out of bounds: it must be in \[0, 10\] m",
    ),
    "max_speed_huge": (  # passed check, then run overflowed
        _set(("max_speed",), 1e300),
        r"'max_speed' = 1e\+300 is out of bounds: it must be in \[0.001, 10\] m/s",
    ),
    "reach_order_mixed_types": (  # TypeError in sorted()
        _set(("reach_order",), ["a", 0]),
        r"'reach_order' must be a permutation of 0..0, got \['a', 0\] \(a list of integers\)",
    ),
    "reach_order_bool": (
        _set(("reach_order",), [False]),
        r"'reach_order' must be a permutation of 0..0",
    ),
    "too_many_robots": (  # run --shield allocated 7.6 GiB
        _set(("robots",), _robots(1000)),
        r"1000 robots; the shield holds at most 128 .*7.5 GiB at N = 1000\); split the team",
    ),
    "robots_unknown_key": (
        _set(("robots", 0, "speed"), 0.3),
        r"robots\[0\]: unknown key\(s\) \['speed'\]; allowed: \['name', 'start'\]",
    ),
    "propositions_unknown_key": (
        _set(("propositions", "conn", "delta3"), 0.3),
        r"\[propositions.conn\]: unknown key\(s\) \['delta3'\]; allowed: "
        r"\['delta1', 'delta2', 'kind', 'robots'\]",
    ),
    "priority_weight_inf": (
        _set(("priority",), {"!r1.O": float("inf")}),
        r"\[priority\] '!r1.O' must be a weight > 0, got inf \(a finite number\)",
    ),
    "priority_weight_nan": (
        _set(("priority",), {"!r1.O": float("nan")}),
        r"\[priority\] '!r1.O' must be a weight > 0, got nan",
    ),
    "priority_weight_negative": (
        _set(("priority",), {"!r1.O": -2.0}),
        r"\[priority\] '!r1.O' must be a weight > 0, got -2.0",
    ),
    "priority_weight_huge": (
        _set(("priority",), {"!r1.O": 1e30}),
        r"\[priority\]: '!r1.O' = 1e\+30 is out of bounds: it must be in \[0.001, 1e\+08\]",
    ),
    "name_not_a_string": (
        _set(("name",), 3),
        r"'name' must be a string, got 3",
    ),
    "description_not_a_string": (
        _set(("description",), ["x"]),
        r"'description' must be a string, got \['x'\]",
    ),
    "spec_not_a_string": (
        _set(("spec",), 7),
        r"'spec' must be an LTL_robotic formula string, got 7",
    ),
    "disc_outside_arena": (
        _set(("regions", "A", "center"), [5.0, 0.0]),
        r"\[regions.A\]: the region lies entirely outside the arena \[-1.0, 1.0, -1.0, 1.0\]",
    ),
    "ellipse_outside_arena": (
        _set(("regions", "O", "center"), [0.0, -1.25]),
        r"\[regions.O\]: the region lies entirely outside the arena",
    ),
    "dt_tiny": (
        _set(("dt",), 1e-9),
        r"'dt' = 1e-09 is out of bounds: it must be in \[0.0001, 0.5\] s",
    ),
    "dt_large": (
        _set(("dt",), 0.9),  # alpha * dt < 1 with the default alpha, still absurd
        r"'dt' = 0.9 is out of bounds: it must be in \[0.0001, 0.5\] s",
    ),
    "alpha_tiny": (
        _set(("cbf",), {"alpha": 1e-9}),
        r"'\[cbf\] alpha' = 1e-09 is out of bounds: it must be in \[0.001, 1000\] 1/s",
    ),
    "gamma_huge": (
        _set(("cbf",), {"gamma": 1e9}),
        r"\[cbf\]: 'gamma' = 1e\+09 is out of bounds: it must be in \[0.0001, 100\]",
    ),
    "wall_weight_huge": (
        _set(("cbf",), {"wall_weight": 1e300}),
        r"'wall_weight' = 1e\+300 is out of bounds",
    ),
    "stall_steps_huge": (
        _set(("cbf",), {"stall_steps": 10**12}),
        r"'stall_steps' = 1000000000000 is out of bounds: it must be in \[1, 1000000\] steps",
    ),
    "max_steps_huge": (
        _set(("max_steps",), 10**9),
        r"'max_steps' = 1000000000 is out of bounds: it must be in \[1, 1000000\] steps",
    ),
    "max_speed_huge_int": (  # an int beyond float range
        _set(("max_speed",), 10**400),
        r"'max_speed' must be a finite number, got 1000",
    ),
    "arena_huge": (
        _set(("arena",), [-1e300, 1e300, -1.0, 1.0]),
        r"'arena' = -1e\+300 is out of bounds: it must be in \[-100, 100\] m",
    ),
    "arena_too_narrow": (
        _set(("arena",), [-1.0, 1.0, -0.01, 0.01]),
        r"'arena' \[-1.0, 1.0, -0.01, 0.01\] is narrower than 0.1 m",
    ),
    "center_huge": (
        _set(("regions", "A", "center"), [1e200, 0.0]),
        r"\[regions.A\]: 'center' = 1e\+200 is out of bounds",
    ),
    "angle_huge": (
        _set(("regions", "O", "angle"), 1e20),
        r"\[regions.O\]: 'angle' = 1e\+20 is out of bounds: it must be in \[-2pi, 2pi\] rad",
    ),
    "start_heading_huge": (
        _set(("robots", 0, "start"), [-0.5, 0.1, 1e300]),
        r"robots\[0\]: 'start\[2\] \(theta\)' = 1e\+300 is out of bounds",
    ),
    "delta2_huge": (
        _set(("propositions", "conn", "delta2"), 1e300),
        r"\[propositions.conn\]: 'delta2' = 1e\+300 is out of bounds",
    ),
    "projection_distance_huge": (
        _set(("projection_distance",), 1e6),
        r"'projection_distance' = 1e\+06 is out of bounds: it must be in \[0.001, 1\] m",
    ),
    "max_angular_speed_tiny": (
        _set(("max_angular_speed",), 1e-300),
        r"'max_angular_speed' = 1e-300 is out of bounds",
    ),
    "region_name_non_ascii": (
        _set(("regions", "Zé"), {"shape": "disc", "center": [0.0, -0.5], "radius": 0.1}),
        r"\[regions.Zé\]: region name must be an identifier \[A-Za-z_\]\[A-Za-z0-9_\]\* "
        r"\(ASCII",
    ),
    "robot_name_non_ascii": (
        _set(("robots", 1, "name"), "rö"),
        r"robots\[1\]: name 'rö' must be an identifier \[A-Za-z_\]\[A-Za-z0-9_\]\* \(ASCII",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUT))
def test_scenario_from_dict_bad_input_raises(case):
    mutate, msg = BAD_INPUT[case]
    d = copy.deepcopy(base_dict())
    mutate(d)
    with pytest.raises(ScenarioError, match=msg):
        scenario_from_dict(d)


@pytest.mark.parametrize("name", ["true", "false", "G", "F", "GF", "FG", "U", "X", "W", "R",
                                  "M", "é", "conn-2", "2conn"])
def test_scenario_named_proposition_unreferenceable_name_raises(name):
    d = base_dict()
    d["spec"] = "F r1.A & G (!r1.O & !r2.O)"  # valid without the named proposition
    d["propositions"] = {name: d["propositions"]["conn"]}
    msg = (r"reserved word of the spec grammar" if name.isalpha() and name.isascii()
           else r"must be an identifier \[A-Za-z_\]\[A-Za-z0-9_\]\* \(ASCII")
    with pytest.raises(ScenarioError, match=rf"\[propositions.{name}\]: .*{msg}"):
        scenario_from_dict(d)


def test_scenario_keyword_region_and_robot_names_are_referenceable():
    # the lexer reads a dotted word as one proposition: r1.G and G.A are fine
    d = base_dict()
    d["regions"]["G"] = d["regions"].pop("A")
    d["robots"][0]["name"] = "true"
    d["propositions"]["conn"]["robots"] = ["true", "r2"]
    d["spec"] = "F true.G & G (!true.O & !r2.O & conn)"
    d["priority"] = {"!true.O": 10.0}
    sc = scenario_from_dict(d)
    assert sc.spec.reach == (frozenset({Literal("true.G")}),)


def test_scenario_team_of_max_robots_loads_and_one_more_raises():
    from cbf_envs.bounds import MAX_ROBOTS

    d = base_dict()
    d["spec"], d["propositions"], d["priority"] = "F r1.A & G !r2.O", {}, {}
    d["robots"] = _robots(MAX_ROBOTS)
    d["regions"]["A"]["center"] = [0.8, 0.9]
    d["regions"]["O"]["center"] = [-0.8, 0.9]
    d["regions"]["A"]["radius"] = 0.05
    d["regions"]["O"]["axes"] = [0.05, 0.03]
    assert scenario_from_dict(d).n == MAX_ROBOTS
    d["robots"] = _robots(MAX_ROBOTS + 1)
    with pytest.raises(ScenarioError, match=rf"{MAX_ROBOTS + 1} robots; the shield holds at "
                                            rf"most {MAX_ROBOTS}"):
        scenario_from_dict(d)


def test_load_scenario_deeply_nested_toml_raises(tmp_path):
    p = tmp_path / "deep.toml"  # tomllib raised RecursionError
    p.write_text("x = " + "[" * 2000 + "]" * 2000 + "\n")
    with pytest.raises(ScenarioError, match=r"deep.toml: not valid TOML for a scenario: "
                                            r"arrays or tables nested too deeply"):
        load_scenario(p)


def test_load_scenario_empty_path_raises():
    with pytest.raises(ScenarioError, match=r"the scenario path is empty; give a built-in"):
        load_scenario("")
    with pytest.raises(ScenarioError, match=r"the scenario path is empty"):
        load_scenario("  ")


def test_load_scenario_binary_file_raises(tmp_path):
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError, match=r"bin.toml: not a UTF-8 text file"):
        load_scenario(p)


def test_scenario_from_dict_not_a_table_raises():
    with pytest.raises(ScenarioError, match=r"a scenario must be a table \(dict\), got \[1\]"):
        scenario_from_dict([1])


def test_scenario_error_message_elides_deep_values():
    d = base_dict()
    v: list = [1.0]
    for _ in range(500):
        v = [v]
    d["max_speed"] = v
    msg = r"'max_speed' must be a finite number, got \[\[\["
    with pytest.raises(ScenarioError, match=msg) as e:
        scenario_from_dict(d)
    assert len(str(e.value)) < 200


@pytest.mark.parametrize("key, value, message", [
    ("bonus", float("nan"), r"bonus must be a finite number, got nan"),
    ("shaping", float("inf"), r"shaping must be a finite number, got inf"),
    ("cost_weight", float("inf"), r"cost_weight must be a finite number, got inf"),
    ("cost_weight", -1.0, r"cost_weight must be >= 0 \(a cost is a penalty\), got -1.0"),
    ("discount", float("nan"), r"discount must be a finite number, got nan"),
    ("discount", 0.0, r"discount must be in \(0, 1\], got 0.0"),
    ("discount", 1.5, r"discount must be in \(0, 1\], got 1.5"),
    ("time_penalty", float("nan"), r"time_penalty must be a finite number, got nan"),
    ("time_penalty", -0.5, r"time_penalty must be >= 0 \(idling must never pay\), got -0.5"),
])
def test_lasso_env_bad_reward_constants_raise(key, value, message):
    from cbf_envs import parallel_env
    from cbf_envs.env import LassoEnv

    with pytest.raises(ValueError, match=message):
        LassoEnv("corridor", **{key: value})
    with pytest.raises(ValueError, match=message):
        parallel_env(scenario="corridor", **{key: value})


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -1.0])
def test_shield_wrapper_bad_correction_penalty_raises(value):
    from cbf_envs.env import LassoEnv
    from shields.wrappers import ShieldWrapper

    with pytest.raises(ValueError, match=r"correction_penalty must be >= 0 and finite, got"):
        ShieldWrapper(LassoEnv("corridor"), correction_penalty=value)


_BOUND_PATHS = {  # every key of the documented bounds table -> where it lives in base_dict()
    "dt": ("dt",), "max_steps": ("max_steps",), "arena": ("arena", 1),
    "max_speed": ("max_speed",), "collision_distance": ("collision_distance",),
    "projection_distance": ("projection_distance",),
    "max_angular_speed": ("max_angular_speed",), "start": ("robots", 0, "start"),
    "center": ("regions", "A", "center", 0), "radius": ("regions", "A", "radius"),
    "axes": ("regions", "O", "axes", 0), "angle": ("regions", "O", "angle"),
    "delta1": ("propositions", "conn", "delta1"), "delta2": ("propositions", "conn", "delta2"),
    "gamma": ("cbf", "gamma"), "rho": ("cbf", "rho"), "alpha": ("cbf", "alpha"),
    "default_weight": ("cbf", "default_weight"), "wall_weight": ("cbf", "wall_weight"),
    "priority": ("priority", "!r1.O"), "stall_steps": ("cbf", "stall_steps"),
    # the rectangle's own keys (cbf_envs/shapes/rectangle.py registers their bounds)
    "size": ("regions", "R", "size", 0), "corner_radius": ("regions", "R", "corner_radius"),
}


@pytest.mark.parametrize("key", sorted(_BOUND_PATHS))
@pytest.mark.parametrize("side", ["below", "above"])
def test_scenario_every_documented_bound_is_enforced(key, side):
    from cbf_envs.bounds import BOUNDS

    assert set(_BOUND_PATHS) == set(BOUNDS)
    b = BOUNDS[key]
    if b.integer:
        v = int(b.lo) - 1 if side == "below" else int(b.hi) + 1
    else:
        v = b.lo - max(1.0, abs(b.lo)) if side == "below" else b.hi + max(1.0, abs(b.hi))
    d = base_dict()
    d["cbf"] = {}
    d["projection_distance"], d["max_angular_speed"] = 0.05, 3.6
    d["regions"]["R"] = {"shape": "rectangle", "center": [0.5, -0.7], "size": [0.2, 0.2]}
    path = _BOUND_PATHS[key]
    node = d
    for k in path[:-1]:
        node = node[k]
    if key == "start":
        node[path[-1]] = [-0.5, 0.1, v]
    else:
        node[path[-1]] = v
    name = re.escape(path[-1] if isinstance(path[-1], str) else path[-2])
    with pytest.raises(ScenarioError, match=rf"{name}.*(must|out of bounds|narrower)"):
        scenario_from_dict(d)


def test_scenario_with_cbf_checks_alpha_dt_and_bounds():
    sc = load_scenario("surveillance")
    assert sc.with_cbf(alpha=2.0, solver="daqp").cbf.alpha == 2.0
    with pytest.raises(ScenarioError, match=r"alpha \* dt = 100 \* 0.033 = 3.3 must be < 1"):
        sc.with_cbf(alpha=100.0)
    with pytest.raises(ScenarioError, match=r"'gamma' = inf|'gamma' must be a finite number"):
        sc.with_cbf(gamma=float("inf"))
    with pytest.raises(ScenarioError, match=r"\[cbf\] unknown key\(s\) \['gama'\]"):
        sc.with_cbf(gama=0.1)


@pytest.mark.parametrize("path, message", [
    (("priority", 1), r"\[priority\] key 1 must be a literal string"),
    (("regions", "A", None), r"\[regions.A\]: unknown key\(s\) \['None'\] for a disc"),
    (("regions", "O", 2), r"\[regions.O\]: unknown key\(s\) \['2'\] for an ellipse"),
    (("cbf", 3), r"\[cbf\] unknown key\(s\) \['3'\]"),
    (("robots", 0, None), r"robots\[0\]: unknown key\(s\) \['None'\]"),
])
def test_scenario_from_dict_non_string_keys_raise(path, message):
    d = base_dict()  # a Python dict (TOML keys are always strings): TypeError before
    d.setdefault("cbf", {})
    _set(path, 1.0)(d)
    with pytest.raises(ScenarioError, match=message):
        scenario_from_dict(d)


def test_docs_ideal_surveillance_is_the_builtin_one_but_for_its_limits():
    """docs/scenarios/surveillance_ideal.toml (issue 11's setting, README "Residual RL")
    must stay surveillance.toml with the ideal limits: a change to one without the other
    fails here.
    """
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "docs" / "scenarios" / "surveillance_ideal.toml"
    ideal, robotarium = load_scenario(path).to_dict(), load_scenario("surveillance").to_dict()
    assert (ideal.pop("limits", "ideal"), robotarium.pop("limits")) == ("ideal", "robotarium")
    assert ideal.pop("name") == "surveillance_ideal" and robotarium.pop("name") == "surveillance"
    assert ideal == robotarium
