import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents.evaluate import evaluate  # noqa: E402
from agents.train import default_out, make_env, resolve_scenario, train  # noqa: E402


@pytest.fixture(scope="module")
def shielded_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "surv"
    path = train(
        "surveillance", algo="ppo", shield=True, timesteps=2048, n_envs=2, seed=0, out=out,
        progress=False, checkpoint_freq=1024, max_episode_steps=256,
        algo_kwargs={"n_steps": 256, "batch_size": 128, "n_epochs": 2}, log_every=256,
    )
    return Path(path)


def test_train_writes_model_config_tensorboard_and_checkpoints(shielded_run):
    out = shielded_run
    assert (out / "model.zip").exists()
    assert list((out / "tb").rglob("events.out.tfevents.*"))
    assert list((out / "checkpoints").glob("model_*_steps.zip"))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["status"] == "done" and cfg["algo"] == "ppo" and cfg["shield"] is True
    assert cfg["scenario_dict"]["name"] == "surveillance"
    assert "stable-baselines3" in cfg["versions"] and "torch" in cfg["versions"]
    assert cfg["algo_kwargs"]["n_steps"] == 256
    # torch's thread count as train set it, after the batched env started numba's pool
    end = json.loads((out / "metrics.json").read_text())["torch_threads_end"]
    assert cfg["vec"] == "batched" and cfg["torch_threads"] == end == 1


def test_train_shielded_total_cost_is_zero(shielded_run):
    m = json.loads((shielded_run / "metrics.json").read_text())
    assert m["steps"] >= 2048
    assert m["total_cost"] == 0.0
    assert m["episodes"] >= 8  # 2 envs x 2048 / 256
    assert m["history"] and all(h["safety/cost_total"] == 0.0 for h in m["history"])


def test_train_tensorboard_has_safety_scalars(shielded_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (f,) = list((shielded_run / "tb").rglob("events.out.tfevents.*"))
    ea = EventAccumulator(str(f))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    for tag in ("safety/cost", "safety/cost_total", "shield/intervention_rate",
                "shield/mean_correction", "shield/fallback_rate", "shield/relaxed_rate",
                "task/stage", "task/cycles", "task/prefix_done_rate"):
        assert tag in tags
    assert all(e.value == 0.0 for e in ea.Scalars("safety/cost_total"))


def test_train_model_reloads_and_evaluates(shielded_run):
    res = evaluate("surveillance", str(shielded_run / "model.zip"), shield=True, episodes=1,
                   max_steps=100)
    json.dumps(res)
    (ep,) = res["episodes"]
    assert ep["steps"] == 100 and ep["cost"] == 0.0
    assert 0.0 <= ep["intervention_rate"] <= 1.0


def test_train_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="algo must be"):
        train("surveillance", algo="dqn", out=tmp_path)
    with pytest.raises(ValueError, match="mode must be"):
        train("surveillance", mode="nope", out=tmp_path)
    with pytest.raises(ValueError, match="unknown scenario 'nowhere'"):
        train("nowhere", out=tmp_path)


