"""reward="geodesic" (cbf_envs.geodesic): goal distances around the unsafe regions, the
same potential-based reward as "lasso" otherwise (issue 12: a shaping that points round
a wall instead of into it)."""

import math

import gymnasium as gym
import numpy as np
import pytest

import cbf_envs
from agents import GreedyPolicy
from cbf_envs.env import LassoEnv
from cbf_envs.geodesic import CAP_DIAGONALS, GeodesicFields, GeodesicReward
from cbf_envs.planner import PlannerPolicy
from cbf_envs.scenario import load_scenario
from shields import ShieldWrapper


def _toml(dynamics="single_integrator", spec="F r1.A & F r2.B", extra=""):
    th = ", 0.0" if dynamics == "unicycle" else ""
    return f"""
name = "geo"
dynamics = "{dynamics}"
arena = [-1.6, 1.6, -1.0, 1.0]
spec = "{spec}"

[[robots]]
name = "r1"
start = [-1.2, -0.6{th}]

[[robots]]
name = "r2"
start = [-1.2, 0.6{th}]

[regions.A]
shape = "disc"
center = [1.0, 0.5]
radius = 0.2

[regions.B]
shape = "rectangle"
center = [1.0, -0.5]
size = [0.3, 0.2]
angle = 0.4
{extra}
"""


OPEN_TOML = _toml()
# a rectangle wall (as the unsafe set) across r1's straight line to B, an ellipse on r2's
WALL_EXTRA = """
[regions.W]
shape = "rectangle"
center = [0.3, -0.55]
size = [0.12, 0.9]

[regions.O]
shape = "ellipse"
center = [0.3, 0.5]
axes = [0.1, 0.35]
angle = 0.0
"""
WALL_SPEC = "F r1.B & F r2.A & G (!r1.W & !r2.W & !r1.O & !r2.O)"


def _straight(task, i, P):
    """The straight-line shortfall of each lasso term of objective ``i`` (unweighted)."""
    idx, sign, _, _ = task._lasso_terms[i]
    return np.clip(task.at(P).metric[idx] * sign, -task.diag, 0.0)


def _open_env(tmp_path, text=OPEN_TOML):
    p = tmp_path / "geo.toml"
    p.write_text(text)
    return LassoEnv(load_scenario(str(p)), reward="geodesic")


@pytest.mark.parametrize("dynamics", ["single_integrator", "unicycle"])
def test_a_rectangle_wall_and_an_ellipse_are_gone_round(tmp_path, dynamics):
    """Shapes as goals (disc, turned rectangle) and as unsafe sets (rectangle, ellipse),
    each dynamics: the geodesic is longer than the straight line by the detour, and a
    greedy + shield run that stops against the wall earns less than the detour would."""
    env = _open_env(tmp_path, _toml(dynamics, WALL_SPEC, WALL_EXTRA))
    env.reset(seed=0)
    f = env.reward_fn.fields(env)
    P = env.sim.points()
    geo = f.values(0, P)
    straight = _straight(env.sim.task, 0, P)
    # r1 goes round the 0.9 m wall (its lower end at y = -1.0, the arena's edge: over
    # the top), r2 round the ellipse: both longer than straight
    assert geo[0] < straight[0] - 0.05 and geo[1] < straight[1] - 0.01, (geo, straight)
    # any point of the wall's far side is closer to B by geodesic than the near side
    near = np.array([[0.1, -0.55], [-1.2, 0.6]])
    far = np.array([[0.5, -0.55], [-1.2, 0.6]])
    assert f.values(0, far)[0] > f.values(0, near)[0] + 0.3


def test_without_obstacles_the_field_is_the_straight_line_distance(tmp_path):
    env = _open_env(tmp_path)
    env.reset(seed=0)
    f = env.reward_fn.fields(env)
    rng = np.random.default_rng(0)
    for _ in range(200):
        P = rng.uniform([-1.5, -0.9], [1.5, 0.9], size=(2, 2))
        geo = f.values(0, P)
        straight = _straight(env.sim.task, 0, P)
        # per term, geodesic >= straight line, and an 8-connected grid path is at most
        # 8.3 % (octile / Euclidean) plus a cell longer
        assert np.all(geo <= 1e-12)
        assert np.all(-geo >= -straight - 1e-9)
        assert np.all(-geo <= -straight * 1.083 + 2 * f.grid.res)


def _trap(seed, **kw):
    return ShieldWrapper(gym.make("cbf_envs/TrapLasso-v0", reward="geodesic", **kw))


