"""The row kernels of ``shields.jit`` (:class:`shields.fast.RowSet`'s row table) against
each term's own numpy methods and against the same kernels run as Python.

Every RowSet-backed function is run twice on the same inputs: once by objects built and
run with the kernels (``shields.jit.ENABLED`` True) and once by objects built *and run*
with ``ENABLED`` False for the whole of their life (RowSet then runs the same row kernels
as Python, ``kernels=False``). A spy on the module's functions checks that the kernel
side did call the row kernels and that the Python side called none of them through the
module (its calls go to their ``py_func``). (The other kernels have no twin any more:
they run on both sides, and ``tests/test_kernels.py`` checks them against the readable
definitions.)
"""

from __future__ import annotations

import collections
import contextlib
import sys

import gymnasium as gym
import numpy as np
import pytest

import cbf_envs.kernels as EK
import shields.jit as J

if not J.ENABLED:
    pytest.skip("compiled kernels are off (NUMBA_DISABLE_JIT=1 or numba missing)",
                allow_module_level=True)

import cbf_envs  # noqa: E402  (registers the gymnasium ids)
from cbf_envs.env import LassoEnv  # noqa: E402
from cbf_envs.parallel import parallel_env  # noqa: E402
from shields import ParallelShieldWrapper, ShieldWrapper  # noqa: E402
from shields.barriers import (  # noqa: E402
    Connectivity,
    Disc,
    Ellipse,
    Halfplane,
    PairDistance,
)
from shields.dynamics import (  # noqa: E402
    Unicycle,
)
from shields.fast import RowSet  # noqa: E402

DT = 0.033
ARENA = (-1.0, 1.0, -1.0, 1.0)
KERNELS = [k for k in J.__all__ if k not in ("ENABLED", "kernel")] + [
    k for k in EK.__all__ if callable(getattr(EK, k))]  # (not the constant NO_SC)
TIMING = {"solve_seconds", "build_seconds"}


# -- helpers --------------------------------------------------------------------------
@contextlib.contextmanager
def twins():
    """Inside: objects are built and run with ``ENABLED = False`` (RowSet then calls the
    same row kernels as Python)."""
    old = J.ENABLED
    J.ENABLED = False
    try:
        yield
    finally:
        J.ENABLED = old


def pair(factory):
    """``(factory() with the compiled kernels, factory() with them as Python)``."""
    a = factory()
    with twins():
        b = factory()
    return a, b


class _JitSpy:
    """Stands in for a kernel module (``shields.jit``, ``cbf_envs.kernels``) in the
    modules that call it and counts each kernel call (kernels calling kernels inside
    compiled code are not counted); anything else (``ENABLED``) is read from the real
    module."""

    def __init__(self, counts, module):
        self._counts = counts
        self._module = module

    def __getattr__(self, name):
        f = getattr(self._module, name)
        if name not in KERNELS:
            return f
        counts = self._counts

        def wrapped(*args):
            counts[name] += 1
            return f(*args)

        setattr(self, name, wrapped)
        return wrapped


@pytest.fixture
def calls(monkeypatch):
    """Counts of the Python-level calls of each ``shields.jit`` kernel (a spy)."""
    counts: collections.Counter = collections.Counter()
    spies = {"jit": (J, _JitSpy(counts, J)), "kernels": (EK, _JitSpy(counts, EK))}
    for name, mod in list(sys.modules.items()):
        if name.split(".")[0] in ("shields", "cbf_envs", "agents") and "." in name:
            for attr, (real, spy) in spies.items():
                if vars(mod).get(attr) is real:
                    monkeypatch.setattr(mod, attr, spy)
    return counts


ROW_KERNELS = ("table_fill", "table_values_metric", "rows_eval", "rows_fill",
               "rows_fill_metric", "rows_values_metric")


def twin_calls(counts, f, *args, **kwargs):
    """``f(*args, **kwargs)`` with RowSet's kernels run as Python; assert it called no
    compiled row kernel of RowSet."""
    before = sum(counts[k] for k in ROW_KERNELS)
    with twins():
        out = f(*args, **kwargs)
    assert sum(counts[k] for k in ROW_KERNELS) == before, "the Python side called a row kernel"
    return out


