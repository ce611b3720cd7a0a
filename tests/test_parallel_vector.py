"""The batched parallel API (``cbf_envs.parallel_vector``) against ``B`` PettingZoo parallel
envs seeded alike: per-agent observations, rewards, terminations and truncations, across
truncation and the next-step autoreset; shielded against ``ParallelShieldWrapper``; a map
family in the loop mode; bad input refused by name."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import cbf_envs
from cbf_envs.parallel_vector import LassoParallelVectorEnv, parallel_vector_env
from cbf_envs.vector import LassoVectorEnv

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _follow(pvec, singles, T, seed, atol, shielded=False):
    """Step ``pvec`` and the single parallel envs with the same random actions; compare."""
    B = pvec.num_envs
    obs, infos = pvec.reset(seed=seed)
    first = [e.reset(seed=seed + b) for b, e in enumerate(singles)]
    agents = pvec.possible_agents
    for b, (o, _) in enumerate(first):
        for a in agents:
            np.testing.assert_allclose(obs[a][b], o[a], rtol=0, atol=atol)
    rng = np.random.default_rng(7)
    done = np.zeros(B, bool)
    seen = {"trunc": False, "auto": False}
    for t in range(T):
        acts = {a: rng.uniform(-1.2, 1.2, (B, 2)).astype(np.float32) for a in agents}
        obs, rew, term, trunc, infos = pvec.step(acts)
        for b, e in enumerate(singles):
            if done[b]:
                o, _ = e.reset()
                r = {a: 0.0 for a in agents}
                te = tr = {a: False for a in agents}
                seen["auto"] = True
            else:
                o, r, te, tr, _ = e.step({a: acts[a][b] for a in agents})
            for a in agents:
                np.testing.assert_allclose(obs[a][b], o[a], rtol=0, atol=atol,
                                           err_msg=f"step {t} env {b} agent {a}")
                assert abs(rew[a][b] - r[a]) <= max(atol, 1e-9), (t, b, a)
                assert term[a][b] == te[a] and trunc[a][b] == tr[a], (t, b, a)
        assert all(obs[a].shape == (B,) + pvec.observation_space(a).shape for a in agents)
        assert all(pvec.observation_space(a).contains(obs[a][0]) for a in agents)
        seen["trunc"] |= bool(trunc[agents[0]].any())
        done = term[agents[0]] | trunc[agents[0]]
        if shielded:
            assert infos[agents[0]]["shield"]["path"].shape == (B,)
    assert seen["trunc"] and seen["auto"]


@pytest.mark.parametrize("scenario, kw", [("surveillance", {}), ("swarm10", {}),
                                          ("corridor", {"local_map": 5})])
def test_batched_parallel_env_follows_parallel_envs(scenario, kw):
    pvec = parallel_vector_env(scenario, num_envs=3, max_cycles=30, **kw)
    assert pvec._base.mode == "batched"
    singles = [cbf_envs.parallel_env(scenario, max_cycles=30, **kw) for _ in range(3)]
    assert pvec.possible_agents == singles[0].possible_agents
    assert pvec.observation_space("r1") == singles[0].observation_space("r1")
    _follow(pvec, singles, 75, 4, atol=0.0)
    assert pvec.state().shape == (3,) + pvec.state_space.shape


def test_batched_parallel_env_under_the_batched_shield():
    from shields import ParallelShieldWrapper, VectorShieldWrapper

    pvec = LassoParallelVectorEnv(VectorShieldWrapper(LassoVectorEnv(3, "surveillance",
                                                                     max_episode_steps=30)))
    assert pvec.vec.mode == "batched"
    singles = [ParallelShieldWrapper(cbf_envs.parallel_env("surveillance", max_cycles=30))
               for _ in range(3)]
    _follow(pvec, singles, 70, 2, atol=1e-6, shielded=True)


def test_a_map_family_loops_with_the_same_api():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        vec = gym.make_vec("cbf_envs/RandomLasso-v0", num_envs=2,
                           vectorization_mode="vector_entry_point", max_episode_steps=20)
        pvec = LassoParallelVectorEnv(vec)
        assert pvec._base.mode == "loop"
        singles = [cbf_envs.parallel_env("random", max_cycles=20) for _ in range(2)]
        _follow(pvec, singles, 45, 9, atol=0.0)


def test_bad_input_is_refused_by_name():
    pvec = parallel_vector_env("corridor", num_envs=2)
    pvec.reset(seed=0)
    good = {a: np.zeros((2, 2), np.float32) for a in pvec.possible_agents}
    with pytest.raises(ValueError, match="missing \\['r2'\\]"):
        pvec.step({"r1": good["r1"]})
    with pytest.raises(ValueError, match="unknown \\['r9'\\]"):
        pvec.step({**good, "r9": good["r1"]})
    with pytest.raises(ValueError, match="'r1' must have shape \\(2, 2\\)"):
        pvec.step({**good, "r1": np.zeros(3)})
    with pytest.raises(TypeError, match="dict"):
        pvec.step(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="agent_rewards='own'"):
        parallel_vector_env("corridor", num_envs=2, agent_rewards="own")
    with pytest.raises(TypeError, match="LassoVectorEnv"):
        LassoParallelVectorEnv(gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")]))
    with pytest.raises(RuntimeError, match="reset"):
        parallel_vector_env("corridor", num_envs=2).state()


def test_bench_reports_the_batched_parallel_api_against_a_loop():
    """``cbf-envs bench``'s ``parallel.*`` keys (figures only: no speed is asserted)."""
    from agents.bench_vector import parallel_figures

    out = parallel_figures({}, 0.0, scenario="corridor", B=4)
    pre = "parallel.corridor.B4"
    assert out[f"{pre}.shielded_env_steps_per_s"] > 0
    assert out[f"{pre}.loop_shielded_env_steps_per_s"] > 0
    assert out[f"{pre}.speedup_vs_loop"] == pytest.approx(
        out[f"{pre}.shielded_env_steps_per_s"] / out[f"{pre}.loop_shielded_env_steps_per_s"])
