"""The Gymnasium env: checkers over the whole registry, seeding, actions, observation."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import cbf_envs
from cbf_envs.env import LassoEnv

IDS = sorted(i for i in gym.registry if i.startswith("cbf_envs/"))
FAST_KW = {"cbf_envs/RandomLasso-v0": {"check_steps": 1500}}


def test_registry_has_every_builtin_and_the_generic_ids():
    expected = {cbf_envs.env_id(n) for n in cbf_envs.builtin_scenarios()}
    expected |= {"cbf_envs/Lasso-v0", "cbf_envs/RandomLasso-v0"}
    assert expected <= set(IDS)


@pytest.mark.parametrize("env_id", IDS)
def test_env_passes_gymnasium_and_sb3_checkers_without_warnings(env_id):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(env_id, **FAST_KW.get(env_id, {}))
        check_env(env.unwrapped)
        sb3_check_env(env.unwrapped, warn=True)
        env.close()
    messages = [str(w.message) for w in caught]
    assert messages == []


@pytest.mark.parametrize("env_id", ["cbf_envs/Surveillance-v0", "cbf_envs/Corridor-v0"])
def test_env_same_seed_same_trajectory(env_id):
    def rollout(seed):
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(60):
            obs, r, *_ = env.step(env.action_space.sample())
            out.append(obs)
            out.append(np.array([r], dtype=np.float32))
        return np.concatenate(out)

    assert np.array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


def test_random_lasso_same_seed_same_map_and_different_seeds_differ():
    env = gym.make("cbf_envs/RandomLasso-v0", check=False)
    o1, i1 = env.reset(seed=11)
    o2, i2 = env.reset(seed=11)
    o3, i3 = env.reset(seed=12)
    assert np.array_equal(o1, o2) and i1["spec"] == i2["spec"]
    assert not np.array_equal(o1, o3)


def test_random_lasso_checked_map_is_solved_by_the_baseline():
    from agents.lasso_qp import LassoQPPolicy

    env = gym.make("cbf_envs/RandomLasso-v0")
    obs, info = env.reset(seed=5)
    assert info["map_check"].startswith("solved")
    pol = LassoQPPolicy(env)
    done = False
    for _ in range(2500):
        a, _ = pol.predict(obs)
        obs, _, _, _, info = env.step(a)
        assert info["cost"] == 0
        if info["prefix_done"] and (info["cycles"] >= 1 or not any(
                o.gamma for o in env.unwrapped.sim.task.lasso.suffix)):
            done = True
            break
    assert done


def test_env_non_finite_action_raises_and_keeps_state():
    env = LassoEnv("surveillance")
    env.reset(seed=0)
    env.step(np.full(6, 0.5, dtype=np.float32))
    x = env.sim.x.copy()
    t = env.sim.t
    bad = np.zeros(6, dtype=np.float32)
    bad[3] = np.nan
    bad[4] = np.inf
    with pytest.raises(ValueError, match=r"non-finite action entries at indices \[3, 4\]"):
        env.step(bad)
    assert np.array_equal(env.sim.x, x) and env.sim.t == t


def test_env_wrong_action_shape_raises():
    env = LassoEnv("corridor")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(4,\)"):
        env.step(np.zeros(3, dtype=np.float32))


def test_env_action_maps_to_physical_velocity_within_limits():
    env = LassoEnv("surveillance")
    env.reset(seed=0)
    u = env.velocity_from_action(np.ones(6))
    assert np.all(np.linalg.norm(u, axis=1) <= env.scenario.max_speed + 1e-12)
    a = env.action_from_velocity(u)
    assert np.allclose(env.velocity_from_action(a), u, atol=1e-7)


def test_env_objective_entries_change_exactly_when_stage_changes():
    from agents.lasso_qp import LassoQPPolicy

    env = LassoEnv("surveillance")
    sl = env.obs_builder.objective_slice()
    obs, info = env.reset(seed=0)
    pol = LassoQPPolicy(env)
    prev_obs, prev_stage = obs[sl].copy(), info["stage"]
    changes = 0
    for _ in range(2600):
        a, _ = pol.predict(obs)
        obs, _, _, _, info = env.step(a)
        stage_changed = info["stage"] != prev_stage
        entries_changed = not np.array_equal(obs[sl], prev_obs)
        assert stage_changed == entries_changed
        assert stage_changed == info["reached"]
        changes += stage_changed
        prev_obs, prev_stage = obs[sl].copy(), info["stage"]
    assert changes >= 4  # R1 -> R2 -> R3 -> R4 -> R5


def test_env_goal_flags_encode_the_current_gamma():
    env = LassoEnv("surveillance")
    obs, info = env.reset(seed=0)
    lay = env.obs_builder.layout()
    props = env.scenario.propositions()
    goal = obs[lay["goal"]]
    assert goal[props.index("r3.A")] == 1.0 and np.count_nonzero(goal) == 1
    safety = obs[lay["safety"]]
    assert safety[props.index("conn")] == 1.0 and safety[props.index("r1.O")] == -1.0


def test_env_reward_bonus_on_reaching_an_objective():
    from agents.lasso_qp import LassoQPPolicy

    env = LassoEnv("surveillance", shaping=0.0)
    obs, _ = env.reset(seed=0)
    pol = LassoQPPolicy(env)
    for _ in range(400):
        a, _ = pol.predict(obs)
        obs, r, _, _, info = env.step(a)
        if info["reached"]:
            assert r == pytest.approx(env.bonus - env.time_penalty)
            break
        assert r == pytest.approx(-env.time_penalty)
    else:
        pytest.fail("R1 never reached")


def test_env_shaping_is_potential_based():
    env = LassoEnv("corridor", bonus=0.0, cost_weight=0.0, discount=0.9, shaping=2.0,
                   time_penalty=0.0)
    env.reset(seed=0)
    task = env.sim.task
    D = task.lasso_bound
    phi0 = task.lasso_potential(env.sim.points())
    _, r, *_ = env.step(np.array([1, 0, 1, 0], dtype=np.float32))
    phi1 = task.lasso_potential(env.sim.points())
    assert r == pytest.approx(2.0 * (0.9 * (D + phi1) - (D + phi0)))


def test_env_terminate_on_violation_option():
    from agents.policies import AdversarialPolicy

    env = LassoEnv("surveillance", terminate_on_violation=True)
    obs, _ = env.reset(seed=0)
    pol = AdversarialPolicy(env)
    for _ in range(3000):
        obs, _, terminated, truncated, info = env.step(pol.predict(obs)[0])
        if info["cost"] > 0:
            assert terminated
            break
        assert not terminated
    else:
        pytest.fail("the adversary never violated a safety literal")


def test_env_rgb_array_render_shape_and_changes_between_steps():
    env = gym.make("cbf_envs/Surveillance-v0", render_mode="rgb_array")
    env.reset(seed=0)
    f0 = env.render()
    for _ in range(20):
        env.step(np.ones(6, dtype=np.float32))
    f1 = env.render()
    assert f0.shape == (400, 640, 3) and f0.dtype == np.uint8
    assert not np.array_equal(f0, f1)
    env.close()


def test_env_bad_render_mode_raises():
    with pytest.raises(ValueError, match="render_mode must be one of"):
        LassoEnv("priority", render_mode="video")


def test_env_lasso_id_takes_a_scenario_path(tmp_path):
    from importlib import resources

    text = (resources.files("cbf_envs") / "scenarios" / "corridor.toml").read_text()
    path = tmp_path / "mine.toml"
    path.write_text(text.replace('name = "corridor"', 'name = "mine"'))
    env = gym.make("cbf_envs/Lasso-v0", scenario=str(path), max_episode_steps=7)
    env.reset(seed=0)
    assert env.unwrapped.scenario.name == "mine"
    for _ in range(7):
        *_, truncated, _ = env.step(env.action_space.sample())
    assert truncated


def _reference_observation(env) -> np.ndarray:
    """The documented observation blocks, built naively from each barrier's metric."""
    sc, t = env.scenario, env.sim.task
    x, P = env.sim.x, env.sim.points()
    parts = []
    for i in range(sc.n):
        parts += list(P[i])
        if sc.dynamics_kind == "unicycle":
            parts += [np.cos(x[i, 2]), np.sin(x[i, 2])]
    for i, r in enumerate(sc.robots):
        for g in sc.regions:
            c = sc.regions[g].center
            parts += [c[0] - P[i, 0], c[1] - P[i, 1], sc.barrier(f"{r}.{g}").metric(P)[0][0]]
    parts += [sc.barrier(q).metric(P)[0][0] for q in sc.named]
    props = sc.propositions()
    o = t.objective
    for lits in (o.gamma, o.sigma):
        flags = [0.0] * len(props)
        for lit in lits:
            flags[props.index(lit.prop)] = 1.0 if lit.positive else -1.0
        parts += flags
    stage = [0.0] * len(t.objectives)
    stage[t.index] = 1.0
    parts += stage
    cur, nxt = t.targets()
    for i in range(sc.n):
        for reg in (cur[i], nxt[i]):
            if reg is None:
                parts += [0.0, 0.0, 0.0]
            else:
                c = sc.regions[reg].center
                parts += [1.0, c[0] - P[i, 0], c[1] - P[i, 1]]
    parts += [float(t.prefix_done), 1.0 + t.lasso_potential(P) / t.lasso_bound, t.phi]
    lo, hi = env.obs_builder.bounds()
    return np.clip(np.array(parts, dtype=np.float32), lo, hi)


