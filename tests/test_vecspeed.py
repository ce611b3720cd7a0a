"""The speed work on the batched env and shield (issue 13 targets): the dual QP's warm
start and row skipping give the cold full-scan solution (and DAQP's), threads give the
same batch, the bench reports every target."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_envs.vector import LassoVectorEnv
from shields import VectorShieldWrapper, batch_qp, threads
from shields import batch as sb
from shields import jit as J

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
daqp = pytest.importorskip("daqp")
from qp_reference import daqp_minimiser, warm_and_cold  # noqa: E402

_daqp = daqp_minimiser


def _recorded(scenario, B=16, steps=12, seed=0):
    """``(G, h, u_nom, previous step's active set)`` of every env the compiled solver took,
    over a few steps of random actions (the bench's instances)."""
    vec = VectorShieldWrapper(LassoVectorEnv(B, scenario))
    vec.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        tb, bt = vec._tables, vec._sb
        prev = [bt.act[b, : bt.nact[b]].copy() for b in range(B)]
        vec.step(rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32))
        stage = vec.unwrapped.stages
        for b in np.flatnonzero(bt.path == 2):
            G, h = sb.dense_rows(tb, bt, b, stage[b])
            out.append((G, h, bt.u_nom[b].copy(), prev[b], bt.u[b].copy()))
    return out


@pytest.mark.parametrize("scenario", ["surveillance", "swarm20"])
def test_warm_start_gives_the_cold_solution_and_daqps(scenario):
    inst = _recorded(scenario)
    assert len(inst) > 20
    warm_used = 0
    for G, h, r, prev, u_batch in inst:
        cold, st, it_cold, act = batch_qp.solve_dense(G, h, r, full=True)
        assert st == 0
        want, flag = _daqp(G, h, r)
        assert flag == 1
        np.testing.assert_allclose(cold, want, atol=1e-8)
        np.testing.assert_allclose(u_batch, cold, atol=1e-10)  # the batch's (warm) solve
        warm, st, it_warm, _ = batch_qp.solve_dense(G, h, r, warm=prev, full=True)
        assert st == 0
        np.testing.assert_allclose(warm, cold, atol=1e-10)
        # started at its own solution's active set, the method only checks it
        again, st, it, _ = batch_qp.solve_dense(G, h, r, warm=act, full=True)
        assert st == 0 and it == 1
        np.testing.assert_allclose(again, cold, atol=1e-10)
        warm_used += len(prev) > 0
    assert warm_used > 0


def test_a_warm_start_that_is_not_dual_feasible_starts_cold():
    G = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    h = np.array([1.0, 1.0, 5.0])
    r = np.array([3.0, 0.0])  # only row 0 binds
    cold, st, it, act = batch_qp.solve_dense(G, h, r, full=True)
    # row 1 (u_y <= 1) is not active at r: its multiplier would be negative
    warm, st2, it2, act2 = batch_qp.solve_dense(G, h, r, warm=[1, 2], full=True)
    assert st == st2 == 0
    np.testing.assert_array_equal(warm, cold)
    assert act2.tolist() == act.tolist() == [0]


@pytest.mark.parametrize("scenario", ["surveillance", "swarm20"])
def test_row_skipping_is_a_full_scan(scenario):
    """With every row a candidate at every iteration (l1 = inf: the full scan of the
    previous solver) the iterates are the same, bit for bit."""
    for G, h, r, _, _ in _recorded(scenario, steps=6):
        R, m = G.shape
        rp, ci, cv = np.empty(R + 1, np.intp), np.empty(R * m, np.intp), np.empty(R * m)
        batch_qp.to_csr(G, rp, ci, cv)
        res = []
        for l1 in (np.abs(G).sum(axis=1), np.full(R, np.inf)):
            s = batch_qp.QPScratch.alloc(m, R)
            s.s0[:] = G @ r - h
            s.l1[:] = l1
            u = np.empty(m)
            st, it, q, nc = batch_qp.dual_qp(rp, ci, cv, *batch_qp.column_index(rp, ci, m), h,
                                             r, u, s, 0, 500)
            res.append((u, st, it, s.act[:q].tolist()))
            full = batch_qp.csr_residual(rp, ci, cv, h, u)  # the skipped rows are slack
            assert max(batch_qp.cand_residual(rp, ci, cv, h, u, s.cand, nc), 0.0) == \
                max(full, 0.0)
        (u1, *a), (u2, *b) = res
        np.testing.assert_array_equal(u1, u2)
        assert a == b


def test_warm_and_cold_batched_shields_agree_over_episodes():
    B, T = 8, 60
    envs = warm_and_cold(B, "swarm10", 25, 4)
    rng = np.random.default_rng(4)
    iters = [0, 0]
    # actions that change little from step to step, as a policy's (with i.i.d. random
    # actions the previous active set is no better a start than the box rows that the
    # nominal velocity violates, which every cold solve now starts from: 687 vs 683)
    A = rng.uniform(-1, 1, envs[0].action_space.shape).astype(np.float32)
    for _ in range(T):
        A = np.clip(A + rng.normal(0, 0.1, A.shape), -1, 1).astype(np.float32)
        outs = [v.step(A) for v in envs]
        np.testing.assert_allclose(envs[0].unwrapped.points, envs[1].unwrapped.points,
                                   atol=1e-9, rtol=0)
        np.testing.assert_allclose(outs[0][1], outs[1][1], atol=1e-9)
        assert (outs[0][4]["shield"]["path"] == outs[1][4]["shield"]["path"]).all()
        for k, v in enumerate(envs):
            iters[k] += int(v._sb.iters.sum())
    assert iters[0] < iters[1]  # the warm start saved iterations


@pytest.mark.parametrize("walk", [False, True])
def test_warm_start_is_tried_when_the_last_active_set_held(walk):
    """The next solve of an env is warm-started only when its last active set held (every
    row of the previous one still active): with i.i.d. actions that is rare, with a
    policy's correlated actions common; either way the batch is the cold one."""
    B, T = 8, 40
    envs = warm_and_cold(B, "swarm10", 25, 5)
    rng = np.random.default_rng(5)
    A = rng.uniform(-1, 1, envs[0].action_space.shape).astype(np.float32)
    tried = solves = 0
    for _ in range(T):
        A = (np.clip(A + rng.normal(0, 0.1, A.shape), -1, 1) if walk
             else rng.uniform(-1, 1, A.shape)).astype(np.float32)
        solving = envs[0]._sb.nact > 0
        tried += int((envs[0]._sb.warm_try & solving).sum())
        solves += int(solving.sum())
        for v in envs:
            v.step(A)
        np.testing.assert_allclose(envs[0].unwrapped.points, envs[1].unwrapped.points,
                                   atol=1e-9, rtol=0)
    assert solves > 50
    share = tried / solves
    assert (share > 0.5) if walk else (share < 0.5), share


@pytest.mark.parametrize("scenario", ["surveillance", "swarm10"])
def test_threads_give_the_same_batch(monkeypatch, scenario):
    B = threads.MIN_BATCH + 5  # (uneven pieces)
    runs = []
    monkeypatch.setattr(threads, "_max_threads", lambda: 8)  # (3 pieces on numba's threads)
    for n in ("1", "2", "3"):
        monkeypatch.setenv("CBF_ENVS_THREADS", n)
        monkeypatch.setattr(threads.os, "cpu_count", lambda: 8)
        vec = VectorShieldWrapper(LassoVectorEnv(B, scenario, max_episode_steps=20))
        assert vec._chunks == int(n) and vec.env.unwrapped._chunks == int(n)
        assert threads.pieces(vec._chunks) == (int(n) if J.ENABLED else 1)
        vec.reset(seed=1)
        rng = np.random.default_rng(1)
        seq = []
        for _ in range(25):
            obs, rew, term, trunc, info = vec.step(
                rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32))
            seq.append((obs, rew, term | trunc, info["shield"]["correction_norm"]))
        runs.append(seq)
    for run in runs[1:]:
        for a, b in zip(runs[0], run, strict=True):
            for x, y in zip(a, b, strict=True):
                np.testing.assert_array_equal(x, y)


