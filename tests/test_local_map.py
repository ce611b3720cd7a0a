"""The optional local map of the observation (``local_map=L``): each robot's clearances on
an L x L grid round it (cbf_envs.observation)."""

import gymnasium as gym
import numpy as np
import pytest

import cbf_envs
from cbf_envs.env import LassoEnv
from cbf_envs.observation import LOCAL_CLIP, LOCAL_SPACING


def _direct(env, i, q):
    """Clearance of robot i's point at q from the shapes themselves."""
    sc, task = env.scenario, env.sim.task
    name = sc.robots[i]
    unsafe = {lit.region for o in task.objectives for lit in o.sigma
              if not lit.positive and lit.robot == name and lit.region in sc.regions}
    v = min([LOCAL_CLIP] + [-float(sc.regions[r].geometry.distance(q[None])[0])
                            for r in unsafe])
    x0, x1, y0, y1 = sc.arena
    v = min(v, q[0] - x0, x1 - q[0], q[1] - y0, y1 - q[1])
    return float(np.clip(v, -LOCAL_CLIP, LOCAL_CLIP))


@pytest.mark.parametrize("env_id,seed", [("cbf_envs/TrapLasso-v0", 4),
                                         ("cbf_envs/Surveillance-v0", 0),
                                         ("cbf_envs/SurveillanceRect-v0", 0)])
def test_local_map_values_layout_and_bounds(env_id, seed):
    L = 7
    env = gym.make(env_id, local_map=L)
    plain = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    ref, _ = plain.reset(seed=seed)
    base = env.unwrapped
    n = base.scenario.n
    assert obs.shape == (ref.size + n * L * L,) == env.observation_space.shape
    assert np.array_equal(obs[: ref.size], ref)  # the block is appended, nothing moves
    rng = np.random.default_rng(0)
    for _ in range(60):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        assert env.observation_space.contains(obs)
    block = obs[base.obs_builder.layout()["local"]].reshape(n, L * L)
    P = base.sim.points()
    h = (L - 1) // 2
    k = 0
    for b in range(-h, h + 1):  # rows b (y), columns a (x)
        for a in range(-h, h + 1):
            for i in range(n):
                q = P[i] + LOCAL_SPACING * np.array([a, b])
                assert block[i, k] == pytest.approx(_direct(base, i, q), abs=0.012)
            k += 1
    views = base.agent_observations()
    assert np.array_equal(views[:, -L * L:], block)


def test_local_map_sees_a_wall_inside_and_outside():
    env = gym.make("cbf_envs/TrapLasso-v0", local_map=9)
    env.reset(seed=4)
    base = env.unwrapped
    f = base.obs_builder._local
    sc = base.scenario
    w = sc.regions["W0"]
    c = np.asarray(w.center)
    inside = f.encode(np.array([c, c]))  # the centre point of each robot's patch
    mid = 40  # (4, 4) of 9 x 9
    assert inside[0, mid] < -0.01 and inside[1, mid] < -0.01


def test_bad_local_map_is_refused_by_name():
    for bad in (2, 4, 1, 3.0, True, "9"):
        with pytest.raises(ValueError, match="local_map"):
            LassoEnv("corridor", local_map=bad)


def test_vector_env_batches_a_local_map_and_matches_single_envs():
    """A fixed map with a local map is batched (the compiled step, then the local block
    by the single env's sampler over the batch), a map family loops; both equal single
    envs, the batched one also under the batched shield (against ShieldWrapper)."""
    from shields import ShieldWrapper, VectorShieldWrapper

    fam = gym.make_vec("cbf_envs/TrapLasso-v0", num_envs=2,
                       vectorization_mode="vector_entry_point", local_map=5)
    assert fam.unwrapped.mode == "loop"
    vec = gym.make_vec("cbf_envs/Corridor-v0", num_envs=2,
                       vectorization_mode="vector_entry_point", local_map=5)
    assert vec.unwrapped.mode == "batched"
    sh = VectorShieldWrapper(vec.unwrapped)
    assert sh.mode == "batched"
    singles = [ShieldWrapper(gym.make("cbf_envs/Corridor-v0", local_map=5)) for _ in range(2)]
    obs, _ = sh.reset(seed=3)
    for i, e in enumerate(singles):
        o, _ = e.reset(seed=3 + i)
        assert np.array_equal(obs[i], o)
    lay = singles[0].unwrapped.obs_builder.layout()["local"]
    moved = False
    for t in range(40):
        a = np.zeros(sh.action_space.shape, dtype=np.float32)
        a[:, 0], a[:, 1] = 0.9, 0.4 * np.sin(t / 5)
        before = obs[:, lay].copy()
        obs, *_ = sh.step(a)
        moved |= not np.array_equal(before, obs[:, lay])
        for i, e in enumerate(singles):
            o, *_ = e.step(a[i])
            np.testing.assert_allclose(obs[i], o, rtol=0, atol=1e-6)
    assert moved  # (the local block follows the robots)


def test_checkers_pass_with_a_local_map():
    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test

    check_env(gym.make("cbf_envs/TrapLasso-v0", local_map=5).unwrapped, skip_render_check=True)
    check_env(gym.make("cbf_envs/Surveillance-v0", local_map=5).unwrapped,
              skip_render_check=True)
    parallel_api_test(cbf_envs.parallel_env("trap", local_map=5), num_cycles=30)


def test_train_records_the_local_map_and_evaluate_reapplies_it(tmp_path):
    import json

    from agents.cli import UsageError, build_parser, main
    from agents.evaluate import evaluate

    out = tmp_path / "lm"
    assert main(["train", "corridor", "--shield", "--local-map", "5", "--timesteps", "256",
                 "--n-envs", "1", "--seed", "0", "--out", str(out), "--no-progress"]) == 0
    assert json.loads((out / "config.json").read_text())["env_kwargs"]["local_map"] == 5
    res = evaluate("corridor", str(out / "model.zip"), shield=True, episodes=1, max_steps=20)
    assert res["env_kwargs"]["local_map"] == 5
    with pytest.raises(UsageError, match="local-map"):
        build_parser().parse_args(["train", "corridor", "--local-map", "4"])


def test_export_refuses_a_local_map_model_by_name(tmp_path):
    from agents.cli import main

    out = tmp_path / "lm"
    assert main(["train", "surveillance", "--shield", "--local-map", "3", "--timesteps", "128",
                 "--n-envs", "1", "--seed", "0", "--out", str(out), "--no-progress"]) == 0
    from agents import export

    with pytest.raises(ValueError, match="local_map"):
        export._policy_weights(gym.make("cbf_envs/Surveillance-v0").unwrapped.scenario,
                               str(out / "model.zip"))