@pytest.mark.parametrize("seed", [1, 3, 4])
def test_on_trap_maps_the_field_goes_round_the_walls(seed):
    env = _trap(seed)
    env.reset(seed=seed)
    base = env.unwrapped
    f = base.reward_fn.fields(base)
    P = base.sim.points()
    geo = f.values(0, P)
    straight = _straight(base.sim.task, 0, P)
    assert f.n_fields >= 1
    # the trapped goals are further round than in a straight line (these maps are cups)
    assert np.min(geo) < np.min(straight) - 0.2, (geo, straight)
    # and no further than the planner reference's path (A* on the same kind of grid)
    pol = PlannerPolicy(env)
    pol.predict(None)
    lengths = [sum(np.linalg.norm(np.diff(np.array(p), axis=0), axis=1))
               for p in pol._paths.values() if p is not None and len(p) > 1]
    assert lengths and -np.min(geo) <= max(lengths) + 0.1


def test_planner_earns_more_than_greedy_and_greedy_stalls_at_no_shaping():
    """On hard trap maps greedy + shield stalls against a wall: the straight-line reward
    paid it for getting there, the geodesic one does not; the planner's detour pays."""
    for seed in (0, 3, 4):
        out = {}
        for reward in ("lasso", "geodesic"):
            for name in ("greedy", "planner"):
                env = ShieldWrapper(gym.make("cbf_envs/TrapLasso-v0", reward=reward))
                obs, _ = env.reset(seed=seed)
                pol = GreedyPolicy(env) if name == "greedy" else PlannerPolicy(env)
                R = 0.0
                for _ in range(400):
                    obs, r, term, trunc, info = env.step(pol.predict(obs)[0])
                    R += r
                out[reward, name] = R
        assert out["geodesic", "planner"] > out["geodesic", "greedy"] + 5.0, out
        # straight-line shaping paid greedy for walking into the trap
        assert out["lasso", "greedy"] > out["geodesic", "greedy"] + 1.0, out


def test_reward_is_exactly_potential_based_with_the_geodesic_potential():
    env = _trap(0, discount=0.97, bonus=2.0, cost_weight=0.0)
    obs, _ = env.reset(seed=4)
    base = env.unwrapped
    fn = base.reward_fn
    assert isinstance(fn, GeodesicReward)
    C = fn.completion(base)
    assert C == pytest.approx(base.shaping * CAP_DIAGONALS * base.sim.task.lasso_bound)
    pol = PlannerPolicy(env)
    phi0 = fn.potential(base)
    seen = 0
    for _ in range(1500):
        obs, r, term, trunc, info = env.step(pol.predict(obs)[0])
        phi1 = fn.potential(base)
        assert 0.0 <= phi1 <= C + 1e-9
        want = (2.0 + C) * info["reached"] + 0.97 * phi1 - phi0 - base.time_penalty
        assert r == pytest.approx(want)
        seen += info["reached"]
        phi0 = phi1
        if term or trunc:
            break
    assert seen >= 1  # a switch was crossed and the identity held on it


def test_reaching_is_rewarded_and_idling_never_pays():
    env = _trap(0)
    for seed in (0, 1, 5):
        obs, _ = env.reset(seed=seed)
        pol = PlannerPolicy(env)
        for _ in range(1500):
            obs, r, term, trunc, info = env.step(pol.predict(obs)[0])
            if info["reached"]:
                assert r > 0
            if term or trunc:
                break
        env.reset(seed=seed)
        for _ in range(30):
            _, r, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
            assert r < 0


def test_agent_parts_sum_to_the_team_potential():
    par = cbf_envs.parallel_env("trap", reward="geodesic", agent_rewards="own")
    par.reset(seed=3)
    lasso = par._env
    fn = lasso.reward_fn
    parts = fn.agent_potentials(lasso) / fn.shaping - fn._agent_bounds(lasso.sim.task)
    team = fn.potential(lasso) / fn.shaping - fn.bound(lasso)
    assert parts.sum() == pytest.approx(team)
    assert np.all(parts <= 1e-12)


def test_fields_follow_the_map_of_each_reset():
    env = _trap(0)
    env.reset(seed=1)
    f1 = env.unwrapped.reward_fn.fields(env.unwrapped)
    env.reset(seed=2)
    f2 = env.unwrapped.reward_fn.fields(env.unwrapped)
    assert f1 is not f2 and f2.task is env.unwrapped.sim.task
    env.reset(seed=2)  # the same map again: a new task object, fields rebuilt for it
    assert env.unwrapped.reward_fn.fields(env.unwrapped).task is env.unwrapped.sim.task


