"""The compiled kernels of ``shields.jit`` and ``cbf_envs.kernels`` against their
numpy twins.

Every kernel-backed function is run twice on the same inputs: once by objects built and
run with the kernels (``shields.jit.ENABLED`` True) and once by objects built *and run*
with the numpy twins (``ENABLED`` False for the whole of their life: a ``CBFQP`` builds
its :class:`shields.problem.Problem` lazily, at the first ``project``, and that problem
reads the switch then). A spy on the module's functions checks that the kernel side did
call the kernels and that the twin side called none, so no test compares numpy with
itself.
"""

from __future__ import annotations

import collections
import contextlib
import math
import sys

import gymnasium as gym
import numpy as np
import pytest

import cbf_envs.kernels as EK
import shields.jit as J

if not J.ENABLED:
    pytest.skip("compiled kernels are off (CBF_ENVS_JIT=0 or numba missing)",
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
    SMALL_TEAM,
    SingleIntegrator,
    Unicycle,
    robotarium_unicycle,
)
from shields.fast import RowSet  # noqa: E402
from shields.shield import CBFQP, GoalSpec, SafetyTerm  # noqa: E402

DT = 0.033
ARENA = (-1.0, 1.0, -1.0, 1.0)
KERNELS = [k for k in J.__all__ if k not in ("ENABLED", "kernel")] + list(EK.__all__)
TIMING = {"solve_seconds", "build_seconds"}


# -- helpers --------------------------------------------------------------------------
@contextlib.contextmanager
def twins():
    """Inside: objects are built and run with the numpy twins (``ENABLED = False``)."""
    old = J.ENABLED
    J.ENABLED = False
    try:
        yield
    finally:
        J.ENABLED = old


def pair(factory):
    """``(factory() with the kernels, factory() with the numpy twins)``."""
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


def twin_calls(counts, f, *args, **kwargs):
    """``f(*args, **kwargs)`` with the twins on; assert it called no kernel."""
    before = sum(counts.values())
    with twins():
        out = f(*args, **kwargs)
    assert sum(counts.values()) == before, "the numpy side called a kernel"
    return out


def kernel_calls(counts, name, f, *args, **kwargs):
    """``f(*args, **kwargs)`` with the kernels on; assert it called kernel ``name``."""
    before = counts[name]
    out = f(*args, **kwargs)
    assert counts[name] > before, f"the kernel side did not call shields.jit.{name}"
    return out


def make_dyn(kind, **kw):
    """``si``, ``uni``; ``uni_dt``: limits over the whole step of DT; ``rob``: the
    Robotarium's (wheels, body collision, arena margin)."""
    if kind == "rob":
        return robotarium_unicycle(DT, **kw)
    if kind == "uni_dt":
        return Unicycle(dt=DT, **kw)
    return SingleIntegrator(**kw) if kind == "si" else Unicycle(**kw)


def random_state(rng, dyn, n, spread=0.9):
    P = rng.uniform(-spread, spread, size=(n, 2))
    if isinstance(dyn, Unicycle):
        return dyn.state_from_point(P, rng.uniform(-np.pi, np.pi, n))
    return P


def wrap(a):
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


# -- 1. input limits ------------------------------------------------------------------
DYNAMICS = [("si", {}), ("uni", {}), ("uni", {"max_angular_speed": 2.0}), ("uni_dt", {}),
            ("rob", {})]


def limit_inputs(rng, dyn, x):
    """Inputs (N, 2): some inside the limits, some outside, and (unicycle) some that
    only break the ``|omega|`` limit (perpendicular to the heading)."""
    n = x.shape[0]
    out = []
    for scale in (0.02, 0.08, 0.15, 0.3, 1.0):
        out.append(rng.normal(scale=scale, size=(n, 2)))
    ang = rng.uniform(-np.pi, np.pi, n)
    out.append(0.9 * dyn.max_speed * np.column_stack([np.cos(ang), np.sin(ang)]))
    if isinstance(dyn, Unicycle):
        th = x[:, 2]
        perp = np.column_stack([-np.sin(th), np.cos(th)])
        lw = dyn.projection_distance * dyn.max_angular_speed
        a = dyn.max_speed * math.cos(math.pi / 8)  # octagon inradius
        if lw < a:  # a speed between the two limits breaks only |omega|
            out.append(perp * (0.5 * (lw + a)))
    return out


