"""One pre-filter / residual kernel for the single and the batched shield (issue 13
point 1, shield side), checked against the readable definitions.

``shields.jit.prefilter`` / ``residual`` are the compressed-row kernels of
``shields.qpkernels``; the single shield's :class:`Problem` reads its dense matrix
through :func:`shields.jit.dense_pattern` (a view), the batched shield through its
sparsity pattern. The definitions: ``residual = max_i (G u - h)_i``; ``prefilter``
returns ``u_ref`` if it meets every row, else the minimum-norm correction when one
row binds (``u - (g.u - h) g / |g|^2``) or the box clip when only bound rows are
violated, if that point meets every row; else it leaves the QP to the solver.
"""

from __future__ import annotations

import importlib
import inspect
import re

import gymnasium as gym
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import cbf_envs  # noqa: E402
import shields.jit as J  # noqa: E402
from shields import ShieldWrapper, batch_csr, batch_kernel, batch_qp, problem, qpkernels  # noqa: E402
from shields.batch_qp import solve_dense  # noqa: E402
from shields.qpkernels import to_csr  # noqa: E402

TOL = 1e-12


def test_single_and_batched_shield_share_the_kernels():
    assert J.prefilter is batch_csr.csr_prefilter is batch_qp.csr_prefilter
    # what shield_range calls: the same body (qpkernels._prefilter) with the rows' norms
    assert batch_kernel.prefilter_norms is qpkernels.prefilter_norms
    assert qpkernels.prefilter_norms.__module__ == J.prefilter.__module__
    assert J.residual is batch_csr.csr_residual is batch_qp.csr_residual
    assert batch_kernel.cand_residual is batch_csr.cand_residual
    assert J.prefilter.__module__ == J.residual.__module__ == "shields.qpkernels"


def test_problem_solve_calls_the_compressed_kernel_on_a_view_of_its_matrix(monkeypatch):
    seen = []
    real = J.prefilter

    def spy(rp, ci, cv, h, *rest):
        seen.append((rp, ci, cv, h))
        return real(rp, ci, cv, h, *rest)

    class _Jit:
        def __getattr__(self, name):
            return spy if name == "prefilter" else getattr(J, name)

    monkeypatch.setattr(problem, "jit", _Jit())
    probs = []
    solve = problem.Problem.solve

    def solve_spy(self, *a, **k):
        probs.append(self)
        return solve(self, *a, **k)

    monkeypatch.setattr(problem.Problem, "solve", solve_spy)
    env = ShieldWrapper(gym.make(cbf_envs.env_id("surveillance")))
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(5):
        env.step(env.action_space.sample())
    assert len(seen) == len(probs) > 0
    for (rp, ci, cv, h), prob in zip(seen, probs, strict=True):
        assert h is prob.hx
        assert np.shares_memory(cv, prob.Gx) and cv.size == prob.Gx.size  # a view, no copy
        R, m = prob.Gx.shape
        assert rp[-1] == R * m and ci.size == 0  # (empty ci: every entry, dense rows)


# -- the kernels against the definitions --------------------------------------------------
def _rows(draw_seed: int, R: int, m: int, density: float, K: int):
    """``K`` general rows (sparse) on top of the ``+-I`` bound rows, ``h`` and ``u_ref``."""
    rng = np.random.default_rng(draw_seed)
    Gk = rng.normal(size=(K, m)) * (rng.random((K, m)) < density)
    lb, ub = -rng.uniform(0.1, 1, m), rng.uniform(0.1, 1, m)
    G = np.vstack([Gk, np.eye(m), -np.eye(m)])
    h = np.concatenate([rng.normal(size=K) + 0.5, ub, -lb])
    u = rng.normal(size=m) * rng.choice([0.2, 1.0, 3.0])
    return np.ascontiguousarray(G), h, u, lb, ub


def _both_forms(G):
    R, m = G.shape
    rp, ci = J.dense_pattern(R, m)
    srp, sci, scv = np.empty(R + 1, np.intp), np.empty(R * m, np.intp), np.empty(R * m)
    to_csr(G, srp, sci, scv)
    return (rp, ci, G.reshape(-1)), (srp, sci, scv)


shapes = st.tuples(st.integers(0, 2**31), st.integers(1, 6), st.sampled_from([0.3, 0.6, 1.0]),
                   st.integers(0, 8))


