"""The row table (shields/rowkernels.py): rows of any shape in the same compiled call as
the quadratic rows -- against each shape's numpy reference, with a toy shape registered
here, and with the number of compiled calls independent of the shapes of a map."""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np
import pytest

import shields.fast
import shields.problem
from cbf_envs.scenario import scenario_from_dict
from cbf_envs.schema import vec
from cbf_envs.shapes.base import SHAPES, Shape, register_shape
from cbf_envs.shapes.rectangle import RoundedRectangle
from cbf_envs.sim import Simulation
from shields import jit
from shields.barriers import Barrier, Disc, Ellipse, KernelRows, PairDistance
from shields.fast import RowSet

pytestmark = pytest.mark.skipif(not jit.ENABLED, reason="the compiled kernels are off")


# -- a toy shape, registered by this test: h = 1 - (dx/a)^4 - (dy/b)^4 ---------------------
@jit.kernel(inline="always")
def quartic_point(prm, px, py, metric):  # pragma: no cover - compiled
    """``prm = (cx, cy, 1/a, 1/b, scale)``; metric: ``scale * h / 4``."""
    ux, uy = (px - prm[0]) * prm[2], (py - prm[1]) * prm[3]
    v = 1.0 - ux**4 - uy**4
    gx, gy = -4.0 * ux**3 * prm[2], -4.0 * uy**3 * prm[3]
    f = 0.25 * prm[4] if metric else 1.0
    return f * v, f * gx, f * gy


class QuarticBarrier(Barrier):
    """The numpy reference of the toy shape (one robot)."""

    def __init__(self, robot, center, axes, name="quartic"):
        self.robot, self.c = int(robot), np.asarray(center, float)
        self.inv = 1.0 / np.asarray(axes, float)
        self.scale = float(min(axes))
        self.names = (name,)
        self.curvature, self.neg_curvature = np.array([12.0 / min(axes) ** 2]), np.zeros(1)
        self.robots_per_row = np.array([1])
        self.bounded, self.neg_bounded = np.array([True]), np.array([False])

    def evaluate(self, P):
        u = (P[self.robot] - self.c) * self.inv
        J = np.zeros((1,) + P.shape)
        J[0, self.robot] = -4.0 * u**3 * self.inv
        return np.array([1.0 - np.sum(u**4)]), J

    def metric(self, P):
        h, J = self.evaluate(P)
        return 0.25 * self.scale * h, 0.25 * self.scale * J

    def kernel_rows(self):
        prm = np.array([[*self.c, *self.inv, self.scale]])
        return KernelRows(quartic_point, prm, np.array([self.robot], np.intp), np.ones(1))


@dataclass(frozen=True)
class Quartic(Shape):
    center: tuple[float, float]
    axes: tuple[float, float]

    kind = "quartic_test"
    keys = ("axes",)

    @classmethod
    def parse(cls, table, where):
        return cls(vec(table, "center", where, 2), vec(table, "axes", where, 2))

    def barrier(self, robot, name):
        return QuarticBarrier(robot, self.center, self.axes, name=name)

    def half_extent(self):
        return tuple(self.axes)

    def table(self):
        return {"axes": list(self.axes)}


@pytest.fixture
def quartic():
    register_shape(Quartic)
    yield Quartic
    SHAPES.pop(Quartic.kind, None)


# -- helpers ----------------------------------------------------------------------------
def mixed_bars(rng, n, toy=True, pairs=True):
    bars = []
    for i in range(n):
        c = rng.uniform(-0.8, 0.8, 2)
        bars.append(RoundedRectangle(i, c, rng.uniform(0.2, 0.8, 2), rng.uniform(0, 3),
                                     rng.uniform(0.01, 0.1)))
        bars.append(Ellipse(i, -c, rng.uniform(0.1, 0.5, 2), rng.uniform(0, 3)))
        if toy:
            bars.append(QuarticBarrier(i, rng.uniform(-0.5, 0.5, 2), rng.uniform(0.2, 0.6, 2)))
        bars.append(Disc(i, rng.uniform(-0.8, 0.8, 2), rng.uniform(0.1, 0.4)))
    bars = [b.negated() if rng.random() < 0.5 else b for b in bars]
    rng.shuffle(bars)
    return bars + ([PairDistance.all_pairs(n, 0.1)] if n > 1 and pairs else [])


