"""The Robotarium's simulator (rps) as a plant, and the exported Robotarium submission."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rps")

import gymnasium as gym  # noqa: E402

import cbf_envs  # noqa: E402, F401
from agents.cli import main, run_scenario  # noqa: E402
from agents.export import FORBIDDEN, export_robotarium, vendored_modules  # noqa: E402
from cbf_envs.env import LassoEnv  # noqa: E402
from cbf_envs.robotarium import with_robotarium_limits  # noqa: E402
from cbf_envs.scenario import ScenarioError, load_scenario, scenario_from_dict  # noqa: E402

UNICYCLE_BUILTINS = [s for s in cbf_envs.builtin_scenarios()
                     if load_scenario(s).dynamics_kind == "unicycle"]
KINDS = ("actuator", "collision", "boundary")


def _toml_data(name: str) -> dict:
    from agents.export import _scenario_data

    return _scenario_data(load_scenario(name))


def _with_rps_limits(name: str, tmp_path: Path) -> str:
    """A TOML copy of built-in ``name`` with ``limits = "robotarium"`` (the Robotarium's
    wheel speeds, centre collisions and arena margin, shields.dynamics).
    """
    from agents.cli import _toml

    data = _toml_data(name)
    data["limits"] = "robotarium"
    path = tmp_path / f"{name}_rps.toml"
    path.write_text("\n".join(_toml(data)) + "\n")
    return str(path)


# -- the plant ----------------------------------------------------------------------------
def test_state_follows_rps_poses_and_errors_are_in_info():
    from agents.lasso_qp import LassoQPPolicy

    env = gym.make("cbf_envs/Surveillance-v0", plant="robotarium")
    base = env.unwrapped
    pol = LassoQPPolicy(env)
    obs, info = env.reset(seed=0)
    assert info["robotarium_errors"] == dict.fromkeys(KINDS, 0)
    plant = base.sim.plant
    exact = base.sim.dynamics
    prev = dict.fromkeys(KINDS, 0)
    moved = 0.0
    for _ in range(60):
        x0 = base.sim.x.copy()
        a, _ = pol.predict(obs)
        obs, _r, _te, _tr, info = env.step(a)
        # the project's state is rps's pose, re-read (rps integrates with Euler)
        np.testing.assert_array_equal(base.sim.x, plant.r.poses.T)
        x_exact = exact.step(x0, _u_of(plant, x0), base.scenario.dt)
        moved = max(moved, float(np.abs(base.sim.x - x_exact).max()))
        e = info["robotarium_errors"]
        assert set(e) == set(KINDS) and all(isinstance(v, int) for v in e.values())
        assert all(e[k] >= prev[k] for k in KINDS)  # cumulative for the episode
        prev = e
    assert 0 < moved < 1e-3  # Euler vs the exact unicycle: sub-millimetre, not zero
    assert 0 < plant.drift["max"] < 1e-3 and plant.drift["steps"] == 60


def _u_of(plant, x0):
    """The point velocities the plant's last (v, omega) correspond to at pose x0."""
    v, w = plant.last_inputs
    th = x0[:, 2]
    l = plant.dynamics.projection_distance
    return np.stack([v * np.cos(th) - l * w * np.sin(th), v * np.sin(th) + l * w * np.cos(th)],
                    axis=1)


def test_error_counts_are_per_episode_and_match_rps():
    """rps 0.0.0's _validate(errors={}) shares one dict across instances: each episode
    must still count only its own errors. A unicycle driven at full speed on a spot
    turns with omega = |u|/l, far above the wheel limit (with limits = "ideal", which
    keep |omega| <= 3.6 rad/s but not the wheels): actuator errors every step.
    """
    data = _toml_data("surveillance")
    data["plant"], data["limits"] = "robotarium", "ideal"
    sc = scenario_from_dict(data)
    env = LassoEnv(sc)
    counts = []
    for _ in range(2):
        env.reset(seed=0)
        a = np.zeros(2 * sc.n, dtype=np.float32)
        a[1] = 1.0  # robot 1 heading 0: its point moves sideways, so it turns hard
        for _ in range(5):
            *_, info = env.step(a)
        counts.append(info["robotarium_errors"])
    assert counts[0] == counts[1]
    assert counts[0]["actuator"] >= 4