def test_threads_env_var_is_checked(monkeypatch):
    monkeypatch.setenv("CBF_ENVS_THREADS", "two")
    with pytest.raises(ValueError, match="CBF_ENVS_THREADS"):
        threads.default_chunks(1024)
    monkeypatch.setenv("CBF_ENVS_THREADS", "2")
    assert threads.default_chunks(1024) == min(2, __import__("os").cpu_count() or 1)
    assert threads.default_chunks(threads.MIN_BATCH - 1) == 1


def test_threads_default_follows_the_free_cores(monkeypatch):
    assert threads.auto_threads(1.0, 2) == 2  # only this process running: both cores
    assert threads.auto_threads(0.2, 2) == 2
    assert threads.auto_threads(3.5, 2) == 1  # a loaded machine: serial
    assert threads.auto_threads(0.0, 64) == 8  # (capped)
    monkeypatch.delenv("CBF_ENVS_THREADS", raising=False)
    two = min(2, threads.os.cpu_count() or 1)
    monkeypatch.setattr(threads, "other_load", lambda: 9.0)  # (busy cores, now)
    assert threads.default_chunks(1024) == 1
    monkeypatch.setattr(threads, "other_load", lambda: 0.0)
    assert threads.default_chunks(1024) == two
    assert threads.default_chunks(threads.MIN_BATCH - 1) == 1
    monkeypatch.setattr(threads, "other_load", lambda: None)  # (no /proc/stat)
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (9.0, 9.0, 9.0))
    assert threads.default_chunks(1024) == 1
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    assert threads.default_chunks(1024) == two