@pytest.mark.parametrize("kind, kw", DYNAMICS)
@pytest.mark.parametrize("n", [1, 3, 10])
def test_saturate_matches_numpy(kind, kw, n, calls):
    da, db = pair(lambda: make_dyn(kind, **kw))
    assert da.jit and not db.jit
    rng = np.random.default_rng(10 * n + len(kw) + (kind == "uni"))
    seen = set()
    omega_only = 0
    for _ in range(20):
        x = random_state(rng, da, n)
        for u in limit_inputs(rng, da, x):
            u0 = u.copy()
            ua = kernel_calls(calls, "clip_saturate", da.saturate, x, u)
            ub = twin_calls(calls, db.saturate, x, u)
            np.testing.assert_allclose(ua, ub, rtol=1e-13, atol=1e-16)
            np.testing.assert_array_equal(u, u0)  # the input is not modified
            g = db.gauge(x, u)
            inside = bool(np.all(g <= 1.0))
            seen.add(inside)
            # the contract: u itself when every robot is inside, a new array otherwise
            assert (ua is u) == inside and (ub is u) == inside
            assert np.all(db.gauge(x, ua) <= 1.0 + 1e-12)
            np.testing.assert_array_equal(ua[g <= 1.0], u[g <= 1.0])  # inside: untouched
            if isinstance(da, Unicycle):
                octo = SingleIntegrator.gauge(da, x, u)
                omega_only += int(np.sum((octo <= 1.0) & (g > 1.0)))
    assert seen == {True, False}
    if kw:  # max_angular_speed = 2: the |omega| limit (0.1 m/s) is inside the octagon
        assert omega_only > 0


@pytest.mark.parametrize("kind, kw", DYNAMICS)
@pytest.mark.parametrize("n", [1, 3, 10])
def test_clip_saturate_matches_numpy(kind, kw, n, calls):
    da, db = pair(lambda: make_dyn(kind, **kw))
    rng = np.random.default_rng(100 + 10 * n + len(kw) + (kind == "uni"))
    scale = da.max_speed
    for _ in range(30):
        x = random_state(rng, da, n)
        for s in (0.3, 1.0, 3.0):
            a = rng.normal(scale=s, size=2 * n)
            a0 = a.copy()
            ua = kernel_calls(calls, "clip_saturate", da.clip_saturate, x, a, scale)
            ub = twin_calls(calls, db.clip_saturate, x, a, scale)
            assert ua.shape == ub.shape == (n, 2)
            np.testing.assert_allclose(ua, ub, rtol=1e-13, atol=1e-16)
            np.testing.assert_array_equal(a, a0)
            # = saturate(x, clip(a, -1, 1) * scale), a new array
            want = db.saturate(x, np.clip(a, -1.0, 1.0).reshape(n, 2) * scale)
            np.testing.assert_allclose(ua, want, rtol=1e-13, atol=1e-16)
            assert not np.shares_memory(ua, a)
    # non-finite entries: None on both sides, wherever they are
    x = random_state(rng, da, n)
    for bad in (np.nan, np.inf, -np.inf):
        for j in range(2 * n):
            a = rng.uniform(-0.5, 0.5, 2 * n)
            a[j] = bad
            assert kernel_calls(calls, "clip_saturate", da.clip_saturate, x, a, scale) is None
            assert twin_calls(calls, db.clip_saturate, x, a, scale) is None