@settings(max_examples=150, deadline=None)
@given(shapes)
def test_residual_is_the_max_of_g_u_minus_h(shape):
    seed, m, dens, K = shape
    G, h, u, _, _ = _rows(seed, 0, m, dens, K)
    ref = float(np.max(G @ u - h))
    dense, sparse = _both_forms(G)
    a, b = J.residual(*dense, h, u), J.residual(*sparse, h, u)
    assert a == b  # the zeros of a dense row are exact
    assert a == pytest.approx(ref, rel=1e-12, abs=1e-12)
    rows = np.arange(len(h), dtype=np.intp)[::2].copy()
    assert J.residual is batch_csr.csr_residual
    assert batch_csr.cand_residual(*sparse, h, u, rows, len(rows)) == pytest.approx(
        float(np.max((G @ u - h)[rows])), rel=1e-12, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(shapes)
def test_prefilter_is_the_closed_form_minimiser(shape):
    seed, m, dens, K = shape
    G, h, u, lb, ub = _rows(seed, 0, m, dens, K)
    s = G @ u - h
    outs = []
    for rows in _both_forms(G):
        out, s0, l1 = np.empty(m), np.empty(len(h)), np.empty(len(h))
        path, res = J.prefilter(*rows, h, K, u, TOL, out, s0)
        assert (path, res) == qpkernels.prefilter_norms(*rows, h, K, u, TOL, out, s0, l1)
        np.testing.assert_allclose(s0, s, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(l1, np.abs(G).sum(axis=1), rtol=1e-12, atol=0)  # row_l1's
        outs.append((path, res, out.copy()))
    (path, res, out), (path2, res2, out2) = outs
    assert (path, res) == (path2, res2)  # bit for bit
    assert path == 2 or np.array_equal(out, out2)  # (path 2: out is scratch)
    viol = np.flatnonzero(s > 0)
    if len(viol) == 0:
        assert path == 0 and np.array_equal(out, u)
        return
    if len(viol) == 1:
        g = G[viol[0]]
        if not g @ g > 1e-300:  # a zero row violated: no projection
            assert path == 2
            return
        cand = u - s[viol[0]] / (g @ g) * g
    elif viol.min() >= K:  # only bound rows: the box clip
        cand = np.clip(u, lb, ub)
    else:
        assert path == 2
        return
    if np.max(G @ cand - h) <= TOL * (1 + 10 * np.abs(h).max()):
        # (a point within rounding of the tolerance may land either side)
        if path != 1:
            assert np.max(G @ cand - h) > TOL * 0.5
            return
        np.testing.assert_allclose(out, cand, rtol=1e-12, atol=1e-12)
        assert res == pytest.approx(max(float(np.max(G @ out - h)), 0.0), abs=1e-12)
        ref, st_ = solve_dense(G, h, u)  # the QP's minimiser (checked against DAQP)
        assert st_ == 0
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-8)
    else:
        assert path == 2


def test_prefilter_nan_row_counts_as_violated():
    G = np.vstack([np.array([[1.0, 0.0]]), np.eye(2), -np.eye(2)])
    h = np.array([np.nan, 1, 1, 1, 1])
    out, s0 = np.empty(2), np.empty(5)
    path, _ = J.prefilter(*J.dense_pattern(5, 2), G.reshape(-1), h, 1, np.zeros(2), TOL,
                          out, s0)
    assert path == 2
    assert np.isnan(J.residual(*J.dense_pattern(5, 2), G.reshape(-1), h, np.zeros(2)))


# -- threads by work (shields.threads.default_chunks(rows=...)) --------------------------
compiled = pytest.mark.skipif(not J.ENABLED, reason="threads only with compiled kernels")


@compiled
def test_thread_threshold_counts_rows_not_envs(monkeypatch):
    from shields import threads

    monkeypatch.setenv("CBF_ENVS_THREADS", "2")
    two = min(2, threads.os.cpu_count() or 1)
    assert threads.default_chunks(threads.MIN_BATCH) == two  # without rows: env count
    assert threads.default_chunks(threads.MIN_BATCH - 1) == 1
    assert threads.default_chunks(2, rows=370) == two  # 2 swarm20 envs: enough work
    assert threads.default_chunks(8, rows=73) == two  # 8 surveillance envs too
    assert threads.default_chunks(4, rows=73) == 1  # 4 are not
    assert threads.default_chunks(1, rows=10**6) == 1


@compiled
def test_batched_swarm20_at_b64_may_split(monkeypatch):
    from cbf_envs.vector import LassoVectorEnv
    from shields import VectorShieldWrapper, threads

    monkeypatch.setenv("CBF_ENVS_THREADS", "2")
    vec = VectorShieldWrapper(LassoVectorEnv(64, "swarm20", max_episode_steps=5))
    assert vec._chunks == min(2, threads.os.cpu_count() or 1)
    one = VectorShieldWrapper(LassoVectorEnv(4, "surveillance", max_episode_steps=5))
    assert one._chunks == 1


def _bundle_args(src: str, cls: str) -> list[str]:
    """The argument names of the call ``cls(...)`` in the source ``src``."""
    body = re.search(rf"\b{cls}\(([^)]*)\)", src).group(1)
    return [a.strip() for a in body.split(",") if a.strip()]


@pytest.mark.parametrize("flat, bundles", [
    ("cbf_envs.vector_kernels.step_range_flat",
     [("wr", "WorldRows"), ("dp", "DynParams"), ("tt", "TaskTables"), ("rp", "RewardParams"),
      ("ot", "ObsTables"), ("st", "BatchState")]),
    ("shields.batch_kernel.shield_range_flat", [("tb", "ShieldTables"), ("sb", "ShieldBatch")]),
])
def test_the_flat_launchers_take_each_bundle_field_by_name_in_order(flat, bundles):
    """The compiled launchers take the bundles' fields flat (numba types an array
    argument fast and a tuple of arrays slowly) and rebuild the bundles inside: their
    parameters and the rebuilds must follow the bundles' fields, name by name, so a field
    added, removed or reordered in a bundle fails here instead of shifting arguments.
    """
    mod, name = flat.rsplit(".", 1)
    mod = importlib.import_module(mod)
    f = getattr(getattr(mod, name), "py_func", getattr(mod, name))
    params = list(inspect.signature(f).parameters)
    src = inspect.getsource(f)
    expect = []
    for prefix, cls in bundles:
        fields = [f"{prefix}_{x}" for x in getattr(mod, cls)._fields]
        assert _bundle_args(src, cls) == fields, cls
        expect += fields
    assert params[: len(expect)] == expect