@pytest.mark.skipif(not __import__("os").path.exists("/proc/stat"), reason="Linux /proc")
def test_other_load_sees_a_busy_process_now(monkeypatch):
    import subprocess
    import sys
    import time

    busy = subprocess.Popen([sys.executable, "-c",
                             "import time\nt = time.time()\nwhile time.time() - t < 3: pass"])
    try:
        time.sleep(0.5)
        monkeypatch.setattr(threads, "_OTHER", [])
        assert threads.other_load(window=0.5) >= 0.5  # (the busy loop: about one core)
    finally:
        busy.kill()
        busy.wait()


def test_threads_leave_out_this_process_own_load():
    assert threads.auto_threads(2.0, 2, own=2.0) == 2  # only this process's two threads
    assert threads.auto_threads(2.0, 2, own=1.0) == 1  # another process on a core
    assert threads.auto_threads(0.3, 2, own=1.0) == 2
    assert 0.0 <= threads.own_load() <= (threads.os.cpu_count() or 1) + 0.5


def _child_steps(q):  # (in a forked child: the same batch, asked for two threads)
    import os

    os.environ["CBF_ENVS_THREADS"] = "2"
    q.put((threads.pieces(2), _run_batch()))


def _run_batch():
    vec = VectorShieldWrapper(LassoVectorEnv(threads.MIN_BATCH + 3, "surveillance",
                                             max_episode_steps=15))
    vec.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(20):
        obs, *_ = vec.step(rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32))
    return obs


