"""The cbf-envs command line: every subcommand, and bad input -> exit 2, one line."""

import json
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from agents.cli import main

CLI = [sys.executable, "-m", "agents.cli"]


def test_cli_list_names_every_builtin(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("surveillance", "corridor", "priority", "RandomLasso-v0"):
        assert name in out


def test_cli_show_prints_defaults_and_the_lasso(capsys):
    assert main(["show", "surveillance"]) == 0
    out = capsys.readouterr().out
    assert "[cbf]" in out and "gamma = 0.15" in out and "(R1 R2 R3)(R4 R5)^omega" in out


def test_cli_check_with_baseline(capsys):
    assert main(["check", "corridor", "--baseline"]) == 0
    assert "baseline (Algorithm 2): solves the task" in capsys.readouterr().out


def test_cli_run_user_toml_end_to_end_with_save_and_plot(tmp_path, capsys):
    text = (resources.files("cbf_envs") / "scenarios" / "surveillance.toml").read_text()
    user = tmp_path / "patrol.toml"
    user.write_text(text.replace('name = "surveillance"', 'name = "patrol"'))
    npz, png = tmp_path / "run.npz", tmp_path / "run.png"
    rc = main(["run", str(user), "--steps", "900", "--save", str(npz), "--plot", str(png)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "scenario patrol" in out and "R3(" in out and "reached at step" in out
    d = np.load(npz)
    T = len(d["t"])
    assert T == 901
    assert d["positions"].shape == (T, 3, 2) and d["states"].shape == (T, 3, 3)
    assert d["actions"].shape == (T - 1, 3, 2) and d["stage"].shape == (T,)
    assert d["qp_seconds"].shape == (T - 1,) and list(d["robots"]) == ["r1", "r2", "r3"]
    assert "conn" in str(d["spec"])
    assert png.stat().st_size > 10_000


def test_cli_run_reports_rungs_min_h_and_solve_times(capsys):
    assert main(["run", "corridor", "--formulation", "individual"]) == 0
    out = capsys.readouterr().out
    assert "relaxed" in out and "VIOLATED" in out and "QP solve time: median" in out


@pytest.mark.parametrize("policy", ["random", "zero", "adversarial"])
def test_cli_run_policies_with_shield(policy, capsys):
    assert main(["run", "surveillance", "--policy", policy, "--shield", "--steps", "200"]) == 0
    out = capsys.readouterr().out
    assert "total cost 0;" in out and "shield rungs:" in out


def test_cli_run_json_report(tmp_path):
    path = tmp_path / "r.json"
    assert main(["run", "priority", "--steps", "600", "--json", str(path)]) == 0
    d = json.loads(path.read_text())
    assert d["report"]["prefix_done_step"] is not None and d["rungs"]["relaxed"] > 0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "no-such-scenario"], "no scenario 'no-such-scenario'"),
        (["run", "surveillance", "--policy", "magic"], "unknown policy 'magic'"),
        (["run", "surveillance", "--policy", "missing.zip"], "no model file"),
        (["show"], "the following arguments are required: scenario"),
        (["frobnicate"], "invalid choice"),
        (["run", "surveillance", "--steps", "many"], "invalid int value"),
        (["run", "surveillance", "--solver", "nonsense"], "unknown QP solver 'nonsense'"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(argv, message):
    p = subprocess.run(CLI + argv, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
    assert "Traceback" not in p.stderr


def test_cli_bad_toml_files_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nspec = "F r1.A | F r1.B"\n[[robots]]\nname="r1"\nstart=[0,0]\n'
                   '[regions.A]\nshape="disc"\ncenter=[1,0]\nradius=0.1\n'
                   '[regions.B]\nshape="disc"\ncenter=[-1,0]\nradius=0.1\n')
    p = subprocess.run(CLI + ["check", str(bad)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "'|'" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    bad.write_text("this is = = not toml")
    p = subprocess.run(CLI + ["run", str(bad)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "not valid TOML" in p.stderr


def test_cli_evaluate_baseline_json(tmp_path):
    path = tmp_path / "ev.json"
    assert main(["evaluate", "corridor", "--policy", "baseline", "--episodes", "2",
                 "--steps", "1800", "--json", str(path)]) == 0
    d = json.loads(path.read_text())
    assert d["policy"] == "baseline" and len(d["episodes"]) == 2
    assert all(e["prefix_done"] for e in d["episodes"])


def test_cli_train_then_run_and_evaluate_the_model(tmp_path, capsys):
    out = tmp_path / "m"
    assert main(["train", "priority", "--timesteps", "512", "--n-envs", "2", "--out", str(out),
                 "--no-progress"]) == 0
    model = out / "model.zip"
    assert model.exists() and (out / "config.json").exists()
    assert main(["run", "priority", "--policy", str(model), "--shield", "--steps", "50"]) == 0
    assert main(["evaluate", "priority", "--policy", str(model), "--shield", "--episodes", "1",
                 "--steps", "50"]) == 0
    assert "priority" in capsys.readouterr().out


def test_cli_bench_quick_json(capsys):
    assert main(["bench", "--quick", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["surveillance.shielded_env_steps_per_s"] > 0
    assert d["solver.fast_path.max_violation"] <= 1e-8


def test_bench_stats_best_chunk_median_resists_a_burst_of_load():
    from agents.bench import _stats

    rng = np.random.default_rng(0)
    t = rng.normal(50e-6, 1e-6, 1000)
    t[200:400] += 100e-6  # other load during one fifth of the run
    out = {}
    _stats("x", t, out)
    assert abs(out["x.median"] - 50) < 1  # microseconds
    assert out["x.median_all"] > out["x.median"]
    assert out["x.p99"] > 140


# -- issue 10: bad input exits 2 with one line -------------------------------------------
def _file(tmp_path, name, old, new):
    text = (resources.files("cbf_envs") / "scenarios" / "surveillance.toml").read_text()
    assert old in text
    p = tmp_path / name
    p.write_text(text.replace(old, new, 1))
    return str(p)


BAD_FILES = {  # name -> (old text of surveillance.toml, new text, message)
    "dt2.toml": ("\ndt = 0.033\n", "\ndt = 2.0\n", "alpha * dt = 1 * 2 = 2 must be < 1"),
    "alpha100.toml": ("\nalpha = 1.0\n", "\nalpha = 100\n", "alpha * dt = 100 * 0.033 = 3.3"),
    "axis.toml": ("axes = [0.3, 0.15]", "axes = [1e-308, 0.15]", "'axes' = 1e-308 is out of"),
    "axis2.toml": ("axes = [0.3, 0.15]", "axes = [1e308, 0.15]", "'axes' = 1e+308 is out of"),
    "radius.toml": ("radius = 0.2", "radius = 1e308", "'radius' = 1e+308 is out of bounds"),
    "coll.toml": ("collision_distance = 0.15", "collision_distance = 1e308",
                  "'collision_distance' = 1e+308 is out of bounds"),
    "speed.toml": ("max_speed = 0.2", "max_speed = 1e300", "'max_speed' = 1e+300 is out of"),
    "order.toml": ("\n[cbf]", '\nreach_order = ["a", 0, 1]\n[cbf]',
                   "'reach_order' must be a permutation of 0..2"),
    "robotkey.toml": ('name = "r1"', 'name = "r1"\nspeed = 2', "unknown key(s) ['speed']"),
    "deep.toml": ("\n[cbf]", "\nx = " + "[" * 2000 + "]" * 2000 + "\n[cbf]",
                  "nested too deeply"),
    "spec600.toml": ('spec = "F r3.A', 'spec = "' + "(" * 600 + "F r3.A)" + ")" * 599 + ' & F r3.A',
                     "parentheses nested more than 100 deep"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_cli_check_bad_file_exits_2_with_one_line(name, tmp_path, capsys):
    old, new, message = BAD_FILES[name]
    path = _file(tmp_path, name, old, new)
    assert main(["check", path]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and err[0].startswith("cbf-envs: ")


def test_cli_check_thousand_robots_names_the_limit(tmp_path, capsys):
    robots = "".join(f'[[robots]]\nname = "q{k}"\nstart = [{-1.5 + 0.003 * k:.3f}, -0.9]\n'
                     for k in range(1000))
    path = _file(tmp_path, "big.toml", "\n[[robots]]", "\n" + robots + "[[robots]]")
    assert main(["check", path]) == 2
    err = capsys.readouterr().err
    assert "1003 robots; the shield holds at most 128" in err and "split the team" in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "surveillance", "--seed", "-1"], "--seed must be >= 0, got -1"),
        (["evaluate", "surveillance", "--seed", "-1"], "--seed must be >= 0, got -1"),
        (["run", "surveillance", "--steps", "-5"], "--steps must be >= 1, got -5"),
        (["run", "surveillance", "--steps", "0"], "--steps must be >= 1, got 0"),
        (["check", "corridor", "--baseline", "--steps", "0"], "--steps must be >= 1, got 0"),
        (["evaluate", "surveillance", "--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["check", ""], "the scenario path is empty"),
    ],
)
def test_cli_bad_argument_exits_2_with_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_cli_bad_seed_and_speed_subprocess_no_traceback(tmp_path):
    speed = _file(tmp_path, "speed.toml", "max_speed = 0.2", "max_speed = 1e300")
    for argv, message in ((["run", "surveillance", "--seed", "-1"], "--seed must be >= 0"),
                          (["run", speed, "--steps", "5"], "'max_speed' = 1e+300 is out of")):
        p = subprocess.run(CLI + argv, capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and "Traceback" not in p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0]


def test_run_scenario_bad_steps_and_seed_raise():
    from agents.cli import run_scenario

    with pytest.raises(ValueError, match=r"steps must be an integer >= 1 or None"):
        run_scenario("corridor", steps=0)
    with pytest.raises(ValueError, match=r"seed must be an integer >= 0, got -1"):
        run_scenario("corridor", steps=3, seed=-1)


def test_cli_show_prints_the_bounds(capsys):
    assert main(["show", "corridor"]) == 0
    out = capsys.readouterr().out
    assert "# bounds of the numeric keys" in out
    assert "#   dt                  [0.0001, 0.5] s" in out
    assert "#   alpha * dt < 1" in out and "#   at most 128 robots" in out


def test_cli_parser_description_is_the_module_docstring_line():
    """The parser lives in agents.cli_parser; its --help line is still agents.cli's."""
    from agents import cli

    assert cli.build_parser().description == cli.__doc__.split("\n\n")[0]


def test_cli_show_check_run_take_the_map_families(tmp_path, capsys):
    """``cbf-envs list`` names ``random`` and ``trap``; ``show``/``check``/``run`` take them
    too: map ``--seed`` of the env (what ``reset(seed=SEED)`` draws), with the map flags."""
    import gymnasium as gym

    import cbf_envs  # noqa: F401  (registers the ids)

    assert main(["show", "random", "--seed", "3", "--raw-maps"]) == 0
    a = capsys.readouterr().out
    assert main(["show", "random", "--seed", "3", "--raw-maps"]) == 0
    assert capsys.readouterr().out == a
    assert main(["show", "random", "--seed", "4", "--raw-maps"]) == 0
    assert capsys.readouterr().out != a
    env = gym.make("cbf_envs/RandomLasso-v0", check=False).unwrapped
    env.reset(seed=3)
    assert f'spec = "{env.scenario.spec_text}"' in a
    env.close()
    # a hard trap map: Algorithm 2 stalls there (exit 1), the planner-proven map is valid
    assert main(["check", "trap", "--seed", "2", "--baseline", "--steps", "400"]) == 1
    assert "baseline (Algorithm 2): FAILS" in capsys.readouterr().out
    path = tmp_path / "t.json"
    assert main(["run", "trap", "--seed", "2", "--difficulty", "easy", "--policy", "greedy",
                 "--shield", "--steps", "300", "--json", str(path)]) == 0
    d = json.loads(path.read_text())
    assert d["cost"] == 0
    env = gym.make("cbf_envs/TrapLasso-v0", difficulty="easy").unwrapped
    env.reset(seed=2)
    out = capsys.readouterr().out
    assert env.scenario.name in out
    env.close()


@pytest.mark.parametrize("argv, message", [
    (["run", "surveillance", "--raw-maps"], "are for 'random' and 'trap' only"),
    (["show", "random", "--difficulty", "easy"], "--difficulty is for the 'trap' scenario"),
    (["check", "trap", "--shapes", "mixed"], "--shapes is for the 'random' scenario"),
    (["show", "surveillance", "--seed", "3"], "--seed is for 'random' and 'trap' only"),
])
def test_cli_map_flags_elsewhere_exit_2(argv, message):
    p = subprocess.run(CLI + argv, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and message in p.stderr and "Traceback" not in p.stderr


def test_run_scenario_refuses_map_options_for_a_single_map():
    from agents.cli import run_scenario

    with pytest.raises(ValueError, match="map options \\['check'\\] are for the map families"):
        run_scenario("surveillance", steps=5, map_kwargs={"check": False})



@pytest.mark.parametrize("argv, want, err", [
    (["--mode", "shared", "--agent-rewards", "own"], {"agent_rewards": "own"}, None),
    (["--mode", "shared", "--agent-rewards", "team"], {"agent_rewards": "team"}, None),
    (["--mode", "shared"], None, None),
    (["--agent-rewards", "own"], None, "--agent-rewards is for --mode shared"),
    (["--engine", "rllib", "--agent-rewards", "own"], None, "--agent-rewards is for the SB3"),
])
def test_cli_train_agent_rewards_reach_the_parallel_env(argv, want, err, monkeypatch, capsys):
    """``train --mode shared --agent-rewards own`` passes the PettingZoo env's per-robot
    rewards to training; the flag is refused outside SB3's shared mode, in one line."""
    pytest.importorskip("stable_baselines3")
    import agents.train as tr

    called = []
    monkeypatch.setattr(tr, "train", lambda *a, **k: called.append(k) or Path("x"))
    rc = main(["train", "surveillance", "--timesteps", "1", *argv])
    if err is None:
        assert rc == 0 and called[0].get("env_kwargs") == want
    else:
        assert rc == 2 and called == []
        msg = capsys.readouterr().err
        assert err in msg and len(msg.strip().splitlines()) == 1



@pytest.mark.parametrize("value, want, err", [
    ("1e-3", 1e-3, None), ("lin_3e-4", "lin_3e-4", None),
    ("fast", None, "'lin_<rate>'"), ("lin_x", None, "'lin_<rate>'"), ("-1", None, "> 0"),
])
def test_cli_train_learning_rate(value, want, err, monkeypatch, capsys):
    """``train --learning-rate RATE|lin_RATE`` reaches train()'s algo_kwargs; a bad value
    exits 2 with one line naming the flag."""
    pytest.importorskip("stable_baselines3")
    import agents.train as tr

    called = []
    monkeypatch.setattr(tr, "train", lambda *a, **k: called.append(k) or Path("x"))
    rc = main(["train", "surveillance", "--timesteps", "1", "--learning-rate", value])
    if err is None:
        assert rc == 0 and called[0]["algo_kwargs"] == {"learning_rate": want}
    else:
        assert rc == 2 and called == []
        msg = capsys.readouterr().err
        assert "--learning-rate" in msg and err in msg and len(msg.strip().splitlines()) == 1