def test_plant_scenario_key_and_kwarg_checks():
    data = _toml_data("surveillance")
    data["plant"] = "robotarium"
    sc = scenario_from_dict(data)
    assert sc.plant == "robotarium" and sc.to_dict()["plant"] == "robotarium"
    assert LassoEnv(sc).sim.plant is not None
    assert LassoEnv(sc, plant="exact").sim.plant is None
    si = _toml_data("corridor")
    si["plant"] = "robotarium"
    with pytest.raises(ScenarioError, match="unicycle"):
        scenario_from_dict(si)
    data["plant"] = "rps"
    with pytest.raises(ScenarioError, match="unknown plant 'rps'"):
        scenario_from_dict(data)
    with pytest.raises(ValueError, match="needs dynamics = 'unicycle'"):
        LassoEnv("corridor", plant="robotarium")
    with pytest.raises(ValueError, match="unknown plant"):
        LassoEnv("surveillance", plant="euler")


def test_pettingzoo_env_takes_the_plant():
    from cbf_envs import surveillance_v0

    penv = surveillance_v0.parallel_env(plant="robotarium")
    penv.reset(seed=0)
    *_, infos = penv.step({a: np.zeros(2, dtype=np.float32) for a in penv.agents})
    assert all(infos[a]["robotarium_errors"] == dict.fromkeys(KINDS, 0) for a in infos)


