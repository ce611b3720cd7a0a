import json
import math

import pytest

from agents.evaluate import evaluate, format_table, summarize, t_interval, wilson_interval


@pytest.fixture(scope="module")
def baseline_surveillance():
    return evaluate("surveillance", "baseline", shield=False, episodes=1, max_steps=1500)


def test_evaluate_baseline_surveillance_completes_prefix_safely(baseline_surveillance):
    res = baseline_surveillance
    (ep,) = res["episodes"]
    assert ep["prefix_done"] and ep["steps_to_prefix"] is not None
    assert ep["cost"] == 0.0 and ep["collisions"] == 0
    assert ep["infeasible"] == 0 and not ep["stalled"]
    assert ep["effort"] > 0.0
    assert res["summary"]["prefix_done_rate"]["mean"] == 1.0


def test_evaluate_results_are_json_able(baseline_surveillance):
    back = json.loads(json.dumps(baseline_surveillance))
    assert back["scenario"] == "surveillance" and back["policy"] == "baseline"
    assert back["shield"] is False and len(back["episodes"]) == 1


def test_evaluate_adversarial_violates_without_shield_and_not_with_it():
    bare = evaluate("surveillance", "adversarial", shield=False, episodes=2, max_steps=150)
    safe = evaluate("surveillance", "adversarial", shield=True, episodes=2, max_steps=150)
    assert all(ep["cost"] > 0 for ep in bare["episodes"])
    assert all(ep["cost"] == 0.0 for ep in safe["episodes"])
    assert safe["summary"]["intervention_rate"]["mean"] > 0.5
    assert safe["summary"]["any_cost_rate"]["mean"] == 0.0
    table = format_table([bare, safe])
    assert table.count("\n") == 3 and "adversarial" in table and "final stage" in table


def test_evaluate_seeds_repeat():
    a = evaluate("surveillance", "random", shield=True, episodes=2, seed=5, max_steps=40)
    b = evaluate("surveillance", "random", shield=True, episodes=2, seed=5, max_steps=40)
    assert [e["seed"] for e in a["episodes"]] == [5, 6]
    assert a["episodes"] == b["episodes"]


def test_evaluate_rejects_unknown_policy():
    with pytest.raises(ValueError, match="unknown policy"):
        evaluate("surveillance", "nobody", shield=False, episodes=1, max_steps=5)
    with pytest.raises(ValueError, match="does not exist"):
        evaluate("surveillance", "missing/model.zip", shield=False, episodes=1, max_steps=5)


def test_t_interval_known_numbers():
    s = t_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    # mean 3, sd sqrt(2.5), t_{0.975, 4} = 2.776
    half = 2.776 * math.sqrt(2.5) / math.sqrt(5)
    assert s["mean"] == pytest.approx(3.0)
    assert s["lo"] == pytest.approx(3.0 - half) and s["hi"] == pytest.approx(3.0 + half)
    assert s["n"] == 5 and s["method"] == "t"
    big = t_interval(list(range(100)))  # df = 99: t = 1.9842
    assert big["hi"] - big["mean"] == pytest.approx(1.9842 * 29.0115 / 10.0, rel=1e-3)
    assert t_interval([7.0])["lo"] == 7.0
    assert t_interval([None, None])["mean"] is None


def test_wilson_interval_known_numbers():
    w = wilson_interval(8, 10)
    assert w["mean"] == 0.8
    assert w["lo"] == pytest.approx(0.4902, abs=1e-3) and w["hi"] == pytest.approx(0.9433, abs=1e-3)
    z = wilson_interval(0, 10)
    assert z["lo"] == 0.0 and z["hi"] == pytest.approx(0.2775, abs=1e-3)


def test_summarize_steps_to_prefix_only_over_finished_episodes():
    rows = [
        {"prefix_done": True, "steps_to_prefix": 100, "cost": 0.0, "stalled": False,
         "cycles": 1},
        {"prefix_done": False, "steps_to_prefix": None, "cost": 2.0, "stalled": True,
         "cycles": 0},
    ]
    s = summarize(rows)
    assert s["steps_to_prefix"]["mean"] == 100 and s["steps_to_prefix"]["n"] == 1
    assert s["prefix_done_rate"]["mean"] == 0.5 and s["any_cost_rate"]["mean"] == 0.5
    assert s["stalled_rate"]["mean"] == 0.5 and s["cycles"]["mean"] == 0.5