@pytest.mark.skipif(not J.ENABLED, reason="numba's threads only with compiled kernels")
def test_a_forked_child_steps_serially_after_the_parent_used_threads(monkeypatch):
    """GNU OpenMP is not fork-safe: numba ends a forked child that starts a parallel region
    once the parent has. The child of a parent that ran two pieces runs one, with the
    parent's results (without the guard in ``threads.pieces`` the child dies)."""
    import multiprocessing as mp

    monkeypatch.setenv("CBF_ENVS_THREADS", "2")
    want = _run_batch()  # (the parent's numba threads run)
    assert threads.pieces(2) == min(2, threads._max_threads())
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child_steps, args=(q,))
    p.start()
    p.join(120)
    assert p.exitcode == 0, f"the forked child ended with {p.exitcode}"
    n, got = q.get(timeout=5)
    import numba

    assert n == (1 if numba.threading_layer() == "omp" else min(2, threads._max_threads()))
    np.testing.assert_array_equal(got, want)


def test_bench_reports_every_target():
    from agents.bench_vector import TARGETS, targets

    out = {key: bound * (2.0 if k % 2 else 0.5) for k, (_, key, bound) in enumerate(TARGETS)}
    out["ppo.surveillance.n16.dummy_seconds"] = 20.0
    out["ppo.surveillance.n16.batched_seconds"] = 15.0
    res = targets(out)
    for k, (name, key, bound) in enumerate(TARGETS):
        assert res[f"targets.{name}.measured"] == out[key]
        assert res[f"targets.{name}.target"] == bound
        assert res[f"targets.{name}.met"] is bool(k % 2)
    assert res["targets.ppo_surveillance.n16.met"] is True
    names = {n for n, _, _ in TARGETS}
    assert {"surveillance_B1024_raw", "surveillance_B1024_shielded", "swarm20_B64_shielded",
            "surveillance_B64_shielded_vs_sync", "swarm20_B1024_shielded_vs_sync"} <= names


def test_train_defaults_to_the_batched_env_where_it_can(tmp_path):
    """``cbf-envs train`` without --vec: the batched env (faster at 16 envs in
    ``python -m agents.bench_vector --ppo``); options it does not take fall back to
    DummyVecEnv with the reason logged."""
    import json

    from agents.batched import auto_vec
    from agents.train import train

    out = train("corridor", timesteps=64, n_envs=2, out=tmp_path / "r", progress=False,
                checkpoint_freq=10**9, max_episode_steps=40,
                algo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1})
    assert json.loads((out / "config.json").read_text())["vec"] == "batched"
    said = []
    assert auto_vec("joint", "env", None, False, log=said.append) == "batched" and not said
    assert auto_vec("joint", "env", "greedy", False, log=said.append) == "dummy"
    assert auto_vec("shared", "progress", None, True, log=said.append) == "dummy"
    assert "residual" in said[0] and "mode='shared'" in said[1] and "include_reach" in said[1]


@pytest.mark.parametrize("scenario", ["surveillance", "swarm20", "corridor",
                                      "surveillance_rect"])