@pytest.mark.parametrize("kind, kw", DYNAMICS[:2])
@pytest.mark.parametrize("n", [1, 3, 10])
def test_saturate_non_finite_input_matches_numpy(kind, kw, n, calls):
    """A non-finite entry (the others inside the limits): the kernel reports it and
    ``Dynamics.saturate`` falls back to ``_saturate_vec`` ("as the numpy path")."""
    da, db = pair(lambda: make_dyn(kind, **kw))
    rng = np.random.default_rng(7 + n)
    x = random_state(rng, da, n)
    for bad in (np.nan, np.inf):
        for i in range(n):
            u = rng.normal(scale=0.02, size=(n, 2))
            u[i, 0] = bad
            with np.errstate(invalid="ignore"):
                ua = kernel_calls(calls, "clip_saturate", da.saturate, x, u)
                ub = twin_calls(calls, db.saturate, x, u)
            np.testing.assert_array_equal(ua, ub, err_msg=f"{bad} at robot {i} of {n}")


# -- 2. the unicycle's exact step -----------------------------------------------------
PI = math.pi


def special_rows():
    """(state row, input row) pairs: zero speed, heading exactly opposite to ``u``
    (``psi = +-pi``), within 1e-12 of it and just beyond, headings that wrap at +-pi."""
    rows = [
        ((0.1, 0.2, 0.7), (0.0, 0.0)),
        ((0.0, 0.0, PI), (0.0, 0.0)),
        ((0.0, 0.0, 0.0), (-0.1, 0.0)),
        ((0.0, 0.0, PI), (0.1, 0.0)),
        ((0.0, 0.0, -PI), (0.1, 0.0)),
        ((0.3, -0.2, PI / 2), (0.0, -0.15)),
        ((0.3, -0.2, -PI / 2), (0.0, 0.15)),
        ((0.0, 0.0, 1e-13), (-0.1, 0.0)),  # |psi| within 1e-12 of pi: stays
        ((0.0, 0.0, 1e-10), (-0.1, 0.0)),  # just beyond: turns (slowly)
        ((0.0, 0.0, PI), (0.1, 1e-14)),
        ((0.0, 0.0, PI - 1e-3), (0.2 * math.cos(-PI + 0.5), 0.2 * math.sin(-PI + 0.5))),
        ((0.0, 0.0, -PI + 1e-3), (0.2 * math.cos(PI - 0.5), 0.2 * math.sin(PI - 0.5))),
        ((0.5, 0.5, PI), (0.2 * math.cos(PI - 0.3), 0.2 * math.sin(PI - 0.3))),
        ((0.5, 0.5, -PI), (0.2 * math.cos(-PI + 0.3), 0.2 * math.sin(-PI + 0.3))),
        ((0.0, 0.0, PI - 1e-15), (0.0, -0.2)),
    ]
    return [(np.array(x, dtype=float), np.array(u, dtype=float)) for x, u in rows]


def assert_same_states(xa, xb, atol=1e-12):
    np.testing.assert_allclose(xa[:, :2], xb[:, :2], rtol=0, atol=atol)
    np.testing.assert_allclose(wrap(xa[:, 2] - xb[:, 2]), 0.0, rtol=0, atol=atol)