def reference(bars, P, metric):
    parts = [b.metric(P) if metric else b.evaluate(P) for b in bars]
    return (np.concatenate([np.atleast_1d(v) for v, _ in parts]),
            np.vstack([J.reshape(len(np.atleast_1d(v)), -1) for v, J in parts]))


class Counter:
    """Stands in for :mod:`shields.jit` in a module and counts the kernel calls."""

    def __init__(self, counts):
        self._counts = counts

    def __getattr__(self, name):
        f = getattr(jit, name)
        if not callable(f) or name == "kernel":
            return f
        counts = self._counts

        def wrapped(*args):
            counts[name] += 1
            return f(*args)

        return wrapped


@pytest.fixture
def counts(monkeypatch):
    c: collections.Counter = collections.Counter()
    for mod in (shields.fast, shields.problem):
        monkeypatch.setattr(mod, "jit", Counter(c))
    return c


# -- tests --------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 3, 6])
@pytest.mark.parametrize("metric", [False, True])
def test_mixed_rows_fill_the_numpy_reference(n, metric, counts):
    """Rectangles, ellipses, discs, the toy shape and pair distances in one set: values
    and gradients of one compiled fill equal each term's own numpy methods to 1e-12."""
    rng = np.random.default_rng(10 * n + metric)
    for _ in range(10):
        bars = mixed_bars(rng, n, pairs=not metric)  # (no pair rows among goals)
        rows = RowSet(bars, metric=metric)
        assert rows.compiled and rows.kp >= 2 * n and not rows.pure
        m = 2 * n
        for _ in range(5):
            P = rng.uniform(-1, 1, (n, 2))
            buf = np.full((rows.k + 3) * m + 1, np.nan)
            buf[:-1] = 0.0
            G = buf[:-1].reshape(-1, m)
            before = collections.Counter(counts)
            h = rows.fill(RowSet.padded(P), G, buf, 3, -1.0)
            assert counts - before == {"table_fill": 1}  # one compiled call, every shape
            v, J = reference(bars, P, metric)
            np.testing.assert_allclose(h, v, rtol=0, atol=1e-12)
            np.testing.assert_allclose(G[3:], -J, rtol=0, atol=1e-12)
            assert not G[:3].any()
            np.testing.assert_allclose(rows.values(P), v, rtol=0, atol=1e-12)
            if not metric:
                k = 4 * n
                mv, hv = rows.values_metric(P, k)
                np.testing.assert_allclose(hv, v, rtol=0, atol=1e-12)
                np.testing.assert_allclose(mv, reference(bars[:k], P, True)[0], rtol=0,
                                           atol=1e-12)


def test_the_python_run_of_the_row_kernels_matches_the_compiled_one():
    rng = np.random.default_rng(5)
    bars = mixed_bars(rng, 3)
    a, b = RowSet(bars), RowSet(bars, kernels=False)
    P = rng.uniform(-1, 1, (3, 2))
    np.testing.assert_allclose(a.values(P), b.values(P), rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.values_metric(P, 5)[0], b.values_metric(P, 5)[0], atol=1e-14)


def quartic_dict(extra_regions):
    return {
        "name": "toy", "dt": 0.033, "dynamics": "single_integrator",
        "spec": "G !r1.Q & G !r2.E & F r1.A & F r2.A",
        "arena": [-1.6, 1.6, -1.0, 1.0], "max_speed": 0.2, "collision_distance": 0.1,
        "robots": [{"name": "r1", "start": [-1.0, 0.0]}, {"name": "r2", "start": [-1.0, 0.6]}],
        "regions": extra_regions,
    }


MAPS = {
    "ellipses": {"Q": {"shape": "ellipse", "center": [0.0, 0.0], "axes": [0.3, 0.2]},
                 "E": {"shape": "ellipse", "center": [0.0, 0.6], "axes": [0.2, 0.2]},
                 "A": {"shape": "ellipse", "center": [1.0, 0.0], "axes": [0.2, 0.3]}},
    "rectangles": {"Q": {"shape": "rectangle", "center": [0.0, 0.0], "size": [0.6, 0.4]},
                   "E": {"shape": "rectangle", "center": [0.0, 0.6], "size": [0.4, 0.4]},
                   "A": {"shape": "rectangle", "center": [1.0, 0.0], "size": [0.4, 0.6]}},
    "toy and rectangle": {
        "Q": {"shape": "quartic_test", "center": [0.0, 0.0], "axes": [0.3, 0.2]},
        "E": {"shape": "rectangle", "center": [0.0, 0.6], "size": [0.4, 0.4], "angle": 0.3},
        "A": {"shape": "disc", "center": [1.0, 0.0], "radius": 0.25}},
}