def kernel_calls(counts, name, f, *args, **kwargs):
    """``f(*args, **kwargs)`` with the kernels on; assert it called kernel ``name``."""
    before = counts[name]
    out = f(*args, **kwargs)
    assert counts[name] > before, f"the kernel side did not call shields.jit.{name}"
    return out


def random_state(rng, dyn, n, spread=0.9):
    P = rng.uniform(-spread, spread, size=(n, 2))
    if isinstance(dyn, Unicycle):
        return dyn.state_from_point(P, rng.uniform(-np.pi, np.pi, n))
    return P


# -- 3. barrier rows ------------------------------------------------------------------
def random_bars(rng, n, generic=False, P=None):
    bars = []
    for _ in range(int(rng.integers(2, 7))):
        i = int(rng.integers(n))
        c = rng.uniform(-1, 1, 2) if P is None else P[i] + rng.normal(scale=0.3, size=2)
        b = (Disc(i, c, rng.uniform(0.1, 0.6)) if rng.random() < 0.5
             else Ellipse(i, c, rng.uniform(0.1, 0.5, 2), rng.uniform(0, np.pi)))
        bars.append(b.negated() if rng.random() < 0.5 else b)
    if n >= 2:
        i, j = (int(v) for v in rng.choice(n, 2, replace=False))
        c = Connectivity(i, j, rng.uniform(-0.5, 0.5), rng.uniform(0.05, 1.5))
        bars.append(c.negated() if rng.random() < 0.3 else c)
        bars.append(PairDistance.all_pairs(n, rng.uniform(0.05, 0.3)))
        bars.append(PairDistance(np.array([[j, i]]), 0.4).negated())
    rng.shuffle(bars)
    if generic:
        bars.insert(int(rng.integers(len(bars) + 1)),
                    Halfplane(int(rng.integers(n)), rng.normal(size=2), rng.normal()))
    return bars


def metric_bars(rng, n, generic=False):
    bars = []
    for _ in range(int(rng.integers(1, 5))):
        i = int(rng.integers(n))
        c = rng.uniform(-1, 1, 2)
        b = (Disc(i, c, rng.uniform(0.1, 0.6)) if rng.random() < 0.5
             else Ellipse(i, c, rng.uniform(0.1, 0.5, 2), rng.uniform(0, np.pi)))
        bars.append(b.negated() if rng.random() < 0.3 else b)
    if generic:
        if n >= 2:
            bars.append(Connectivity(0, n - 1, 0.3, 0.5))  # generic in metric mode
        bars.append(Halfplane(int(rng.integers(n)), rng.normal(size=2), rng.normal()))
        rng.shuffle(bars)
    return bars


def fill_both(counts, ra, rb, P, rows_before, m, sign, seed):
    """``RowSet.fill`` of both sets into identical garbage-filled buffers."""
    k = ra.k
    out = []
    for rows, on in ((ra, True), (rb, False)):
        g = np.random.default_rng(seed).normal(size=(rows_before + k + 2) * m + 1)
        G = g[:-1].reshape(-1, m)
        Pz = RowSet.padded(P)
        if on:
            name = "table_fill"
            h = kernel_calls(counts, name, rows.fill, Pz, G, g, rows_before, sign)
        else:
            h = twin_calls(counts, rows.fill, Pz, G, g, rows_before, sign)
        out.append((h, g[:-1]))
    return out


