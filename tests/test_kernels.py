"""The kernels of ``shields.jit`` and ``cbf_envs.kernels`` against the readable statements
of what they compute.

Each kernel is the one implementation of its stage (no numpy twin). The references
here are the definitions production and tests share -- :mod:`shields.cbf` for the rows,
:meth:`Barrier.value` / :meth:`Barrier.evaluate` for the barrier values and gradients,
:meth:`Dynamics.limit_rows` for the input polytope -- or, for the unicycle's exact
step, a plain-numpy statement of it written below (and checked against a numerical
integration of the closed loop). The last tests run a shielded episode with numba's
``NUMBA_DISABLE_JIT=1`` (the kernels as Python: the debugging and coverage mode) and
check it against the compiled run.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from cbf_envs import kernels as EK
from cbf_envs.env import LassoEnv
from shields.barriers import Connectivity, Disc, Ellipse, Halfplane, PairDistance
from shields.cbf import class_k, discrete_margin, zcbf_rows
from shields.dynamics import SingleIntegrator, Unicycle, robotarium_unicycle
from shields.shield import CBFQP, SafetyTerm

DT = 0.033
ARENA = (-1.0, 1.0, -1.0, 1.0)


def make_dyn(kind):
    """``si``, ``uni``, ``uni_dt`` (limits over the whole step), ``rob`` (Robotarium:
    wheels, body collision, arena margin)."""
    return {"si": lambda: SingleIntegrator(max_speed=0.2),
            "uni": lambda: Unicycle(max_speed=0.2, max_angular_speed=2.0),
            "uni_dt": lambda: Unicycle(max_speed=0.2, dt=DT),
            "rob": lambda: robotarium_unicycle(DT)}[kind]()


def random_state(rng, dyn, n, spread=0.9):
    P = rng.uniform(-spread, spread, size=(n, 2))
    if isinstance(dyn, Unicycle):
        return dyn.state_from_point(P, rng.uniform(-np.pi, np.pi, n))
    return P


def wrap(a):
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


# -- the unicycle's exact step ----------------------------------------------------------
def reference_unicycle_step(x, u, dt, l):
    """The exact step, stated in numpy: ``p' = p + u dt``; with ``psi = theta - atan2(u)``,
    ``tan(psi'/2) = tan(psi/2) exp(-|u| dt / l)``; ``psi = +-pi`` (backwards) stays;
    ``u = 0`` keeps the heading; the base is ``l`` behind the new point."""
    th = x[:, 2]
    p = x[:, :2] + l * np.column_stack([np.cos(th), np.sin(th)]) + u * dt
    speed = np.hypot(u[:, 0], u[:, 1])
    phi = np.arctan2(u[:, 1], u[:, 0])
    psi = wrap(th - phi)
    new = 2.0 * np.arctan(np.tan(0.5 * psi) * np.exp(-speed * dt / l))
    back = np.abs(np.abs(psi) - np.pi) < 1e-12
    new[back] = psi[back]
    theta = np.where(speed == 0, th, phi + new)
    theta = wrap(theta)
    base = p - l * np.column_stack([np.cos(theta), np.sin(theta)])
    return np.column_stack([base, theta]), p


def test_reference_step_is_the_closed_loop():
    """The reference is the closed loop ``theta_dot = n(theta) . u / l`` (RK4, 2000 steps)."""
    rng = np.random.default_rng(1)
    l = 0.05
    for _ in range(20):
        x = np.array([[0.1, -0.2, rng.uniform(-np.pi, np.pi)]])
        u = rng.normal(scale=0.15, size=(1, 2))
        th, h = x[0, 2], DT / 2000

        def f(t, u=u):
            return (-math.sin(t) * u[0, 0] + math.cos(t) * u[0, 1]) / l

        for _ in range(2000):
            k1 = f(th)
            k2 = f(th + 0.5 * h * k1)
            k3 = f(th + 0.5 * h * k2)
            k4 = f(th + h * k3)
            th += h * (k1 + 2 * k2 + 2 * k3 + k4) / 6
        x1, _ = reference_unicycle_step(x, u, DT, l)
        assert abs(wrap(x1[0, 2] - th)) < 1e-9


def special_inputs(rng, x, n):
    u = rng.normal(scale=0.15, size=(n, 2))
    u[rng.random(n) < 0.2] = 0.0  # still
    back = rng.random(n) < 0.2  # straight behind the heading: psi = pi
    u[back] = -0.1 * np.column_stack([np.cos(x[back, 2]), np.sin(x[back, 2])])
    return u


@pytest.mark.parametrize("n", [1, 3, 10])
@pytest.mark.parametrize("dt", [0.001, DT, 0.5])
def test_unicycle_step_matches_the_reference(n, dt):
    dyn = Unicycle(max_speed=0.2, projection_distance=0.05)
    rng = np.random.default_rng(10 + n)
    for _ in range(100):
        x = random_state(rng, dyn, n)
        u = special_inputs(rng, x, n)
        x_ref, p_ref = reference_unicycle_step(x, u, dt, dyn.projection_distance)
        x1, P1 = dyn.advance(x, u, dt)
        np.testing.assert_allclose(x1, x_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(P1, p_ref, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(dyn.step(x, u, dt), x1)
        np.testing.assert_allclose(dyn.point(x1), P1, rtol=0, atol=1e-12)
        th = x[:, 2]
        np.testing.assert_allclose(
            dyn.point(x), x[:, :2] + 0.05 * np.column_stack([np.cos(th), np.sin(th)]),
            rtol=0, atol=1e-15)


@pytest.mark.parametrize("dt", [DT, 0.5])
def test_unicycle_step_at_extreme_speeds_matches_the_reference(dt):
    """The half-angle form at its ends: ``exp(-|u| dt / l)`` underflowing to 0 (the
    heading turns onto ``u``), tiny and subnormal inputs, headings near ``+-pi`` and
    inputs almost straight behind the heading (``cos psi`` near -1, ``cot(psi/2)``
    near 0)."""
    dyn = Unicycle(max_speed=0.2, projection_distance=0.05)
    rng = np.random.default_rng(77)
    for scale in (1e-300, 1e-9, 0.15, 40.0, 1e4):
        for _ in range(50):
            x = random_state(rng, dyn, 4)
            x[0, 2] = np.pi - 1e-14  # near the wrap
            u = rng.normal(scale=scale, size=(4, 2))
            if scale <= 0.15:  # almost straight behind (at higher speeds the result
                # depends on pi - psi times exp(|u| dt / l): ill-conditioned in any form)
                th = x[1, 2] + np.pi + 1e-9 * rng.normal()
                u[1] = scale * np.array([math.cos(th), math.sin(th)])
            x_ref, p_ref = reference_unicycle_step(x, u, dt, dyn.projection_distance)
            x1, P1 = dyn.advance(x, u, dt)
            assert np.all(np.isfinite(x1))
            assert np.all((-np.pi <= x1[:, 2]) & (x1[:, 2] < np.pi))
            np.testing.assert_allclose(x1[:, :2], x_ref[:, :2], rtol=0, atol=1e-12)
            np.testing.assert_allclose(wrap(x1[:, 2] - x_ref[:, 2]), 0.0, atol=1e-12)
            np.testing.assert_allclose(P1, p_ref, rtol=1e-15, atol=1e-15)
    x = np.array([[0.0, 0.0, 0.3]])
    x1, _ = dyn.advance(x, np.array([[0.0, 1e4]]), 0.5)  # exp(-1e5): aligned with u
    assert x1[0, 2] == pytest.approx(np.pi / 2, abs=1e-15)
    x = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, np.nan]])
    x1, _ = dyn.advance(x, np.array([[-1e4, 0.0], [0.1, 0.0]]), 0.5)
    assert x1[0, 2] == 0.0  # straight backwards stays, whatever the speed
    assert np.isnan(x1[1]).all()  # a NaN heading is not turned into a finite one


def test_heading_limits_of_an_older_pickle_are_the_same():
    """A unicycle pickled before ``cos delta, sin delta`` joined its heading parameters
    (4 entries) is upgraded when loaded, and gauges, saturates and fills as a new one."""
    import pickle

    dyn = make_dyn("rob")
    assert dyn._head_prm.shape == (6,)
    state = dict(dyn.__dict__)
    state["_head_prm_"] = state["_head_prm"] = dyn._head_prm_[:4].copy()
    old = Unicycle.__new__(Unicycle)
    old.__setstate__(state)
    assert old._head_prm.shape == (6,) and old._head_prm_ is old._head_prm
    np.testing.assert_array_equal(old._head_prm, dyn._head_prm)
    old = pickle.loads(pickle.dumps(old))
    rng = np.random.default_rng(5)
    for _ in range(30):
        x = random_state(rng, dyn, 3)
        for u in limit_inputs(rng, dyn, x):
            np.testing.assert_array_equal(old.gauge(x, u), dyn.gauge(x, u))
            np.testing.assert_allclose(old.gauge(x, u), reference_gauge(dyn, x, u),
                                       rtol=1e-12, atol=1e-14)


def test_unicycle_backwards_equilibrium_is_kept():
    dyn = Unicycle()
    x = np.array([[0.0, 0.0, 0.7]])
    u = -0.1 * np.array([[math.cos(0.7), math.sin(0.7)]])
    for _ in range(50):
        x = dyn.step(x, u, DT)
    assert abs(wrap(x[0, 2] - 0.7)) < 1e-12


def test_single_integrator_step():
    dyn = SingleIntegrator()
    x, u = np.array([[0.1, 0.2]]), np.array([[0.3, -0.1]])
    x1, P1 = dyn.advance(x, u, DT)
    np.testing.assert_array_equal(x1, x + u * DT)
    np.testing.assert_array_equal(P1, x1)


# -- input limits ------------------------------------------------------------------------
def limit_inputs(rng, dyn, x):
    n = x.shape[0]
    out = [rng.normal(scale=s, size=(n, 2)) for s in (0.02, 0.08, 0.15, 0.3, 1.0)]
    if isinstance(dyn, Unicycle):  # along n(theta): only |omega| binds
        th = x[:, 2]
        out.append(0.12 * np.column_stack([-np.sin(th), np.cos(th)]))
    return out


def reference_gauge(dyn, x, u):
    """``max_k A_k u / b_k`` over :meth:`Dynamics.limit_rows`: the polytope's gauge."""
    A, b = dyn.limit_rows(x)
    return (np.einsum("nkj,nj->nk", A, u) / b).max(axis=1)


@pytest.mark.parametrize("kind", ["si", "uni", "uni_dt", "rob"])
@pytest.mark.parametrize("n", [1, 3, 10])
def test_gauge_and_saturate_match_the_limit_rows(kind, n):
    dyn = make_dyn(kind)
    rng = np.random.default_rng(20 + n)
    scaled = kept = 0
    for _ in range(40):
        x = random_state(rng, dyn, n)
        for u in limit_inputs(rng, dyn, x):
            g = reference_gauge(dyn, x, u)
            np.testing.assert_allclose(dyn.gauge(x, u), g, rtol=1e-12, atol=1e-14)
            us = dyn.saturate(x, u)
            if g.max() <= 1.0:
                assert us is u
                kept += 1
            else:
                np.testing.assert_allclose(us, u / np.maximum(g, 1.0)[:, None], rtol=1e-12,
                                           atol=1e-15)
                assert reference_gauge(dyn, x, us).max() <= 1.0 + 1e-12
                scaled += 1
            a = u.reshape(-1) / dyn.max_speed
            uc = dyn.clip_saturate(x, a, dyn.max_speed)
            want = np.clip(a, -1, 1).reshape(n, 2) * dyn.max_speed
            gw = reference_gauge(dyn, x, want)
            np.testing.assert_allclose(uc, want / np.maximum(gw, 1.0)[:, None], rtol=1e-12,
                                       atol=1e-15)
    assert scaled and kept


@pytest.mark.parametrize("kind", ["si", "uni"])
def test_non_finite_inputs(kind):
    """``clip_saturate``: None; ``saturate``: ``u / max(gauge, 1)`` (NaN robot: NaN; an
    infinite entry: NaN there, the robot's other entry 0), the other robots as usual."""
    dyn = make_dyn(kind)
    x = random_state(np.random.default_rng(3), dyn, 3)
    for bad in (np.nan, np.inf, -np.inf):
        a = np.full(6, 0.3)
        a[2] = bad
        assert dyn.clip_saturate(x, a, 0.2) is None
        u = np.full((3, 2), 0.05)
        u[1, 0] = bad
        with np.errstate(invalid="ignore"):
            us = dyn.saturate(x, u)
        np.testing.assert_array_equal(us[[0, 2]], u[[0, 2]])
        if np.isnan(bad):
            assert np.isnan(us[1]).all()
        else:
            assert np.isnan(us[1, 0]) and us[1, 1] == 0.0


# -- Problem.fill against shields.cbf and Barrier.evaluate -------------------------------
def safety_bars(rng, n, generic):
    bars = [Disc(int(rng.integers(n)), rng.uniform(-0.6, 0.6, 2), 0.15).negated(),
            Ellipse(int(rng.integers(n)), rng.uniform(-0.6, 0.6, 2), [0.2, 0.1], 0.4).negated()]
    if n >= 2:
        bars += [PairDistance.all_pairs(n, 0.05), Connectivity(0, n - 1, 0.0, 1.5)]
    if generic:
        bars.append(Halfplane(0, np.array([0.3, 1.0]), 1.5))
    return bars


def reference_body_rows(prob, x, P, alpha, kind):
    """The body-collision rows (``Problem._body_setup``): ``b = p - beta e(theta)``,
    ``d = b_i - b_j``, ``g = e_d - (beta / l) (e_d . n) n``; ``-g_i u_i + g_j u_j <=
    alpha(|d| - D) - margin``."""
    th = x[:, 2]
    E = np.column_stack([np.cos(th), np.sin(th)])
    Nv = np.column_stack([-np.sin(th), np.cos(th)])
    I, J, beta = prob.bI, prob.bJ, prob.b_beta[:, None]
    d = (P[I] - beta * E[I]) - (P[J] - beta * E[J])
    nd = np.hypot(d[:, 0], d[:, 1])
    ed = d / nd[:, None]
    G = np.zeros((len(I), P.size))
    for k, (i, j) in enumerate(zip(I, J, strict=True)):
        gi = ed[k] - prob.b_ratio[k] * (ed[k] @ Nv[i]) * Nv[i]
        gj = ed[k] - prob.b_ratio[k] * (ed[k] @ Nv[j]) * Nv[j]
        G[k, 2 * i: 2 * i + 2] = -gi
        G[k, 2 * j: 2 * j + 2] = gj
    return G, class_k(nd - prob.b_dist, alpha, kind) - prob.b_margin


@pytest.mark.parametrize("kind", ["si", "uni_dt", "rob"])
@pytest.mark.parametrize("n", [1, 3, 6])
@pytest.mark.parametrize("arena", [None, ARENA])
@pytest.mark.parametrize("alpha_kind", ["linear", "cubic"])
@pytest.mark.parametrize("generic", [False, True])
def test_problem_fill_matches_the_definitions(kind, n, arena, alpha_kind, generic):
    """Limit rows = ``limit_rows`` rows 4:, bounds = the axis rows cut by the walls'
    ZCBF bounds (``class_k``), ZCBF rows = :func:`shields.cbf.zcbf_rows` of
    :meth:`Barrier.evaluate`, body rows = :func:`reference_body_rows`."""
    dyn = make_dyn(kind)
    alpha = 5.0
    rng = np.random.default_rng(40 + n + 7 * generic)
    qp = CBFQP(dyn, DT, alpha, alpha_kind, arena=arena)
    bars = safety_bars(rng, n, generic)
    terms = [SafetyTerm(b) for b in bars]
    for t in range(15):
        x = random_state(rng, dyn, n, spread=1.1 if t % 3 == 2 else 0.8)  # some outside
        P = dyn.point(x)
        prob = qp._problem(x, terms, None)
        lb, ub = prob.fill(x, P)
        m = 2 * n
        A, b = dyn.limit_rows(x)
        kl = prob.kl
        Gl = np.zeros((kl, m))
        ke = A.shape[1] - 4
        for i in range(n):
            Gl[i * ke:(i + 1) * ke, 2 * i: 2 * i + 2] = A[i, 4:]
        np.testing.assert_allclose(prob.G[:kl], Gl, rtol=0, atol=1e-15)
        np.testing.assert_allclose(prob.h[:kl], b[:, 4:].reshape(-1), rtol=0, atol=1e-15)
        hi = b[:, (0, 2)].copy()
        lo = -b[:, (1, 3)]
        if arena is not None:
            x0, x1, y0, y1 = dyn.point_arena(arena)
            hi = np.minimum(hi, class_k(np.array([x1, y1]) - P, alpha, alpha_kind))
            lo = np.maximum(lo, -class_k(P - np.array([x0, y0]), alpha, alpha_kind))
            lo = np.minimum(lo, hi)
        np.testing.assert_allclose(ub, hi.reshape(-1), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(lb, lo.reshape(-1), rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(prob.hx[prob.K: prob.K + m], ub)
        np.testing.assert_array_equal(prob.hx[prob.K + m:], -lb)
        order = sorted(bars, key=lambda bb: bb.quadratic_rows(False) is None
                       and bb.kernel_rows() is not None)
        h = np.concatenate([bb.value(P) for bb in order])
        Lg = np.concatenate([bb.evaluate(P)[1].reshape(bb.k, -1) for bb in order])
        curv = np.concatenate([bb.curvature for bb in order])
        rpr = np.concatenate([bb.robots_per_row for bb in order])
        margin = discrete_margin(curv, rpr, dyn.max_speed, DT) + qp.tighten
        G, hq = zcbf_rows(h, Lg, alpha, alpha_kind, margin=margin)
        k0 = kl
        np.testing.assert_allclose(prob.G[k0: k0 + prob.ks], G, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(prob.h[k0: k0 + prob.ks], hq, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(prob.h0, h, rtol=1e-10, atol=1e-12)
        if prob.kb:
            Gb, hb = reference_body_rows(prob, x, P, alpha, alpha_kind)
            kb0 = k0 + prob.ks
            np.testing.assert_allclose(prob.G[kb0: kb0 + prob.kb], Gb, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(prob.h[kb0: kb0 + prob.kb], hb, rtol=1e-12, atol=1e-14)
    assert (prob.kb > 0) == (kind == "rob" and n >= 2)


# -- would_violate against the barrier values --------------------------------------------
def reference_violates(dyn, qp, x, u, bars, arena):
    """Rows with ``h >= 0`` at ``P`` and ``h < 0`` at ``P + sat(u) dt`` (Barrier.value), a
    wall crossed, or a non-finite ``u``."""
    if not np.isfinite(u).all():
        return True
    P0 = dyn.point(x)
    P1 = P0 + dyn.saturate(x, u) * qp.dt
    for b in bars:
        if np.any((b.value(P0) >= 0) & (b.value(P1) < 0)):
            return True
    lo, hi = np.array([arena[0], arena[2]]), np.array([arena[1], arena[3]])
    return bool(((P0 >= lo) & (P1 < lo)).any() or ((P0 <= hi) & (P1 > hi)).any())


@pytest.mark.parametrize("kind", ["si", "uni", "rob"])
@pytest.mark.parametrize("n", [1, 3, 6])
@pytest.mark.parametrize("generic", [False, True])
def test_would_violate_matches_the_barrier_values(kind, n, generic):
    dyn = make_dyn(kind)
    rng = np.random.default_rng(60 + n + 5 * generic)
    qp = CBFQP(dyn, 0.5, 1.0, arena=ARENA)  # (a long step: rows get crossed)
    bars = safety_bars(rng, n, generic)
    terms = [SafetyTerm(b) for b in bars]
    seen = {True: 0, False: 0}
    for t in range(60):
        x = random_state(rng, dyn, n, spread=0.98)
        u = rng.normal(scale=0.6 if t % 2 else 0.1, size=(n, 2))
        want = reference_violates(dyn, qp, x, u, bars, ARENA)
        assert qp.would_violate(x, u, terms) == want
        ctx = qp.project(x, np.zeros((n, 2)), terms).context
        assert qp.would_violate(x, u, terms, context=ctx) == want
        us = dyn.saturate(x, u)
        assert qp.would_violate(x, us, terms, saturated=True, context=ctx) == want
        seen[want] += 1
        bad = u.copy()
        bad[0, 1] = np.nan
        assert qp.would_violate(x, bad, terms) and qp.would_violate(x, bad, terms, context=ctx)
    assert seen[True] and seen[False]


# -- cbf_envs.kernels -------------------------------------------------------------------
def test_to_action_outside_and_the_minima():
    rng = np.random.default_rng(7)
    u = rng.normal(scale=0.3, size=(4, 2))
    out = np.empty(8, dtype=np.float32)
    EK.to_action(u, 1 / 0.2, out)
    np.testing.assert_array_equal(out, np.clip(u.reshape(-1) / 0.2, -1, 1).astype(np.float32))
    arena = np.array(ARENA)
    for P in (np.zeros((3, 2)), np.array([[0.0, 0.0], [1.2, 0.0]]),
              np.array([[0.0, np.nan]]), np.array([[1.0, -1.0]])):
        lo, hi = arena[[0, 2]], arena[[1, 3]]
        assert EK.outside(P, arena) == (not bool(((P >= lo) & (P <= hi)).all()))
    v = rng.normal(size=12)
    idx = np.array([3, 0, 7], dtype=np.intp)
    sign = np.array([1.0, -1.0, 1.0])
    assert EK.signed_min(v, idx, sign, 0) == (v[idx] * sign).min()
    assert EK.signed_min(v, idx[:0], sign[:0], 5) == v[5:].min()
    assert EK.signed_min(v, idx[:0], sign[:0], 12) == np.inf
    tot, low = EK.neg_sum_min(v, idx, sign)
    w = v[idx] * sign
    assert tot == pytest.approx(w[w < 0].sum(), abs=1e-15) and low == w.min()
    assert EK.neg_sum_min(v, idx[:0], sign[:0]) == (0.0, np.inf)
    v[0] = np.nan
    assert np.isnan(EK.signed_min(v, idx, sign, 0)) and np.isnan(EK.neg_sum_min(v, idx, sign)[1])


@pytest.mark.parametrize("name", ["surveillance", "swarm10", "corridor"])
def test_observation_blocks_match_their_definitions(name):
    """The observation's blocks (observation module docstring): robots ``x, y (cos, sin)``,
    regions ``c - p, d`` (d: the task's metric of ``robot.region``), named metrics,
    the stage one-hot, progress; clipped to the bounds."""
    env = LassoEnv(name)
    env.reset(seed=0)
    ob, task = env.obs_builder, env.sim.task
    lay = ob.layout()
    lo, hi = ob.bounds()
    rng = np.random.default_rng(8)
    dyn = env.sim.dynamics
    for t in range(10):
        x = random_state(rng, dyn, ob.n, spread=1.5)
        P = dyn.point(x)
        task.index = t % len(task.objectives)
        o = ob.encode(x, P)
        met = task.world(P)[0]
        rob = [P[i].tolist() + ([math.cos(x[i, 2]), math.sin(x[i, 2])] if ob.unicycle else [])
               for i in range(ob.n)]
        reg = []
        for i, r in enumerate(task.scenario.robots):
            for g in ob.regions:
                c = task.scenario.regions[g].center
                reg += [c[0] - P[i, 0], c[1] - P[i, 1], met[ob.props.index(f"{r}.{g}")]]
        named = [met[ob.props.index(q)] for q in ob.named]
        stage = np.eye(ob.K)[task.index]
        D = task.lasso_bound
        prog = [float(task.prefix_done), 1.0 + task.lasso_potential(P) / D if D > 0 else 1.0,
                task.phi]
        for block, want in (("robots", np.ravel(rob)), ("regions", reg), ("named", named),
                            ("stage", stage), ("progress", prog)):
            s = lay[block]
            np.testing.assert_allclose(o[s], np.clip(np.asarray(want, dtype=np.float32),
                                                     lo[s], hi[s]), rtol=1e-6, atol=1e-6,
                                       err_msg=block)


# -- NUMBA_DISABLE_JIT: the kernels as Python --------------------------------------------
_EPISODE = """
import json, sys
import numpy as np
import shields.jit as J
from cbf_envs.env import LassoEnv
from shields import ShieldWrapper
env = ShieldWrapper(LassoEnv("surveillance"))
obs, _ = env.reset(seed=3)
rng = np.random.default_rng(3)
pos, corr = [], []
for t in range(int(sys.argv[1])):
    a = np.clip(rng.normal(0.3, 0.8, size=6), -1.5, 1.5).astype(np.float32)
    obs, r, term, trunc, info = env.step(a)
    pos.append(env.unwrapped.sim.points().tolist())
    corr.append(info["shield"]["correction_norm"])
print(json.dumps({"compiled": J.ENABLED, "pos": pos, "corr": corr}))
"""


def _environ(**env):
    """This process's environment without ``NUMBA_DISABLE_JIT`` (the suite may run under
    it), plus ``env``."""
    base = {k: v for k, v in os.environ.items() if k != "NUMBA_DISABLE_JIT"}
    return dict(base, **env)


def _episode(steps, **env):
    out = subprocess.run([sys.executable, "-c", _EPISODE, str(steps)],
                         env=_environ(**env), capture_output=True, text=True,
                         timeout=600, cwd=os.path.dirname(os.path.dirname(__file__)))
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_numba_disable_jit_runs_the_same_episode():
    """``NUMBA_DISABLE_JIT=1`` runs every kernel as Python: the same shielded episode
    (positions to 1e-9) as the compiled kernels."""
    fast = _episode(60)
    slow = _episode(60, NUMBA_DISABLE_JIT="1")
    assert fast["compiled"] and not slow["compiled"]
    np.testing.assert_allclose(np.array(slow["pos"]), np.array(fast["pos"]), rtol=0,
                               atol=1e-9)
    np.testing.assert_allclose(slow["corr"], fast["corr"], rtol=0, atol=1e-9)
    assert max(fast["corr"]) > 1e-3  # the shield did intervene


_BATCH = """
import json, sys
import numpy as np
import shields.jit as J
from cbf_envs.vector import LassoVectorEnv
from shields import VectorShieldWrapper
out = {"compiled": J.ENABLED}
for name in sys.argv[2:]:
    sh = VectorShieldWrapper(LassoVectorEnv(2, name))
    sh.reset(seed=0)
    rng = np.random.default_rng(0)
    obs, rew, paths = [], [], set()
    for t in range(int(sys.argv[1])):
        a = np.clip(rng.normal(0.3, 0.8, sh.action_space.shape), -1.5, 1.5)
        o, r, term, trunc, info = sh.step(a.astype(np.float32))
        obs.append(o.tolist())
        rew.append(r.tolist())
        paths |= set(sh._sb.path.tolist())
    out[name] = {"modes": [sh.env.unwrapped.mode, sh.mode], "obs": obs, "rew": rew,
                 "paths": sorted(paths)}
print(json.dumps(out))
"""


def test_numba_disable_jit_runs_the_batched_kernels_as_python():
    """Under ``NUMBA_DISABLE_JIT=1`` the batched env and the batched shield run their
    kernels (the env's step, the shield's fill, dual QP and checks) as Python, not a loop
    of single envs, so breakpoints and coverage reach them; the same observations and
    rewards as compiled (1e-9). A unicycle map with discs, an ellipse and connectivity; a
    rounded rectangle as goal and as obstacle; single integrators."""
    names = ["surveillance", "surveillance_rect", "corridor"]
    runs = []
    for env in ({}, {"NUMBA_DISABLE_JIT": "1"}):
        p = subprocess.run([sys.executable, "-c", _BATCH, "30", *names],
                           env=_environ(**env), capture_output=True, text=True,
                           timeout=900, cwd=os.path.dirname(os.path.dirname(__file__)))
        assert p.returncode == 0, p.stderr
        runs.append(json.loads(p.stdout.strip().splitlines()[-1]))
    fast, slow = runs
    assert fast["compiled"] and not slow["compiled"]
    for name in names:
        assert slow[name]["modes"] == ["batched", "batched"], name
        assert slow[name]["paths"] == fast[name]["paths"], name
        for key in ("obs", "rew"):
            np.testing.assert_allclose(np.array(slow[name][key]), np.array(fast[name][key]),
                                       rtol=0, atol=1e-9, err_msg=f"{name} {key}")
    assert 2 in fast["surveillance"]["paths"]  # (rows bound: the dual QP ran)


def test_cbf_envs_jit_only_warns():
    """The former switch ``CBF_ENVS_JIT=0`` warns and changes nothing."""
    code = ("import warnings; warnings.simplefilter('always'); "
            "import shields.jit as J; print(J.ENABLED)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=_environ(CBF_ENVS_JIT="0"), timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"
    assert "CBF_ENVS_JIT=0 is ignored" in out.stderr and "NUMBA_DISABLE_JIT=1" in out.stderr


@pytest.mark.parametrize("kind", ["si", "uni_dt", "rob"])
def test_goal_reach_is_the_rate_the_limits_deliver(kind):
    """``Problem._deliverable`` (:func:`shields.jit.goal_reach`): ``0.9 sum_r |g_r| /
    gauge_r(g_r / |g_r|)``, the gauge that of :meth:`Dynamics.limit_rows`."""
    from shields.problem import GOAL_RATE_FRACTION

    dyn = make_dyn(kind)
    rng = np.random.default_rng(9)
    n = 3
    qp = CBFQP(dyn, DT, 5.0)
    prob = qp._problem(random_state(rng, dyn, n), [], None)
    for _ in range(20):
        x = random_state(rng, dyn, n)
        g = rng.normal(size=(4, 2 * n))
        g[1, 2:4] = 0.0  # a robot without a share of the row
        want = []
        for row in g:
            gr = row.reshape(n, 2)
            nr = np.hypot(gr[:, 0], gr[:, 1])
            on = nr > 1e-12
            U = np.where(on[:, None], gr / np.where(on, nr, 1.0)[:, None], 0.0)
            gauge = reference_gauge(dyn, x, U)
            want.append(GOAL_RATE_FRACTION * np.sum(nr[on] / gauge[on]))
        np.testing.assert_allclose(prob._deliverable(x, g), want, rtol=1e-12)


def test_kernel_inputs_are_named_bundles():
    """The fill's, the body rows' and the observation's inputs are NamedTuples whose
    bundle kernels give what the flat call-boundary wrappers give."""
    import shields.jit as J

    dyn = make_dyn("rob")
    rng = np.random.default_rng(11)
    x = random_state(rng, dyn, 3)
    P = dyn.point(x)
    qp = CBFQP(dyn, DT, 5.0, arena=ARENA)
    prob = qp._problem(x, [SafetyTerm(b) for b in safety_bars(rng, 3, False)], None)
    lb, ub = prob.fill(x, P)
    t = prob.tables
    assert isinstance(t, J.FillTables) and t.K == prob.K and t.buf is prob.buf
    G, h = prob.G.copy(), prob.h.copy()
    # spoil what the kernels rewrite: the compact ZCBF rows (RowSet's own path fills
    # them without shields.jit: under NUMBA_DISABLE_JIT=1), the body rows, the bounds
    kl = prob.kl if prob.jrows is not None else prob.kl + prob.ks
    k = prob.kl + prob.ks + prob.kb
    rows = prob.G[kl:k]
    rows[rows != 0] += 1.0
    prob.h[kl:k] += 1.0
    prob.hx[prob.K:] += 1.0
    h0, lo, hi = np.empty(prob.ks), np.empty(6), np.empty(6)
    J._fill_shield(P, x, t, *prob.point_rows, h0, lo, hi)  # (the bundle kernel itself)
    J.fill_body(x, P, prob.body, t.alpha, prob.G, prob.h, prob.kl + prob.ks, t.cubic)
    assert isinstance(prob.body, J.BodyRows) and len(prob.body.I) == prob.kb == 6
    np.testing.assert_array_equal(prob.G, G)
    np.testing.assert_array_equal(prob.h, h)
    np.testing.assert_array_equal(prob.hx[prob.K:], np.concatenate([ub, -lb]))
    np.testing.assert_array_equal(lo, lb)
    np.testing.assert_array_equal(hi, ub)
    env = LassoEnv("surveillance")
    env.reset(seed=0)
    ob, task = env.obs_builder, env.sim.task
    plan = ob._obs_plans[task.index]
    assert isinstance(plan, EK.ObsPlan) and plan.uni
    xs, Ps = np.asarray(env.sim.x), np.asarray(env.sim.points())
    out = np.empty(ob.size, dtype=np.float32)
    D = task.lasso_bound
    prog = (float(task.prefix_done), 1.0 + task.lasso_potential(Ps) / D, task.phi)
    EK.encode_plan(plan, Ps, task.world(Ps)[0], xs, EK.NO_SC, prog, out)
    np.testing.assert_array_equal(out, ob.encode(xs, Ps))
    # the headings' sines and cosines as the batched env keeps them: the same entries
    sc = np.array([[math.sin(th), math.cos(th)] for th in xs[:, 2]])
    out2 = np.empty_like(out)
    EK.encode_plan(plan, Ps, task.world(Ps)[0], xs, sc, prog, out2)
    np.testing.assert_array_equal(out2, out)
