"""The paper's results end to end with the Algorithm 2 controller (agents.lasso_qp).

* Sec. VI case study (eq. (30)): the surveillance task completes its prefix and keeps
  cycling the suffix on the hard QP only, safe throughout.
* Fig. 1 / eq. (9) vs Theorem 1: in the low-connectivity corridor, individual FCBF rows
  make the hard QP infeasible; the composite FCBF finishes on the hard rung.
* Sec. IV-B: the relaxed QP of eq. (14) enters the region of lower slack weight.
"""

from collections import Counter

import numpy as np
import pytest

from agents.lasso_qp import LassoQPController
from cbf_envs.monitor import monitor
from cbf_envs.scenario import Scenario, load_scenario, scenario_from_dict
from cbf_envs.sim import Simulation


def run(sc: Scenario, formulation=None, stop_after_reach=None):
    """Algorithm 2 for ``sc.max_steps`` steps; returns what the tests inspect."""
    sim = Simulation(sc, formulation=formulation)
    ctl = LassoQPController(sim)
    values = {p: [v] for p, v in sim.task.prop_values(sim.points()).items()}
    rungs = Counter()
    non_hard_points = []
    reached = []
    for _ in range(sc.max_steps):
        u = ctl.control()
        rungs[ctl.last.rung] += 1
        if ctl.last.rung != "hard":
            non_hard_points.append(sim.points().copy())
        ev = sim.step(u)
        for p, v in sim.task.prop_values(sim.points()).items():
            values[p].append(v)
        if ev.switched:
            reached.append(ev.reached_index)
            if stop_after_reach is not None and len(reached) >= stop_after_reach:
                break
    return {
        "sim": sim,
        "rungs": rungs,
        "non_hard_points": np.array(non_hard_points).reshape(-1, sc.n, 2),
        "reached": reached,
        "values": {p: np.array(v) for p, v in values.items()},
        "traj": sim.trajectory(),
    }


@pytest.fixture(scope="module")
def surveillance():
    sc = load_scenario("surveillance")
    return sc, run(sc)


def test_surveillance_completes_prefix_and_cycles_on_hard_rung(surveillance):
    sc, out = surveillance
    sim = out["sim"]
    assert set(out["rungs"]) == {"hard"}, out["rungs"]
    assert sim.task.prefix_done
    assert sim.task.cycles >= 2
    assert not sim.task.stalled
    rep = monitor(sim.task.lasso, out["values"], out["traj"]["stage"])
    assert rep.prefix_done_step is not None
    assert rep.cycles >= 2
    assert rep.safe
    assert all(step is not None for step in rep.reach_met.values())


def test_surveillance_safety_literals_never_violated(surveillance):
    sc, out = surveillance
    rep = monitor(out["sim"].task.lasso, out["values"], out["traj"]["stage"])
    for lit in ("conn", "!r1.O", "!r2.O", "!r3.O"):
        assert lit in rep.safety
        assert rep.safety[lit].min_h >= 0.0, (lit, rep.safety[lit])
        assert rep.safety[lit].violated_steps == 0
    v = out["values"]
    assert v["conn"].min() >= 0.0
    for r in ("r1", "r2", "r3"):
        assert (-v[f"{r}.O"]).min() >= 0.0
    # The connectivity constraint was active (the corridor of poor connectivity mattered).
    assert v["conn"].min() < 1e-2
    # Collision distance respected between all robots at every row.
    P = out["traj"]["positions"]
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.linalg.norm(P[:, i] - P[:, j], axis=1).min() >= sc.collision_distance - 1e-9


def test_surveillance_visits_targets_in_lasso_order(surveillance):
    sc, out = surveillance
    # Prefix objectives 0..2 (r3 at A, B, C), then the suffix 3, 4 repeating.
    assert out["reached"][:3] == [0, 1, 2]
    assert out["reached"][3:7] == [3, 4, 3, 4]


@pytest.fixture(scope="module")
def corridor():
    sc = load_scenario("corridor")
    return sc, run(sc, "individual"), run(sc, "composite")


def test_corridor_individual_rows_make_hard_qp_infeasible_in_corridor(corridor):
    sc, ind, _ = corridor
    assert ind["rungs"]["hard"] < sc.max_steps
    assert ind["rungs"]["relaxed"] + ind["rungs"]["fallback"] > 0
    delta1 = sc.named["conn"]["delta1"]
    x2 = ind["non_hard_points"][:, 1, 0]  # robot 2's x where the hard QP failed
    assert x2.size > 0
    # Approaching the corridor of poor connectivity around x = -delta1 = -0.3.
    assert np.all(np.abs(x2 + delta1) < 0.3), x2
    d12 = np.linalg.norm(ind["non_hard_points"][:, 0] - ind["non_hard_points"][:, 1], axis=1)
    assert np.all(d12 < 0.4)


def test_corridor_composite_completes_both_reach_objectives_on_hard_rung(corridor):
    sc, _, comp = corridor
    assert set(comp["rungs"]) == {"hard"}, comp["rungs"]
    assert comp["reached"][:2] == [0, 1]
    assert comp["sim"].task.prefix_done
    assert comp["values"]["conn"].min() >= 0.0
    rep = monitor(comp["sim"].task.lasso, comp["values"], comp["traj"]["stage"])
    assert rep.safe and all(step is not None for step in rep.reach_met.values())


def steps_inside(out, prop):
    return int(np.sum(out["values"][prop] >= 0))


@pytest.fixture(scope="module")
def priority():
    sc = load_scenario("priority")
    d = sc.to_dict()
    d["priority"] = {"!r1.A": sc.priority["!r1.B"], "!r1.B": sc.priority["!r1.A"]}
    swapped = scenario_from_dict(d, source="swapped")
    return sc, swapped, run(sc), run(swapped)


def test_priority_enters_lighter_weighted_region(priority):
    sc, swapped, out, out_sw = priority
    assert sc.priority == {"!r1.A": 1000.0, "!r1.B": 1.0}
    assert swapped.priority == {"!r1.A": 1.0, "!r1.B": 1000.0}
    # The goal C lies inside A and B: only the relaxed QP reaches it.
    for o in (out, out_sw):
        assert o["rungs"]["relaxed"] > 0
        assert o["reached"][:1] == [0]
    in_a, in_b = steps_inside(out, "r1.A"), steps_inside(out, "r1.B")
    assert in_b > in_a
    sw_a, sw_b = steps_inside(out_sw, "r1.A"), steps_inside(out_sw, "r1.B")
    assert sw_a > sw_b


def test_priority_swapped_weights_change_trajectory(priority):
    _, _, out, out_sw = priority
    pa, pb = out["traj"]["positions"], out_sw["traj"]["positions"]
    n = min(len(pa), len(pb))
    assert np.max(np.abs(pa[:n] - pb[:n])) > 0.05
    # Mirror images about y = 0 (the map is symmetric), up to solver tolerance.
    np.testing.assert_allclose(pa[:n, :, 0], pb[:n, :, 0], atol=1e-3)
    np.testing.assert_allclose(pa[:n, :, 1], -pb[:n, :, 1], atol=1e-3)