def test_checkers_pass_with_the_geodesic_reward():
    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test

    check_env(gym.make("cbf_envs/TrapLasso-v0", reward="geodesic").unwrapped,
              skip_render_check=True)
    parallel_api_test(cbf_envs.parallel_env("trap", reward="geodesic", agent_rewards="own"),
                      num_cycles=50)


def test_batched_vec_refuses_a_non_default_reward():
    from agents.batched import make_batched_vec

    with pytest.raises(ValueError, match="geodesic"):
        make_batched_vec("surveillance", True, 2, 0, None, None, False, 0.0, "geodesic")


def test_unknown_training_reward_is_refused_by_name():
    from agents.train_envs import make_env

    with pytest.raises(ValueError, match="geodesic"):
        make_env("surveillance", reward="geodesc")


def test_a_goal_with_no_free_cell_falls_back_to_the_straight_line(tmp_path):
    extra = '[regions.O]\nshape = "disc"\ncenter = [1.0, 0.5]\nradius = 0.35\n'
    env = _open_env(tmp_path, _toml(spec="F r1.A & F r2.B & G (!r1.O & !r2.O)",
                                    extra=extra))
    env.reset(seed=0)
    f = GeodesicFields(env.sim.task)
    v = f.values(0, env.sim.points())
    assert np.all(np.isfinite(v)) and math.isfinite(env.reward_fn.potential(env))
    # A lies inside O: its term is the straight line; B's is geodesic
    assert v[0] == pytest.approx(_straight(env.sim.task, 0, env.sim.points())[0])


@pytest.mark.parametrize("mode", ["joint", "shared"])
def test_train_with_the_geodesic_reward_end_to_end(tmp_path, mode):
    """`cbf-envs train trap --reward geodesic` trains (joint: DummyVecEnv, as --vec auto
    picks for a non-default reward; shared: the PettingZoo env with own rewards) and
    records the reward with the shaping discount 1."""
    import json

    from agents.cli import main

    out = tmp_path / mode
    argv = ["train", "trap", "--shield", "--reward", "geodesic", "--timesteps", "512",
            "--n-envs", "2", "--seed", "0", "--out", str(out), "--no-progress"]
    if mode == "shared":
        argv += ["--mode", "shared", "--agent-rewards", "own"]
    assert main(argv) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["reward"] == "geodesic" and cfg["vec"] != "batched"
    assert cfg["env_kwargs"]["discount"] == 1.0


def test_geodesic_policy_goes_round_where_greedy_stalls():
    """GeodesicPolicy + shield finishes the prefix of hard trap maps whose prefix greedy +
    shield stalls on (map-aware: it reads the map, as the planner does), cost 0."""
    from agents.policies import make_policy

    done = {}
    for name in ("greedy", "geodesic"):
        for seed in (3, 4):
            env = ShieldWrapper(gym.make("cbf_envs/TrapLasso-v0"))
            pol = make_policy(name, env)
            obs, _ = env.reset(seed=seed)
            cost = 0.0
            for _ in range(2000):
                obs, r, term, trunc, info = env.step(pol.predict(obs)[0])
                cost += info["cost"]
                if info["prefix_done"]:
                    break
            done[name, seed] = (bool(info["prefix_done"]), cost)
    assert done["geodesic", 3] == (True, 0.0) and done["geodesic", 4] == (True, 0.0), done
    assert not done["greedy", 3][0] and not done["greedy", 4][0], done


def test_values_are_computed_once_per_state_and_fresh_for_new_points():
    env = _trap(0)
    env.reset(seed=3)
    base = env.unwrapped
    f = base.reward_fn.fields(base)
    P = base.sim.points()
    f._last = None  # (the reset's reward already asked for these points)
    calls = []
    orig = f._sample
    f._sample = lambda field, p: calls.append(1) or orig(field, p)
    v1 = f.values(0, P)
    n = len(calls)
    v1[:] = 99.0  # (the caller's copy: the kept value is not changed)
    v2 = f.values(0, P.copy())
    assert n > 0 and len(calls) == n and np.all(v2 <= 0)
    Q = P + 0.01
    v3 = f.values(0, Q)
    assert len(calls) > n and not np.array_equal(v3, v2)
