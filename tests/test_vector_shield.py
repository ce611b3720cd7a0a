"""The batched shield (shields.batch): its QP solver against DAQP, ShieldWrapper's
results per env, the single shield's ladder for an env whose compiled solve fails."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import cbf_envs
from cbf_envs.env import LassoEnv
from cbf_envs.scenario import load_scenario, scenario_from_dict
from cbf_envs.vector import LassoVectorEnv
from shields import ShieldWrapper, VectorShieldWrapper
from shields import batch as sb

daqp = pytest.importorskip("daqp")
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _daqp(G, h, r):
    from ctypes import c_int

    m = G.shape[1]
    H = 2.0 * np.eye(m)
    f = -2.0 * r
    sense = np.zeros(len(h), dtype=c_int)
    x, fval, flag, info = daqp.solve(H, f, np.ascontiguousarray(G), h, -1e30 * np.ones(len(h)),
                                     sense)
    return x, flag


def test_dual_qp_matches_daqp_on_random_problems():
    rng = np.random.default_rng(0)
    n_ok = 0
    for _ in range(300):
        m = int(rng.integers(2, 12))
        R = int(rng.integers(1, 3 * m))
        G = rng.normal(size=(R, m))
        x0 = rng.normal(size=m)  # a feasible point: the QP is feasible
        h = G @ x0 + rng.uniform(0, 1, R)
        r = rng.normal(size=m) * 3
        u, st = sb.solve_dense(G, h, r)
        want, flag = _daqp(G, h, r)
        assert st == 0 and flag == 1
        np.testing.assert_allclose(u, want, atol=1e-8)
        n_ok += 1
    assert n_ok == 300


def test_dual_qp_reports_infeasible():
    G = np.array([[1.0, 0.0], [-1.0, 0.0]])
    h = np.array([-1.0, -1.0])  # x <= -1 and x >= 1
    _, st = sb.solve_dense(G, h, np.zeros(2))
    assert st == 1


@pytest.mark.parametrize("scenario", ["surveillance", "swarm20"])
def test_dual_qp_matches_daqp_on_bench_instances(scenario):
    """The QPs of the shield at random-action states (where the rows bind)."""
    B = 16
    vec = VectorShieldWrapper(LassoVectorEnv(B, scenario))
    vec.reset(seed=0)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(15):
        vec.step(rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32))
        x, P, stage, _ = vec.unwrapped.shield_batch_state()
        tb, bt = vec._tables, vec._sb
        for b in np.flatnonzero(bt.path == 2):
            i = stage[b]
            G, h = sb.dense_rows(tb, bt, b, i)
            want, flag = _daqp(G, h, bt.u_nom[b])
            assert flag == 1
            u, st = sb.solve_dense(G, h, bt.u_nom[b])
            assert st == 0
            np.testing.assert_allclose(u, want, atol=1e-8)
            checked += 1
    assert checked > 20


def _binding(vec) -> int:
    """Point rows (a shape's own kernel) active at the shielded velocity, over the envs
    the compiled solver served this step."""
    x, P, stage, _ = vec.unwrapped.shield_batch_state()
    tb, bt, n = vec._tables, vec._sb, 0
    for b in np.flatnonzero(bt.path == 2):
        i = stage[b]
        ri = tb.ri[i, : tb.nq[i] + 3 * tb.npf[i]]
        for j in range(tb.npf[i]):
            row = tb.k0[i] + ri[tb.nq[i] + 3 * j + 2]
            lo, hi = tb.rp[i][row], tb.rp[i][row + 1]
            r = bt.cv[b, lo:hi] @ bt.u[b, tb.ci[i][lo:hi]] - bt.hx[b, row]
            n += bool(r > -1e-9)
    return n


def _compare(scenario, B=6, T=70, steps=30, scale=1.5, mode="batched", toward=None):
    """The batched env under VectorShieldWrapper (in ``mode``) against B ShieldWrapper
    envs seeded alike (``scenario``: a registered name, or a Scenario object); actions
    uniform in ``[-scale, scale]``, or (``toward``: a point) each robot heading there at
    ``scale`` with noise, so that the point's region binds."""
    if isinstance(scenario, str):
        vec = VectorShieldWrapper(gym.make_vec(cbf_envs.env_id(scenario), num_envs=B,
                                               vectorization_mode="vector_entry_point",
                                               max_episode_steps=steps))
        envs = [ShieldWrapper(gym.make(cbf_envs.env_id(scenario), max_episode_steps=steps))
                for _ in range(B)]
    else:
        vec = VectorShieldWrapper(LassoVectorEnv(B, scenario, max_episode_steps=steps))
        envs = [ShieldWrapper(gym.wrappers.TimeLimit(LassoEnv(scenario=scenario), steps))
                for _ in range(B)]
    assert vec.unwrapped.mode == "batched" and vec.mode == mode
    vec.reset(seed=2)
    for k, e in enumerate(envs):
        e.reset(seed=2 + k)
    rng = np.random.default_rng(3)
    done = np.zeros(B, bool)
    paths: dict = {}
    for t in range(T):
        A = rng.uniform(-scale, scale, vec.action_space.shape).astype(np.float32)
        if toward is not None:
            d = np.asarray(toward) - vec.unwrapped.points
            d = scale * d / np.linalg.norm(d, axis=-1, keepdims=True)
            A = (d + rng.normal(0.0, 0.5, d.shape)).reshape(B, -1).astype(np.float32)
        obs, rew, term, trunc, info = vec.step(A)
        if toward is not None and mode == "batched":
            paths["point_rows_binding"] = paths.get("point_rows_binding", 0) + _binding(vec)
        for k, e in enumerate(envs):
            if done[k]:
                e.reset()
                assert not info["_shield"][k]
                continue
            ok, rk, tk, uk, ik = e.step(A[k])
            np.testing.assert_allclose(vec.unwrapped.points[k], e.unwrapped.sim.points(),
                                       atol=1e-9, rtol=0)
            assert abs(rk - rew[k]) <= 1e-6 and (tk, uk) == (term[k], trunc[k])
            assert info["_shield"][k]
            p = info["shield"]["path"][k]
            paths[p] = paths.get(p, 0) + 1
            paths["pre"] = paths.get("pre", 0) + int(ik["shield"]["pre_filter_cost"])
            for key, a in ik["shield"].items():
                if key in ("solve_seconds", "build_seconds"):
                    continue
                b = info["shield"][key][k]
                if isinstance(a, float):
                    assert abs(a - b) <= 1e-6, (t, k, key, a, b)
                else:
                    assert a == b, (t, k, key, a, b)
        done = term | trunc
    return paths


@pytest.mark.parametrize("scenario", ["surveillance", "corridor", "swarm10"])
def test_batched_shield_matches_shield_wrapper(scenario):
    paths = _compare(scenario)
    assert paths.get("solver", 0) > 0  # the compiled solver ran, not only the first tries


def _rect_single_integrator():
    """surveillance_rect (rectangles as goals and as the obstacle) on the single
    integrator with ideal limits."""
    d = load_scenario("surveillance_rect").to_dict()
    d["dynamics"], d["limits"] = "single_integrator", "ideal"
    d.pop("projection_distance", None)
    for r in d["robots"]:
        r["start"] = r["start"][:2]
    return scenario_from_dict(d)


@pytest.mark.parametrize("which", ["unicycle", "single_integrator"])
def test_shapes_with_their_own_kernel_are_batched_in_env_and_shield(which):
    """surveillance_rect: the rectangles' point rows (a kernel of their own) step in the
    batched env and in the compiled shield (fill, QP, crossed check), with
    ShieldWrapper's results and info, on both dynamics."""
    sc = "surveillance_rect" if which == "unicycle" else _rect_single_integrator()
    paths = _compare(sc, B=4, T=340, steps=400, toward=(0.1, 0.0))
    assert paths.get("solver", 0) > 50 and paths["pre"] > 5
    assert paths["point_rows_binding"] > 50  # (O's rows: (0.1, 0) is its centre)


def test_batched_env_with_rows_off_the_compiled_shield_is_shielded_env_by_env():
    """A cubic class-K function is off the compiled shield's tables: the env steps
    batched and each env's action goes through the single shield (path "single"), with
    ShieldWrapper's results and info."""
    sc = load_scenario("surveillance")
    sc = dataclasses.replace(sc, cbf=dataclasses.replace(sc.cbf, alpha_kind="cubic"))
    paths = _compare(sc, B=3, T=40, mode="per_env")
    assert set(paths) == {"single", "pre"} and paths["single"] > 60


def test_failing_env_goes_through_the_single_ladder(monkeypatch):
    """An env whose compiled solve fails takes the single shield's ladder, that env only:
    here the compiled solver is given no iteration, so every binding QP falls back."""
    orig = sb.compile_shield

    def no_iteration(*a, **k):
        return orig(*a, **k)._replace(max_iter=0)

    monkeypatch.setattr(sb, "compile_shield", no_iteration)
    paths = _compare("surveillance", B=4, T=40)
    assert paths.get("single", 0) > 0 and "solver" not in paths


def test_non_finite_action_brakes_in_that_env_only():
    vec = VectorShieldWrapper(LassoVectorEnv(3, "corridor"))
    vec.reset(seed=0)
    A = np.full(vec.action_space.shape, 0.5)
    A[1, 0] = np.inf
    _, _, _, _, info = vec.step(A)
    s = info["shield"]
    assert s["fallback"].tolist() == [False, True, False]
    assert "non-finite" in s["message"][1] and s["path"][1] == "single"


def test_loop_mode_vector_env_is_shielded_env_by_env():
    vec = VectorShieldWrapper(LassoVectorEnv(2, "corridor", reward="progress"))
    assert vec.mode == "loop"
    vec.reset(seed=0)
    _, _, _, _, info = vec.step(np.ones(vec.action_space.shape, np.float32))
    assert info["_shield"].all() and "rung" in info["shield"]
    # the batched mode's keys, "path" included (every env takes the single shield here)
    bat = VectorShieldWrapper(LassoVectorEnv(2, "corridor"))
    bat.reset(seed=0)
    _, _, _, _, binfo = bat.step(np.ones(bat.action_space.shape, np.float32))
    assert set(info["shield"]) == set(binfo["shield"])
    assert list(info["shield"]["path"]) == ["single", "single"]


def test_a_pickled_batched_rect_env_steps_in_a_fresh_process(tmp_path):
    """The point rows' codes in the compiled tables are addresses of this process's
    kernels: a pickled batched env and shield rebuild their tables where they load (a
    fresh interpreter here), and step as the original does."""
    import pickle
    import subprocess
    import sys

    vec = VectorShieldWrapper(LassoVectorEnv(2, "surveillance_rect"))
    vec.reset(seed=0)
    A = np.tile(np.array([1.0, 0.2, 1.0, -0.2, 0.8, -0.9], np.float32), (2, 1))
    (tmp_path / "env.pkl").write_bytes(pickle.dumps(vec))
    code = (
        "import pickle, sys, numpy as np; import cbf_envs, shields\n"
        f"vec = pickle.loads(open({str(tmp_path / 'env.pkl')!r}, 'rb').read())\n"
        f"A = np.array({A.tolist()!r}, np.float32)\n"
        "for _ in range(40):\n"
        "    obs, *_ = vec.step(A)\n"
        f"np.save({str(tmp_path / 'obs.npy')!r}, obs)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    for _ in range(40):
        obs, *_ = vec.step(A)
    np.testing.assert_array_equal(np.load(tmp_path / "obs.npy"), obs)
