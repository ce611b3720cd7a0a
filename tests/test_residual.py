import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch  # noqa: E402
from stable_baselines3 import PPO, SAC  # noqa: E402

from agents import GreedyPolicy, LassoQPPolicy  # noqa: E402
from agents.cli import main  # noqa: E402
from agents.evaluate import evaluate, load_policy  # noqa: E402
from agents.residual import (  # noqa: E402
    ResidualAction,
    ResidualPolicy,
    make_nominal,
    mark_residual,
    residual_of,
    zero_action_head,
)
from agents.train import make_env, train  # noqa: E402
from cbf_envs.env import LassoEnv  # noqa: E402
from shields.wrappers import ShieldWrapper  # noqa: E402


def _fresh(cls, env, nominal="greedy", **kw):
    model = cls("MlpPolicy", env, seed=0, device="cpu", **kw)
    zero_action_head(model)
    mark_residual(model, nominal)
    return model


@pytest.mark.parametrize("cls", [PPO, SAC])
@pytest.mark.parametrize("nominal", ["greedy", "baseline"])
def test_fresh_residual_model_acts_exactly_like_its_nominal(cls, nominal):
    env = make_env("surveillance", shield=True, residual=nominal)
    model = _fresh(cls, env, nominal, **({"learning_starts": 0} if cls is SAC else {}))
    pol = ResidualPolicy(model, nominal, env)
    ref = (GreedyPolicy if nominal == "greedy" else LassoQPPolicy)(env)
    obs, _ = env.reset(seed=0)
    for _ in range(60):
        learned, _ = model.predict(obs, deterministic=True)
        assert np.all(learned == 0.0)
        a, _ = pol.predict(obs, deterministic=True)
        want = ref.predict(obs)[0]
        assert np.array_equal(a, np.clip(want, -1, 1))
        obs, *_ = env.step(learned)  # ResidualAction adds the nominal's action
    assert env.unwrapped.sim.t == 60


def test_unzeroed_model_is_not_the_nominal():
    """The zeroing is what makes the start exact (the check above could not pass without)."""
    env = make_env("surveillance", shield=True, residual="greedy")
    model = PPO("MlpPolicy", env, seed=0, device="cpu")
    obs, _ = env.reset(seed=0)
    assert np.abs(model.predict(obs, deterministic=True)[0]).max() > 1e-4


def test_residual_action_with_zero_residual_is_the_shielded_nominal():
    a = ResidualAction(ShieldWrapper(LassoEnv("surveillance")), "greedy")
    b = ShieldWrapper(LassoEnv("surveillance"))
    a.reset(seed=0)
    b.reset(seed=0)
    greedy = GreedyPolicy(b)
    zero = np.zeros(a.action_space.shape, dtype=np.float32)
    for _ in range(300):
        _, ra, _, _, ia = a.step(zero)
        _, rb, _, _, ib = b.step(greedy.predict(None)[0])
        assert ra == rb and ia["shield"]["correction_norm"] == ib["shield"]["correction_norm"]
    assert np.array_equal(a.unwrapped.sim.x, b.unwrapped.sim.x)
    assert np.array_equal(a.last_nominal, greedy.predict(None)[0])


def test_residual_save_load_round_trip_evaluates_identically(tmp_path):
    env = make_env("surveillance", shield=True, residual="greedy")
    model = _fresh(PPO, env)
    with torch.no_grad():  # a non-trivial residual, so the round trip is not the nominal's
        model.policy.action_net.weight.normal_(0.0, 0.05)
    path = tmp_path / "model.zip"
    model.save(path)
    back = load_policy(path, LassoEnv("surveillance"))
    assert isinstance(back, ResidualPolicy) and back.nominal_name == "greedy"
    assert residual_of(back.model) == "greedy"
    res = evaluate("surveillance", str(path), shield=True, episodes=1, max_steps=150)
    # the same episode by hand, with the model in memory
    ev = ShieldWrapper(LassoEnv("surveillance"))
    pol = ResidualPolicy(model, "greedy", ev)
    obs, _ = ev.reset(seed=0)
    ret = 0.0
    for _ in range(150):
        obs, r, *_ = ev.step(pol.predict(obs, deterministic=True)[0])
        ret += r
    assert res["episodes"][0]["return"] == pytest.approx(ret, abs=1e-9)
    greedy = evaluate("surveillance", "greedy", shield=True, episodes=1, max_steps=150)
    assert res["episodes"][0]["return"] != greedy["episodes"][0]["return"]


