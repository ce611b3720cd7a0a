"""PettingZoo ParallelEnv / AEC env: API tests, seeding, rendering, shield, LassoEnv parity.

Every test fails on an unexpected warning (module-level ``filterwarnings("error")``). The
only warnings tolerated are named where they are tolerated: PettingZoo's ``api_test``
recommends agent names like ``player_0`` while ours are the robot names (the contract), and
``render_mode="human"`` warns once when pygame or a display is missing.
"""

from __future__ import annotations

import random
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence

with warnings.catch_warnings():
    # importing pettingzoo.test loads deprecated classic envs (DeprecationWarning)
    warnings.simplefilter("ignore")
    from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
    from pettingzoo.test.render_test import collect_render_results, render_test

import cbf_envs
from cbf_envs import corridor_v0, parallel, priority_v0, surveillance_v0
from cbf_envs.env import LassoEnv
from shields import ParallelShieldWrapper

pytestmark = pytest.mark.filterwarnings("error")

INFO_KEYS = {
    "cost", "stage", "objective", "prefix_done", "cycles", "reached", "violated", "stalled",
    "collision", "cost_literals", "cost_collision",
}
NAMING = "We recommend agents to be named"

USER_TOML = """
name = "user-pair"
dynamics = "single_integrator"
dt = 0.05
max_steps = 400
arena = [-1.0, 1.0, -1.0, 1.0]
max_speed = 0.3
collision_distance = 0.1
spec = "GF (scout.A & tank.B) & GF (scout.B & tank.A) & G (link & !scout.O & !tank.O)"

[[robots]]
name = "scout"
start = [-0.6, 0.2]

[[robots]]
name = "tank"
start = [-0.6, -0.2]

[regions.A]
shape = "disc"
center = [0.6, 0.3]
radius = 0.15

[regions.B]
shape = "disc"
center = [0.6, -0.3]
radius = 0.15

[regions.O]
shape = "ellipse"
center = [0.0, 0.0]
axes = [0.15, 0.1]
angle = 0.3

[propositions.link]
kind = "connectivity"
robots = ["scout", "tank"]
delta1 = 1.5
delta2 = 0.1
"""


@pytest.fixture
def user_toml(tmp_path):
    p = tmp_path / "user_pair.toml"
    p.write_text(USER_TOML)
    return p


MODULES = {"surveillance_v0": surveillance_v0, "corridor_v0": corridor_v0,
           "priority_v0": priority_v0}


def _factories(name, path):
    """(parallel factory, AEC factory) for a module name or the user TOML."""
    if name == "user_toml":
        return (lambda **kw: cbf_envs.parallel_env(scenario=path, **kw),
                lambda **kw: parallel.env(scenario=path, **kw))
    m = MODULES[name]
    return m.parallel_env, m.env


ENVS = [*MODULES, "user_toml"]


@pytest.fixture(params=ENVS)
def factories(request, user_toml):
    return _factories(request.param, user_toml)


def _random_actions(env, rng):
    return {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}


# -- PettingZoo's own tests -------------------------------------------------------------------
def test_parallel_api(factories):
    par, _ = factories
    parallel_api_test(par(), num_cycles=120)


def test_parallel_seed(factories):
    par, _ = factories
    parallel_seed_test(lambda: par(max_cycles=60), num_cycles=60)


def test_parallel_seed_shielded(factories):
    """Shielded infos are deterministic: no wall-clock timings in ``info["shield"]``."""
    par, _ = factories
    parallel_seed_test(lambda: ParallelShieldWrapper(par(max_cycles=60)), num_cycles=60)


def test_parallel_shield_timings_are_an_option():
    env = ParallelShieldWrapper(priority_v0.parallel_env(max_cycles=5))
    assert env.last_timings == {}
    env.reset(seed=0)
    _, _, _, _, infos = env.step(_random_actions(env, np.random.default_rng(0)))
    timing = {"solve_seconds", "build_seconds"}
    assert not timing & set(infos["r1"]["shield"])
    assert set(env.last_timings) == timing and env.last_timings["build_seconds"] >= 0
    timed = ParallelShieldWrapper(priority_v0.parallel_env(max_cycles=5), timings=True)
    timed.reset(seed=0)
    _, _, _, _, infos = timed.step(_random_actions(timed, np.random.default_rng(0)))
    assert all(timing <= set(i["shield"]) for i in infos.values())


def test_aec_api(factories):
    _, aec = factories
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        api_test(aec(max_cycles=80), num_cycles=100)
    other = [str(w.message) for w in rec if not str(w.message).startswith(NAMING)]
    assert other == []