@pytest.mark.parametrize("n", [1, 3, 10, 30])
@pytest.mark.parametrize("generic", [False, True])
def test_rowset_fill_and_values_match_numpy(n, generic, calls):
    rng = np.random.default_rng(200 + n + 1000 * generic)
    for trial in range(12):
        bars = random_bars(rng, n, generic)
        ra, rb = pair(lambda bars=bars: RowSet(bars))
        assert ra.jit and not rb.jit and ra.pure == (not generic)
        m = 2 * n
        for _ in range(3):
            P = rng.uniform(-1, 1, size=(n, 2))
            for sign in (-1.0, 1.0):
                (ha, Ga), (hb, Gb) = fill_both(calls, ra, rb, P, 2, m, sign, trial)
                np.testing.assert_allclose(ha, hb, rtol=1e-12, atol=1e-13)
                np.testing.assert_allclose(Ga, Gb, rtol=1e-12, atol=1e-13)
                # the reference: each term's own evaluate (the buffers hold garbage
                # outside each row's sparsity pattern: compare the nonzeros of J)
                J = np.vstack([b.evaluate(P)[1].reshape(b.k, m) for b in bars])
                nz = J != 0
                np.testing.assert_allclose(Ga.reshape(-1, m)[2 : 2 + ra.k][nz], sign * J[nz],
                                           rtol=1e-12, atol=1e-13)
                np.testing.assert_allclose(ha, np.concatenate([b.evaluate(P)[0] for b in bars]),
                                           rtol=1e-12, atol=1e-13)
            va = kernel_calls(calls, "table_fill", ra.values, P)
            vb = twin_calls(calls, rb.values, P)
            np.testing.assert_allclose(va, vb, rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(va, np.concatenate([b.value(P) for b in bars]),
                                       rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("n", [1, 3, 10])
@pytest.mark.parametrize("generic", [False, True])
def test_rowset_metric_fill_matches_numpy(n, generic, calls):
    rng = np.random.default_rng(300 + n + 1000 * generic)
    for trial in range(15):
        bars = metric_bars(rng, n, generic)
        ra, rb = pair(lambda bars=bars: RowSet(bars, metric=True))
        m = 2 * n
        for t in range(4):
            P = rng.uniform(-1, 1, size=(n, 2))
            # At the centre of a disc / ellipse the metric is ``scale (1 - sqrt(q))`` with
            # ``q`` = 0 up to rounding, and sqrt amplifies it: both paths are then only
            # within ``scale * sqrt(eps)`` (~1e-8) of the exact value and of each other.
            tol = dict(rtol=1e-12, atol=1e-13)
            if t == 0:  # a robot at the centre of a disc / ellipse: zero gradient
                b0 = next(b for b in bars if hasattr(getattr(b, "inner", b), "center"))
                b0 = getattr(b0, "inner", b0)
                P[b0.robot] = b0.center
                tol = dict(rtol=0, atol=1e-7)
            for sign in (1.0, -1.0):
                (ha, Ga), (hb, Gb) = fill_both(calls, ra, rb, P, 1, m, sign, trial)
                np.testing.assert_allclose(ha, hb, **tol)
                np.testing.assert_allclose(Ga, Gb, **tol)
            want = np.concatenate([b.metric(P)[0] for b in bars])
            np.testing.assert_allclose(ha, want, rtol=1e-10, atol=max(tol["atol"], 1e-12))
            np.testing.assert_allclose(ra.values(P), twin_calls(calls, rb.values, P), **tol)


@pytest.mark.parametrize("n", [1, 3, 10])
def test_rowset_values_metric_matches_numpy(n, calls):
    """``(metric of the first k rows, h)``: one kernel call (disc / ellipse metrics
    from ``h``; connectivity's and a half-plane's by their own metric_value after it);
    equal to the Python run's and to each barrier's metric."""
    rng = np.random.default_rng(400 + n)
    kinds = set()
    for trial in range(24):
        props = metric_bars(rng, n)
        if trial % 3 and n >= 2:  # connectivity: a metric that does not follow from h
            props.insert(int(rng.integers(len(props) + 1)),
                         Connectivity(0, n - 1, rng.uniform(-0.5, 0.5), 0.5))
        if trial % 4 == 3:  # a generic row: the numpy fallback on both sides
            props.append(Halfplane(0, rng.normal(size=2), rng.normal()))
        rest = random_bars(rng, n) if trial % 2 else []
        bars = props + rest
        ra, rb = pair(lambda bars=bars: RowSet(bars))
        k = sum(b.k for b in props)
        for _ in range(3):
            P = rng.uniform(-1, 1, size=(n, 2))
            before = calls["table_values_metric"]
            ma, ha = ra.values_metric(P, k)
            kernel = calls["table_values_metric"] > before
            assert kernel  # (one compiled call whatever the rows)
            kinds.add((kernel, len(ra._mplan[k][3]) > 0))  # (kernel, rows not from h)
            mb, hb = twin_calls(calls, rb.values_metric, P, k)
            np.testing.assert_allclose(ha, hb, rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(ma, mb, rtol=1e-12, atol=1e-12)
            want = np.concatenate([b.metric(P)[0] for b in props])
            np.testing.assert_allclose(ma, want, rtol=1e-9, atol=1e-10)
            assert ma.shape == (k,) and ha.shape == (ra.k,)
    assert (True, False) in kinds
    if n >= 2:
        assert (True, True) in kinds


# -- 6. the env's world, observation, action mapping and walls ------------------------
SCENARIOS = cbf_envs.builtin_scenarios()


def env_pair(name):
    ea = LassoEnv(name)
    with twins():
        eb = LassoEnv(name)
    assert ea.sim.task._world_h.jit and not eb.sim.task._world_h.jit
    return ea, eb


def env_states(rng, env, count):
    dyn = env.sim.dynamics
    for t in range(count):
        x = random_state(rng, dyn, env.scenario.n, spread=2.0 if t % 4 == 3 else 1.0)
        yield x, dyn.point(x)


@pytest.mark.parametrize("name", SCENARIOS)
def test_task_world_and_encode_match_numpy(name, calls):
    ea, eb = env_pair(name)
    rng = np.random.default_rng(800 + SCENARIOS.index(name))
    ta, tb = ea.sim.task, eb.sim.task
    n_obj = len(ta.objectives)
    kernel_world = 0
    for t, (x, P) in enumerate(env_states(rng, ea, 40)):
        # the same tracker state on both sides (template, progress block)
        for task in (ta, tb):
            task.index = t % n_obj
            task.cycles = t // 3
            task.prefix_done = bool(t % 2)
            task.phi = -rng.uniform(0, 3) if task is ta else ta.phi
        if t % 2:
            P.flags.writeable = False  # (world caches read-only points)
        before = calls["table_values_metric"]
        ma, ha = ta.world(P)
        kernel_world += calls["table_values_metric"] > before
        mb, hb = twin_calls(calls, tb.world, P)
        np.testing.assert_allclose(ha, hb, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(ma, mb, rtol=1e-12, atol=1e-12)
        assert len(ma) == len(ta.props)
        oa = kernel_calls(calls, "encode", ea.obs_builder.encode, x, P)
        ob = twin_calls(calls, eb.obs_builder.encode, x, P)
        assert oa.dtype == ob.dtype == np.float32 and oa.shape == ob.shape
        np.testing.assert_allclose(oa, ob, rtol=0, atol=1e-6)
        assert ea.observation_space.contains(oa)
    # one kernel call per evaluation when every row is compiled (quadratic form or a
    # shape's own kernel; connectivity propositions included: their metric comes from
    # their own metric_value)
    assert kernel_world == (40 if ta._world_h.compiled else 0)


def goal_points(rng, task, P):
    """Move the robots of the current objective's positive goal literals into their
    regions (so that ``Task.update`` switches)."""
    sc = task.scenario
    for lit in task.objectives[task.index].gamma:
        robot, _, region = lit.prop.partition(".")
        if lit.positive and region in sc.regions:
            c = np.asarray(sc.regions[region].center, dtype=float)
            P[sc.robot_index(robot)] = c + rng.normal(scale=0.01, size=2)


@pytest.mark.parametrize("name", ["corridor", "swarm10"])
def test_world_non_finite_point(name, calls, monkeypatch):
    """A NaN labelled point: the rows that read it are NaN, and the kernel leaves every
    other row as it is (compiled and run as Python alike)."""
    ea, _ = env_pair(name)
    with twins():
        eb = LassoEnv(name)
    n = ea.scenario.n
    for i in range(n):
        P = ea.sim.points().copy()
        P[i, 0] = np.nan
        ma, ha = ea.sim.task.world(P)
        mb, hb = twin_calls(calls, eb.sim.task.world, P)
        assert np.isnan(ha).any() and not np.isnan(ha).all(), f"NaN at robot {i} of {n}"
        np.testing.assert_allclose(ha, hb, rtol=0, atol=1e-12, err_msg=f"h, NaN at robot {i}")
        np.testing.assert_allclose(ma, mb, rtol=0, atol=1e-12, err_msg=f"metric, NaN at {i}")


# -- 7. end to end --------------------------------------------------------------------
def assert_same_info(a, b, where):
    assert set(a) == set(b), where
    for k, va in a.items():
        if k in TIMING:
            continue
        vb = b[k]
        assert type(va) is type(vb), (where, k)
        if isinstance(va, dict):
            assert_same_info(va, vb, f"{where}[{k}]")
        elif isinstance(va, float):
            assert va == pytest.approx(vb, rel=1e-9, abs=1e-9), (where, k)
        else:
            assert va == vb, (where, k)


def biased_actions(rng, n, t, state):
    """A random walk with a drift that changes every 40 steps (to reach the walls,
    obstacles and other robots), beyond [-1, 1] at times."""
    if t % 40 == 0:
        state["drift"] = rng.uniform(-1.3, 1.3, 2 * n)
    return np.clip(state["drift"] + rng.normal(scale=0.4, size=2 * n), -1.5, 1.5)


def rollout(make, steps, seed, policy):
    """``[(obs, reward, terminated, truncated, info, x)]`` of a seeded rollout."""
    env = make()
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, False, False, info, base.sim.x.copy())]
    state: dict = {}
    for t in range(steps):
        a = policy(rng, base, t, state).astype(np.float32)
        obs, r, term, trunc, info = env.step(a)
        out.append((obs, r, term, trunc, info, base.sim.x.copy()))
        if term or trunc:
            break
    jit_on = J.ENABLED
    assert all(p.srows.jit == jit_on for p in base.sim.qp._cache.values())
    env.close()
    return out


def random_policy(rng, base, t, state):
    """:func:`biased_actions`, or (every other 40-step period) full speed towards a
    random region centre per robot plus noise: obstacles, goals and walls get reached."""
    n = base.scenario.n
    a = biased_actions(rng, n, t, state)
    if t % 40 == 0:
        centres = [r.center for r in base.scenario.regions.values()]
        state["goal"] = (np.array([centres[rng.integers(len(centres))] for _ in range(n)])
                         if rng.random() < 0.5 else None)
    if state["goal"] is not None:
        d = state["goal"] - base.sim.points()
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        a = (1.2 * d).reshape(-1) + rng.normal(scale=0.3, size=2 * n)
    return a


def algorithm2_policy(rng, base, t, state):
    """Algorithm 2's QP input (each side computes its own), plus a little noise."""
    u = base.sim.qp_control().u
    return base.action_from_velocity(u) + rng.normal(scale=0.1, size=2 * base.scenario.n)


def compare_rollouts(calls, make, steps, seed, policy, kernels_used):
    before = dict(calls)
    A = rollout(make, steps, seed, policy)
    for k in kernels_used:
        assert calls[k] > before.get(k, 0), f"the kernel run did not call {k}"
    B = twin_calls(calls, rollout, make, steps, seed, policy)
    assert len(A) == len(B)
    for t, (a, b) in enumerate(zip(A, B, strict=True)):
        oa, ra, terma, trunca, ia, xa = a
        ob, rb, termb, truncb, ib, xb = b
        assert oa.dtype == ob.dtype == np.float32
        np.testing.assert_allclose(oa, ob, rtol=0, atol=1e-5, err_msg=f"step {t}")
        assert ra == pytest.approx(rb, rel=1e-9, abs=1e-9), t
        assert (terma, trunca) == (termb, truncb), t
        assert_same_info(ia, ib, f"step {t}")
        np.testing.assert_allclose(xa, xb, rtol=0, atol=1e-9, err_msg=f"state at step {t}")
    return A


def env_maker(name, shielded, **kw):
    def make():
        env = gym.make(cbf_envs.env_id(name))
        return ShieldWrapper(env, **kw) if shielded else env
    return make


@pytest.mark.parametrize("shielded", [False, True])
@pytest.mark.parametrize("name", SCENARIOS)
def test_random_rollout_matches_numpy(name, shielded, calls):
    uni = cbf_envs.load_scenario(name).dynamics_kind == "unicycle"
    # (the task's signed_min / neg_sum_min run inside cbf_envs.task_kernels.task_step now:
    # tests/test_task_kernels.py spies it)
    used = ["clip_saturate", "outside", "encode", "table_values_metric"] + (
        ["unicycle_advance"] if uni else [])
    if shielded:
        used += ["shield_fill_table", "prefilter"]
    A = compare_rollouts(calls, env_maker(name, shielded), 300, SCENARIOS.index(name),
                         random_policy, used)
    if shielded:  # the shield did something to compare
        assert any(s[4]["shield"]["intervened"] for s in A[1:])


@pytest.mark.parametrize("name, steps, shielded, rungs", [
    ("surveillance", 500, False, {"hard"}),  # stage switches (goal rows, templates)
    ("priority", 450, True, {"relaxed"}),  # Algorithm 2's QP on the relaxed rung
    ("corridor", 300, True, {"hard"}),  # the solver path
])
def test_algorithm2_rollout_matches_numpy(name, steps, shielded, rungs, calls):
    make = env_maker(name, shielded, include_reach=True)
    A = compare_rollouts(calls, make, steps, 3, algorithm2_policy,
                         ["table_fill", "prefilter", "encode"])
    if name == "surveillance":
        assert any(s[4]["reached"] for s in A[1:])
        assert len({s[4]["stage"] for s in A}) > 1
    if shielded:
        assert rungs <= {s[4]["shield"]["rung"] for s in A[1:]}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_map_rollout_matches_numpy(seed, calls):
    """``RandomLasso-v0`` (a new map per seed: ellipse obstacles), shielded."""
    def make():
        return ShieldWrapper(gym.make("cbf_envs/RandomLasso-v0", check=False))

    A = compare_rollouts(calls, make, 300, seed, random_policy,
                         ["shield_fill_table", "prefilter", "table_values_metric", "encode"])
    assert any(s[4]["shield"]["intervened"] for s in A[1:])


def test_parallel_env_rollout_matches_numpy(calls):
    def run(seed=4, steps=300):
        env = ParallelShieldWrapper(parallel_env("surveillance", max_cycles=steps))
        rng = np.random.default_rng(seed)
        obs, infos = env.reset(seed=seed)
        out = [(obs, {}, {}, {}, infos, env.unwrapped.state())]
        state: dict = {}
        n = len(env.possible_agents)
        for t in range(steps):
            a = biased_actions(rng, n, t, state).astype(np.float32)
            acts = {ag: a[2 * i: 2 * i + 2] for i, ag in enumerate(env.agents)}
            obs, rew, term, trunc, infos = env.step(acts)
            out.append((obs, rew, term, trunc, infos, env.unwrapped.state()))
            if not env.agents:
                break
        return out

    before = calls["shield_fill_table"]
    A = run()
    assert calls["shield_fill_table"] > before and calls["encode"] > 0
    B = twin_calls(calls, run)
    assert len(A) == len(B) == 301
    for t, (a, b) in enumerate(zip(A, B, strict=True)):
        oa, ra, terma, trunca, ia, sa = a
        ob, rb, termb, truncb, ib, sb = b
        assert set(oa) == set(ob)
        for ag in oa:
            np.testing.assert_allclose(oa[ag], ob[ag], rtol=0, atol=1e-5, err_msg=f"{t} {ag}")
            assert_same_info(ia[ag], ib[ag], f"step {t} {ag}")
        assert ra.keys() == rb.keys()
        for ag in ra:
            assert ra[ag] == pytest.approx(rb[ag], rel=1e-9, abs=1e-9)
        assert terma == termb and trunca == truncb
        np.testing.assert_allclose(sa, sb, rtol=0, atol=1e-5)
    assert all(A[-1][3].values())  # truncated at max_cycles
    assert any(ia[ag]["shield"]["intervened"] for *_, ia, _ in A[1:] for ag in ia)
