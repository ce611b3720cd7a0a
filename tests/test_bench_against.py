"""``cbf-envs bench --against OLD.json``: the single-env figures against an earlier run,
normalised by the machine's own speed (the QP solvers this project does not build)."""

from __future__ import annotations

import json

import pytest

from agents import bench
from agents.bench_against import compare, load_reference, machine_keys


def _run(shield=25.0, raw=32.0, machine=1.0):
    """A bench result: surveillance's figures and the solvers that time the machine."""
    res = {"commit": "abc", "surveillance.raw_env_step_us.median": raw,
           "surveillance.shielded_env_step_us.median": raw + shield,
           "surveillance.shield_us.median": shield,
           "surveillance.raw_env_steps_per_s": 1e6 / raw,  # (not compared: a rate)
           "solver.fast_path.solve_us.median": 5.0 * machine}
    for k, t in (("daqp", 9.0), ("piqp", 75.0), ("qpsolvers:cvxopt", 1800.0),
                 ("qpsolvers:quadprog", 57.0), ("qpsolvers:daqp", 35.0)):
        res[f"solver.{k}.solve_us.median"] = t * machine
    return res


def test_a_slower_shield_is_a_regression_and_a_slower_machine_is_not():
    old = _run()
    same = compare(_run(), old)
    assert same["against.regressions"] == 0 and same["against.machine_ratio"] == 1.0
    assert len(machine_keys(old)) == 5 and same["against.machine_figures"] == 5
    odd = _run()  # one machine figure off by 2x (as DAQP's own has read): the median holds
    odd["solver.daqp.solve_us.median"] *= 0.5
    assert compare(_run(), odd)["against.machine_ratio"] == 1.0
    slow = compare(_run(shield=25.0 * 1.2), old)  # the shield 20 % slower, machine alike
    assert slow["against.regressions"] == 1  # (the shielded step: 62 / 57 = 1.09, within)
    assert "surveillance.shield_us" in slow["against.regressed"]
    assert slow["against.surveillance.shield_us.ratio"] == pytest.approx(1.2)
    # the whole machine 1.5x slower: every figure 1.5x, none regressed
    m = 1.5
    slowm = compare(_run(shield=25 * m, raw=32 * m, machine=m), old)
    assert slowm["against.machine_ratio"] == pytest.approx(1.5)
    assert slowm["against.regressions"] == 0
    assert slowm["against.surveillance.shield_us.ratio"] == pytest.approx(1.5)
    assert slowm["against.surveillance.shield_us.normalised"] == pytest.approx(1.0)
    # ... and the shield 20 % slower on that slower machine is still caught
    both = compare(_run(shield=25 * m * 1.2, raw=32 * m, machine=m), old)
    assert "surveillance.shield_us" in both["against.regressed"]
    assert compare(_run(shield=25 * 1.2), old, tolerance=0.25)["against.regressions"] == 0
    assert "against.surveillance.raw_env_steps_per_s.ratio" not in same


def test_a_bad_reference_file_is_refused_before_the_run(tmp_path, monkeypatch, capsys):
    ran = []
    monkeypatch.setattr(bench, "run_bench", lambda **k: ran.append(1) or _run())
    missing, notjson, other = (tmp_path / n for n in ("none.json", "x.json", "y.json"))
    notjson.write_text("{not json")
    other.write_text(json.dumps({"a": 1}))
    for f, msg in ((missing, "cannot read it"), (notjson, "not JSON"),
                   (other, "no single-env figures")):
        with pytest.raises(ValueError, match=msg):
            load_reference(f)
        assert bench.main(["--against", str(f)]) == 2
        err = capsys.readouterr().err
        assert msg in err and "cbf-envs bench --json > old.json" in err
    assert bench.main(["--against", str(other), "--tolerance", "-1"]) == 2
    assert not ran


def test_bench_against_exits_1_on_a_regression(tmp_path, monkeypatch, capsys):
    from agents.cli import main

    ref = tmp_path / "old.json"
    ref.write_text(json.dumps(_run()))
    monkeypatch.setattr(bench, "run_bench", lambda **k: _run())
    assert main(["bench", "--json", "--against", str(ref)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["against.regressions"] == 0 and d["against.commit"] == "abc"
    monkeypatch.setattr(bench, "run_bench", lambda **k: _run(shield=40.0))
    assert main(["bench", "--against", str(ref)]) == 1
    assert "against.regressed" in capsys.readouterr().out
    assert main(["bench", "--against", str(ref), "--tolerance", "1.0"]) == 0