def test_aec_render_rgb_array(factories):
    # pettingzoo.test.render_test also runs "human", which warns without pygame/display;
    # here the rgb_array part of it, on the AEC env (render_test itself runs below when
    # pygame and a display are available).
    _, aec = factories
    env = aec(render_mode="rgb_array", render_size=(160, 120))
    frames = collect_render_results(env)
    env.close()
    assert len(frames) == 5
    for f in frames:
        assert isinstance(f, np.ndarray) and f.dtype == np.uint8 and f.shape == (120, 160, 3)
    assert not np.array_equal(frames[0], frames[-1])  # the robots moved


@pytest.mark.parametrize("module", [surveillance_v0, corridor_v0, priority_v0])
def test_aec_render_test_every_mode(module, monkeypatch):
    """PettingZoo's render_test over every declared mode ('human' draws off-screen
    through SDL's dummy driver, as on a headless CI machine)."""
    pytest.importorskip("pygame")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        render_test(lambda render_mode=None: module.env(render_mode=render_mode))


def test_parallel_render_human_returns_none():
    env = corridor_v0.parallel_env(render_mode="human", render_size=(128, 96))
    env.reset(seed=0)
    try:
        import pygame  # noqa: F401
        have_pygame = True
    except ImportError:
        have_pygame = False
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
        assert env.render() is None
    env.close()
    msgs = [str(w.message) for w in rec]
    assert all("render_mode='human'" in m for m in msgs), msgs
    if not have_pygame:
        assert any("pygame" in m for m in msgs)


def test_parallel_render_without_mode_warns():
    env = priority_v0.parallel_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


# -- the API in detail -----------------------------------------------------------------------
def test_parallel_agents_are_robots_and_spaces_fixed(user_toml):
    env = cbf_envs.parallel_env(scenario=user_toml)
    assert env.possible_agents == ["scout", "tank"]
    assert env.agents == []
    obs, infos = env.reset(seed=1)
    assert env.agents == ["scout", "tank"]
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
        box = env.action_space(a)
        assert box.shape == (2,) and box.dtype == np.float32
        assert np.all(box.low == -1) and np.all(box.high == 1)
        assert env.observation_space(a).dtype == np.float32
        assert env.observation_space(a).contains(obs[a])
    assert str(env) == "user_pair_v0"
    assert env.state().shape == env.state_space.shape


def test_parallel_observation_is_encode_agent():
    env = surveillance_v0.parallel_env()
    obs, _ = env.reset(seed=0)
    b, sim = env.obs_builder, env.sim
    sc = env.scenario
    n, R, Q, M, K = sc.n, len(sc.regions), len(sc.named), len(sc.propositions()), b.K
    size = 4 + 3 * R + 2 * (n - 1) + Q + 3 * M + K + 6 + 3
    for i, a in enumerate(env.possible_agents):
        assert obs[a].shape == (size,)
        np.testing.assert_array_equal(obs[a], b.encode_agent(i, sim.x, sim.points()))


def test_parallel_matches_lasso_env():
    rng = np.random.default_rng(5)
    par = corridor_v0.parallel_env()
    gym_env = LassoEnv("corridor")
    par.reset(seed=2)
    gym_env.reset(seed=2)
    for _ in range(150):
        acts = _random_actions(par, rng)
        joint = par.joint_action(acts)
        _, rewards, terms, truncs, infos = par.step(acts)
        _, r, term, trunc, info = gym_env.step(joint.astype(np.float32))
        np.testing.assert_array_equal(par.sim.x, gym_env.sim.x)
        for a in par.possible_agents:
            assert rewards[a] == r
            assert terms[a] == term
            assert set(infos[a]) == set(info) == INFO_KEYS
            assert data_equivalence(infos[a], info)


def test_parallel_same_seed_same_trajectory(factories):
    par, _ = factories

    def run():
        env = par(max_cycles=150)
        env.reset(seed=11)
        for i, a in enumerate(env.possible_agents):
            env.action_space(a).seed(100 + i)
        out = []
        while env.agents:
            acts = {a: env.action_space(a).sample() for a in env.agents}
            out.append((acts, *env.step(acts)))
        return out

    np_state, py_state = np.random.get_state(), random.getstate()
    first, second = run(), run()
    assert len(first) == 150
    assert data_equivalence(first, second)
    # nothing touched the global RNGs
    assert data_equivalence(np.random.get_state(), np_state)
    assert random.getstate() == py_state