def test_pre_filter_cost_skips_only_rows_that_cannot_cross(scenario):
    """The batched shield's crossing check (``shields.crosskernels.crossed_skipping``: rows
    its bound proves positive at P + u dt are not evaluated) answers as every row
    evaluated there (the point rows of surveillance_rect's rectangles included) and as
    ``shields.jit.table_crossed`` (the single shield's), over states and velocities from
    small to far past the limits; residuals that lie about the rows fool it (so it does
    skip rows)."""
    from shields import crosskernels, jit, rowkernels
    from shields.batch_qp import csr_prefilter

    vec = VectorShieldWrapper(LassoVectorEnv(8, scenario))
    vec.reset(seed=3)
    rng = np.random.default_rng(3)
    tb, bt = vec._tables, vec._sb
    n_true = n = n_fooled = 0
    for _ in range(10):
        vec.step(rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32))
        x, P, stage, skip = vec.unwrapped.shield_batch_state()
        sb.run_shield(tb, bt, x, P, stage, np.zeros((8, bt.u.shape[1])), skip)  # (a fill at P)
        for b in range(8):
            i = int(stage[b])
            if skip[b] or bt.last[b] != i:
                continue
            ns, nq, R = int(tb.ns[i]), int(tb.nq[i]), int(tb.rows[i])
            C, bz = tb.C[i, : tb.nC[i], : ns + 1].copy(), tb.bz[i, : nq * ns].copy()
            sidx, kc = tb.sidx[i, : nq * ns].copy(), tb.kc[i, :nq].copy()
            npf = int(tb.npf[i])
            ri, pf = tb.ri[i, : nq + 3 * npf if npf else 0].copy(), tb.pf[i, :npf].copy()
            ks = nq + npf
            m = bt.u.shape[1]
            Pz, hq, g = np.empty(m + 2), np.empty(max(ks, 1)), np.empty(nq * ns + 2 * len(pf))
            h0, h1 = np.empty(ks), np.empty(ks)
            rowkernels.table_fill(C, bz, sidx, kc, ns, ri, pf, np.r_[P[b].ravel(), 0.0, 1.0],
                                  np.zeros(0, np.intp), g, 1.0, False, kc, h0)
            hx, k0, cq = bt.hx[b, :R], int(tb.k0[i]), tb.cq[i, :nq]
            for scale in (0.01, 0.3, 1.0, 5.0, 50.0):
                u = rng.normal(size=(m // 2, 2)) * scale
                s0 = np.empty(R)
                csr_prefilter(tb.rp[i], tb.ci[i], bt.cv[b], hx, int(tb.K[i]), u.ravel(),
                              1e-12, np.empty(m), s0)
                # every row evaluated at P + u dt, and the walls
                Q = P[b] + u * tb.dt
                rowkernels.table_fill(C, bz, sidx, kc, ns, ri, pf, np.r_[Q.ravel(), 0.0, 1.0],
                                      np.zeros(0, np.intp), np.empty_like(g), 1.0, False, kc,
                                      h1)
                lo, hi = tb.arena[[0, 2]], tb.arena[[1, 3]]
                wall = tb.arena.size == 4 and bool(
                    (((P[b] >= lo) & (Q < lo)) | ((P[b] <= hi) & (Q > hi))).any())
                rows = bool(((h1 < 0) & (h0 >= 0)).any())
                want = rows or wall
                assert jit.table_crossed(C, bz, sidx, kc, ns, ri, pf, P[b], u, tb.dt, h0,
                                         tb.arena, Pz, np.empty(max(ks, 1)), g) == want
                got = crosskernels.crossed_skipping(C, bz, sidx, kc, ns, ri, pf, P[b], u, tb.dt,
                                                  h0, tb.arena, Pz, hq[:nq], g[: nq * ns],
                                                  s0, hx, k0, cq)
                assert got == want
                # residuals that claim every quadratic row climbs fast (no walls): rows
                # are skipped on the bound's word
                liar = -hx - 1e6
                fooled = crosskernels.crossed_skipping(
                    C, bz, sidx, kc, ns, ri, pf, P[b], u, tb.dt, h0, np.zeros(0), Pz, hq[:nq],
                    g[: nq * ns], liar, hx, k0, cq)
                n += 1
                n_true += want
                n_fooled += rows and not fooled
    assert n > 100 and 0 < n_true < n
    assert n_fooled > 0  # (the bound did skip rows)
    assert (tb.cq >= 0).any()  # the bound applies to the rows of these scenarios


@pytest.mark.parametrize("scenario", ["trap", "random"])
def test_train_default_vec_on_the_map_per_env_ids_falls_back_to_dummy(scenario, tmp_path):
    """A map per env has no compiled batch: ``vec="auto"`` trains on ``DummyVecEnv`` (the
    reason logged) instead of failing, and the looped vector env keeps its time limit.
    """
    import json

    import gymnasium as gym

    from agents.batched import auto_vec, compiled_vector
    from agents.train import train

    assert not compiled_vector(scenario) and compiled_vector("surveillance")
    said = []
    assert auto_vec("joint", "env", None, False, log=said.append, scenario=scenario) == "dummy"
    assert "a map per env" in said[0]
    out = train(scenario, timesteps=64, n_envs=2, out=tmp_path / "r", progress=False,
                checkpoint_freq=10**9, max_episode_steps=40,
                env_kwargs={"check": False},
                algo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1})
    assert json.loads((out / "config.json").read_text())["vec"] == "dummy"
    env_id = "cbf_envs/TrapLasso-v0" if scenario == "trap" else "cbf_envs/RandomLasso-v0"
    vec = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point",
                       max_episode_steps=40, check=False)
    assert vec.unwrapped.max_episode_steps == 40