def test_residual_of_reads_the_run_config_for_models_without_the_mark(tmp_path):
    env = make_env("surveillance", shield=False)
    model = PPO("MlpPolicy", env, seed=0, device="cpu")
    (tmp_path / "checkpoints").mkdir()
    path = tmp_path / "checkpoints" / "model_1_steps.zip"
    model.save(path)
    assert residual_of(PPO.load(path), path) is None
    (tmp_path / "config.json").write_text(json.dumps({"algo": "ppo", "residual": "baseline"}))
    assert residual_of(PPO.load(path), path) == "baseline"
    (tmp_path / "config.json").write_text(json.dumps({"algo": "ppo", "residual": "magic"}))
    with pytest.raises(ValueError, match="not a known nominal"):
        residual_of(PPO.load(path), path)


def test_residual_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="unknown residual nominal 'magic'"):
        train("surveillance", residual="magic", out=tmp_path)
    with pytest.raises(ValueError, match="mode='joint'"):
        train("surveillance", residual="greedy", mode="shared", out=tmp_path)
    with pytest.raises(ValueError, match="unknown residual nominal"):
        ResidualAction(LassoEnv("surveillance"), "zero")


def test_cli_train_residual_then_evaluate_applies_the_nominal(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "surveillance", "--residual", "greedy", "--timesteps", "256",
                 "--n-envs", "1", "--out", str(out), "--no-progress"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["residual"] == "greedy"
    m = json.loads((out / "metrics.json").read_text())
    assert m["total_cost"] == 0.0
    assert residual_of(PPO.load(out / "model.zip")) == "greedy"
    capsys.readouterr()
    assert main(["evaluate", "surveillance", "--policy", str(out / "model.zip"), "--shield",
                 "--episodes", "1", "--steps", "50", "--json", "-"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["episodes"][0]["steps"] == 50 and res["episodes"][0]["cost"] == 0.0
    assert main(["run", "surveillance", "--policy", str(out / "model.zip"), "--shield",
                 "--steps", "50"]) == 0


def test_train_residual_sac_skips_the_uniform_warm_up(tmp_path):
    out = train("surveillance", algo="sac", residual="greedy", timesteps=64, n_envs=1,
                out=tmp_path / "sac", progress=False, checkpoint_freq=0,
                algo_kwargs={"batch_size": 16, "buffer_size": 1000}, max_episode_steps=64)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["algo_kwargs"]["learning_starts"] == 0 and cfg["residual"] == "greedy"
    back = load_policy(out / "model.zip", LassoEnv("surveillance"))
    assert isinstance(back, ResidualPolicy) and isinstance(back.model, SAC)


def test_residual_critic_warmup_keeps_the_nominal_until_the_actor_trains(tmp_path):
    """--residual with --critic-warmup N: during the warm-up only the value function
    learns, so the zeroed action head (and log_std) stay exactly as built and the trained
    model still acts exactly like its nominal; after N timesteps the head moves (that the
    critic learns meanwhile is test_train's critic warm-up test)."""
    kw = dict(algo="ppo", shield=True, residual="greedy-lookahead", n_envs=1, seed=0,
              progress=False, checkpoint_freq=0, max_episode_steps=128, log_every=128,
              algo_kwargs={"n_steps": 64, "batch_size": 64, "n_epochs": 2,
                           "learning_rate": 1e-3})

    def head(out):
        pol = PPO.load(Path(out) / "model.zip", device="cpu").policy
        return (pol.action_net.weight.detach().clone(), pol.action_net.bias.detach().clone(),
                pol.log_std.detach().clone())

    warm = train("surveillance", timesteps=128, out=tmp_path / "warm", critic_warmup=128, **kw)
    w, b, log_std = head(warm)
    assert torch.count_nonzero(w) == 0 and torch.count_nonzero(b) == 0
    assert torch.equal(log_std, torch.full_like(log_std, -1.0))
    env = make_env("surveillance", shield=True, residual="greedy-lookahead")
    pol = load_policy(Path(warm) / "model.zip", env)
    ref = make_nominal("greedy-lookahead", env)
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        assert np.array_equal(pol.predict(obs)[0], np.clip(ref.predict(obs)[0], -1, 1))
        obs, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    both = train("surveillance", timesteps=256, out=tmp_path / "both", critic_warmup=128, **kw)
    assert torch.count_nonzero(head(both)[0]) > 0


def test_cli_residual_choices_are_the_nominals():
    """The parser lists the nominals literally (it imports nothing heavy); they must be
    agents.residual.NOMINALS, which is derived from agents.greedy.GREEDY_POLICIES."""
    from agents.cli_parser import build_parser
    from agents.greedy import GREEDY_POLICIES
    from agents.residual import NOMINALS

    train_parser = build_parser()._subparsers._group_actions[0].choices["train"]
    (residual,) = [a for a in train_parser._actions if a.dest == "residual"]
    assert tuple(residual.choices) == NOMINALS == (*GREEDY_POLICIES, "baseline")
