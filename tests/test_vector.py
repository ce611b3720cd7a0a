"""The batched env (cbf_envs.vector): the same episodes as B single envs, Gymnasium's API."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import cbf_envs
from cbf_envs.vector import LassoVectorEnv, to_sb3

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

IDS = sorted(i for i in gym.registry if i.startswith("cbf_envs/"))


def _singles(scenario, B, seed, steps, **kw):
    envs = [gym.make(cbf_envs.env_id(scenario), max_episode_steps=steps, **kw) for _ in range(B)]
    return envs, [e.reset(seed=seed + k) for k, e in enumerate(envs)]


def _same_info(single: dict, vec: dict, k: int, where):
    for key, a in single.items():
        assert vec["_" + key][k], (where, key)
        b = vec[key][k]
        if isinstance(a, float):
            assert abs(a - b) <= 1e-12, (where, key, a, b)
        else:
            assert a == b, (where, key, a, b)


def _single_steps(envs, done, A):
    """Each single env's ``(obs, reward, term, trunc, info)`` for the action row ``A[k]``,
    as the batch's next-step autoreset gives them (an env that ended resets instead)."""
    out = []
    for k, e in enumerate(envs):
        if done[k]:
            ok, ik = e.reset()
            out.append((ok, 0.0, False, False, ik))
        else:
            out.append(e.step(A[k]))
    return out


@pytest.mark.parametrize("scenario, kw", [
    ("surveillance", {}), ("corridor", {}), ("priority", {}), ("swarm10", {}),
    ("surveillance_rect", {}), ("corridor", {"local_map": 5}),
    ("surveillance_rect", {"local_map": 3})])
def test_batch_follows_single_envs(scenario, kw):
    """Positions, observations, rewards, terminations, truncations and infos of a batch
    equal B single envs made by gym.make and seeded alike, across truncation at
    max_episode_steps and the next-step autoreset (with a local map too: its block is
    the single env's sampler over the batch)."""
    B, T, steps = 3, 75, 30
    vec = gym.make_vec(cbf_envs.env_id(scenario), num_envs=B,
                       vectorization_mode="vector_entry_point", max_episode_steps=steps, **kw)
    assert vec.unwrapped.mode == "batched"
    obs, info = vec.reset(seed=5)
    envs, first = _singles(scenario, B, 5, steps, **kw)
    for k in range(B):
        np.testing.assert_array_equal(obs[k], first[k][0])
        _same_info(first[k][1], info, k, "reset")
    rng = np.random.default_rng(1)
    done = np.zeros(B, bool)
    seen_trunc = seen_auto = False
    for t in range(T):
        A = rng.uniform(-1.3, 1.3, vec.action_space.shape).astype(np.float32)
        obs, rew, term, trunc, info = vec.step(A)
        seen_auto |= bool(done.any())
        for k, (ok, rk, tk, uk, ik) in enumerate(_single_steps(envs, done, A)):
            e = envs[k]
            np.testing.assert_allclose(vec.unwrapped.points[k], e.unwrapped.sim.points(),
                                       atol=1e-9, rtol=0)
            np.testing.assert_array_equal(obs[k], ok)
            assert abs(rew[k] - rk) <= 1e-9 and term[k] == tk and trunc[k] == uk, (t, k)
            _same_info(ik, info, k, t)
        seen_trunc |= bool(trunc.any())
        done = term | trunc
    assert seen_trunc and seen_auto


def test_every_registered_id_makes_a_vector_env():
    for i in IDS:
        vec = gym.make_vec(i, num_envs=2, vectorization_mode="vector_entry_point")
        assert isinstance(vec.unwrapped, gym.vector.VectorEnv)
        assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
        obs, info = vec.reset(seed=0)
        assert obs.shape == vec.observation_space.shape == (2,) + vec.single_observation_space.shape
        assert vec.action_space.shape == (2,) + vec.single_action_space.shape
        obs, rew, term, trunc, info = vec.step(vec.action_space.sample())
        assert vec.observation_space.contains(obs), i
        assert rew.shape == term.shape == trunc.shape == (2,)
        assert info["_stage"].all() and info["stage"].shape == (2,)
        vec.close()


def test_random_maps_loop_single_envs():
    """RandomLasso (maps differ per env) loops over single envs inside the class."""
    vec = gym.make_vec("cbf_envs/RandomLasso-v0", num_envs=2,
                       vectorization_mode="vector_entry_point")
    assert vec.unwrapped.mode == "loop"
    obs, _ = vec.reset(seed=[3, 4])
    single = gym.make("cbf_envs/RandomLasso-v0")
    o1, _ = single.reset(seed=4)
    np.testing.assert_array_equal(obs[1], o1)
    with pytest.raises(RuntimeError, match="needs the compiled batch.*mode 'loop'"):
        vec.unwrapped.shield_batch_state()  # (a clear error, not an AttributeError)


