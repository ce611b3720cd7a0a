"""One implementation of the task / reward / wall arithmetic (issue 13 point 1, env side).

The single env and the batched env both step through :mod:`cbf_envs.task_kernels`
(spied here: the batched step is run as Python, ``step_range.py_func`` and its loop
``step_envs.py_func``, so a patched module attribute is seen by both), and each kernel
equals the readable definition of what it computes (the docstring maths of
``Task.update``, ``Task.lasso_potential``, ``LassoReward`` and ``Simulation.step``'s
wall) on random inputs.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cbf_envs
from cbf_envs import task_kernels, vector_kernels
from cbf_envs.task_kernels import GAM, LP, SIG
from cbf_envs.vector import LassoVectorEnv
from shields import jit
from shields.unicycle import Unicycle

finite = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)


class Spy:
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *a):
        self.calls += 1
        return self.fn(*a)


def _spy(monkeypatch):
    out = {}
    for name in ("task_step", "lasso_reward", "wall_stop"):
        out[name] = Spy(getattr(task_kernels, name))
        monkeypatch.setattr(task_kernels, name, out[name])
    return out


@pytest.fixture
def spies(monkeypatch):
    return _spy(monkeypatch)


def _counts(spies):
    return {k: s.calls for k, s in spies.items()}


def test_the_single_env_steps_through_the_task_kernels(spies):
    env = gym.make("cbf_envs/Surveillance-v0").unwrapped
    env.reset(seed=0)
    before = _counts(spies)
    env.step(np.ones(env.action_space.shape, np.float32))
    after = _counts(spies)
    assert after["task_step"] == before["task_step"] + 1
    assert after["lasso_reward"] == before["lasso_reward"] + 1
    # drive robot 0 into the wall: the single env's wall is the kernel's
    a = np.zeros(env.action_space.shape, np.float32)
    a[0] = -1.0
    for _ in range(400):
        env.step(a)
        if spies["wall_stop"].calls:
            break
    assert spies["wall_stop"].calls > 0
    xmin = env.scenario.arena[0]
    assert env.sim.points()[0, 0] >= xmin


@pytest.mark.skipif(not jit.ENABLED, reason="the batched mode needs the compiled kernels")
def test_the_batched_env_steps_through_the_same_kernels(monkeypatch):
    B = 3
    vec = LassoVectorEnv(B, "surveillance")
    assert vec.mode == "batched"
    vec.reset(seed=0)  # (compiled before the spies go in)
    spies = _spy(monkeypatch)
    # the step as Python (its loop over the envs and its helper that calls the wall, too),
    # the kernels it calls spied
    monkeypatch.setattr(vector_kernels, "_advance", vector_kernels._advance.py_func)
    monkeypatch.setattr(vector_kernels, "step_envs", vector_kernels.step_envs.py_func)
    st_ = vec._st
    A = np.zeros((B, vec._zero_actions.shape[1]))
    A[:, 0] = -1.0  # every env towards the left wall
    reset = np.zeros(B, bool)
    for _ in range(400):
        vector_kernels.step_range.py_func(*vec._tables, st_, A, reset, 0, B)
        if spies["wall_stop"].calls:
            break
    steps = spies["lasso_reward"].calls
    assert steps > 0 and steps % B == 0
    assert spies["task_step"].calls == steps
    assert spies["wall_stop"].calls > 0
    # the batched env's tables are the single task's own
    assert vec._tables[2] is vec.template.sim.task.tables


def test_the_duplicates_are_gone():
    for name in ("_costs", "_switch", "_lasso_pot", "_reward"):
        assert not hasattr(vector_kernels, name)
    from cbf_envs.task import Task

    assert not hasattr(Task, "_plans_lp")


# -- each kernel against its readable definition ------------------------------------------
def _tables(rng, K, L, n_props):
    sel_n = rng.integers(0, L + 1, size=(K, 3))
    sel_idx = rng.integers(0, n_props, size=(K, 3, L)).astype(np.intp)
    sel_sign = rng.choice([-1.0, 1.0], size=(K, 3, L))
    lp_w = rng.choice([1.0, 0.5], size=(K, L))
    succ = np.stack([rng.integers(0, K, K), rng.integers(0, 2, K), rng.integers(0, 2, K)],
                    axis=1).astype(np.int64)
    return sel_idx, sel_sign, lp_w, sel_n.astype(np.int64), succ


def _ref_lasso(sel_idx, sel_sign, lp_w, sel_n, i, diag, met):
    """Task.lasso_potential: sum_lit w_lit * clip(d_lit, -diag, 0)."""
    n = sel_n[i, LP]
    d = met[sel_idx[i, LP, :n]] * sel_sign[i, LP, :n]
    return float(np.sum(lp_w[i, :n] * np.clip(d, -diag, 0.0)))


def _ref_task(tabs, diag, tol, n_props, h, met, i, armed, best, since):
    """Task.update as its module docstring says it."""
    sel_idx, sel_sign, lp_w, sel_n, succ = tabs
    ns = sel_n[i, SIG]
    sig = h[sel_idx[i, SIG, :ns]] * sel_sign[i, SIG, :ns]
    viol = sig < -tol
    cost_col = float(np.sum(h[n_props:] < -1e-9))

    def goal(k):
        ng = sel_n[k, GAM]
        d = met[sel_idx[k, GAM, :ng]] * sel_sign[k, GAM, :ng]
        return float(np.sum(np.minimum(d, 0.0))), (ng > 0 and bool(np.all(d >= 0)))

    phi, holds = goal(i)
    switched = cycle = prefix = False
    armed = armed or not holds
    if holds and armed:
        cycle, prefix = bool(succ[i, 1]), bool(succ[i, 2])
        armed = succ[i, 0] != i
        i = int(succ[i, 0])
        switched, best, since = True, -np.inf, 0
        phi = goal(i)[0]
    if phi > best + 1e-3:
        best, since = phi, 0
    else:
        since += 1
    lp = _ref_lasso(sel_idx, sel_sign, lp_w, sel_n, i, diag, met)
    return (i, armed, best, since, phi, lp, float(viol.sum()), cost_col, switched, cycle,
            prefix), viol


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 4), st.integers(1, 5), st.booleans(),
       st.floats(-3.0, 0.0), st.integers(0, 50))
def test_task_step_is_the_task_update_definition(seed, K, L, armed, best, since):
    rng = np.random.default_rng(seed)
    n_props, n_pairs = 6, 3
    tabs = _tables(rng, K, L, n_props)
    # values near the thresholds too (0, -tol, the goal test)
    h = rng.choice([-1.0, -1e-12, 0.0, 1e-3, 0.7], size=n_props + n_pairs) * rng.uniform(
        0.5, 1.5, n_props + n_pairs)
    met = rng.choice([-2.0, -0.3, 0.0, 0.4], size=n_props) * rng.uniform(0.5, 1.5, n_props)
    i = int(rng.integers(K))
    viol = np.zeros(L, bool)
    got = task_kernels.task_step(*tabs, 1.7, 1e-9, n_props, h, met, i, armed, best, since,
                                 False, viol)
    want, wviol = _ref_task(tabs, 1.7, 1e-9, n_props, h, met, i, armed, best, since)
    assert got[0] == want[0] and got[1] == want[1] and got[3] == want[3]
    assert got[8:] == want[8:] and got[6:8] == want[6:8]
    np.testing.assert_allclose(got[2], want[2], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[4:6], want[4:6], rtol=1e-12, atol=1e-12)
    assert (viol[: len(wviol)] == wviol).all()


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.1, 5.0))
def test_lasso_potential_is_its_definition(seed, diag):
    rng = np.random.default_rng(seed)
    tabs = _tables(rng, 3, 6, 8)
    met = rng.uniform(-8.0, 3.0, 8)
    for i in range(3):
        got = task_kernels.lasso_potential(tabs[0], tabs[1], tabs[2], tabs[3], i, diag, met)
        want = _ref_lasso(*tabs[:4], i, diag, met)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
        assert -diag * tabs[2][i, : tabs[3][i, LP]].sum() - 1e-12 <= got <= 0.0


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 20), st.floats(0, 20), st.floats(0.5, 1.0), st.floats(0, 5),
       st.floats(0, 0.1), st.floats(0, 10), st.floats(-10, 0), st.floats(0, 200),
       st.booleans(), st.sampled_from([0.0, 1.0, 2.0, 3.0]))
def test_lasso_reward_is_its_docstring_formula(b, shaping, gamma, wc, ct, D, lp, phi0, sw,
                                               cost):
    r, phi1 = task_kernels.lasso_reward(b, shaping, gamma, wc, ct, D, lp, phi0, sw, cost)
    Phi1 = shaping * (D + lp)  # Phi(x, i) = shaping * (D + phi_i(x))
    want = (b + shaping * D) * sw + gamma * Phi1 - phi0 - ct - wc * cost
    assert phi1 == pytest.approx(Phi1, rel=1e-12, abs=1e-12)
    assert r == pytest.approx(want, rel=1e-9, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_wall_stop_is_clip_and_state_from_point(seed, uni):
    rng = np.random.default_rng(seed)
    n, l = 4, 0.05
    arena = np.array([-1.0, 1.0, -0.5, 0.5])
    x = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n),
                         rng.uniform(-np.pi, np.pi, n)])
    if not uni:
        x = x[:, :2].copy()
    dyn = Unicycle(projection_distance=l) if uni else None
    P = dyn.point(x) if uni else x.copy()
    Pw = np.clip(P, arena[[0, 2]], arena[[1, 3]])
    xw = dyn.state_from_point(Pw, x[:, 2]) if uni else Pw.copy()
    task_kernels.wall_stop(uni, l, arena, x, P)
    np.testing.assert_allclose(P, Pw, rtol=0, atol=1e-15)
    np.testing.assert_allclose(x, xw, rtol=0, atol=1e-15)


@pytest.mark.skipif(not jit.ENABLED, reason="the batched mode needs the compiled kernels")
@pytest.mark.parametrize("scenario", ["surveillance", "swarm10"])
def test_batch_equals_single_envs_at_the_wall_and_in_violation(scenario):
    """Driven into the walls and through the obstacles: the batch's states, rewards and
    violated names equal single envs' bit for bit (the wall and the task are one kernel)."""
    B, T = 3, 400
    vec = LassoVectorEnv(B, scenario, max_episode_steps=1000)
    vec.reset(seed=2)
    envs = [gym.make(cbf_envs.env_id(scenario), max_episode_steps=1000) for _ in range(B)]
    for k, e in enumerate(envs):
        e.reset(seed=2 + k)
    rng = np.random.default_rng(3)
    arena = np.array(envs[0].unwrapped.scenario.arena)
    centre = np.array([(arena[0] + arena[1]) / 2 + 0.1, (arena[2] + arena[3]) / 2])
    walls = named = 0
    for t in range(T):
        if t < 150:  # into the lower-left walls
            d = -np.ones((B, vec.single_action_space.shape[0]))
        else:  # then every robot through the centre of the arena (obstacles, connectivity)
            d = (centre - vec.points).reshape(B, -1) * 20.0
        A = (d + rng.normal(scale=0.3, size=d.shape)).astype(np.float32)
        _, rew, term, trunc, info = vec.step(A)
        for k, e in enumerate(envs):
            _, rk, tk, uk, ik = e.step(A[k])
            np.testing.assert_array_equal(vec.states[k], e.unwrapped.sim.x)
            assert rew[k] == rk and term[k] == tk and trunc[k] == uk
            assert info["violated"][k] == ik["violated"]
            assert info["cost"][k] == ik["cost"]
            named += bool(ik["violated"])
        P = vec.points
        walls += int(sum(np.isclose(P[..., c // 2], arena[c]).sum() for c in range(4)))
        if (term | trunc).any():
            break
    assert walls > 0 and named > 0, (walls, named, t)