def calls_of_one_step(sim, counts):
    """Kernel calls of a shield fill, a pre-filter check, a world evaluation and the
    goal rows' fill (Algorithm 2), each on its own."""
    qp, task = sim.qp, sim.task
    x, P = sim.x, np.array(sim.points())
    prob = qp._problem(x, task.safety_terms(), None)
    assert prob.jrows is not None  # (every ZCBF row in the row table)
    out = {}
    for what, f in (
        ("fill", lambda: prob.fill(x, P)),
        ("crossed", lambda: prob.crossed(P, np.full_like(P, 0.1), qp.dt, qp._arena_arr)),
        ("world", lambda: task.world(P + 1e-3 * np.random.default_rng().normal(size=P.shape))),
        ("goal fill", lambda: qp._problem(x, task.safety_terms(), task.goal()).fill(x, P)),
    ):
        f()  # (compile, build caches)
        before = collections.Counter(counts)
        f()
        out[what] = dict(collections.Counter(counts) - before)
    return out


def test_compiled_calls_do_not_depend_on_the_shapes_of_a_map(quartic, counts):
    per_map = {}
    for name, regions in MAPS.items():
        sim = Simulation(scenario_from_dict(quartic_dict(regions)), record=False)
        per_map[name] = calls_of_one_step(sim, counts)
    first = per_map["ellipses"]
    assert first["fill"] == {"shield_fill_table": 1}
    assert first["crossed"] == {"table_crossed": 1}
    assert first["world"] == {"table_values_metric": 1}
    for name, c in per_map.items():
        assert c == first, name


def test_toy_shape_runs_compiled_in_the_same_call(quartic, counts, monkeypatch):
    """The toy shape (registered above) as an unsafe set of a shielded map: its rows are
    in the shield's one fill call, the pre-filter's and the world's, never its numpy
    methods; the shield keeps the robot out of it."""
    regions = MAPS["toy and rectangle"]
    sim = Simulation(scenario_from_dict(quartic_dict(regions)), record=False)
    bar = next(t.barrier for t in sim.task.safety_terms()
               if isinstance(getattr(t.barrier, "inner", None), QuarticBarrier))
    prob = sim.qp._problem(sim.x, sim.task.safety_terms(), None)
    assert prob.srows.compiled and prob.srows.kp == 2

    def slow(*a, **k):
        raise AssertionError("a toy row fell back to the numpy path")

    reference_h = QuarticBarrier.evaluate  # (the numpy reference, kept for the check)
    for m in ("evaluate", "value", "metric", "metric_value"):
        monkeypatch.setattr(QuarticBarrier, m, slow)
    hs = []
    for _ in range(200):
        P = sim.points()
        u = (np.array([[0.0, 0.0], [0.0, 0.6]]) - P) * 50.0  # straight at the centres
        res = sim.qp.project(sim.x, u, sim.task.safety_terms(), points=P)
        sim.step(res.u)
        sim.task.world(sim.points())
        hs.append(-reference_h(bar.inner, sim.points())[0][0])
    assert min(hs) >= 0  # never inside the toy obstacle
    assert sim.points()[0, 0] > -0.45  # (pressed towards its boundary at x = -0.3)
    assert counts["shield_fill_table"] >= 200 and counts["table_values_metric"] > 0


def test_point_code_names_a_kernel_that_does_not_compile():
    @jit.kernel
    def bad(prm, px, py, metric):  # pragma: no cover - compiled
        return prm  # an array, not three numbers

    with pytest.raises(TypeError, match="does not compile as"):
        RowSet([type("B", (QuarticBarrier,), {"kernel_rows": lambda self: KernelRows(
            bad, np.zeros((1, 5)), np.zeros(1, np.intp), np.ones(1))})(0, (0, 0), (1, 1))])