def test_train_resolves_scenarios(tmp_path):
    assert resolve_scenario("surveillance")[0] == "cbf_envs/Surveillance-v0"
    assert resolve_scenario("random")[0] == "cbf_envs/RandomLasso-v0"
    toml = tmp_path / "one.toml"
    toml.write_text(
        'name = "one"\ndynamics = "single_integrator"\nspec = "F r1.A"\n'
        '[[robots]]\nname = "r1"\nstart = [0.0, 0.0]\n'
        '[regions.A]\nshape = "disc"\ncenter = [1.0, 0.0]\nradius = 0.2\n'
    )
    env_id, kw = resolve_scenario(str(toml))
    assert env_id == "cbf_envs/Lasso-v0" and kw["scenario"] == str(toml.resolve())
    env = make_env(str(toml), shield=True, max_episode_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        *_, trunc, info = env.step(env.action_space.sample())
    assert trunc and "shield" in info
    assert default_out("a/b/one.toml", "ppo", False, 3) == Path("runs/one-ppo-noshield-s3")


def test_train_shared_mode_without_parallel_env_says_so(tmp_path, monkeypatch):
    import cbf_envs

    monkeypatch.delattr(cbf_envs, "parallel_env", raising=False)
    with pytest.raises(NotImplementedError, match="parallel_env"):
        train("surveillance", mode="shared", timesteps=64, out=tmp_path, progress=False)


@pytest.mark.slow
def test_train_sac_short_run(tmp_path):
    out = train("priority", algo="sac", timesteps=1500, n_envs=1, out=tmp_path / "sac",
                progress=False, max_episode_steps=300, checkpoint_freq=0,
                algo_kwargs={"learning_starts": 200})
    m = json.loads((out / "metrics.json").read_text())
    assert m["total_cost"] == 0.0
    assert evaluate("priority", str(out / "model.zip"), True, episodes=1, max_steps=50)


def test_train_shared_mode_parameter_sharing(tmp_path):
    pytest.importorskip("supersuit")
    import cbf_envs

    if not hasattr(cbf_envs, "parallel_env"):
        pytest.skip("cbf_envs.parallel_env not available")
    out = train("surveillance", mode="shared", shield=True, timesteps=768, n_envs=1,
                out=tmp_path / "shared", progress=False, checkpoint_freq=0,
                max_episode_steps=128, algo_kwargs={"n_steps": 128, "batch_size": 128,
                                                    "n_epochs": 1}, log_every=128)
    cfg = json.loads((out / "config.json").read_text())
    m = json.loads((out / "metrics.json").read_text())
    assert cfg["mode"] == "shared" and cfg["agents_per_env"] == 3
    assert m["total_cost"] == 0.0
    # 3 agent slots per env: env steps counted once, so 768 slot-steps = 256 env steps
    assert m["steps"] == 256 and m["episodes"] == 2


def test_shared_model_acts_on_the_joint_env_per_robot(tmp_path):
    """A --mode shared model evaluates on the joint env (evaluate / run --policy): each
    robot's action is the model's on that robot's PettingZoo view of the same state."""
    pytest.importorskip("supersuit")
    import gymnasium as gym

    import cbf_envs
    from agents.evaluate import load_policy
    from agents.shared import SharedPolicy, mode_of

    out = train("surveillance", mode="shared", shield=True, timesteps=384, n_envs=1,
                out=tmp_path / "shared", progress=False, checkpoint_freq=0,
                max_episode_steps=128, algo_kwargs={"n_steps": 128, "batch_size": 128,
                                                    "n_epochs": 1}, log_every=128)
    env = gym.make("cbf_envs/Surveillance-v0")
    pol = load_policy(out / "model.zip", env)
    assert isinstance(pol, SharedPolicy) and mode_of(pol.model) == "shared"
    par = cbf_envs.parallel_env("surveillance")
    obs, _ = env.reset(seed=3)
    pobs, _ = par.reset(seed=3)
    for _ in range(20):
        a, _ = pol.predict(obs, deterministic=True)
        assert a.shape == env.action_space.shape and a.dtype == np.float32
        want = {ag: pol.model.predict(pobs[ag], deterministic=True)[0] for ag in par.agents}
        # (one batched forward pass against one per robot: float32 rounding only)
        np.testing.assert_allclose(a, np.concatenate([want[ag] for ag in par.agents]),
                                   rtol=1e-5, atol=1e-7)
        views = env.unwrapped.agent_observations()
        for i, ag in enumerate(par.agents):
            np.testing.assert_array_equal(views[i], pobs[ag])
        obs, *_ = env.step(a)
        pobs, *_ = par.step({ag: a[2 * i: 2 * i + 2] for i, ag in enumerate(par.agents)})
    # evaluate() and the CLI's run take it as any model
    row = evaluate("surveillance", str(out / "model.zip"), True, episodes=1, max_steps=30)
    assert row["episodes"][0]["steps"] == 30
    # the Robotarium export refuses it by name (its bundle runs a joint MLP)
    from agents.export import export_robotarium

    with pytest.raises(ValueError, match="--mode shared"):
        export_robotarium("surveillance", tmp_path / "bundle", policy=str(out / "model.zip"))
    # a joint model is not taken for a shared one, and a wrong scenario is named
    with pytest.raises(ValueError, match="one robot's observation"):
        SharedPolicy(pol.model, gym.make("cbf_envs/Swarm20-v0"))


def test_mode_of_reads_the_model_then_the_run_config(tmp_path):
    from agents.shared import mark_mode, mode_of

    class M:  # (a stand-in: mode_of reads an attribute or the run's config.json)
        pass

    m = M()
    assert mode_of(m) == "joint"
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "config.json").write_text(json.dumps({"mode": "shared"}))
    assert mode_of(m, tmp_path / "checkpoints" / "model_1_steps.zip") == "shared"
    mark_mode(m, "joint")
    assert mode_of(m, tmp_path / "model.zip") == "joint"
    with pytest.raises(ValueError, match="'joint' or 'shared'"):
        mark_mode(m, "independent")