def _unicycles10():
    """Ten unicycles: above SMALL_TEAM, so the vectorised heading paths run."""
    from cbf_envs.scenario import scenario_from_dict

    return scenario_from_dict({
        "name": "uni10", "dynamics": "unicycle", "max_steps": 500, "arena": [-1.6, 1.6, -1, 1],
        "collision_distance": 0.1, "spec": "F r0.A & G !r5.O",
        "robots": [{"name": f"r{i}", "start": [-1.3 + 0.28 * i, -0.6, 0.3 * i]}
                   for i in range(10)],
        "regions": {"A": {"shape": "disc", "center": [1.0, 0.5], "radius": 0.2},
                    "O": {"shape": "ellipse", "center": [0.0, 0.2], "axes": [0.3, 0.15],
                          "angle": 0.4}},
    })


@pytest.mark.parametrize("name", ["surveillance", "corridor", "priority", "swarm10", "uni10"])
def test_env_observation_matches_the_documented_blocks(name):
    from agents.lasso_qp import LassoQPPolicy

    env = LassoEnv(_unicycles10() if name == "uni10" else name)
    obs, _ = env.reset(seed=0)
    pol = LassoQPPolicy(env)
    rng = np.random.default_rng(0)
    for k in range(300):
        a = pol.predict(obs)[0] if k % 3 else rng.uniform(-1, 1, env.action_space.shape)
        obs, *_ = env.step(a.astype(np.float32))
        if k % 10 == 0:
            np.testing.assert_allclose(obs, _reference_observation(env), rtol=0, atol=2e-6)


