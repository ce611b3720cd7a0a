import json
import math

import numpy as np
import pytest

from cbf_envs.lasso import lasso_sequence
from cbf_envs.monitor import LiteralReport, MonitorReport, labels_from_values, monitor, trace

NEG = -1.0


def arr(*xs):
    return np.array(xs, dtype=float)


def visit_run(c_row5=0.5, b=None):
    """F A & F B & G !C over 8 rows; C is entered at row 5 unless c_row5 < 0."""
    lasso = lasso_sequence("F A & F B & G !C")
    values = {
        "A": arr(-1, -1, 1, -1, -1, -1, -1, -1),
        "B": arr(-1, -1, -1, -1, 1, 1, -1, -1) if b is None else b,
        "C": arr(-1, -1, -1, -1, -1, c_row5, -1, -1),
    }
    return lasso, values


def test_trace_collapses_consecutive_repeats():
    a, b, e = frozenset({"a"}), frozenset({"b"}), frozenset()
    assert trace([a, a, e, b, b, b, a]) == [a, e, b, a]
    assert trace([]) == []
    assert trace([{"a", "b"}, {"b", "a"}]) == [frozenset({"a", "b"})]


def test_trace_of_paper_descendant_example():
    # {!A,!B,!C}{A,!B,!C} {!A,!B,!C}{!A,B,!C} {!A,B,!C}^omega, sampled with repeats
    labels = [set(), set(), {"A"}, {"A"}, set(), {"B"}, {"B"}, {"B"}]
    assert trace(labels) == [frozenset(), frozenset({"A"}), frozenset(), frozenset({"B"})]


def test_labels_from_values_uses_h_nonnegative():
    labels = labels_from_values({"a": arr(1, -1, 0), "!b": arr(1, -1, 0.5)})
    assert labels == [frozenset({"a"}), frozenset({"b"}), frozenset({"a"})]
    assert trace(labels) == labels


def test_labels_from_values_rejects_unequal_lengths():
    with pytest.raises(ValueError, match="differ in length"):
        labels_from_values({"a": arr(1, 2), "b": arr(1)})
    assert labels_from_values({}) == []


def test_monitor_safety_violation_and_switches():
    lasso, values = visit_run()
    stage = np.array([0, 0, 1, 1, 2, 2, 2, 2])
    rep = monitor(lasso, values, stage)
    assert isinstance(rep, MonitorReport)
    assert rep.steps == 7
    assert rep.safe is False
    r = rep.safety["!C"]
    assert isinstance(r, LiteralReport)
    assert (r.min_h, r.violated_steps, r.first_violation_step, r.max_violation) == (
        -0.5, 1, 5, 0.5)
    assert rep.reach_met == {"A": 2, "B": 4}
    assert rep.objectives_reached == [(0, 2), (1, 4)]
    assert rep.prefix_done_step == 4
    assert rep.cycles == 0  # hold objective R3 = R({!C}, {})
    assert rep.persistence_since is None and rep.persistence_held is True


def test_monitor_safe_run():
    lasso, values = visit_run(c_row5=-2.0)
    rep = monitor(lasso, values, np.array([0, 0, 1, 1, 2, 2, 2, 2]))
    assert rep.safe is True
    assert rep.safety["!C"].min_h == 1.0
    assert rep.safety["!C"].first_violation_step is None
    assert rep.safety["!C"].max_violation == 0.0


def test_monitor_missed_reach_target():
    lasso, values = visit_run(b=np.full(8, NEG))
    rep = monitor(lasso, values, np.array([0, 0, 1, 1, 1, 1, 1, 1]))
    assert rep.reach_met == {"A": 2, "B": None}
    assert rep.prefix_done_step is None
    assert rep.objectives_reached == [(0, 2)]
    assert any("reach B: never met" in line for line in rep.summary_lines())
    assert any("prefix: not finished" in line for line in rep.summary_lines())


def test_monitor_accepts_literal_keys():
    lasso, values = visit_run()
    values["!C"] = -values.pop("C")
    rep = monitor(lasso, values, np.array([0, 0, 1, 1, 2, 2, 2, 2]))
    assert rep.safety["!C"].violated_steps == 1
    assert rep.safety["!C"].max_violation == 0.5


def test_monitor_counts_cycles_from_last_to_first_suffix_objective():
    lasso = lasso_sequence("GF a & GF b & G !o")
    z = np.zeros(8)
    values = {"a": z, "b": z, "o": z - 1}
    rep = monitor(lasso, values, np.array([0, 0, 1, 1, 0, 1, 0, 0]))
    assert rep.objectives_reached == [(0, 2), (1, 4), (0, 5), (1, 6)]
    assert rep.cycles == 2
    assert rep.prefix_done_step == 0


def test_monitor_cycles_single_recurrence_target_by_entries():
    lasso = lasso_sequence("GF a")
    values = {"a": arr(-1, 1, 1, -1, 1, -1, -1, 1)}
    rep = monitor(lasso, values, np.zeros(8, dtype=int))
    assert rep.cycles == 3
    assert rep.objectives_reached == [(0, 1), (0, 4), (0, 7)]
    assert rep.reach_met == {"a": 1}