@pytest.mark.parametrize("n", [1, 3, 10])
@pytest.mark.parametrize("dt", [0.001, DT, 0.5])
def test_unicycle_step_and_advance_match_numpy(n, dt, calls):
    da, db = pair(Unicycle)
    rng = np.random.default_rng(n + int(1000 * dt))
    specials = special_rows()
    batches = []
    if n == 1:
        batches += [(x[None], u[None]) for x, u in specials]
    for _ in range(25):
        x = random_state(rng, da, n)
        u = rng.normal(scale=0.15, size=(n, 2))
        for i in range(n):  # special rows at random places
            if rng.random() < 0.5:
                xs, us = specials[rng.integers(len(specials))]
                x[i], u[i] = xs, us
        batches.append((x, u))
    wrapped = 0
    for x, u in batches:
        xa = kernel_calls(calls, "unicycle_advance", da.step, x, u, dt)
        xb = twin_calls(calls, db.step, x, u, dt)
        assert_same_states(xa, xb)
        assert_same_states(xa, db._step_small(x, u, dt))
        assert_same_states(xa, db._step_vec(x, u, dt))
        xa1, Pa1 = kernel_calls(calls, "unicycle_advance", da.advance, x, u, dt)
        xb1, Pb1 = twin_calls(calls, db.advance, x, u, dt)
        np.testing.assert_array_equal(xa1, xa)
        assert_same_states(xa1, xb1)
        np.testing.assert_allclose(Pa1, Pb1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Pa1, db.point(x) + u * dt, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Pa1, db.point(xa1), rtol=0, atol=1e-12)
        assert np.all(np.abs(xa[:, 2]) <= PI)
        still = np.all(u == 0, axis=1)  # zero speed: the heading is kept (wrapped)
        np.testing.assert_allclose(wrap(xa[still, 2] - x[still, 2]), 0.0, atol=1e-15)
        np.testing.assert_allclose(xa[still, :2], x[still, :2], rtol=0, atol=1e-15)
        wrapped += int(np.sum(np.abs(xa[:, 2] - x[:, 2]) > PI))
    assert wrapped > 0  # some headings crossed +-pi


def test_unicycle_backwards_equilibrium_matches_numpy():
    """``psi = +-pi`` exactly: the heading stays (both paths), also over many steps."""
    da, db = pair(Unicycle)
    assert da.jit and not db.jit
    for x, u in special_rows()[2:8]:
        xa, xb = x[None], x[None]
        for _ in range(50):
            xa = da.step(xa, u[None], DT)
            with twins():
                xb = db.step(xb, u[None], DT)
        assert_same_states(xa, xb)
        np.testing.assert_allclose(wrap(xa[0, 2] - x[2]), 0.0, atol=1e-12)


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


# -- 4. Problem.fill ------------------------------------------------------------------
def shield_terms(rng, dyn, x, n, generic=False, inside=False):
    """Random ZCBF terms, each safe at ``x`` (a row with ``h < 0`` is negated; pair
    distances below the closest pair's), plus, with ``inside``, an obstacle around
    robot 0 (``h < 0`` and a rate the speed limit cannot meet: infeasible)."""
    P = dyn.point(x)
    terms = []
    for b in random_bars(rng, n, generic, P):
        if isinstance(b, PairDistance):
            d = np.linalg.norm(P[b.pairs[:, 0]] - P[b.pairs[:, 1]], axis=1).min()
            b = PairDistance(b.pairs, rng.uniform(0.3, 0.95) * d)
        elif b.k == 1 and b.value(P)[0] < 0:
            b = b.negated()
        terms.append(SafetyTerm(b, rng.uniform(0.5, 10)))
    if inside:
        terms.append(SafetyTerm(Disc(0, P[0] + rng.normal(scale=0.02, size=2), 0.5).negated(),
                                rng.uniform(1, 5)))
    return terms


