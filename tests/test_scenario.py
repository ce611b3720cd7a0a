"""The scenario loader of ``cbf_envs.scenario``: built-ins, malformed input, a user TOML."""

import copy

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
        r"\[regions.A\]: unknown shape 'square'; use 'disc' or 'ellipse'",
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
        r"unknown dynamics 'car'; use 'single_integrator' or 'unicycle'",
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