def _count_evaluations(task):
    """Wrap the task's one evaluation of every proposition with a call counter."""
    calls = []
    inner = task._world_h.values_metric

    def counted(P, n):
        calls.append(1)
        return inner(P, n)

    task._world_h.values_metric = counted
    return calls


def test_task_world_keyed_on_point_values_not_identity():
    env = LassoEnv("surveillance")
    env.reset(seed=0)
    task = env.sim.task
    calls = _count_evaluations(task)
    P = env.sim.points()
    m, h = task.world(P)  # (evaluated by the reset already)
    assert task.world(P)[1] is h and not h.flags.writeable and not m.flags.writeable
    assert len(calls) == 0
    Q = np.array(P)  # an equal copy (writeable): the same values, no second evaluation
    assert Q is not P and Q.flags.writeable
    mq, hq = task.world(Q)
    assert mq is m and hq is h and len(calls) == 0
    assert task.lasso_potential(Q) == task.lasso_potential(P) and len(calls) == 0
    c0 = task.cost(Q)
    lp0 = task.lasso_potential(Q)
    Q[2] = env.scenario.regions["O"].center  # changed in place: r3 into the danger zone
    assert task.cost(Q) != c0 and "!r3.O" in task.cost(Q)[1]
    assert len(calls) == 1  # evaluated once at the new values, not served stale
    fresh = task._world_h.values_metric(np.array(Q), len(task.props))
    np.testing.assert_array_equal(task.world(Q)[1], fresh[1])
    assert task.lasso_potential(Q) != lp0
    lp1 = task.lasso_potential(Q)  # memoised per objective; a new next_weight recomputes
    task.next_weight = 2.0
    assert task.lasso_potential(Q) != lp1
    task.next_weight = 0.5
    assert task.lasso_potential(Q) == lp1
    # back at the simulation's points: the values of P again, bit for bit
    m2, h2 = task.world(P)
    np.testing.assert_array_equal(m2, m)
    np.testing.assert_array_equal(h2, h)


def test_task_world_same_values_as_a_fresh_task():
    """The world served along an episode is what a fresh evaluation gives, bit for bit."""
    env = LassoEnv("surveillance")
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(20):
        env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        task, P = env.sim.task, env.sim.points()
        m, h = task._world_h.values_metric(np.array(P), len(task.props))
        np.testing.assert_array_equal(task.world(P)[0], m)
        np.testing.assert_array_equal(task.world(P)[1], h)
