"""The RLlib engine (agents/rllib.py): a local Ray cluster, 2 env runners, checkpoints.

The first half needs no Ray (observation mapping, the callback's counting, the CLI's
refusals); the tests marked ``rllib`` need the ``rllib`` extra and are skipped without
it (CI runs them in a second venv: see .ci/run).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from agents import rllib
from agents.cli import main
from cbf_envs import priority_v0, surveillance_v0
from cbf_envs.env import LassoEnv
from shields import ParallelShieldWrapper

HAVE_RAY = importlib.util.find_spec("ray") is not None


# -- without Ray -------------------------------------------------------------------------
@pytest.mark.parametrize("module", [priority_v0, surveillance_v0])
def test_agent_observations_rebuild_the_parallel_env_observations(module):
    par = module.parallel_env(max_cycles=40)
    obs, _ = par.reset(seed=4)
    rng = np.random.default_rng(4)
    gym_env = LassoEnv(par.scenario.name)
    full, _ = gym_env.reset(seed=4)
    for _ in range(30):
        mine = rllib.agent_observations(gym_env, full)
        assert set(mine) == set(obs)
        for a in obs:
            assert mine[a].dtype == np.float32
            np.testing.assert_array_equal(mine[a], obs[a])
        acts = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in par.agents}
        obs, *_ = par.step(acts)
        full, *_ = gym_env.step(par.joint_action(acts))


class _Episode:
    def __init__(self):
        self.custom_data = {}
        self.info = {}

    def get_infos(self, index):
        return {"r1": self.info, "r2": self.info}


class _Logger:
    def __init__(self):
        self.calls = []

    def log_value(self, key, value, reduce=None, window=None, **kw):
        self.calls.append((key, value, reduce))

    def values(self, reduce):
        return {k[1]: v for k, v, r in self.calls if r == reduce}


def _info(cost, intervened, stage, prefix, cycles, slack=0.0):
    return {"cost": cost, "stage": stage, "prefix_done": prefix, "cycles": cycles,
            "shield": {"intervened": intervened, "slack": slack, "fallback": False}}


def test_safety_metrics_count_cost_interventions_and_lasso_progress():
    cb = rllib.SafetyMetrics()
    ep, log = _Episode(), _Logger()
    cb.on_episode_start(episode=ep)
    steps = [_info(0.0, False, 0, False, 0), _info(1.0, True, 1, True, 0, slack=0.2),
             _info(2.0, True, 2, True, 1)]
    for info in steps:
        ep.info = info
        cb.on_episode_step(episode=ep)
    cb.on_episode_end(episode=ep, metrics_logger=log)
    mean = log.values("mean")
    assert mean == {"episode_cost": 3.0, "episode_interventions": 2.0, "final_stage": 2.0,
                    "prefix_done": 1.0, "cycles": 1.0}
    assert log.values("lifetime_sum") == {"episodes": 1}
    log2 = _Logger()
    cb.on_sample_end(metrics_logger=log2)
    s = log2.values("sum")
    assert s == {"steps": 3.0, "cost": 3.0, "interventions": 2.0, "relaxed": 1.0,
                 "fallback": 0.0, "prefix_steps": 2.0, "stage_sum": 3.0}
    assert log2.values("lifetime_sum") == {"cost_total": 3.0, "interventions_total": 2.0,
                                           "steps_total": 3.0}
    log3 = _Logger()  # the window restarts after each report
    cb.on_sample_end(metrics_logger=log3)
    assert all(v == 0.0 for v in log3.values("sum").values())


def test_make_parallel_env_is_shielded_and_refuses_random_and_trap():
    env = rllib.make_parallel_env("priority", shield=True, max_cycles=10)
    assert isinstance(env, ParallelShieldWrapper)
    assert env.unwrapped.max_cycles == 10
    assert type(env.unwrapped.lasso_env.reward_fn).__name__ == "ProgressReward"  # the env's
    assert not isinstance(rllib.make_parallel_env("priority", shield=False, reward="env"),
                          ParallelShieldWrapper)
    for name in ("random", "trap"):  # (trap once failed as an unknown scenario)
        with pytest.raises(ValueError, match=f"'{name}' .*draws a map per reset.*sb3"):
            rllib.make_parallel_env(name)
    with pytest.raises(ValueError, match="unknown scenario"):
        rllib.make_parallel_env("nope")


def test_find_checkpoint_names_what_is_expected(tmp_path):
    with pytest.raises(ValueError, match="no RLlib run"):
        rllib.find_checkpoint(tmp_path / "missing")
    with pytest.raises(ValueError, match="--engine rllib"):
        rllib.find_checkpoint(tmp_path)
    assert not rllib.is_rllib_run(tmp_path)
    (tmp_path / "checkpoints" / "step_000000100" / "learner_group").mkdir(parents=True)
    (tmp_path / "checkpoints" / "step_000000200" / "learner_group").mkdir(parents=True)
    assert rllib.find_checkpoint(tmp_path).name == "step_000000200"
    (tmp_path / "checkpoint" / "learner_group").mkdir(parents=True)
    assert rllib.find_checkpoint(tmp_path) == tmp_path / "checkpoint"
    assert rllib.is_rllib_run(tmp_path)


@pytest.mark.parametrize("argv, msg", [
    (["--engine", "rllib", "--mode", "joint"], "--mode shared or --mode independent"),
    (["--engine", "rllib", "--algo", "sac"], "PPO only"),
    (["--mode", "independent"], "needs --engine rllib"),
    (["--engine", "torch"], "invalid choice"),
])
def test_cli_train_engine_refusals(argv, msg, capsys):
    assert main(["train", "priority", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("residual, refused", [("baseline", True), ("greedy", True),
                                               (None, False), ("none", False)])
def test_cli_train_rllib_refuses_residual(residual, refused, monkeypatch):
    """``--residual`` (SB3 only) is refused whatever flag spelling the parser gives it."""
    import argparse

    from agents import cli

    called = []
    monkeypatch.setattr(rllib, "require_ray", lambda: None)
    monkeypatch.setattr(rllib, "train", lambda *a, **k: called.append(k) or Path("x"))
    args = argparse.Namespace(scenario="priority", engine="rllib", residual=residual,
                              algo="ppo", mode=None, shield=True, timesteps=1, seed=0,
                              out=None, num_env_runners=0, n_envs=1, address=None,
                              num_cpus=None, no_progress=True)
    if refused:
        with pytest.raises(cli.UsageError, match="--residual is not supported"):
            cli.cmd_train(args)
        assert called == []
    else:
        assert cli.cmd_train(args) == 0 and called[0]["mode"] == "shared"


@pytest.mark.skipif(HAVE_RAY, reason="ray is installed")
def test_cli_train_rllib_without_ray_names_the_extra(capsys, tmp_path):
    assert main(["train", "priority", "--engine", "rllib", "--out", str(tmp_path)]) == 2
    assert "pip install -e '.[rllib]'" in capsys.readouterr().err


@pytest.mark.skipif(HAVE_RAY, reason="ray is installed")
def test_cli_evaluate_rllib_dir_without_ray_names_the_extra(capsys, tmp_path):
    (tmp_path / "checkpoint" / "learner_group").mkdir(parents=True)
    assert main(["evaluate", "priority", "--policy", str(tmp_path), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "pip install -e '.[rllib]'" in err and len(err.strip().splitlines()) == 1


# -- on a local Ray cluster --------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.rllib")
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="ERROR",
             log_to_driver=False)
    yield ray
    ray.shutdown()


SMALL = {"train_batch_size_per_learner": 400, "minibatch_size": 128, "num_epochs": 2}


@pytest.fixture(scope="module")
def shared_run(ray_cluster, tmp_path_factory):
    out = tmp_path_factory.mktemp("rllib") / "prio"
    return rllib.train(
        "priority", shield=True, timesteps=800, seed=0, out=out, num_env_runners=2,
        max_episode_steps=100, ppo=SMALL, checkpoint_freq=400, progress=False,
    )


@pytest.mark.rllib
def test_rllib_two_runners_two_iterations_shielded_cost_zero(shared_run):
    cfg = json.loads((shared_run / "config.json").read_text())
    assert cfg["status"] == "done" and cfg["engine"] == "rllib"
    assert cfg["num_env_runners"] == 2 and cfg["modules"] == ["shared"]
    assert cfg["iterations"] == 2 and cfg["final_timesteps"] >= 800
    assert cfg["versions"]["ray"] != "not installed"
    m = json.loads((shared_run / "metrics.json").read_text())
    assert m["iterations"] == 2 and len(m["history"]) == 2
    assert m["total_cost"] == 0.0
    assert m["episodes"] >= 6  # 800 steps, episodes of 100
    # the callback saw every sampled step, once
    assert m["sampled_steps"] == sum(h["steps_total"] - p for h, p in zip(
        m["history"], [0] + [h["steps_total"] for h in m["history"][:-1]], strict=True))
    assert m["sampled_steps"] == cfg["final_timesteps"]
    assert all(h["cost"] == 0.0 and h["env_steps_per_s"] > 0 for h in m["history"])
    assert all(0.0 <= h["intervention_rate"] <= 1.0 for h in m["history"])
    assert (shared_run / "checkpoint" / "learner_group").is_dir()
    ckpts = sorted(p.name for p in (shared_run / "checkpoints").iterdir())
    assert len(ckpts) == 2 and all(c.startswith("step_") for c in ckpts)


@pytest.mark.rllib
def test_rllib_tensorboard_has_custom_metrics(shared_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (f,) = list((shared_run / "tb").rglob("events.out.tfevents.*"))
    ea = EventAccumulator(str(f))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    for tag in ("env_runners/cbf/cost", "env_runners/cbf/cost_total",
                "env_runners/cbf/interventions", "env_runners/cbf/final_stage",
                "env_runners/cbf/prefix_done", "env_runners/cbf/cycles",
                "cbf/intervention_rate", "cbf/stage", "cbf/prefix_rate",
                "perf/env_steps_per_s", "env_runners/episode_return_mean"):
        assert tag in tags, tag
    assert [e.value for e in ea.Scalars("env_runners/cbf/cost_total")] == [0.0, 0.0]


@pytest.mark.rllib
@pytest.mark.parametrize("which", ["run", "checkpoint", "relative"])
def test_rllib_checkpoint_restored_and_evaluated_cost_zero(shared_run, which, tmp_path, capsys,
                                                          monkeypatch):
    path = shared_run if which == "run" else min((shared_run / "checkpoints").iterdir())
    if which == "relative":  # as typed after `cbf-envs train ... --out runs/x`
        monkeypatch.chdir(shared_run.parent)
        path = Path(shared_run.name)
    js = tmp_path / "eval.json"
    rc = main(["evaluate", "priority", "--policy", str(path), "--shield", "--episodes", "2",
               "--steps", "150", "--json", str(js)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| priority |" in out and "prefix done %" in out
    res = json.loads(js.read_text())
    assert [e["steps"] for e in res["episodes"]] == [150, 150]
    assert all(e["cost"] == 0.0 and e["collisions"] == 0 for e in res["episodes"])
    assert 0.0 <= res["summary"]["intervention_rate"]["mean"] <= 1.0


@pytest.mark.rllib
def test_rllib_run_policy_dir(shared_run, capsys, tmp_path):
    js = tmp_path / "run.json"
    assert main(["run", "priority", "--policy", str(shared_run), "--shield", "--steps", "60",
                 "--json", str(js)]) == 0
    assert "+ shield" in capsys.readouterr().out
    assert json.loads(js.read_text())["cost"] == 0.0


@pytest.mark.rllib
def test_rllib_policy_acts_like_the_module_on_the_parallel_env(shared_run):
    import torch

    env = LassoEnv("priority")
    pol = rllib.load_policy(shared_run, env)
    assert set(pol.mapping.values()) == {"shared"}
    obs, _ = env.reset(seed=3)
    a1, _ = pol.predict(obs, deterministic=True)
    a2, _ = pol.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape == env.action_space.shape and np.all(np.abs(a1) <= 1)
    par = priority_v0.parallel_env()
    pobs, _ = par.reset(seed=3)
    mod = pol.modules["shared"]
    with torch.no_grad():
        logits = mod.forward_inference({"obs": torch.from_numpy(np.stack(
            [pobs[a] for a in par.possible_agents]))})["action_dist_inputs"].numpy()
    np.testing.assert_allclose(a1, np.clip(logits[:, :2], -1, 1).reshape(-1), atol=1e-6)


@pytest.mark.rllib
def test_rllib_independent_mode_cli_one_module_per_robot(ray_cluster, tmp_path, capsys):
    out = tmp_path / "indep"
    rc = main(["train", "corridor", "--engine", "rllib", "--mode", "independent",
               "--num-env-runners", "0", "--timesteps", "1", "--seed", "1", "--out", str(out),
               "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    assert "trained RLlib policy" in capsys.readouterr().out
    cfg = json.loads((out / "config.json").read_text())
    robots = cfg["robots"]
    assert cfg["mode"] == "independent" and cfg["modules"] == robots and len(robots) >= 2
    assert cfg["envs_per_runner"] == 4 and cfg["num_env_runners"] == 0  # --n-envs default
    mods = out / "checkpoint" / "learner_group" / "learner" / "rl_module"
    assert sorted(p.name for p in mods.iterdir() if p.is_dir()) == sorted(robots)
    pol = rllib.load_policy(out, LassoEnv("corridor"))
    assert pol.mapping == {r: r for r in robots}
    with pytest.raises(ValueError, match="another scenario"):
        rllib.load_policy(out, LassoEnv("surveillance"))
    assert json.loads((out / "metrics.json").read_text())["total_cost"] == 0.0


@pytest.mark.rllib
def test_rllib_trains_on_a_relative_toml_path(ray_cluster, tmp_path, monkeypatch):
    from importlib import resources

    from cbf_envs.scenario import load_scenario

    (tmp_path / "maps").mkdir()
    text = (resources.files("cbf_envs") / "scenarios" / "priority.toml").read_text()
    (tmp_path / "maps" / "mine.toml").write_text(text)
    monkeypatch.chdir(tmp_path)
    out = rllib.train("maps/mine.toml", timesteps=1, num_env_runners=1, out="run",
                      max_episode_steps=50, ppo={**SMALL, "train_batch_size_per_learner": 200},
                      progress=False)
    cfg = json.loads((tmp_path / out / "config.json").read_text())
    assert cfg["env_config"]["scenario"] == str((tmp_path / "maps" / "mine.toml").resolve())
    assert cfg["status"] == "done" and cfg["scenario_dict"] == load_scenario(
        "maps/mine.toml").to_dict()


@pytest.mark.rllib
def test_rllib_bad_arguments(ray_cluster, tmp_path):
    with pytest.raises(ValueError, match="mode"):
        rllib.train("priority", mode="joint", out=tmp_path)
    with pytest.raises(ValueError, match="num_env_runners"):
        rllib.train("priority", num_env_runners=-1, out=tmp_path)
    with pytest.raises(ValueError, match="envs_per_runner"):
        rllib.train("priority", envs_per_runner=0, out=tmp_path)
    assert not Path(tmp_path / "config.json").exists()


def _port(address: str) -> str:
    return address.rsplit(":", 1)[1]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    """``ray start --head --block`` in a subprocess (the head of a multi-node cluster);
    terminated by its pid at the end (``--block`` stops the processes it started).
    """
    import subprocess
    import sys
    import time

    pytest.importorskip("ray.rllib")
    exe = Path(sys.executable).with_name("ray")
    port = _free_port()
    log = tmp_path_factory.mktemp("head") / "head.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(
            [str(exe), "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1",
             "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
             f"--ray-client-server-port={_free_port()}", "--block"],
            stdout=fh, stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in log.read_text():
            assert proc.poll() is None, log.read_text()[-2000:]
            assert time.monotonic() < deadline, "ray start --head did not come up in 120 s"
            time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=60)


@pytest.mark.rllib
def test_rllib_cli_connects_to_a_running_cluster_with_address(ray_head, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "addr"
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        [sys.executable, "-m", "agents.cli", "train", "priority", "--engine", "rllib",
         "--address", ray_head, "--num-env-runners", "2", "--n-envs", "1",
         "--timesteps", "1", "--out", str(out), "--no-progress"],
        cwd=root, capture_output=True, text=True, timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["address"] == ray_head and cfg["status"] == "done"
    assert _port(cfg["gcs_address"]) == _port(ray_head)  # that cluster, not a new local one
    assert cfg["cluster_resources"]["CPU"] == 2.0 and cfg["num_env_runners"] == 2
    assert json.loads((out / "metrics.json").read_text())["total_cost"] == 0.0


@pytest.mark.rllib
def test_rllib_without_address_starts_its_own_cluster_next_to_a_running_one(ray_head, tmp_path):
    """A cluster left by ``ray start`` (and its address file) is not joined by default."""
    import subprocess
    import sys

    out = tmp_path / "local"
    code = (
        "from agents import rllib; "
        f"rllib.train('priority', timesteps=1, num_env_runners=0, out={str(out)!r}, "
        "ppo={'train_batch_size_per_learner': 200, 'minibatch_size': 100, 'num_epochs': 1}, "
        "progress=False)"
    )
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["address"] is None and _port(cfg["gcs_address"]) != _port(ray_head)