def test_linear_learning_rate_falls_to_zero_and_is_saved(tmp_path):
    """``learning_rate="lin_<rate>"`` (rl-zoo's spelling) falls linearly to 0 over the run,
    is recorded as given in config.json, and the saved model loads with it."""
    from agents.evaluate import load_model
    from agents.train import LinearLR, learning_rate_of

    sched = learning_rate_of("lin_2e-3")
    assert isinstance(sched, LinearLR) and sched(1.0) == 2e-3 and sched(0.25) == 5e-4
    assert learning_rate_of(3e-4) == 3e-4
    for bad in ("2e-3", "lin_", "lin_-1", True, 0.0):
        with pytest.raises(ValueError, match="learning_rate"):
            learning_rate_of(bad)
    with pytest.raises(ValueError, match="learning_rate"):
        train("priority", timesteps=64, out=tmp_path / "bad", progress=False,
              algo_kwargs={"learning_rate": "slow"})
    assert not (tmp_path / "bad" / "config.json").exists()  # (failed before writing)
    out = train("priority", timesteps=256, n_envs=1, out=tmp_path / "lin", progress=False,
                checkpoint_freq=0, max_episode_steps=64,
                algo_kwargs={"learning_rate": "lin_2e-3", "n_steps": 128, "batch_size": 64,
                             "n_epochs": 1})
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["algo_kwargs"]["learning_rate"] == "lin_2e-3"
    model = load_model(out / "model.zip")
    assert model.lr_schedule(0.5) == pytest.approx(1e-3)
    # SB3 logs the rate it used last: below the start, at the end of the run
    assert model.policy.optimizer.param_groups[0]["lr"] < 2e-3



@pytest.mark.parametrize("scenario,kw", [("random", {"check": False}),
                                         ("trap", {"difficulty": "easy"})])
def test_shared_mode_on_the_map_families(scenario, kw, tmp_path):
    """--mode shared on random/trap trains over the family's PettingZoo env (a new map
    per reset, every one shielded), and its model evaluates on the Gymnasium family."""
    pytest.importorskip("supersuit")
    out = train(scenario, mode="shared", shield=True, timesteps=1024, n_envs=2,
                out=tmp_path / "fam", progress=False, checkpoint_freq=0,
                max_episode_steps=64, env_kwargs=kw, seed=5,
                algo_kwargs={"n_steps": 128, "batch_size": 128, "n_epochs": 1},
                log_every=128)
    cfg = json.loads((out / "config.json").read_text())
    m = json.loads((out / "metrics.json").read_text())
    assert cfg["mode"] == "shared" and cfg["agents_per_env"] == 2
    # 2 envs x 128 steps x 2 rollouts, episodes of 64 steps: 8 episodes, each its own map
    assert m["steps"] == 512 and m["episodes"] == 8 and m["total_cost"] == 0.0
    row = evaluate(scenario, str(out / "model.zip"), True, episodes=2, max_steps=40,
                   env_kwargs=kw)
    assert [e["steps"] for e in row["episodes"]] == [40, 40]


def test_shared_training_metrics_read_the_episode_that_ended(tmp_path):
    """SuperSuit merges the next episode's reset info over the last step's: the training
    metrics of --mode shared must count the episode that ended (its stage, its cost), as
    agents.shared.TerminalInfo keeps it in info["terminal_info"]."""
    ss = pytest.importorskip("supersuit")
    import cbf_envs
    from agents import GreedyParallelPolicy
    from agents.callbacks import SafetyCallback
    from agents.shared import TerminalInfo
    from shields.wrappers import ParallelShieldWrapper

    penv = ParallelShieldWrapper(cbf_envs.parallel_env("surveillance", max_cycles=400))
    greedy = GreedyParallelPolicy(penv)
    venv = ss.pettingzoo_env_to_vec_env_v1(TerminalInfo(penv))
    venv.reset(seed=0)
    cb = SafetyCallback(agents_per_env=3)
    cb._ep_cost = None
    for t in range(400):
        acts, _ = greedy.predict()
        obs, rew, terms, truncs, infos = venv.step(
            np.stack([acts[a] for a in penv.possible_agents]))
        dones = terms | truncs
        cb.locals = {"infos": infos, "dones": dones}
        cb.num_timesteps = t + 1
        cb._on_step()
    assert dones.all() and infos[0]["stage"] == 0  # (the reset's, merged over the step's)
    last = infos[0]["terminal_info"]
    assert last["stage"] >= 1 and "shield" in last  # greedy got r3 to A in 400 steps
    assert cb.episodes == 1 and cb.episode_log[-1]["stage"] == last["stage"]
    assert cb.total_steps == 400 and cb.total_cost == 0.0