def test_seeds_and_random_stage():
    """reset(seed=int) seeds env i with seed + i; a list gives one seed each; the stage
    drawn by start_stage='random' follows each env's seed."""
    vec = LassoVectorEnv(4, "surveillance", start_stage="random")
    _, info = vec.reset(seed=10)
    singles = [cbf_envs.env.LassoEnv("surveillance", start_stage="random") for _ in range(4)]
    want = [e.reset(seed=10 + k)[1]["stage"] for k, e in enumerate(singles)]
    assert info["stage"].tolist() == want
    _, info2 = vec.reset(seed=[13, 12, 11, 10])
    assert info2["stage"].tolist() == want[::-1]
    with pytest.raises(ValueError, match="4 seeds"):
        vec.reset(seed=[1, 2])


@pytest.mark.parametrize("scenario", ["surveillance", "corridor"])
def test_reset_mask_resets_only_masked_envs(scenario):
    """``reset(options={"reset_mask": m})`` resets the masked envs and leaves the others
    exactly as they were (state, observation, step count, stall counter): a batch with
    partial resets follows single envs of which only the masked ones were reset, across
    truncation at max_episode_steps (a unicycle and a single integrator)."""
    B, steps = 3, 12
    vec = gym.make_vec(cbf_envs.env_id(scenario), num_envs=B,
                       vectorization_mode="vector_entry_point", max_episode_steps=steps)
    obs, _ = vec.reset(seed=2)
    envs, _ = _singles(scenario, B, 2, steps)
    rng = np.random.default_rng(3)
    done = np.zeros(B, bool)
    seen_trunc = False
    for t in range(40):
        prev = obs
        if t % 7 == 6:
            mask = np.array([t % 2 == 0, True, False])
            state = vec.unwrapped.states.copy()
            obs, info = vec.reset(options={"reset_mask": mask})
            assert info["_stage"].tolist() == mask.tolist()
            for k, e in enumerate(envs):
                if mask[k]:
                    ok, ik = e.reset()
                    np.testing.assert_array_equal(obs[k], ok)
                    _same_info(ik, info, k, ("reset", t))
                    done[k] = False
                else:  # untouched: the same bits
                    np.testing.assert_array_equal(vec.unwrapped.states[k], state[k])
                    np.testing.assert_array_equal(obs[k], prev[k])
        A = rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32)
        obs, rew, term, trunc, info = vec.step(A)
        for k, (ok, rk, tk, uk, ik) in enumerate(_single_steps(envs, done, A)):
            np.testing.assert_array_equal(obs[k], ok)
            assert abs(rew[k] - rk) <= 1e-9 and term[k] == tk and trunc[k] == uk, (t, k)
            _same_info(ik, info, k, t)
        seen_trunc |= bool(trunc[2])
        done = term | trunc
    assert seen_trunc  # (env 2, never reset by mask, reached its time limit)


def test_kept_sines_and_cosines_are_those_of_the_headings():
    """The batched step keeps each unicycle's sin, cos of its heading from step to step
    (the input limits, the dynamics and the observation read them): after resets,
    steps, autoresets and partial resets they are ``math.sin``/``math.cos`` of the
    heading, to the bit."""
    vec = LassoVectorEnv(4, "surveillance", max_episode_steps=9)
    vec.reset(seed=0)
    rng = np.random.default_rng(0)

    def check():
        th = vec.states[..., 2]
        want = np.stack([np.vectorize(math.sin)(th), np.vectorize(math.cos)(th)], axis=-1)
        np.testing.assert_array_equal(vec._st.sc, want)

    check()
    for t in range(25):
        vec.step(rng.uniform(-1, 1, vec.action_space.shape))
        check()
        if t == 12:
            vec.reset(options={"reset_mask": np.array([True, False, True, False])})
            check()


def test_non_finite_action_is_refused_and_nothing_moves():
    vec = LassoVectorEnv(2, "corridor")
    vec.reset(seed=0)
    P = vec.points.copy()
    A = np.zeros(vec.action_space.shape)
    A[1, 2] = np.nan
    with pytest.raises(ValueError, match="env 1 at indices \\[2\\]"):
        vec.step(A)
    np.testing.assert_array_equal(vec.points, P)


def test_other_reward_loops_with_the_same_api():
    vec = LassoVectorEnv(2, "corridor", reward="progress")
    assert vec.mode == "loop"
    vec.reset(seed=0)
    _, rew, *_ = vec.step(np.zeros(vec.action_space.shape, np.float32))
    assert rew.shape == (2,)