def test_cli_run_plant_reports_errors(tmp_path, capsys):
    out = tmp_path / "run.json"
    assert main(["run", "surveillance", "--steps", "100", "--plant", "robotarium",
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "plant robotarium (rps): errors actuator" in text and "drift" in text
    d = json.loads(out.read_text())
    assert d["plant"] == "robotarium" and set(d["robotarium_errors"]) == set(KINDS)
    assert 0 < d["drift"]["max"] < 1e-3
    assert main(["run", "corridor", "--plant", "robotarium"]) == 2
    assert "unicycle" in capsys.readouterr().err


RUNS = [("baseline", False), ("greedy", True), ("random", True)]


@pytest.mark.parametrize("scenario", UNICYCLE_BUILTINS)
@pytest.mark.parametrize(("policy", "shield"), RUNS)
def test_zero_rps_errors_and_same_task_results(scenario, policy, shield):
    """Issue 14 point 4: the built-in as shipped (limits = "robotarium"), 3000 steps
    through rps: zero errors, the exact plant's task results.
    """
    assert load_scenario(scenario).limits == "robotarium"
    rps = run_scenario(scenario, policy, shield, steps=3000, plant="robotarium")
    exact = run_scenario(scenario, policy, shield, steps=3000, plant="exact")
    assert rps["robotarium_errors"] == dict.fromkeys(KINDS, 0), rps["robotarium_errors"]
    r1, r0 = rps["report"], exact["report"]
    assert (r1.prefix_done_step is None) == (r0.prefix_done_step is None)
    assert r1.cycles == r0.cycles
    if policy != "random":  # the controllers do the task (surveillance: the prefix)
        assert r0.prefix_done_step is not None and r0.cycles >= 1
    if r0.prefix_done_step is not None:
        assert abs(r1.prefix_done_step - r0.prefix_done_step) <= 30
    assert rps["cost"] == exact["cost"] == 0


# -- the export ---------------------------------------------------------------------------
_BLOCK = textwrap.dedent(f"""
    import importlib.abc, importlib.machinery, sys
    class _Block(importlib.abc.MetaPathFinder, importlib.abc.Loader):
        # importing a forbidden module fails (probing it with find_spec still works,
        # as for any installed module; the fresh-venv test has them truly absent)
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in {FORBIDDEN!r}:
                return importlib.machinery.ModuleSpec(name, self)
        def create_module(self, spec):
            raise ImportError("the bundle may not import " + spec.name)
        def exec_module(self, module):
            raise ImportError("the bundle may not import " + module.__name__)
    sys.meta_path.insert(0, _Block())
""")



def _bundle_velocities(main_py: Path, poses: np.ndarray, tmp_path: Path) -> np.ndarray:
    """Run main.py's controller (everything before the Robotarium is built) in a fresh
    process that cannot import numba, DAQP, gymnasium, torch ..., on ``poses`` (T, 3, N).
    """
    np.save(tmp_path / "poses.npy", poses)
    script = _BLOCK + textwrap.dedent(f"""
        import numpy as np
        src = open({str(main_py)!r}).read().split("\\nr = make_robotarium(")[0]
        ns = {{"__name__": "bundle"}}
        exec(compile(src, {str(main_py)!r}, "exec"), ns)
        ctl = ns["controller"]
        out = np.array([ctl(p) for p in np.load({str(tmp_path / 'poses.npy')!r})])
        np.save({str(tmp_path / 'dxu.npy')!r}, out)
        bad = sorted(m for m in sys.modules if m.split(".")[0] in {FORBIDDEN!r})
        assert not bad, bad
        assert sys.modules["cbf_envs.sim"].__spec__.origin == "main.py"
    """)
    subprocess.run([sys.executable, "-c", script], cwd=tmp_path, check=True, timeout=600,
                   env={**os.environ, "PYTHONPATH": ""})
    return np.load(tmp_path / "dxu.npy")


def _project_run(policy, shield: bool, steps: int, model=None):
    """The project's env on the rps plant: poses before each step and the (v, omega)
    sent to rps. ``model``: a MODEL.zip path, loaded as ``run`` / ``evaluate`` do.
    """
    from agents.evaluate import load_policy
    from agents.policies import make_policy
    from shields.wrappers import ShieldWrapper

    sc = with_robotarium_limits(load_scenario("surveillance"))  # as the export does
    base = LassoEnv(sc, plant="robotarium")
    env = ShieldWrapper(base) if shield else base
    pol = load_policy(model, env) if model is not None else make_policy(policy, env, 0)
    obs, _ = env.reset(seed=0)
    poses, dxu = [], []
    for _ in range(steps):
        poses.append(base.sim.plant.r.poses.copy())
        a, _ = pol.predict(obs, deterministic=True)
        obs, *_ = env.step(a)
        dxu.append(base.sim.plant.last_inputs.copy())
    return np.array(poses), np.array(dxu), base.sim.task


@pytest.mark.parametrize(("policy", "shield", "steps"),
                         [("baseline", False, 1000), ("greedy", True, 900),
                          ("baseline", True, 300), ("greedy-preposition", True, 600)])
def test_export_gives_the_projects_velocities(tmp_path, policy, shield, steps):
    """The bundle's controller (vendored sources, no numba, cvxopt) on the poses of the
    project's own run returns the velocities the project sent, to 1e-6.
    """
    poses, dxu, task = _project_run(policy, shield, steps)
    if steps >= 400:
        assert task.index > 0  # the run switches objectives (the task state is exercised)
    main_py = export_robotarium("surveillance", tmp_path / "bundle", policy, shield, steps=10)
    got = _bundle_velocities(main_py, poses, tmp_path)
    assert got.shape == dxu.shape
    assert np.abs(got - dxu).max() < 1e-6, np.abs(got - dxu).max()


@pytest.mark.parametrize(("algo", "residual"), [("ppo", None), ("sac", None), ("ppo", "greedy")])
def test_export_mlp_policy_as_numpy_weights(tmp_path, algo, residual):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO, SAC

    from agents.residual import mark_residual

    env = LassoEnv(with_robotarium_limits(load_scenario("surveillance")), plant="robotarium")
    if algo == "ppo":
        model = PPO("MlpPolicy", env, seed=0, n_steps=64, batch_size=64,
                    policy_kwargs={"net_arch": [32, 32]}, device="cpu")
    else:
        model = SAC("MlpPolicy", env, seed=0, buffer_size=100,
                    policy_kwargs={"net_arch": [32, 32]}, device="cpu")
    mark_residual(model, residual)  # (a residual model adds its nominal's action)
    model.save(tmp_path / "model.zip")
    poses, dxu, _ = _project_run("mlp", True, 150, model=str(tmp_path / "model.zip"))
    main_py = export_robotarium("surveillance", tmp_path / "bundle", str(tmp_path / "model.zip"),
                                True, steps=10)
    assert "torch" not in main_py.read_text().split("_SOURCES = ")[0]
    got = _bundle_velocities(main_py, poses, tmp_path)
    assert np.abs(got - dxu).max() < 1e-6, np.abs(got - dxu).max()


def _run_bundle(main_py: Path, python: str = sys.executable, block: bool = True) -> dict:
    code = (_BLOCK if block else "") + f"import runpy; runpy.run_path({str(main_py)!r}, " \
        "run_name='__main__')"
    p = subprocess.run([python, "-c", code], cwd=main_py.parent, capture_output=True, text=True,
                       timeout=1200, env={**os.environ, "PYTHONPATH": ""}, check=True)
    line = next(s for s in p.stdout.splitlines() if s.startswith("cbf-envs: "))
    assert "DEBUG OUTPUT" in p.stdout  # call_at_scripts_end ran
    return json.loads(line[len("cbf-envs: "):])


def test_exported_bundle_runs_with_zero_errors_and_the_projects_task(tmp_path):
    main_py = export_robotarium("surveillance", tmp_path / "b", "greedy", True, steps=3000)
    text = main_py.read_text()
    for needle in ("robotarium.Robotarium(number_of_robots=N", "initial_conditions=",
                   "r.get_poses()", "r.set_velocities(np.arange(N), dxu)", "r.step()",
                   "r.call_at_scripts_end()"):
        assert needle in text
    got = _run_bundle(main_py)
    ref = run_scenario(_with_rps_limits("surveillance", tmp_path), "greedy", True, steps=3000,
                       plant="robotarium")
    assert got["robotarium_errors"] == dict.fromkeys(KINDS, 0)
    assert got["cycles"] == ref["report"].cycles
    assert abs(got["prefix_done_step"] - ref["report"].prefix_done_step) <= 30


def test_vendored_modules_are_the_projects_sources():
    import agents.rps_controller
    import cbf_envs.sim

    src = vendored_modules()
    assert src["cbf_envs.sim"] == Path(cbf_envs.sim.__file__).read_text()
    assert src["agents.rps_controller"] == Path(agents.rps_controller.__file__).read_text()
    assert "cbf_envs.env" not in src and "shields.wrappers" not in src  # (gymnasium)


def test_export_bad_input(tmp_path, capsys):
    assert main(["export", "corridor", "--robotarium", str(tmp_path / "a")]) == 2
    assert "unicycle" in capsys.readouterr().err
    assert main(["export", "surveillance", "--robotarium", str(tmp_path / "b"),
                 "--policy", "zero"]) == 2
    assert ("baseline, greedy, greedy-preposition, greedy-lookahead or MODEL.zip"
            in capsys.readouterr().err)
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "x.txt").write_text("mine")
    assert main(["export", "surveillance", "--robotarium", str(tmp_path / "c")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["export", "surveillance", "--robotarium", str(tmp_path / "c"),
                 "--steps", "5", "--force"]) == 0
    assert (tmp_path / "c" / "main.py").exists() and (tmp_path / "c" / "x.txt").exists()


@pytest.mark.slow
def test_bundle_in_a_fresh_venv_with_only_rps(tmp_path):
    """``python -m venv V && V/bin/pip install robotarium-python-simulator`` and nothing
    else: the surveillance bundle runs there with zero errors (slow: the install).
    """
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = str(venv / "bin" / "python")
    subprocess.run([py, "-m", "pip", "install", "-q", "robotarium-python-simulator"],
                   check=True, timeout=1200)
    main_py = export_robotarium("surveillance", tmp_path / "b", "greedy", True, steps=3000)
    got = _run_bundle(main_py, python=py, block=False)
    print(got)
    assert got["robotarium_errors"] == dict.fromkeys(KINDS, 0)
    ref = run_scenario(_with_rps_limits("surveillance", tmp_path), "greedy", True, steps=3000,
                       plant="robotarium")
    assert got["cycles"] == ref["report"].cycles
    assert abs(got["prefix_done_step"] - ref["report"].prefix_done_step) <= 30
