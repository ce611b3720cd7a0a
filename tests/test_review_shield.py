"""Review guards for the compiled shield (onekernel, rectfast, vecspeed): the batched
shield's dual QP against DAQP on adversarial sparse problems (any warm start, row
skipping = full scan), the batched step at random (also unsafe, also non-finite)
states against the single shield (same velocity, rows of the reference fill satisfied,
same pre-filter cost), threads on the same random states."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from cbf_envs.vector import LassoVectorEnv
from shields import VectorShieldWrapper, batch_qp
from shields import batch as sb

daqp = pytest.importorskip("daqp")
from qp_reference import daqp_minimiser, warm_and_cold  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


_daqp = daqp_minimiser


def _run(G, h, r, l1, warm):
    R, m = G.shape
    rp, ci, cv = np.empty(R + 1, np.intp), np.empty(R * m, np.intp), np.empty(R * m)
    batch_qp.to_csr(G, rp, ci, cv)
    s = batch_qp.QPScratch.alloc(m, R)
    s.s0[:] = G @ r - h
    s.l1[:] = l1
    s.act[: len(warm)] = warm
    u = np.empty(m)
    st_, it, q, nc = batch_qp.dual_qp(rp, ci, cv, *batch_qp.column_index(rp, ci, m), h, r, u,
                                      s, len(warm), 500)
    full = batch_qp.csr_residual(rp, ci, cv, h, u)
    part = batch_qp.cand_residual(rp, ci, cv, h, u, s.cand, nc)
    return u, st_, it, s.act[:q].tolist(), full, part


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(2, 10), hscale=st.sampled_from(
    [1e-3, 1.0, 1e3, 1e6]), rscale=st.sampled_from([1e-2, 1.0, 1e2]))
@example(seed=5480, m=2, hscale=1e-3, rscale=1e-2)  # rows of norm 4e-4 (DAQP's tolerance)
@example(seed=953602557, m=8, hscale=1.0, rscale=1e-2)  # DAQP's point 3.7e-5 outside
def test_dual_qp_on_sparse_mixed_scale_rows_with_any_warm_start(seed, m, hscale, rscale):
    """Rows touching <= 4 columns (the shield's), right-hand sides and references over
    many scales, near-parallel rows, a random (maybe stale, repeated) warm start: the
    same solution as DAQP; row skipping gives the full scan's iterates bit for bit, and
    the candidate residual is the full one."""
    rng = np.random.default_rng(seed)
    R = int(rng.integers(1, 4 * m))
    G = np.zeros((R, m))
    for i in range(R):
        cols = rng.choice(m, size=min(m, int(rng.integers(1, 5))), replace=False)
        G[i, cols] = rng.normal(size=len(cols)) * rng.choice([1e-3, 1.0, 30.0])
    if R > 1:  # a near-parallel pair
        G[-1] = G[0] * (1 + 1e-9) + 1e-12
    x0 = rng.normal(size=m) * rscale
    h = G @ x0 + rng.uniform(0, 1, R) * hscale
    r = rng.normal(size=m) * rscale * 3
    warm = rng.integers(0, R, size=int(rng.integers(0, m + 1)))
    want, flag = _daqp(G, h, r)
    assert flag == 1
    u, st_, _, act, full, part = _run(G, h, r, np.abs(G).sum(axis=1), warm)
    assert st_ == 0
    assert max(full, 0.0) == max(part, 0.0)
    assert full <= 1e-9 * (1 + np.abs(h).max())
    if (G @ want - h).max() <= 1e-9 * (1 + np.abs(h).max()):
        np.testing.assert_allclose(u, want, atol=1e-7 * (1 + np.abs(want).max()))
    else:  # DAQP stopped at its own tolerance, outside the set (seed 953602557: 3.7e-5
        # over a row): our point instead by its KKT certificate on the active rows
        GA = G[act]
        lam = np.linalg.lstsq(GA.T, -2.0 * (u - r), rcond=None)[0]
        scale = 1 + np.abs(u - r).max()
        assert np.abs(GA.T @ lam + 2.0 * (u - r)).max() <= 1e-8 * scale
        assert lam.min() >= -1e-8 * scale * (1 + np.abs(lam).max())  # (feasible + KKT:
        # the minimiser of this convex QP)
    cold = _run(G, h, r, np.abs(G).sum(axis=1), [])
    scan = _run(G, h, r, np.full(R, np.inf), [])
    np.testing.assert_array_equal(cold[0], scan[0])
    assert cold[1:4] == scan[1:4]


def _random_states(vec, rng, B, spread):
    base = vec.unwrapped
    x, P, _, _ = base.shield_batch_state()
    X = np.repeat(x[:1], B, axis=0).copy()
    N = X.shape[1]
    X[:, :, :2] += rng.normal(size=(B, N, 2)) * spread
    if X.shape[2] > 2:
        X[:, :, 2] = rng.uniform(-np.pi, np.pi, size=(B, N))
    dyn = base._template.sim.dynamics
    Pts = np.stack([dyn.point(X[b]) for b in range(B)])
    return np.ascontiguousarray(X), np.ascontiguousarray(Pts)


@pytest.mark.parametrize("scenario", ["surveillance", "swarm10", "corridor"])
def test_batched_step_at_random_states_is_the_single_shield(scenario):
    """At random states (robots inside obstacles, out of the arena, overlapping: rows
    with h < 0 too) and actions beyond [-1, 1] (some NaN/inf), every env the batched
    kernel solves (path >= 0) gets the single shield's velocity, satisfies the rows of the
    reference fill (Problem.fill) and reports would_violate's pre-filter cost; an env
    with a non-finite action or state goes to the single ladder (path -1)."""
    B = 48
    rng = np.random.default_rng(7)
    vec = VectorShieldWrapper(LassoVectorEnv(B, scenario))
    vec.reset(seed=3)
    base, qp, objs = vec.unwrapped, vec._qp, vec._objectives
    tb, bt = vec._tables, vec._sb
    checked = bad = 0
    for rep in range(4):
        X, Pts = _random_states(vec, rng, B, spread=(0.05, 0.15, 0.3, 1.0)[rep])
        stage = rng.integers(0, len(objs), size=B).astype(base.shield_batch_state()[2].dtype)
        A = rng.uniform(-1.6, 1.6, size=(B, X.shape[1] * 2))
        A[0, 0], A[1, 1], A[2, 0] = np.nan, np.inf, -np.inf
        X[3, 0, 0] = np.nan
        Pts[3] = np.stack([base._template.sim.dynamics.point(X[3])])[0]
        skip = np.zeros(B, bool)
        sb.run_shield(tb, bt, X, Pts, stage, np.ascontiguousarray(A), skip, 1)
        assert (bt.path[:4] == -1).all(), bt.path[:4]
        for b in range(B):
            if bt.path[b] < 0:
                bad += 1
                continue
            x = X[b].copy()
            x.flags.writeable = False
            terms = objs[int(stage[b])]
            un = base.single_velocity(x, A[b])
            np.testing.assert_allclose(bt.u_nom[b].reshape(-1, 2), un, atol=1e-12)
            res = qp.project(x, un, terms, None, points=Pts[b].copy())
            u = bt.u[b]
            assert np.isfinite(u).all()
            if res.fallback:  # (the single shield needed its ladder: the rows may be
                continue  # infeasible; the compiled solve claimed success)
            np.testing.assert_allclose(u, res.u.reshape(-1), atol=1e-6)
            prob = qp._problem(x, terms, None)
            lo, hi = prob.fill(x, Pts[b])
            G, h = prob.Gx, prob.hx  # (the general rows and the +-I bounds)
            assert (G @ u - h).max() <= 1e-6 * (1 + np.abs(h).max())
            want, flag = _daqp(np.ascontiguousarray(G), h.copy(), un.reshape(-1))
            assert flag == 1
            np.testing.assert_allclose(u, want, atol=1e-6)  # the reference QP's minimiser
            pre = qp.would_violate(x, un, terms, saturated=True)
            assert bool(bt.pre[b]) == (bool(pre) and bt.path[b] != 0), (b, bt.path[b])
            checked += 1
    assert checked > 40, (checked, bad)


def test_threads_at_random_states_give_the_one_range_batch():
    """The thread pool's ranges write the same outputs as one range (random states,
    warm starts carried over two calls)."""
    B = 64
    rng = np.random.default_rng(11)
    vecs = [VectorShieldWrapper(LassoVectorEnv(B, "swarm10")) for _ in range(2)]
    for v in vecs:
        v.reset(seed=2)
    for _ in range(3):
        X, Pts = _random_states(vecs[0], rng, B, spread=1.0)
        stage = np.zeros(B, vecs[0].unwrapped.shield_batch_state()[2].dtype)
        A = np.ascontiguousarray(rng.uniform(-1.2, 1.2, size=(B, X.shape[1] * 2)))
        skip = rng.uniform(size=B) < 0.1
        for v, ch in zip(vecs, (1, 4), strict=True):
            sb.run_shield(v._tables, v._sb, X, Pts, stage, A, skip, ch)
        a, b = vecs[0]._sb, vecs[1]._sb
        for f in ("u", "path", "pre", "action", "nact", "iters", "corr"):
            np.testing.assert_array_equal(getattr(a, f)[~skip], getattr(b, f)[~skip], err_msg=f)


@pytest.mark.parametrize("kind", ["linear", "cubic"])
@pytest.mark.parametrize("scenario", ["surveillance", "swarm10", "surveillance_rect"])
def test_fill_bounds_are_the_class_k_walls(kind, scenario):
    """Problem.fill's bounds (and the +-I rows) at random points, also outside the arena:
    ``min(box_hi, alpha(wall_hi - P))`` and ``max(box_lo, -alpha(P - wall_lo))`` lowered to
    the upper bound (6e2eb31's statement, with shields.cbf.class_k), for both class-K
    functions (the ZCBF rows against zcbf_rows: tests/test_cbf.py)."""
    from cbf_envs.scenario import load_scenario
    from cbf_envs.sim import Simulation
    from shields import CBFQP
    from shields.cbf import class_k

    sc = load_scenario(scenario)
    sim = Simulation(sc, record=False)
    qp = CBFQP(sim.dynamics, sc.dt, sc.cbf.alpha, kind, arena=sc.arena)
    rng = np.random.default_rng(5)
    terms = sim.task.safety_terms(0)
    prob = qp.compile(sim.x, terms)
    xmin, xmax, ymin, ymax = prob.arena
    for _ in range(40):
        x = sim.x.copy()
        x[:, :2] = rng.uniform(-2.5, 2.5, size=(len(x), 2))
        if x.shape[1] > 2:
            x[:, 2] = rng.uniform(-np.pi, np.pi, len(x))
        P = sim.dynamics.point(x)
        lo, hi = prob.fill(x, P)
        bhi, blo = prob.box_hi, prob.box_lo
        whi = np.minimum(bhi, class_k(np.array([xmax, ymax]) - P, qp.alpha, kind))
        wlo = np.maximum(blo, -class_k(P - np.array([xmin, ymin]), qp.alpha, kind))
        wlo = np.minimum(wlo, whi)
        np.testing.assert_allclose(hi, whi.reshape(-1), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(lo, wlo.reshape(-1), rtol=1e-12, atol=1e-12)
        K, m = prob.K, prob.m
        np.testing.assert_allclose(prob.hx[K: K + m], hi, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(prob.hx[K + m: K + 2 * m], -lo, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["linear", "cubic"])
@pytest.mark.parametrize("scenario", ["surveillance", "swarm10", "surveillance_rect"])
def test_would_violate_is_the_barriers_reference(kind, scenario):
    """CBFQP.would_violate (one path: Problem.crossed -> the row table's kernels, point
    rows of rectangles included) against Barrier.value at ``P`` and ``P + u dt`` and the
    raw arena's walls, at random states and (saturated) velocities, also near-tangent
    ones (u scaled so that one row lands near 0)."""
    from cbf_envs.scenario import load_scenario
    from cbf_envs.sim import Simulation
    from shields import CBFQP

    sc = load_scenario(scenario)
    sim = Simulation(sc, record=False)
    dyn = sim.dynamics
    qp = CBFQP(dyn, sc.dt, sc.cbf.alpha, kind, arena=sc.arena)
    rng = np.random.default_rng(9)
    arena = qp._arena_arr
    n_true = 0
    for i in range(len(sim.task.objectives)):
        terms = sim.task.safety_terms(i)
        bars = [t.barrier for t in terms]
        for _ in range(150):
            x = sim.x.copy()
            x[:, :2] += rng.normal(scale=0.6, size=(len(x), 2))
            if x.shape[1] > 2:
                x[:, 2] = rng.uniform(-np.pi, np.pi, len(x))
            P0 = dyn.point(x)
            h0 = np.concatenate([b.value(P0) for b in bars]) if bars else np.zeros(0)
            J = np.concatenate([b.evaluate(P0)[1] for b in bars]) if bars else None
            ok = np.flatnonzero(h0 >= 0)
            if len(ok) and rng.uniform() < 0.7:  # a Newton step to h = a few mm of a row
                r = ok[np.argmin(h0[ok])]
                gg = (J[r] ** 2).sum()
                if gg > 1e-12:
                    x[:, :2] -= J[r] * (h0[r] - rng.uniform(0, 0.01) * np.sqrt(gg)) / gg
                    P0 = dyn.point(x)
                    h0 = np.concatenate([b.value(P0) for b in bars])
                    J = np.concatenate([b.evaluate(P0)[1] for b in bars])
                    ok = np.flatnonzero(h0 >= 0)
            w = rng.normal(scale=2.0, size=(len(x), 2))
            if len(ok) and rng.uniform() < 0.7:  # straight down the nearest row
                r = ok[np.argmin(h0[ok])]
                w = w * 0.2 - J[r] * 50.0
            u = dyn.saturate(x, w)
            P1 = P0 + u * sc.dt
            h1 = np.concatenate([b.value(P1) for b in bars]) if bars else np.zeros(0)
            want = bool(np.any((h0 >= 0) & (h1 < 0)))
            if len(arena) == 4:
                a0, a1, b0, b1 = arena
                px, py, qx, qy = P0[:, 0], P0[:, 1], P1[:, 0], P1[:, 1]
                want |= bool(np.any(((px >= a0) & (a0 > qx)) | ((px <= a1) & (a1 < qx))
                                    | ((py >= b0) & (b0 > qy)) | ((py <= b1) & (b1 < qy))))
            got = qp.would_violate(x, u, terms, saturated=True)
            if abs(h1).min(initial=1.0) > 1e-9:  # (no tie at the boundary)
                assert got == want, (i, h0, h1)
            n_true += got
    assert n_true > 5


@pytest.mark.parametrize("scenario", ["surveillance", "swarm10", "corridor"])
def test_batched_shield_keeps_every_safe_row_safe_under_extreme_actions(scenario):
    """End to end: with actions at the corners of [-1, 1] (and past them), every env the
    batched kernel shields (path >= 0) keeps each ZCBF row of its objective that is
    >= 0 before the step >= 0 after it (Barrier.value at the env's points: the float32
    action round trip, the env's own saturation and step included), and stays in the
    arena it was in."""
    B, T = 16, 150
    vec = VectorShieldWrapper(LassoVectorEnv(B, scenario, max_episode_steps=100))
    vec.reset(seed=12)
    base, objs = vec.unwrapped, vec._objectives
    arena = vec._qp._arena_arr
    rng = np.random.default_rng(12)
    shielded = 0
    for t in range(T):
        _, P, stage, skip = base.shield_batch_state()
        P0, stage0, skip0 = P.copy(), stage.copy(), skip.copy()
        if t % 25 == 0:  # a direction held for 25 steps: the robots run into things
            A = np.sign(rng.normal(size=vec.action_space.shape)) * rng.choice(
                [1.0, 1.5], size=(B, 1))
        vec.step(A.astype(np.float32))
        P1 = base.shield_batch_state()[1]
        for b in np.flatnonzero(~skip0 & (vec._sb.path >= 0)):
            bars = [t.barrier for t in objs[int(stage0[b])]]
            h0 = np.concatenate([br.value(P0[b]) for br in bars])
            h1 = np.concatenate([br.value(P1[b]) for br in bars])
            assert not np.any((h0 >= 0) & (h1 < -1e-9)), (b, h0, h1)
            if len(arena) == 4:
                x0, x1, y0, y1 = arena
                inside0 = (P0[b, :, 0] >= x0) & (P0[b, :, 0] <= x1) & (P0[b, :, 1] >= y0) & (
                    P0[b, :, 1] <= y1)
                inside1 = (P1[b, :, 0] >= x0 - 1e-9) & (P1[b, :, 0] <= x1 + 1e-9) & (
                    P1[b, :, 1] >= y0 - 1e-9) & (P1[b, :, 1] <= y1 + 1e-9)
                assert not np.any(inside0 & ~inside1), b
            shielded += int(vec._sb.path[b] != 0)
    assert shielded > 50


@pytest.mark.parametrize("kind", ["linear", "cubic"])
@pytest.mark.parametrize("scenario", ["surveillance_rect", "swarm10"])
def test_single_shield_hard_rung_is_daqps_minimiser(kind, scenario):
    """CBFQP.project on the hard rung (the one compiled fill, rectangle point rows and the
    cubic class-K function included) returns DAQP's minimiser of the filled stacked rows
    at random states, and satisfies them."""
    from cbf_envs.scenario import load_scenario
    from cbf_envs.sim import Simulation
    from shields import CBFQP

    sc = load_scenario(scenario)
    sim = Simulation(sc, record=False)
    dyn = sim.dynamics
    qp = CBFQP(dyn, sc.dt, sc.cbf.alpha, kind, arena=sc.arena)
    rng = np.random.default_rng(21)
    hard = 0
    for i in range(len(sim.task.objectives)):
        terms = sim.task.safety_terms(i)
        prob = qp.compile(sim.x, terms)
        for _ in range(40):
            x = sim.x.copy()
            x[:, :2] += rng.normal(scale=0.3, size=(len(x), 2))
            if x.shape[1] > 2:
                x[:, 2] = rng.uniform(-np.pi, np.pi, len(x))
            P = dyn.point(x)
            un = dyn.saturate(x, rng.normal(scale=1.0, size=(len(x), 2)))
            res = qp.project(x, un, terms, None, points=P, problem=prob)
            if res.info()["rung"] != "hard" or res.fallback:
                continue
            prob.fill(x, P)
            G, h = prob.Gx.copy(), prob.hx.copy()
            u = res.u.reshape(-1)
            assert (G @ u - h).max() <= 1e-7 * (1 + np.abs(h).max())
            want, flag = _daqp(G, h, un.reshape(-1))
            assert flag == 1
            np.testing.assert_allclose(u, want, atol=1e-6)
            hard += 1
    assert hard > 20


def test_a_pickled_env_with_point_rows_works_in_a_fresh_process(tmp_path):
    """A RowSet's point rows hold their kernels' codes, addresses in the process that
    built them: a pickled env of the rectangle map (its Task's world RowSet) loaded in a
    new interpreter must evaluate the same rows and step (it crashed with a
    segmentation fault: the old process's addresses were called)."""
    import pickle
    import subprocess
    import sys
    from pathlib import Path

    from cbf_envs.env import LassoEnv

    env = LassoEnv(scenario="surveillance_rect")
    env.reset(seed=0)
    sim = env.unwrapped.sim
    want = sim.task._world_h.values(sim.dynamics.point(sim.x))
    assert sim.task._world_h.kp > 0  # (the map has point rows)
    (tmp_path / "env.pkl").write_bytes(pickle.dumps(env))
    code = (
        "import pickle, sys, numpy as np\n"
        f"env = pickle.loads(open({str(tmp_path / 'env.pkl')!r}, 'rb').read())\n"
        "sim = env.unwrapped.sim\n"
        "v = sim.task._world_h.values(sim.dynamics.point(sim.x))\n"
        "for _ in range(3): env.step(np.ones(env.action_space.shape, np.float32))\n"
        "np.save(sys.argv[1], v)\n"
    )
    out = tmp_path / "v.npy"
    root = str(Path(__file__).resolve().parents[1])
    r = subprocess.run([sys.executable, "-W", "ignore", "-c", code, str(out)], cwd=root,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    np.testing.assert_array_equal(np.load(out), want)


def test_warm_start_survives_partial_resets_and_objective_changes():
    """Partial resets (``reset_mask``: the kept active sets are of the last episode) and
    objective switches: the warm-started batched shield moves every env as the cold one."""
    B = 8
    envs = warm_and_cold(B, "swarm10", 40, 6)
    rng = np.random.default_rng(6)
    warm_used = 0
    for t in range(90):
        if t % 15 == 14:
            mask = rng.uniform(size=B) < 0.5
            for v in envs:
                v.reset(options={"reset_mask": mask.copy()})
        warm_used += int((envs[0]._sb.nact > 0).sum())
        A = rng.uniform(-1, 1, envs[0].action_space.shape).astype(np.float32)
        for v in envs:
            v.step(A)
        np.testing.assert_allclose(envs[0].unwrapped.points, envs[1].unwrapped.points,
                                   atol=1e-9, rtol=0)
        assert (envs[0]._sb.path == envs[1]._sb.path).all()
    assert warm_used > 0