def test_render_env_zero():
    vec = LassoVectorEnv(2, "corridor", render_mode="rgb_array", render_size=(96, 64))
    vec.reset(seed=0)
    vec.step(np.zeros(vec.action_space.shape, np.float32))
    frame = vec.render()
    assert frame.ndim == 3 and frame.shape[2] == 3


def test_single_env_is_a_batch_of_one():
    vec = LassoVectorEnv(1, "surveillance")
    env = gym.make("cbf_envs/Surveillance-v0")
    o, _ = vec.reset(seed=0)
    o1, _ = env.reset(seed=0)
    np.testing.assert_array_equal(o[0], o1)
    a = np.full((1, 6), 0.7, np.float32)
    o, r, *_ = vec.step(a)
    o1, r1, *_ = env.step(a[0])
    np.testing.assert_array_equal(o[0], o1)
    assert r[0] == r1


def test_sb3_adapter_learns():
    from stable_baselines3 import PPO

    venv = to_sb3(LassoVectorEnv(2, "corridor", max_episode_steps=40), first_lengths=[10, None])
    venv.seed(0)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=32, n_epochs=1, seed=0, verbose=0)
    model.learn(256)
    assert len(model.ep_info_buffer) > 0  # Monitor-like episode stats reached SB3
    obs = venv.reset()
    obs, rew, done, infos = venv.step(np.zeros((2, 4), np.float32))
    assert obs.shape == (2, 55) and len(infos) == 2 and "cost" in infos[0]


def test_sb3_adapter_resets_done_envs_in_the_same_step():
    venv = to_sb3(LassoVectorEnv(2, "corridor", max_episode_steps=3))
    venv.reset()
    for _ in range(2):
        _, _, done, _ = venv.step(np.zeros((2, 4), np.float32))
        assert not done.any()
    obs, _, done, infos = venv.step(np.zeros((2, 4), np.float32))
    assert done.all() and infos[0]["TimeLimit.truncated"]
    assert "terminal_observation" in infos[0] and infos[0]["episode"]["l"] == 3
    first = LassoVectorEnv(1, "corridor").reset(seed=0)[0][0]
    np.testing.assert_array_equal(obs[0], first)


def test_sb3_adapter_on_the_batch_follows_it_on_single_envs():
    """The SB3 adapter resets the envs that end with ``reset_mask`` (staggered first
    episodes: at different steps); on the batched env it returns what it returns on a
    loop of single envs (Gymnasium's SyncVectorEnv): the same observations, rewards,
    dones and episode lengths, so the other envs' episodes are not cut short."""
    B, steps = 3, 12
    eid = cbf_envs.env_id("surveillance")
    batched = LassoVectorEnv(B, "surveillance", max_episode_steps=steps)
    loop = LassoVectorEnv(B, env_fn=lambda: gym.make(eid, max_episode_steps=steps),
                          max_episode_steps=steps)
    assert (batched.mode, loop.mode) == ("batched", "loop")
    venvs = [to_sb3(v, first_lengths=[5, None, 9]) for v in (batched, loop)]
    for v in venvs:
        v.seed(4)
    o = [v.reset() for v in venvs]
    np.testing.assert_array_equal(o[0], o[1])
    rng = np.random.default_rng(5)
    lengths = [[], []]
    for _ in range(40):
        A = rng.uniform(-1, 1, (B, 6)).astype(np.float32)
        out = [v.step(A) for v in venvs]
        for j in range(3):
            np.testing.assert_allclose(out[0][j], out[1][j], atol=1e-9, rtol=0)
        for k, v in enumerate(out):
            lengths[k] += [(b, i["episode"]["l"]) for b, i in enumerate(v[3]) if "episode" in i]
    assert lengths[0] == lengths[1]
    assert {b for b, _ in lengths[0]} == {0, 1, 2}
    assert (2, steps) in lengths[0]  # (a whole episode next to the others' resets)


def test_train_vec_batched(tmp_path):
    """``cbf-envs train --vec batched``: PPO on the shielded batched env, staggered starts."""
    from agents.train import train

    train("corridor", algo="ppo", shield=True, timesteps=128, n_envs=2, vec="batched",
          seed=0, out=tmp_path, checkpoint_freq=10**9, max_episode_steps=50,
          algo_kwargs={"n_steps": 64, "batch_size": 64, "n_epochs": 1})
    assert any(tmp_path.iterdir())
    with pytest.raises(ValueError, match="vec='batched' does not support residual"):
        train("corridor", timesteps=64, n_envs=2, vec="batched", residual="greedy",
              out=tmp_path)