def test_a_point_row_out_of_the_team_is_a_clear_error():
    rows = RowSet([RoundedRectangle(3, (0, 0), (0.4, 0.4))])
    with pytest.raises(ValueError, match=r"refers to robot 3, but the team has 2 robots"):
        rows.values(np.zeros((2, 2)))


def test_pair_distance_rows_take_their_closed_form_with_the_loops_numbers():
    """Rows whose coefficients are +- a plain pair distance's carry the kind +-1 in the
    compact form's last column, one-point rows (discs, ellipses) the kind 2, others 0
    (connectivity, a scaled metric); the first two are evaluated by their closed forms
    (shields.rowkernels._row): the same values and gradient entries as the generic loop
    on the same rows (the table without that column; kind 2 to the bit, the sign of a
    zero too), with and without a placement index, robots apart, on top of each other and at
    a region's centre."""
    from shields.barriers import Connectivity

    n = 5
    bars = [PairDistance.all_pairs(n, 0.2), PairDistance.all_pairs(3, 0.1).negated(),
            Connectivity(0, 2, 0.3, 0.05), Connectivity(1, 3, -0.2, 0.1).negated(),
            Disc(1, [0.3, -0.2], 0.25), Ellipse(4, [0.1, 0.4], [0.3, 0.2], 0.4).negated()]
    rs = RowSet(bars)
    C, bz, sidx, kc, ns, ri, pf = rs.table(2 * n + 2)
    kinds = C[::ns, ns + 1]
    n_pairs = n * (n - 1) // 2
    assert C.shape[1] == ns + 2
    assert (kinds[:n_pairs] == 1.0).all() and (kinds[n_pairs: n_pairs + 3] == -1.0).all()
    assert (kinds[n_pairs + 3: n_pairs + 5] == 0.0).all()  # connectivity: generic
    assert (kinds[n_pairs + 5:] == 2.0).all()  # the disc and the ellipse: one point
    rng = np.random.default_rng(4)
    m = len(kc) * ns
    for trial in range(30):
        P = rng.uniform(-1.5, 1.5, (n, 2))
        if trial % 5 == 0:
            P[1] = P[0]  # two robots on top of each other
        if trial % 3 == 0:
            P[1], P[4] = (0.3, -0.2), (0.1, 0.4)  # at the centres: zero gradients
        Pz = RowSet.padded(P)
        for idx in (np.zeros(0, np.intp), rng.permutation(m + 7)[:m].astype(np.intp)):
            out = []
            for table in (C, np.ascontiguousarray(C[:, : ns + 1])):
                g, h = np.full(m + 7, 9.0), np.empty(len(kc))
                jit.table_fill(table, bz, sidx, kc, ns, ri, pf, Pz, idx, g, -1.0, False, kc, h)
                out.append((g, h))
            (g1, h1), (g2, h2) = out
            np.testing.assert_array_equal(g1, g2)
            np.testing.assert_array_equal(h1, h2)
            one = np.flatnonzero(kinds == 2.0)  # (kind 2: the sign of a zero too)
            at = (one[:, None] * ns + np.arange(ns)).ravel()
            at = idx[at] if idx.size else at
            np.testing.assert_array_equal(g1[at].view(np.int64), g2[at].view(np.int64))
            np.testing.assert_array_equal(h1[one].view(np.int64), h2[one].view(np.int64))
    from shields.quadform import _PAIR, _kind  # the rule itself: a constant makes it generic

    blk = np.zeros((4, 5))
    blk[:, :4] = _PAIR
    assert _kind(blk, 4, True) == 1.0 and _kind(-blk, 4, True) == -1.0
    assert _kind(2 * blk, 4, True) == 0.0
    blk[2, 4] = 1e-3
    assert _kind(blk, 4, True) == 0.0
    one = np.zeros((4, 5))
    one[:2, :2], one[:2, 4] = -2.0 * np.eye(2), (0.6, -0.4)
    assert _kind(one, 4, False) == 2.0 and _kind(one[:2, [0, 1, 4]], 2, False) == 0.0
    one[0, 2] = 1e-3  # a coefficient on the pad: generic
    assert _kind(one, 4, False) == 0.0
    want = np.array([b.evaluate(P)[0] for b in bars], dtype=object)
    h_ref = np.concatenate([np.atleast_1d(w) for w in want])
    np.testing.assert_allclose(h1[: len(h_ref)], h_ref, rtol=1e-12, atol=1e-12)
