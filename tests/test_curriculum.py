import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents.cli import main  # noqa: E402
from agents.curriculum import (  # noqa: E402
    DEFAULT_GAMMA,
    StaggeredStart,
    horizon_gamma,
    stagger_lengths,
)
from agents.train import DEFAULT_ALGO_KWARGS, _make_joint_vec, make_env, train  # noqa: E402


def test_stagger_lengths_spread_the_envs_evenly():
    assert stagger_lengths(6000, 4) == [6000, 4500, 3000, 1500]
    assert stagger_lengths(10, 1) == [10]
    with pytest.raises(ValueError, match="n_envs must be >= 1"):
        stagger_lengths(10, 0)


def test_staggered_start_cuts_only_the_first_episode():
    env = StaggeredStart(make_env("surveillance", shield=False, max_episode_steps=20), 7)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    lengths = []
    for _ in range(3):
        env.reset(seed=0)
        n, done = 0, False
        while not done:
            _, _, term, trunc, info = env.step(zero)
            n, done = n + 1, term or trunc
        lengths.append(n)
    assert lengths == [7, 20, 20]


def test_vector_envs_reset_on_different_steps():
    venv, _ = _make_joint_vec("surveillance", False, 4, "dummy", 0, 40, None, False, 0.0,
                              "progress", stagger=True)
    venv.reset()
    zero = np.zeros((4,) + venv.action_space.shape, dtype=np.float32)
    done_at = {k: [] for k in range(4)}
    for t in range(1, 81):
        _, _, dones, _ = venv.step(zero)
        for k in np.flatnonzero(dones):
            done_at[int(k)].append(t)
    assert done_at == {0: [40, 80], 1: [30, 70], 2: [20, 60], 3: [10, 50]}
    venv.close()
    sync, _ = _make_joint_vec("surveillance", False, 2, "dummy", 0, 40, None, False, 0.0,
                              "progress", stagger=False)
    sync.reset()
    for _ in range(39):
        sync.step(zero[:2])
    assert list(sync.step(zero[:2])[2]) == [True, True]  # without stagger: in lockstep


def test_horizon_gamma_is_one_objective_of_greedy():
    from agents.cli import run_scenario

    g = horizon_gamma("surveillance", steps=1500)
    # the switches of the same greedy + shield rollout (251, 417, 747, 1199 here)
    rows = [row for _, row in run_scenario("surveillance", "greedy", shield=True,
                                           steps=1500)["report"].objectives_reached]
    assert g["switches"] == len(rows) >= 3
    assert g["steps_per_objective"] == pytest.approx(rows[-1] / len(rows))
    assert g["gamma"] == pytest.approx(1 - len(rows) / rows[-1])
    assert DEFAULT_ALGO_KWARGS["sac"]["gamma"] == DEFAULT_GAMMA  # (PPO: 0.99, measured)
    assert abs(DEFAULT_GAMMA - horizon_gamma("surveillance")["gamma"]) < 1e-3


def test_train_records_gamma_stagger_and_env_discount(tmp_path):
    out = train("surveillance", timesteps=64, n_envs=2, out=tmp_path / "r", progress=False,
                checkpoint_freq=0, reward="env", gamma=0.995, max_episode_steps=64,
                algo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1})
    cfg = json.loads((out / "config.json").read_text())
    # the env's own shaping discount 1, whatever the learner's gamma (train's docstring)
    assert cfg["algo_kwargs"]["gamma"] == 0.995 and cfg["env_kwargs"]["discount"] == 1.0
    assert cfg["stagger"] is True and cfg["random_stage"] is False
    with pytest.raises(ValueError, match="gamma must be in"):
        train("surveillance", gamma=1.5, out=tmp_path / "bad")
    with pytest.raises(ValueError, match="max_episode_steps must be >= 1"):
        train("surveillance", max_episode_steps=0, out=tmp_path / "bad")


def test_cli_train_rejects_a_bad_gamma(capsys):
    assert main(["train", "surveillance", "--gamma", "high"]) == 2
    assert "--gamma must be a number or 'auto'" in capsys.readouterr().err


def test_random_stage_starts_vector_envs_across_the_lasso(tmp_path):
    venv, _ = _make_joint_vec("surveillance", True, 4, "dummy", 0, 100,
                              {"start_stage": "random"}, False, 0.0, "env", stagger=True)
    venv.reset()
    stages = [info["stage"] for info in venv.reset_infos]
    assert len(set(stages)) > 1  # seeds 0..3 draw different objectives
    venv.close()
    out = train("surveillance", timesteps=32, n_envs=1, out=tmp_path / "r", progress=False,
                checkpoint_freq=0, random_stage=True, max_episode_steps=32,
                algo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1})
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["random_stage"] is True and cfg["env_kwargs"]["start_stage"] == "random"
    assert cfg["reward"] == "env" and cfg["env_kwargs"]["discount"] == 1.0
    assert cfg["algo_kwargs"]["gamma"] == DEFAULT_ALGO_KWARGS["ppo"]["gamma"] == 0.99


def test_stagger_uses_a_toml_scenarios_max_steps(tmp_path):
    toml = tmp_path / "one.toml"
    toml.write_text(
        'name = "one"\ndynamics = "single_integrator"\nspec = "F r1.A"\nmax_steps = 12\n'
        '[[robots]]\nname = "r1"\nstart = [0.0, 0.0]\n'
        '[regions.A]\nshape = "disc"\ncenter = [1.0, 0.0]\nradius = 0.2\n'
    )
    venv, _ = _make_joint_vec(str(toml), False, 2, "dummy", 0, None, None, False, 0.0,
                              "env", stagger=True)
    venv.reset()
    zero = np.zeros((2,) + venv.action_space.shape, dtype=np.float32)
    done_at = {0: [], 1: []}
    for t in range(1, 13):
        for k in np.flatnonzero(venv.step(zero)[2]):
            done_at[int(k)].append(t)
    assert done_at == {0: [12], 1: [6]}  # env 1 of 2: its first episode is cut at 12 / 2
    venv.close()