@pytest.mark.parametrize("kind", ["si", "uni", "rob"])
@pytest.mark.parametrize("n", [1, 3, 10])
@pytest.mark.parametrize("arena", [None, ARENA])
@pytest.mark.parametrize("alpha_kind", ["linear", "cubic"])
def test_problem_fill_matches_numpy(kind, n, arena, alpha_kind, calls):
    rng = np.random.default_rng(500 + n + 7 * (kind == "uni") + 13 * (arena is None)
                                + 17 * (alpha_kind == "cubic"))
    da, db = pair(lambda: make_dyn(kind, max_speed=0.2))
    for case in ("rows", "none", "generic", "goal"):
        x0 = random_state(rng, da, n)
        terms = [] if case == "none" else shield_terms(rng, da, x0, n, case == "generic")
        goal = None
        if case == "goal":
            goal = GoalSpec(metric_bars(rng, n), 0.1, 0.5,
                            "composite" if rng.random() < 0.5 else "individual")
        qa = CBFQP(da, DT, alpha=rng.uniform(0.5, 2.0), alpha_kind=alpha_kind, arena=arena)
        qb = twin_calls(calls, CBFQP, db, DT, alpha=qa.alpha, alpha_kind=alpha_kind,
                        arena=arena)
        pa = qa._problem(x0, terms, goal)
        pb = twin_calls(calls, qb._problem, x0, terms, goal)
        assert pa.jit and not pb.jit and pb._jfill is None
        fused = alpha_kind == "linear" and case in ("rows", "none")
        assert (pa._jfill is not None) == fused
        for t in range(5):
            x = random_state(rng, da, n, spread=1.1 if t % 2 else 0.9)  # some outside
            P = da.point(x)
            if fused:
                lo_a, hi_a = kernel_calls(calls, "shield_fill_table", pa.fill, x, P)
            else:
                lo_a, hi_a = pa.fill(x, P)
            lo_b, hi_b = twin_calls(calls, pb.fill, x, P)
            np.testing.assert_allclose(lo_a, lo_b, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(hi_a, hi_b, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(pa.buf[:-1], pb.buf[:-1], rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(pa.Gx, pb.Gx, rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(pa.hx, pb.hx, rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(pa.h0, pb.h0, rtol=1e-12, atol=1e-13)
            assert pa.h0.shape == (pa.ks,)
            assert np.all(lo_a <= hi_a)
            if terms and case != "generic":
                hs = np.concatenate([tm.barrier.value(P) for tm in terms])
                np.testing.assert_allclose(pa.h0, hs, rtol=1e-12, atol=1e-13)


# -- 5. CBFQP.project and would_violate -----------------------------------------------
def qp_instances(rng, kind, n, count):
    """Random shield / Algorithm 2 instances, some infeasible (relaxed / fallback)."""
    for c in range(count):
        dyn = make_dyn(kind, max_speed=0.2)
        x = random_state(rng, dyn, n)
        inside = c % 4 == 3
        terms = shield_terms(rng, dyn, x, n, generic=c % 5 == 4, inside=inside)
        goal = None
        if c % 3 == 2:
            goal = GoalSpec(metric_bars(rng, n), rng.uniform(0.05, 0.5), 0.5,
                            "composite" if rng.random() < 0.5 else "individual")
        relax = c % 7 != 6
        u_nom = None if goal is not None and rng.random() < 0.5 else rng.normal(
            scale=0.15, size=(n, 2))
        if c % 11 == 10:
            u_nom = np.full((n, 2), np.nan)  # replaced by braking
        yield dyn, x, terms, goal, relax, u_nom


@pytest.mark.parametrize("kind", ["si", "uni", "rob"])
@pytest.mark.parametrize("n", [1, 3, 10])
def test_project_matches_numpy(kind, n, calls):
    rng = np.random.default_rng(600 + n + 50 * (kind == "uni"))
    seen = collections.Counter()
    for dyn, x, terms, goal, relax, u_nom in qp_instances(rng, kind, n, 60):
        arena = ARENA if rng.random() < 0.7 else None
        alpha_kind = "cubic" if rng.random() < 0.2 else "linear"
        with twins():
            db = make_dyn(kind, max_speed=0.2)
            qb = CBFQP(db, DT, alpha_kind=alpha_kind, arena=arena, relax=relax)
        qa = CBFQP(dyn, DT, alpha_kind=alpha_kind, arena=arena, relax=relax)
        for _ in range(2):  # the second call reuses the compiled problem
            ra = kernel_calls(calls, "prefilter", qa.project, x, u_nom, terms, goal)
            rb = twin_calls(calls, qb.project, x, u_nom, terms, goal)
            path = ra.qp.extra.get("path")
            seen[ra.rung if ra.rung != "hard" else path] += 1
            assert ra.rung == rb.rung
            assert path == rb.qp.extra.get("path")
            np.testing.assert_allclose(ra.u, rb.u, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(ra.u_nom, rb.u_nom)
            assert ra.correction == pytest.approx(rb.correction, rel=1e-9, abs=1e-10)
            assert (ra.intervened, ra.fallback) == (rb.intervened, rb.fallback)
            assert ra.qp.hard_infeasible == rb.qp.hard_infeasible
            np.testing.assert_allclose(ra.qp.slack, rb.qp.slack, rtol=1e-6, atol=1e-9)
            assert ra.qp.slack_names == rb.qp.slack_names
            assert ra.message == rb.message
            assert ra.u.shape == (n, 2) and np.all(np.isfinite(ra.u))
    # (the Robotarium's body rows make most random 10-robot teams infeasible)
    want = {"skip", "relaxed"} if (kind, n) == ("rob", 10) else {
        "skip", "closed_form", "relaxed", "fallback"}
    assert want <= set(seen), seen
    if n > 1:
        assert seen["solver"] > 0, seen


def wall_or_row_crossed(terms, P0, P1, arena):
    """Ground truth: a row safe at ``P0`` negative at ``P1``, or a wall crossed."""
    rows = any(np.any((t.barrier.value(P0) >= 0) & (t.barrier.value(P1) < 0)) for t in terms)
    if arena is None:
        return bool(rows)
    lo, hi = np.array([arena[0], arena[2]]), np.array([arena[1], arena[3]])
    walls = np.any((P0 >= lo) & (P1 < lo)) or np.any((P0 <= hi) & (P1 > hi))
    return bool(rows or walls)


@pytest.mark.parametrize("kind", ["si", "uni", "rob"])
@pytest.mark.parametrize("n", [1, 3, 10])
def test_would_violate_matches_numpy(kind, n, calls):
    rng = np.random.default_rng(700 + n + 50 * (kind == "uni"))
    seen = collections.Counter()
    for c in range(40):
        dyn = make_dyn(kind, max_speed=0.2)
        x = random_state(rng, dyn, n)
        if c % 2:  # robot 0 at 3 mm from the right wall
            P = dyn.point(x)
            P[0, 0] = 0.997
            x = dyn.state_from_point(P, x[:, 2] if kind == "uni" else None)
        terms = shield_terms(rng, dyn, x, n, generic=c % 5 == 4, inside=c % 4 == 3)
        arena = ARENA if c % 3 else None
        with twins():
            db = make_dyn(kind, max_speed=0.2)
            qb = CBFQP(db, DT, arena=arena)
        qa = CBFQP(dyn, DT, arena=arena)
        u = rng.normal(scale=0.5, size=(n, 2))
        us = dyn.saturate(x, u)
        P0 = dyn.point(x)
        want = {False: wall_or_row_crossed(terms, P0, P0 + us * DT, arena),
                True: wall_or_row_crossed(terms, P0, P0 + u * DT, arena)}
        bad = u.copy()
        bad[rng.integers(n), rng.integers(2)] = np.nan
        # fresh (a writeable state: nothing reused)
        for sat in (False, True):
            wa = qa.would_violate(x, u, terms, saturated=sat)
            wb = twin_calls(calls, qb.would_violate, x, u, terms, saturated=sat)
            assert wa == wb == want[sat]
            seen[wa] += 1
            assert qa.would_violate(x, bad, terms, saturated=sat)
            assert twin_calls(calls, qb.would_violate, x, bad, terms, saturated=sat)
        # reusing the points and h of a projection at this very (read-only) state
        xr = x.copy()  # (the context is explicit: the state need not be read-only)
        ca = qa.project(xr, us, terms).context
        cb = twin_calls(calls, qb.project, xr, us, terms).context
        kernel = ca.problem.jrows is not None
        for sat, uu in ((True, us), (False, u), (True, u)):
            if kernel:
                wa = kernel_calls(calls, "table_crossed", qa.would_violate, xr, uu, terms,
                                  saturated=sat, context=ca)
            else:
                wa = qa.would_violate(xr, uu, terms, saturated=sat, context=ca)
            wb = twin_calls(calls, qb.would_violate, xr, uu, terms, saturated=sat,
                            context=cb)
            assert wa == wb == want[sat and uu is u]
            seen[("reuse", wa)] += 1
        with np.errstate(invalid="ignore"):
            for sat in (False, True):
                assert qa.would_violate(xr, bad, terms, saturated=sat)
                assert twin_calls(calls, qb.would_violate, xr, bad, terms, saturated=sat)
    assert seen[True] and seen[False] and seen[("reuse", True)] and seen[("reuse", False)]


# -- 6. the env's world, observation, action mapping and walls ------------------------
SCENARIOS = cbf_envs.builtin_scenarios()


def env_pair(name):
    ea = LassoEnv(name)
    with twins():
        eb = LassoEnv(name)
    assert ea._jit and ea.sim._jit and ea.obs_builder.jit
    assert not (eb._jit or eb.sim._jit or eb.obs_builder.jit or eb.sim.task._world_h.jit)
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


@pytest.mark.parametrize("name", SCENARIOS)
def test_task_cost_collision_and_update_match_numpy(name, calls):
    """``Task.cost`` / ``collided`` (:func:`shields.jit.signed_min`) and ``Task.update``
    (:func:`shields.jit.neg_sum_min`) along the same sequence of points."""
    ea, eb = env_pair(name)
    ta, tb = ea.sim.task, eb.sim.task
    assert ta._jit and not tb._jit
    rng = np.random.default_rng(850 + SCENARIOS.index(name))
    n = ea.scenario.n
    seen = collections.Counter()
    for t, (_, P) in enumerate(env_states(rng, ea, 200)):
        if rng.random() < 0.6:
            goal_points(rng, ta, P)
        if n > 1 and t % 3 == 0:  # two robots (nearly) on top of each other
            i, j = rng.choice(n, 2, replace=False)
            P[j] = P[i] + rng.normal(scale=0.03, size=2)
        if t % 2:
            P.flags.writeable = False
        for i in range(len(ta.objectives)):
            if len(ta._sigma_sel[i][0]):
                ca = kernel_calls(calls, "signed_min", ta.cost, P, i)
            else:
                ca = ta.cost(P, i)
            cb = twin_calls(calls, tb.cost, P, i)
            assert ca == cb
            seen["cost"] += ca[0] > 0
        coll = kernel_calls(calls, "signed_min", ta.collided, P)
        assert coll == twin_calls(calls, tb.collided, P)
        seen["collision"] += coll
        va = kernel_calls(calls, "neg_sum_min", ta.update, P)
        vb = twin_calls(calls, tb.update, P)
        assert va.progress == pytest.approx(vb.progress, rel=1e-12, abs=1e-12)
        assert (va.cost, va.switched, va.reached_index, va.cycle_completed,
                va.prefix_completed, va.violated) == (
                vb.cost, vb.switched, vb.reached_index, vb.cycle_completed,
                vb.prefix_completed, vb.violated)
        assert (ta.index, ta.cycles, ta.prefix_done, ta._armed, ta._since_best,
                ta.stalled) == (tb.index, tb.cycles, tb.prefix_done, tb._armed,
                                tb._since_best, tb.stalled)
        assert ta.phi == pytest.approx(tb.phi, rel=1e-12, abs=1e-12)
        seen["switch"] += va.switched
        seen["cycle"] += va.cycle_completed
    assert seen["cost"] > 0 and seen["switch"] >= min(2, len(ta.objectives) - 1), seen
    if ea.scenario.collision_barrier() is not None:
        assert seen["collision"] > 0, seen
    if all(o.gamma for o in ta.objectives):  # (else the lasso ends in an empty goal)
        assert seen["cycle"] > 0, seen


@pytest.mark.parametrize("name", ["surveillance", "swarm10", "corridor"])
def test_action_mapping_matches_numpy(name, calls):
    ea, eb = env_pair(name)
    rng = np.random.default_rng(900 + SCENARIOS.index(name))
    n, vmax = ea.scenario.n, ea.scenario.max_speed
    for t, (x, _) in enumerate(env_states(rng, ea, 30)):
        ea.sim.x = x
        eb.sim.x = x
        a = rng.normal(scale=[0.3, 1.0, 3.0][t % 3], size=2 * n)
        for act in (a, a.astype(np.float32), a.reshape(n, 2)):
            va = ea.velocity_from_action(act)
            vb = twin_calls(calls, eb.velocity_from_action, act)
            np.testing.assert_allclose(va, vb, rtol=1e-13, atol=1e-16)
            assert va.shape == (n, 2)
        a[rng.integers(2 * n)] = [np.nan, np.inf, -np.inf][t % 3]
        va = ea.velocity_from_action(a)
        vb = twin_calls(calls, eb.velocity_from_action, a)
        np.testing.assert_array_equal(va, vb)  # (non-finite: a * max_speed, kept)
        np.testing.assert_array_equal(va, a.reshape(n, 2) * vmax)
        u = rng.normal(scale=0.15, size=(n, 2))
        u[0] = (vmax, -vmax)  # exactly the limits
        if n > 1:
            u[1] = (2 * vmax, -3 * vmax)  # beyond them: clipped
        aa = kernel_calls(calls, "to_action", ea.action_from_velocity, u)
        ab = twin_calls(calls, eb.action_from_velocity, u)
        assert aa.dtype == ab.dtype == np.float32 and aa.shape == (2 * n,)
        np.testing.assert_array_equal(aa, ab)
        assert aa[0] == 1.0 and aa[1] == -1.0
        np.testing.assert_array_equal(ea.action_from_velocity(u.reshape(-1)), ab)
        # the round trip action -> velocity -> action
        va = ea.velocity_from_action(aa)
        np.testing.assert_allclose(ea.action_from_velocity(va),
                                   twin_calls(calls, eb.action_from_velocity, va), atol=0)


@pytest.mark.parametrize("name", ["surveillance", "swarm10", "swarm20"])
def test_outside_matches_numpy(name, calls):
    ea, eb = env_pair(name)
    rng = np.random.default_rng(950 + SCENARIOS.index(name))
    n = ea.scenario.n
    xmin, xmax, ymin, ymax = ea.scenario.arena
    edge = [(xmin, 0.0), (xmax, 0.0), (0.0, ymin), (0.0, ymax), (xmin, ymax),
            (np.nextafter(xmin, -9), 0.0), (np.nextafter(xmax, 9), 0.0),
            (0.0, np.nextafter(ymin, -9)), (0.0, np.nextafter(ymax, 9))]
    seen = set()
    for t in range(60):
        P = np.column_stack([rng.uniform(xmin, xmax, n), rng.uniform(ymin, ymax, n)])
        if t % 2:
            P[rng.integers(n)] = edge[t % len(edge)]
        if t % 5 == 4:
            P[rng.integers(n)] = rng.uniform(-3, 3, 2)
        oa = kernel_calls(calls, "outside", ea.sim._outside, P)
        ob = twin_calls(calls, eb.sim._outside, P)
        want = not bool(np.all((P[:, 0] >= xmin) & (P[:, 0] <= xmax)
                               & (P[:, 1] >= ymin) & (P[:, 1] <= ymax)))
        assert bool(oa) == bool(ob) == want
        seen.add(want)
    assert seen == {True, False}


@pytest.mark.parametrize("name", ["surveillance", "swarm10"])
def test_outside_non_finite_point_matches_numpy(name, calls):
    """A NaN labelled point: the kernel and the numpy twin of the same team size."""
    ea, eb = env_pair(name)
    n = ea.scenario.n
    for i in range(n):
        P = np.zeros((n, 2))
        P[i, i % 2] = np.nan
        oa = kernel_calls(calls, "outside", ea.sim._outside, P)
        ob = twin_calls(calls, eb.sim._outside, P)
        assert bool(oa) == bool(ob), f"NaN at robot {i} of {n} (SMALL_TEAM={SMALL_TEAM})"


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
    assert all(p.jit == jit_on for p in base.sim.qp._cache.values())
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
    used = ["clip_saturate", "outside", "encode", "table_values_metric", "signed_min",
            "neg_sum_min"] + (["unicycle_advance"] if uni else [])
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