def test_init_starts_from_a_saved_model_and_refuses_a_mismatch(shielded_run, tmp_path):
    """train(init=...) continues from the saved weights (fine-tuning) with this run's
    hyperparameters, and names what differs when the model does not fit the run."""
    import torch
    from stable_baselines3 import PPO

    src = PPO.load(shielded_run / "model.zip", device="cpu")
    kw = dict(algo="ppo", shield=True, n_envs=2, seed=1, progress=False,
              max_episode_steps=256, log_every=256,
              algo_kwargs={"n_steps": 256, "batch_size": 128, "n_epochs": 1,
                           "learning_rate": 1e-12})
    out = train("surveillance", timesteps=256, out=tmp_path / "ft",
                init=str(shielded_run / "model.zip"), **kw)
    ft = PPO.load(Path(out) / "model.zip", device="cpu")
    # a learning rate of 1e-12: the weights are the source's (to float precision), not new
    for a, b in zip(src.policy.parameters(), ft.policy.parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    assert ft.learning_rate == 1e-12
    cfg = json.loads((Path(out) / "config.json").read_text())
    assert cfg["init"] == str(shielded_run / "model.zip") and cfg["status"] == "done"
    # a fresh model with the same seed is different (so the check above is not vacuous)
    fresh = train("surveillance", timesteps=256, out=tmp_path / "fresh", **kw)
    fr = PPO.load(Path(fresh) / "model.zip", device="cpu")
    assert not all(torch.allclose(a, b, atol=1e-6)
                   for a, b in zip(src.policy.parameters(), fr.policy.parameters(), strict=True))
    with pytest.raises(ValueError, match="has observation space"):
        train("corridor", timesteps=256, out=tmp_path / "bad",
              init=str(shielded_run / "model.zip"), **kw)
    src.cbf_mode = "shared"  # same spaces, another mode
    src.save(tmp_path / "shared.zip")
    with pytest.raises(ValueError, match="has mode 'shared', this run has 'joint'"):
        train("surveillance", timesteps=256, out=tmp_path / "bad2",
              init=str(tmp_path / "shared.zip"), **kw)
    with pytest.raises(ValueError, match="no model file"):
        train("surveillance", timesteps=256, out=tmp_path / "bad3", init="nope.zip", **kw)


def test_critic_warmup_trains_only_the_critic_then_everything(shielded_run, tmp_path):
    """train(init=..., critic_warmup=N): the first N timesteps move the value function
    only (the actor and log_std stay the source's exactly); after them, both move."""
    import torch
    from stable_baselines3 import PPO

    src = PPO.load(shielded_run / "model.zip", device="cpu")
    kw = dict(algo="ppo", shield=True, n_envs=2, seed=1, progress=False,
              max_episode_steps=256, log_every=256, init=str(shielded_run / "model.zip"),
              algo_kwargs={"n_steps": 128, "batch_size": 128, "n_epochs": 2,
                           "learning_rate": 1e-3})

    def parts(model):
        pol = model.policy
        critic = {id(p) for p in list(pol.mlp_extractor.value_net.parameters())
                  + list(pol.value_net.parameters())}
        actor = [p.detach().clone() for p in pol.parameters() if id(p) not in critic]
        return actor, [p.detach().clone() for p in pol.parameters() if id(p) in critic]

    sa, sc = parts(src)
    out = train("surveillance", timesteps=256, out=tmp_path / "warm", critic_warmup=256, **kw)
    wa, wc = parts(PPO.load(Path(out) / "model.zip", device="cpu"))
    assert all(torch.equal(a, b) for a, b in zip(sa, wa, strict=True))
    assert not all(torch.allclose(a, b) for a, b in zip(sc, wc, strict=True))
    assert json.loads((Path(out) / "config.json").read_text())["critic_warmup"] == 256
    out = train("surveillance", timesteps=512, out=tmp_path / "both", critic_warmup=256, **kw)
    ba, _ = parts(PPO.load(Path(out) / "model.zip", device="cpu"))
    assert not all(torch.allclose(a, b) for a, b in zip(sa, ba, strict=True))
    with pytest.raises(ValueError, match="critic_warmup needs algo='ppo'"):
        train("surveillance", timesteps=256, out=tmp_path / "bad", **{**kw, "algo": "sac",
              "algo_kwargs": None, "init": None}, critic_warmup=10)
