"""The batched shield's dual QP starts from the rows that the reference violates on
pairwise disjoint columns (``shields.batch_qp._disjoint_rows``: the speed box, axis
limits, and general rows no other chosen row touches): a dual-feasible start, so the
same minimiser as DAQP, in fewer iterations.
"""

from __future__ import annotations

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
daqp = pytest.importorskip("daqp")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from qp_reference import daqp_minimiser  # noqa: E402

from shields.batch_qp import solve_dense  # noqa: E402

_daqp = daqp_minimiser


def test_a_box_violation_alone_is_solved_by_the_start():
    m = 6
    G = np.vstack([np.array([[1.0, 1.0, 0, 0, 0, 0]]), np.eye(m), -np.eye(m)])
    h = np.concatenate([[10.0], np.full(m, 0.2), np.full(m, 0.2)])
    r = np.array([0.5, -0.9, 0.1, 0.3, -0.1, 0.0])  # three coordinates past the box
    u, status, it, act = solve_dense(G, h, r, full=True)
    assert status == 0
    np.testing.assert_allclose(u, np.clip(r, -0.2, 0.2), rtol=0, atol=1e-15)
    assert sorted(act.tolist()) == [1 + 0, 1 + 3, 1 + m + 1]  # the violated box rows
    assert it == 1  # (from u = r: one iteration per violated row, 3)


def test_violated_rows_on_disjoint_columns_are_solved_by_the_start():
    """Two pair-like rows on columns {0, 1, 2, 3} and {4, 5, 6, 7}, and a box row on
    column 8, all violated at r: each row's own projection is the minimiser, found by
    the start with no iteration of the method (only the final check). The one-entry
    start alone took one iteration per general row (3 here).
    """
    m = 10
    g1 = np.array([1.0, -2.0, -1.0, 2.0, 0, 0, 0, 0, 0, 0])
    g2 = np.array([0, 0, 0, 0, 0.5, 0.5, -0.5, -0.5, 0, 0])
    G = np.vstack([g1, g2, np.eye(m), -np.eye(m)])
    h = np.concatenate([[-0.1, -0.2], np.full(m, 1.0), np.full(m, 1.0)])
    r = np.zeros(m)
    r[8] = 1.5
    u, status, it, act = solve_dense(G, h, r, full=True)
    want = r.copy()
    want[8] = 1.0
    for g, hh in ((g1, -0.1), (g2, -0.2)):
        want -= (g @ r - hh) / (g @ g) * g
    assert status == 0 and it == 1
    np.testing.assert_allclose(u, want, rtol=0, atol=1e-15)
    assert sorted(act.tolist()) == [0, 1, 2 + 8]
    np.testing.assert_allclose(G @ u - h, np.minimum(G @ u - h, 1e-15))


def test_overlapping_violated_rows_start_from_the_most_violated():
    """Two violated rows share column 1: the start keeps the more violated one, the
    method adds the other; the result is still DAQP's minimiser."""
    G = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0]])
    h = np.array([-1.0, -3.0])  # at r = 0: residuals 1 and 3
    r = np.zeros(3)
    u, status, it, act = solve_dense(G, h, r, full=True)
    want, flag = _daqp(G, h, r)
    assert status == 0 and flag == 1
    np.testing.assert_allclose(u, want, atol=1e-12)
    assert act[0] == 1  # (the start: the more violated row)


def test_a_violated_zero_row_is_left_out_of_the_start_and_found_infeasible():
    """A row whose stored entries are all zero with h < 0 (robots on top of each other,
    say) cannot be met: the start skips it (its projection does not exist) and the
    method reports the problem infeasible, not a wrong point."""
    G = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    h = np.array([-1.0, 0.5, 0.5])
    u, status = solve_dense(G, h, np.array([1.0, 1.0]))
    assert status == 1


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 10), rscale=st.sampled_from(
    [0.1, 1.0, 10.0]))