def test_monitor_single_suffix_goal_held_when_prefix_finishes():
    lasso = lasso_sequence("F b & GF a")
    values = {"a": arr(-1, -1, 1, 1, -1), "b": arr(-1, -1, 1, -1, -1)}
    rep = monitor(lasso, values, np.array([0, 0, 1, 1, 1]))
    assert rep.prefix_done_step == 2
    assert rep.objectives_reached == [(0, 2), (1, 2)]
    assert rep.cycles == 1


def test_monitor_persistence_broken_after_reached():
    lasso = lasso_sequence("FG q & G !o")
    values = {"q": arr(-1, -1, 1, 1, -1, 1, 1), "o": np.full(7, NEG)}
    rep = monitor(lasso, values, np.array([0, 0, 1, 1, 1, 1, 1]))
    assert rep.prefix_done_step == 2
    assert rep.persistence_since == 5
    assert rep.persistence_held is False
    # q is a safety literal of Sigma_2 = {!o, q}: judged only from row 2 on
    assert rep.safety["q"].violated_steps == 1 and rep.safety["q"].first_violation_step == 4
    assert rep.safety["q"].min_h == -1.0
    assert rep.safety["!o"].violated_steps == 0
    assert rep.safe is False


def test_monitor_persistence_held():
    lasso = lasso_sequence("FG q")
    rep = monitor(lasso, {"q": arr(-1, 1, 1, 1)}, np.array([0, 1, 1, 1]))
    assert (rep.prefix_done_step, rep.persistence_since, rep.persistence_held) == (1, 1, True)
    assert rep.safe is True and rep.cycles == 0


def test_monitor_persistence_not_holding_at_end():
    lasso = lasso_sequence("FG q")
    rep = monitor(lasso, {"q": arr(-1, 1, 1, -1)}, np.array([0, 1, 1, 1]))
    assert rep.persistence_since is None and rep.persistence_held is False


def test_monitor_literal_never_judged_has_infinite_min():
    lasso = lasso_sequence("FG q")
    rep = monitor(lasso, {"q": arr(-1, -1, -1)}, np.zeros(3, dtype=int))
    assert math.isinf(rep.safety["q"].min_h)
    assert rep.safety["q"].violated_steps == 0 and rep.safe is True
    d = rep.to_dict()
    assert d["safety"]["q"]["min_h"] is None
    json.dumps(d)


def test_monitor_jump_over_objectives_and_initial_stage():
    lasso = lasso_sequence("F a & F b & F c")
    z = np.ones(4)
    rep = monitor(lasso, {"a": z, "b": z, "c": z}, np.array([1, 1, 3, 3]))
    assert rep.objectives_reached == [(0, 0), (1, 2), (2, 2)]
    assert rep.prefix_done_step == 2


def test_monitor_to_dict_and_summary():
    lasso, values = visit_run()
    rep = monitor(lasso, values, np.array([0, 0, 1, 1, 2, 2, 2, 2]))
    d = rep.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["objectives_reached"] == [[0, 2], [1, 4]]
    assert d["safety"]["!C"]["first_violation_step"] == 5
    lines = rep.summary_lines()
    assert lines[0] == "steps: 7"
    assert any("VIOLATED !C" in line and "step 5" in line for line in lines)
    assert any(line == "reach A: step 2" for line in lines)


def test_monitor_eq30_recurrence_keys():
    text = ("F r3.A & F r3.B & F r3.C & GF (r1.A & r2.B) & GF (r1.C & r2.C) "
            "& G (conn & !r1.O & !r2.O & !r3.O)")
    lasso = lasso_sequence(text)
    props = lasso.spec.propositions()
    values = {p: np.full(3, -1.0) for p in props}
    values["conn"] = np.ones(3)
    rep = monitor(lasso, values, np.zeros(3, dtype=int))
    assert list(rep.reach_met) == ["r3.A", "r3.B", "r3.C", "r1.A & r2.B", "r1.C & r2.C"]
    assert rep.safe is True
    assert set(rep.safety) == {"conn", "!r1.O", "!r2.O", "!r3.O"}


@pytest.mark.parametrize("values,stage,pattern", [
    ({"A": np.ones(3), "B": np.ones(3)}, [0, 0, 0], "no barrier values for literal '!C'"),
    ({"A": np.ones(3), "B": np.ones(3), "C": np.ones(2)}, [0, 0, 0], "have 2 rows"),
    ({"A": np.ones(3), "B": np.ones(3), "C": np.ones(3)}, [0, 0, 3], r"stage values .* 0\.\.2"),
    ({"A": np.ones(3), "B": np.ones(3), "C": np.ones(3)}, [0, 1, 0], "not along the lasso"),
    ({"A": np.ones(3), "B": np.ones(3), "C": np.ones(3)}, [0, 0.5, 1], "integer"),
    ({"A": np.ones(0), "B": np.ones(0), "C": np.ones(0)}, [], "empty run"),
])
def test_monitor_rejects_bad_input(values, stage, pattern):
    lasso = lasso_sequence("F A & F B & G !C")
    with pytest.raises(ValueError, match=pattern):
        monitor(lasso, values, np.array(stage))