def test_watch_steps_serially_for_a_while_when_threads_lose(monkeypatch):
    """Every EVERY parallel calls one runs serially; two windows in a row whose parallel
    calls took longer on average than that serial one switch the env to serial steps for
    the backoff (10 s, then 20 s in a row); one losing window alone does not."""
    clock = [100.0]
    monkeypatch.setattr(threads.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(threads, "pieces", lambda c: c)  # (whatever numba allows here)
    w = threads.Watch()
    for _ in range(4):
        w.record(1.0, w.pieces(2))  # (loading the kernels: not judged)

    def window(sec, odd=0):  # EVERY parallel calls (odd of them 100x slower), the probe
        for k in range(w.EVERY):
            n = w.pieces(2)
            assert n == 2
            w.record(sec * (100 if k < odd else 1), n)
        assert w.pieces(2) == 1  # the probe's turn
        w.record(3e-4, 1)

    window(1e-4, odd=1)  # an odd interruption: the threads still win
    assert w.pieces(2) == 2
    window(5e-3)  # one losing window: not yet
    assert w.pieces(2) == 2
    window(1e-4)
    window(5e-3)  # (a win in between: still not)
    assert w.pieces(2) == 2
    assert w.trips == 0 and w.serial == 4  # (the four probes)
    window(5e-3)  # two in a row: serial for 10 s
    assert w.trips == 1
    clock[0] += 9.9
    assert w.pieces(2) == 1 and w.serial == 6  # (a probe, a call of the spell)
    w.record(3e-4, 1)  # (serial calls outside a probe are not judged)
    clock[0] += 0.2
    window(5e-3)
    window(5e-3)
    clock[0] += 19.9
    assert w.pieces(2) == 1  # the second trip in a row: 20 s
    clock[0] += 0.2
    window(1e-4)
    assert w.backoff == 10.0 and w.pieces(2) == 2
    assert w.pieces(1) == 1


def test_python_threads_step_their_own_batches_at_once():
    """Batched envs stepped from several Python threads at once, each on numba's threads,
    give what each gives alone (numba's omp layer is thread-safe; workqueue is off)."""
    import threading

    def run(out, k, chunks):
        vec = VectorShieldWrapper(LassoVectorEnv(threads.MIN_BATCH * 2, "swarm10",
                                                 max_episode_steps=20))
        vec._chunks = vec.env.unwrapped._chunks = chunks
        vec.reset(seed=k)
        rng = np.random.default_rng(k)
        for _ in range(40):
            obs, *_ = vec.step(rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32))
        out[k] = obs

    want, got = {}, {}
    for k in range(3):
        run(want, k, 1)
    ts = [threading.Thread(target=run, args=(got, k, 2)) for k in range(3)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for k in range(3):
        np.testing.assert_array_equal(got[k], want[k])


def test_bench_ratio_replays_the_sync_steps_from_the_same_reset():
    """The speedup is measured on the same work: the batched side replays, from the
    same reset, the k steps SyncVectorEnv ran, with the same actions in the same order
    (each repeat starts with a reset)."""
    from agents.bench_vector import _window_median

    calls = []
    acts = np.arange(5.0)
    t, reps = _window_median(lambda a: calls.append(float(a)), lambda: calls.append("reset"),
                             acts, 7, 0.0, min_repeats=3)
    assert reps == 3 and t >= 0.0
    one = ["reset", 0.0, 1.0, 2.0, 3.0, 4.0, 0.0, 1.0]
    assert calls == one * 3


def test_bench_ratio_interleaves_rounds_of_the_same_steps(monkeypatch):
    """Each round runs SyncVectorEnv, then the batched side over the same k steps from
    the same reset (k fixed by the first round); the ratio is per round, so a slow phase
    of the machine falls on both sides of a round alike."""
    import agents.bench_vector as bv

    log = []
    real = bv._median_step

    def spy(step, actions, budget_s, min_steps):
        log.append("sync")
        return real(step, actions, budget_s, min_steps)

    monkeypatch.setattr(bv, "_median_step", spy)

    class Fake:  # the batched shield: records what it is asked to run
        def reset(self, seed=None):
            log.append(("reset", seed))

        def step(self, a):
            log.append(round(float(a[0, 0]), 6))

    acts = np.arange(6.0).reshape(6, 1, 1) * np.ones((6, 2, 6)) / 10  # (step, env, action)
    r = bv._same_steps("cbf_envs/Surveillance-v0", 2, Fake(), acts.astype(np.float32),
                       0.0, 4, 3)
    assert r["k"] == 4 and len(r["ratios"]) == 3 and r["repeats"] >= 9
    rounds, cur = [], None
    for e in log:
        if e == "sync":
            cur = []
            rounds.append(cur)
        else:
            cur.append(e)
    one = [("reset", 0), 0.0, 0.1, 0.2, 0.3]
    assert len(rounds) == 3
    for got in rounds:  # (at least 3 repeats of the same 4 steps after each sync round)
        assert len(got) >= 15 and got == one * (len(got) // 5)
    assert r["sync"] > 0 and r["batched"] > 0
    assert min(r["ratios"]) <= np.median(r["ratios"]) <= max(r["ratios"])


def test_bench_default_figure_is_the_median_of_three_spread_windows(monkeypatch):
    """The default-thread figures are measured in three windows between the 1- and
    2-thread ones; the figure is the median window, ``_low`` the slowest: one slow
    window (a slow phase of the machine) shows in ``_low`` only."""
    import types

    import agents.bench_vector as bv

    order = []
    ms = {"raw": iter([4.0, 2.0, 1.0, 1.0, 1.0]), "sh": iter([1.0, 3.0, 1.0, 1.0, 1.0])}

    def fake(step, acts, budget, k):  # ms per step, by env, in the order of the calls
        name = step.__self__.name
        order.append((name, step.__self__._chunks))
        return next(ms[name]) * 1e-3, 10

    class E:
        def __init__(self, name):
            self.name, self._chunks = name, 2
            self._watch = types.SimpleNamespace(serial=0, trips=0)
            self.env = types.SimpleNamespace(unwrapped=self)

        def step(self, a):
            pass

    monkeypatch.setattr(bv, "_median_step", fake)
    out = {}
    raw, sh = E("raw"), E("sh")
    bv._thread_figures(out, "p", raw, sh, None, 64, 1.0)
    assert [c for n, c in order if n == "raw"] == [2, 1, 2, 2, 2]  # default, 1, d, 2, d
    assert out["p.raw_env_steps_per_s"] == 64 / 1e-3  # windows 4, 1, 1 ms: the median
    assert out["p.raw_env_steps_per_s_low"] == 64 / 4e-3
    assert out["p.raw_1thread_env_steps_per_s"] == 64 / 2e-3
    assert out["p.shielded_1thread_env_steps_per_s"] == 64 / 3e-3
    assert out["p.shielded_env_steps_per_s"] == out["p.shielded_env_steps_per_s_low"]
    assert raw._chunks == sh._chunks == 2  # (restored)