def test_dual_qp_with_the_axis_start_is_daqps_minimiser(seed, m, rscale):
    """General rows on <= 4 columns, axis rows of any scale (several on one column),
    the box as +-I rows, a reference anywhere: DAQP's minimiser."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(int(rng.integers(0, 3 * m + 1))):
        g = np.zeros(m)
        cols = rng.choice(m, size=min(m, int(rng.integers(1, 5))), replace=False)
        g[cols] = rng.normal(size=len(cols))
        rows.append(g)
    for _ in range(int(rng.integers(0, m + 1))):  # axis limits
        g = np.zeros(m)
        g[rng.integers(m)] = rng.choice([-1, 1]) * rng.uniform(0.1, 10)
        rows.append(g)
    G = np.array(rows).reshape(-1, m)
    x0 = rng.uniform(-0.5, 0.5, m)  # a feasible point
    h = G @ x0 + rng.uniform(0, 1, len(G))
    ub, lb = x0 + rng.uniform(0.01, 1, m), x0 - rng.uniform(0.01, 1, m)
    G = np.vstack([G, np.eye(m), -np.eye(m)])
    h = np.concatenate([h, ub, -lb])
    r = rng.normal(size=m) * rscale
    want, flag = _daqp(G, h, r)
    assert flag == 1
    u, status = solve_dense(G, h, r)
    assert status == 0
    np.testing.assert_allclose(u, want, atol=1e-8 * (1 + np.abs(want).max()))


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_the_disjoint_start_is_the_warm_start_in_closed_form(seed):
    """``batch_qr.disjoint_start`` on violated rows with disjoint columns gives the
    generic ``warm_start``'s multipliers, point and QR (``G_A^T = Q Rm``)."""
    from shields.batch_qp import QPScratch, _disjoint_rows, to_csr
    from shields.batch_qr import disjoint_start, warm_start

    rng = np.random.default_rng(seed)
    m = int(rng.integers(2, 12))
    R = int(rng.integers(1, 10))
    G = np.zeros((R, m))
    for i in range(R):
        cols = rng.choice(m, size=min(m, int(rng.integers(1, 5))), replace=False)
        G[i, cols] = rng.normal(size=len(cols)) * rng.choice([0.01, 1.0, 100.0])
    r = rng.normal(size=m)
    h = G @ r - rng.uniform(-1, 1, R)  # about half violated at r
    rp, ci, cv = np.empty(R + 1, np.intp), np.empty(R * m, np.intp), np.empty(R * m)
    to_csr(G, rp, ci, cv)
    s = QPScratch.alloc(m, R)
    s.s0[:] = G @ r - h
    q0 = _disjoint_rows(rp, ci, cv, h, s.s0, s.act, s.cand, s.z, m)
    rows = s.act[:q0].copy()
    for a in range(len(rows)):  # (the chosen rows: violated, on disjoint columns)
        assert s.s0[rows[a]] > 0
        for b in range(a):
            assert not ((G[rows[a]] != 0) & (G[rows[b]] != 0)).any()
    out = []
    for fn in ("closed", "generic"):
        t = QPScratch.alloc(m, R)
        t.act[:q0] = rows
        u = np.empty(m)
        if fn == "closed":
            q, ns = disjoint_start(rp, ci, cv, r, s.s0, u, t.act, q0, t.lam, t.Qt, t.Rm, t.sc,
                                   t.ins)
        else:
            q, ns = warm_start(rp, ci, cv, h, r, u, t.act, q0, t.lam, t.Qt, t.Rm, t.z, t.w,
                               t.sc, t.ins)
        assert (q, ns) == (q0, int((G[rows] != 0).any(axis=0).sum()))
        cols = np.sort(t.sc[:ns])
        np.testing.assert_array_equal(t.sc[:ns], cols)
        Q = np.zeros((q, m))
        Q[:, cols] = t.Qt[:q][:, cols]
        np.testing.assert_allclose(Q.T @ np.triu(t.Rm[:q, :q]), G[rows].T, atol=1e-12 * (
            1 + np.abs(G).max()))
        out.append((u, t.lam[:q].copy()))
    np.testing.assert_allclose(out[0][0], out[1][0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[0][1], out[1][1], rtol=1e-9, atol=1e-300)