def test_parallel_reset_seed_sets_np_random():
    env = priority_v0.parallel_env()
    env.reset(seed=7)
    a = env.np_random.random()
    env.reset(seed=7)
    assert env.np_random.random() == a
    assert env.np_random_seed == 7


def test_parallel_truncation_empties_agents():
    env = corridor_v0.parallel_env(max_cycles=5)
    env.reset(seed=0)
    for k in range(5):
        _, _, terms, truncs, _ = env.step({a: np.zeros(2) for a in env.agents})
        assert all(truncs.values()) == (k == 4)
        assert not any(terms.values())
    assert env.agents == []
    assert set(truncs) == set(env.possible_agents)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


def test_parallel_default_truncation_is_scenario_max_steps(user_toml):
    env = cbf_envs.parallel_env(scenario=user_toml)
    assert env.max_cycles == 400 == env.scenario.max_steps


def test_parallel_terminate_on_violation():
    env = priority_v0.parallel_env(terminate_on_violation=True)
    obs, _ = env.reset(seed=0)
    c = np.asarray(env.scenario.regions["C"].center)
    for _ in range(env.max_cycles):
        d = c - env.sim.points()[0]
        _, _, terms, truncs, infos = env.step({"r1": d / max(np.linalg.norm(d), 1e-9)})
        if terms["r1"]:
            break
    assert terms["r1"] and infos["r1"]["cost"] > 0 and env.agents == []


def test_joint_and_split_action():
    env = surveillance_v0.parallel_env()
    env.reset(seed=0)
    j = env.joint_action({"r2": [0.5, -0.25]})
    np.testing.assert_array_equal(j, [0, 0, 0.5, -0.25, 0, 0])
    s = env.split_action(np.arange(6))
    assert list(s) == env.possible_agents
    assert s["r3"].dtype == np.float32 and s["r3"].tolist() == [4.0, 5.0]
    with pytest.raises(ValueError, match="unknown agent 'r9'"):
        env.joint_action({"r9": [0, 0]})
    with pytest.raises(ValueError, match="agent 'r1' must have shape"):
        env.joint_action({"r1": [0, 0, 0]})
    with pytest.raises(ValueError, match="shape"):
        env.split_action(np.zeros(4))


def test_parallel_nonfinite_action_raises_state_unchanged():
    env = surveillance_v0.parallel_env()
    env.reset(seed=0)
    env.step({a: np.full(2, 0.5, np.float32) for a in env.agents})
    x = env.sim.x.copy()
    with pytest.raises(ValueError, match=r"agent 'r2' at index \[1\]"):
        env.step({"r1": [0.1, 0.1], "r2": [0.0, np.nan], "r3": [0.0, 0.0]})
    with pytest.raises(ValueError, match=r"agent 'r2' at index \[1\]"):
        env.joint_action({"r2": [0.0, np.inf]}, check_finite=True)
    np.testing.assert_array_equal(env.sim.x, x)
    assert env.sim.t == 1


def test_velocity_mapping_delegates():
    env = surveillance_v0.parallel_env()
    env.reset(seed=0)
    a = np.array([1.0, 0.0, 0.0, -1.0, 0.3, 0.3])
    inner = env.lasso_env
    np.testing.assert_array_equal(env.velocity_from_action(a), inner.velocity_from_action(a))
    u = env.velocity_from_action(a)
    np.testing.assert_array_equal(env.action_from_velocity(u), inner.action_from_velocity(u))
    assert env.shield_qp is inner.shield_qp
    np.testing.assert_array_equal(env.shield_state(), inner.shield_state())
    assert env.shield_terms() == inner.shield_terms()
    assert env.shield_goal() is inner.shield_goal()


# -- shield -------------------------------------------------------------------------------------
def _sticky_random_run(env, seed: int) -> tuple[float, int]:
    """Piecewise-constant random actions (resampled with probability 0.05 per step, the
    same sequence whatever the state): total cost of agent 0 and the number of steps."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    total, steps, acts = 0.0, 0, {}
    while env.agents:
        if not acts or rng.random() < 0.05:
            acts = _random_actions(env, rng)
        _, _, _, _, infos = env.step(acts)
        steps += 1
        for info in infos.values():
            assert INFO_KEYS <= set(info)
            if isinstance(env, ParallelShieldWrapper):
                assert "shield" in info
        total += infos[env.possible_agents[0]]["cost"]
    return total, steps


@pytest.mark.parametrize("name", ["surveillance_v0", "corridor_v0", "user_toml"])
def test_shielded_parallel_random_actions_cost_zero(name, user_toml):
    par, _ = _factories(name, user_toml)
    raw_cost, _ = _sticky_random_run(par(max_cycles=300), seed=0)
    assert raw_cost > 0  # the same actions unshielded do violate Sigma (control)
    cost, steps = _sticky_random_run(ParallelShieldWrapper(par(max_cycles=300)), seed=0)
    assert steps == 300
    assert cost == 0.0


def test_shielded_parallel_replaces_nonfinite():
    env = ParallelShieldWrapper(surveillance_v0.parallel_env())
    env.reset(seed=0)
    _, _, _, _, infos = env.step({"r1": [np.nan, 0.0], "r2": [0.2, 0.1], "r3": [np.inf, 1]})
    for info in infos.values():
        assert info["shield"]["fallback"] is True
        assert info["cost"] == 0.0
    assert np.all(np.isfinite(env.unwrapped.sim.x))


# -- map families (random, trap): the PettingZoo form of RandomLasso / TrapLasso ---------
FAMILIES = [("random", {"check": False}, "cbf_envs/RandomLasso-v0"),
            ("trap", {"difficulty": "easy"}, "cbf_envs/TrapLasso-v0")]


@pytest.mark.parametrize("family,kw,gym_id", FAMILIES)
def test_family_parallel_env_passes_pettingzoo_checks(family, kw, gym_id):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (the API test's made-up reset option, below)
        parallel_api_test(cbf_envs.parallel_env(family, **kw), num_cycles=100)
    parallel_seed_test(lambda: cbf_envs.parallel_env(family, **kw))
    parallel_seed_test(lambda: ParallelShieldWrapper(cbf_envs.parallel_env(family, **kw)))


@pytest.mark.parametrize("family,kw,gym_id", FAMILIES)
def test_family_parallel_env_is_the_gymnasium_family_map_for_map(family, kw, gym_id):
    """reset(seed=k) is the Gymnasium env's map k, a reset without a seed draws the next
    map, and the same joint actions give the same trajectory and observations."""
    par = cbf_envs.parallel_env(family, **kw)
    genv = gym.make(gym_id, **kw).unwrapped
    specs = []
    for k in (4, 9):
        pobs, pinfo = par.reset(seed=k)
        gobs, ginfo = genv.reset(seed=k)
        assert par.scenario.spec_text == genv.scenario.spec_text == ginfo["spec"]
        assert pinfo["r1"]["spec"] == ginfo["spec"]
        specs.append(ginfo["spec"])
        rng = np.random.default_rng(k)
        for _ in range(25):
            a = rng.uniform(-1, 1, 4).astype(np.float32)
            pobs, *_ = par.step({"r1": a[:2], "r2": a[2:]})
            gobs, *_ = genv.step(a)
        views = genv.agent_observations()
        np.testing.assert_array_equal(pobs["r1"], views[0])
        np.testing.assert_array_equal(pobs["r2"], views[1])
        np.testing.assert_array_equal(par.state(), gobs)
    last = par.state()
    pobs, _ = par.reset()  # no seed: the next map of the stream, as the Gymnasium env's
    gobs, _ = genv.reset()
    np.testing.assert_array_equal(par.state(), gobs)
    np.testing.assert_array_equal(pobs["r2"], genv.agent_observations()[1])
    assert not np.array_equal(par.state(), last)


@pytest.mark.parametrize("family,kw,gym_id", FAMILIES)
def test_family_parallel_env_shielded_is_safe_on_every_map(family, kw, gym_id):
    """The shield reads the current map's safety set after every reset (its rows are not
    cached from the first map): adversarial random actions, cost 0 on 3 maps."""
    env = ParallelShieldWrapper(cbf_envs.parallel_env(family, max_cycles=150, **kw))
    rng = np.random.default_rng(0)
    for k in range(3):
        env.reset(seed=20 + k)
        while env.agents:
            acts = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
            _, _, _, _, infos = env.step(acts)
            assert all(i["cost"] == 0.0 for i in infos.values())


def test_trap_parallel_env_warns_and_drops_an_unknown_reset_option():
    """The Gymnasium TrapLasso refuses unknown reset options; its PettingZoo form (whose
    checker passes a made-up one) keeps the known ones and names what it ignored."""
    par = cbf_envs.parallel_env("trap")
    with pytest.warns(UserWarning, match=r"ignores the reset options \['difficuly'\]"):
        par.reset(seed=1, options={"difficuly": "easy", "difficulty": "easy"})
    assert par.unwrapped._env.difficulty == "hard"  # (the env's default; the option is per reset)
    ref = cbf_envs.parallel_env("trap", difficulty="easy")
    ref.reset(seed=1)
    assert par.scenario.spec_text == ref.scenario.spec_text
