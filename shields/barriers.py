"""Barrier functions on the robots' labelled points, with analytic Jacobians.

A barrier term holds ``k`` scalar functions ``h_r(P)`` of the stacked labelled points
``P`` (shape (N, 2), metres) and returns them together with their Jacobians
``dh_r/dP`` (shape (k, N, 2)), all in one vectorised evaluation. The set a row
describes is ``{P : h_r(P) >= 0}`` (the paper's assumption before Definition 3: each
atomic proposition ``pi`` is ``[[pi]] = {x : h_pi(x) >= 0}``); a negated literal uses
``h_{!pi} = -h_pi`` (:meth:`Barrier.negated`).

Shapes (``p`` a robot's point, ``c`` a centre):

=================  ======================================================  ===========
term               ``h``                                                   units
=================  ======================================================  ===========
:class:`Disc`      ``r^2 - |p - c|^2``                                     m^2
:class:`Ellipse`   ``1 - (p-c)^T R diag(1/a^2, 1/b^2) R^T (p-c)``          1
:class:`Connectivity` ``(p_j^x + delta1)^2 + delta2 - |p_j - p_i|^2``, eqs. (31)-(32)  m^2
:class:`PairDistance` ``|p_i - p_j|^2 - d^2`` for each listed pair          m^2
:class:`Arena`     ``p^x - xmin``, ``xmax - p^x``, ``p^y - ymin``, ``ymax - p^y``   m
=================  ======================================================  ===========

For goal (FCBF) rows every term also offers :meth:`Barrier.metric`: a function with the
same zero level set whose gradient has (about) unit norm, in metres -- the signed
distance for a disc (``r - |p - c|``), ``min(a, b) (1 - ||p - c||_M)`` for an ellipse,
``d_conn - |p_j - p_i|`` for connectivity -- so FCBF rates are speeds in m/s and can be
chosen against ``max_speed`` (DESIGN.md, "FCBF rate against the speed limit"). The
ellipse's has ``|grad| = 1`` on the minor axis and ``b/a`` on the major one; the goal rows
(:meth:`shields.problem.Problem._goal`) therefore use every metric through
``m / |grad m|`` and ``grad m / |grad m|`` (for the ellipse ``(1 - r) r / |M d|``, the
first-order signed distance, exact on both axes), so a goal rate is a speed along the
true direction; the metric itself (same sign and zero set as ``h``, ``|m|`` at most the
distance) is what observations and shaping read. ``bounded``
says whether that function is bounded above on the plane (Theorem 1's ``h_i < M_i``).

Every row also carries ``curvature``: an upper bound on the largest eigenvalue of
``-Hessian(h_r)`` over the points it involves (0 where ``h_r`` is convex), and
``robots_per_row``. ``shields.cbf`` uses both for the discrete-time margin that keeps
``h(x') >= (1 - alpha dt) h(x)`` exact under a zero-order hold (DESIGN.md, "Discrete time").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

__all__ = [
    "Barrier",
    "KernelRows",
    "Disc",
    "Ellipse",
    "Connectivity",
    "PairDistance",
    "Arena",
    "Halfplane",
    "Negated",
]


class KernelRows(NamedTuple):
    """A term's rows on a compiled point kernel of its own (a shape that is not quadratic).

    ``fn(prm, px, py, metric) -> (v, dv/dx, dv/dy)`` is a :func:`shields.jit.kernel`
    (typically ``@kernel(inline="always")``) giving, for one row at the point
    ``(px, py)`` of robot ``rob[r]`` with parameters ``prm[r]``, the barrier value
    ``v`` (``metric`` False) or its distance-like metric (True) and its gradient; row
    ``r`` is ``sgn[r] * v``. :class:`shields.fast.RowSet` puts these rows into its row
    table beside the quadratic ones, so every row of a set, whatever its shape, is
    evaluated in the same compiled call (:mod:`shields.rowkernels`: the kernel is
    reached through a pointer, compiled once for
    :data:`shields.rowkernels.POINT_SIGNATURE`; no registration needed).
    """

    fn: Callable
    prm: np.ndarray  # (k, p) float64
    rob: np.ndarray  # (k,) intp
    sgn: np.ndarray  # (k,) float64, +-1


class Barrier:
    """Base class of a vectorised barrier term of ``k`` rows.

    Subclasses set ``names`` (k,), ``curvature`` (k,), ``neg_curvature`` (k,) (the bound
    for ``-h``), ``robots_per_row`` (k,), ``robots`` (indices each row touches, used for
    sparsity) and implement :meth:`evaluate`. For the compiled hot path a term offers
    either :meth:`quadratic_rows` (a quadratic form, see :mod:`shields.fast`) or
    :meth:`kernel_rows` (its own compiled point kernel); a term with neither is evaluated
    through :meth:`evaluate` / :meth:`metric` (correct, slower).
    """

    def quadratic_rows(self, metric: bool) -> list[tuple] | None:
        """Per row, the parameters ``(a, b, w, cx, cy, m00, m01, m11, c0, e, d1, s)`` of
        the quadratic form of :mod:`shields.fast` (``metric``: of the distance-like
        metric), or None when the term is not of that form.
        """
        return None

    def kernel_rows(self) -> KernelRows | None:
        """The term's rows on its own compiled point kernel (:class:`KernelRows`), or None."""
        return None

    names: tuple[str, ...]
    curvature: np.ndarray
    neg_curvature: np.ndarray
    robots_per_row: np.ndarray

    @property
    def k(self) -> int:
        """Number of rows."""
        return len(self.names)

    def evaluate(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values (k,) and Jacobians (k, N, 2) at the points ``P`` (N, 2), metres."""
        raise NotImplementedError

    def value(self, P: np.ndarray) -> np.ndarray:
        """Values (k,) only; subclasses override when cheaper than :meth:`evaluate`."""
        return self.evaluate(P)[0]

    def negated(self) -> Barrier:
        """The term with ``h -> -h`` (the negated literal)."""
        return Negated(self)

    bounded: np.ndarray
    neg_bounded: np.ndarray

    def metric(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance-like values (k,) in metres and Jacobians (k, N, 2) for FCBF rows.

        The default divides ``h`` and ``J`` by the gradient norm, which is exact only for
        linear terms (constant gradient); every nonlinear subclass overrides it with an
        exact distance-like function and its Jacobian.
        """
        h, J = self.evaluate(P)
        g = np.sqrt(np.einsum("kij,kij->k", J, J))
        g = np.maximum(g, 1e-9)
        return h / g, J / g[:, None, None]

    def metric_value(self, P: np.ndarray) -> np.ndarray:
        """The values (k,) of :meth:`metric` only (subclasses override when cheaper)."""
        return self.metric(P)[0]


class Negated(Barrier):
    """``-h`` of another term; Jacobians and curvature bounds follow."""

    def __init__(self, inner: Barrier, names: Sequence[str] | None = None):
        self.inner = inner
        self.names = tuple(names) if names is not None else tuple("!" + n for n in inner.names)
        self.curvature = inner.neg_curvature
        self.neg_curvature = inner.curvature
        self.robots_per_row = inner.robots_per_row

    def evaluate(self, P):
        h, J = self.inner.evaluate(P)
        return -h, -J

    def value(self, P):
        return -self.inner.value(P)

    def negated(self) -> Barrier:
        return self.inner

    def quadratic_rows(self, metric):
        rows = self.inner.quadratic_rows(metric)
        return None if rows is None else [r[:11] + (-r[11],) for r in rows]

    def kernel_rows(self):
        kr = self.inner.kernel_rows()
        return None if kr is None else kr._replace(sgn=-kr.sgn)

    @property
    def bounded(self):
        return self.inner.neg_bounded

    @property
    def neg_bounded(self):
        return self.inner.bounded

    def metric(self, P):
        m, J = self.inner.metric(P)
        return -m, -J

    def metric_value(self, P):
        return -self.inner.metric_value(P)


def _one(name: str, curv: float, neg_curv: float, n_robots: int):
    return (name,), np.array([curv]), np.array([neg_curv]), np.array([n_robots])


def _unit(d: np.ndarray) -> tuple[float, np.ndarray]:
    n = float(np.hypot(d[0], d[1]))
    return n, (d / n if n > 1e-12 else np.zeros(2))


class Disc(Barrier):
    """``h = r^2 - |p_i - c|^2``: robot ``i`` inside the disc (centre m, radius m)."""

    def __init__(self, robot: int, center: Sequence[float], radius: float, name: str = "disc"):
        self.robot = int(robot)
        self.center = np.asarray(center, dtype=float).reshape(2)
        self.radius = float(radius)
        if not self.radius > 0:
            raise ValueError(f"disc radius must be > 0 m, got {radius!r}")
        self.names, self.curvature, self.neg_curvature, self.robots_per_row = _one(
            name, 2.0, 0.0, 1
        )

    def value(self, P):
        d = P[self.robot] - self.center
        return np.array([self.radius**2 - d @ d])

    def evaluate(self, P):
        d = P[self.robot] - self.center
        J = np.zeros((1,) + P.shape)
        J[0, self.robot] = -2.0 * d
        return np.array([self.radius**2 - d @ d]), J

    bounded = np.array([True])
    neg_bounded = np.array([False])

    def quadratic_rows(self, metric):
        cx, cy = (float(v) for v in self.center)
        if metric:
            r2 = self.radius**2
            return [(self.robot, self.robot, 0.0, cx, cy, 1.0 / r2, 0.0, 1.0 / r2, self.radius,
                     0.0, 0.0, 1.0)]
        return [(self.robot, self.robot, 0.0, cx, cy, 1.0, 0.0, 1.0, self.radius**2, 0.0, 0.0,
                 1.0)]

    def metric(self, P):
        n, e = _unit(P[self.robot] - self.center)
        J = np.zeros((1,) + P.shape)
        J[0, self.robot] = -e
        return np.array([self.radius - n]), J


class Ellipse(Barrier):
    """``h = 1 - (p_i-c)^T M (p_i-c)``, ``M = R diag(1/a^2, 1/b^2) R^T``.

    ``axes = (a, b)`` are the semi-axes in metres, ``angle`` the rotation in radians.
    """

    def __init__(
        self,
        robot: int,
        center: Sequence[float],
        axes: Sequence[float],
        angle: float = 0.0,
        name: str = "ellipse",
    ):
        self.robot = int(robot)
        self.center = np.asarray(center, dtype=float).reshape(2)
        a, b = (float(v) for v in axes)
        if not (a > 0 and b > 0):
            raise ValueError(f"ellipse axes must both be > 0 m, got {tuple(axes)!r}")
        c, s = np.cos(angle), np.sin(angle)
        R = np.array([[c, -s], [s, c]])
        self.M = R @ np.diag([1.0 / a**2, 1.0 / b**2]) @ R.T
        self._scale = min(a, b)
        self.names, self.curvature, self.neg_curvature, self.robots_per_row = _one(
            name, 2.0 / min(a, b) ** 2, 0.0, 1
        )

    def value(self, P):
        d = P[self.robot] - self.center
        return np.array([1.0 - d @ self.M @ d])

    def evaluate(self, P):
        d = P[self.robot] - self.center
        Md = self.M @ d
        J = np.zeros((1,) + P.shape)
        J[0, self.robot] = -2.0 * Md
        return np.array([1.0 - d @ Md]), J

    bounded = np.array([True])
    neg_bounded = np.array([False])

    def quadratic_rows(self, metric):
        cx, cy = (float(v) for v in self.center)
        M = 0.5 * (self.M + self.M.T)
        c0 = self._scale if metric else 1.0
        return [(self.robot, self.robot, 0.0, cx, cy, M[0, 0], M[0, 1], M[1, 1], c0, 0.0, 0.0,
                 1.0)]

    def metric(self, P):
        d = P[self.robot] - self.center
        Md = self.M @ d
        r = float(np.sqrt(max(d @ Md, 0.0)))
        J = np.zeros((1,) + P.shape)
        if r > 1e-12:
            J[0, self.robot] = -self._scale * Md / r
        return np.array([self._scale * (1.0 - r)]), J


class Connectivity(Barrier):
    """Eqs. (31)-(32): ``h = (p_j^x + delta1)^2 + delta2 - |p_j - p_i|^2``.

    The allowed distance ``d_conn = sqrt((p_j^x + delta1)^2 + delta2)`` (m) shrinks to
    ``sqrt(delta2)`` where robot ``j`` is at ``x = -delta1``: the corridor of poor
    connectivity. ``delta1`` in m, ``delta2`` in m^2.
    """

    def __init__(self, i: int, j: int, delta1: float, delta2: float, name: str = "conn"):
        if i == j:
            raise ValueError("connectivity needs two different robots")
        if not delta2 > 0:
            raise ValueError(f"connectivity delta2 must be > 0 m^2, got {delta2!r}")
        self.i, self.j = int(i), int(j)
        self.delta1, self.delta2 = float(delta1), float(delta2)
        self.names, self.curvature, self.neg_curvature, self.robots_per_row = _one(
            name, 4.0, 2.0, 2
        )

    def value(self, P):
        d = P[self.j] - P[self.i]
        return np.array([(P[self.j, 0] + self.delta1) ** 2 + self.delta2 - d @ d])

    def evaluate(self, P):
        d = P[self.j] - P[self.i]
        J = np.zeros((1,) + P.shape)
        J[0, self.i] = 2.0 * d
        J[0, self.j] = -2.0 * d
        J[0, self.j, 0] += 2.0 * (P[self.j, 0] + self.delta1)
        h = (P[self.j, 0] + self.delta1) ** 2 + self.delta2 - d @ d
        return np.array([h]), J

    bounded = np.array([False])
    neg_bounded = np.array([False])

    def quadratic_rows(self, metric):
        if metric:
            return None
        return [(self.j, self.i, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0, self.delta2, 1.0, self.delta1, 1.0)]

    def metric_value(self, P):
        (xi, yi), (xj, yj) = P[self.i].tolist(), P[self.j].tolist()
        xs = xj + self.delta1
        return np.array([math.sqrt(xs * xs + self.delta2) - math.hypot(xj - xi, yj - yi)])

    def metric(self, P):
        xs = P[self.j, 0] + self.delta1
        dc = float(np.sqrt(xs**2 + self.delta2))
        n, e = _unit(P[self.j] - P[self.i])
        J = np.zeros((1,) + P.shape)
        J[0, self.i] = e
        J[0, self.j] = -e
        J[0, self.j, 0] += xs / dc
        return np.array([dc - n]), J


class PairDistance(Barrier):
    """``h_r = |p_i - p_j|^2 - d^2`` for each pair ``(i, j)`` of ``pairs`` (collisions)."""

    def __init__(self, pairs: np.ndarray, distance: float, names: Sequence[str] | None = None):
        self.pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
        self.distance = float(distance)
        k = len(self.pairs)
        self.names = (
            tuple(names) if names is not None else tuple(f"dist{i}-{j}" for i, j in self.pairs)
        )
        self.curvature = np.zeros(k)
        self.neg_curvature = np.full(k, 4.0)
        self.robots_per_row = np.full(k, 2)
        self._rows = np.arange(k)
        self.bounded = np.zeros(k, dtype=bool)
        self.neg_bounded = np.ones(k, dtype=bool)

    @classmethod
    def all_pairs(cls, n: int, distance: float, robot_names: Sequence[str] | None = None):
        """Every unordered pair of ``n`` robots."""
        i, j = np.triu_indices(n, 1)
        names = None
        if robot_names is not None:
            names = [f"dist({robot_names[a]},{robot_names[b]})" for a, b in zip(i, j, strict=True)]
        return cls(np.stack([i, j], axis=1), distance, names)

    def quadratic_rows(self, metric):
        if metric:
            return None
        d2 = self.distance**2
        return [(int(i), int(j), 1.0, 0.0, 0.0, 1.0, 0.0, 1.0, d2, 0.0, 0.0, -1.0)
                for i, j in self.pairs]

    def value(self, P):
        d = P[self.pairs[:, 0]] - P[self.pairs[:, 1]]
        return np.einsum("ij,ij->i", d, d) - self.distance**2

    def evaluate(self, P):
        d = P[self.pairs[:, 0]] - P[self.pairs[:, 1]]
        J = np.zeros((len(self.pairs),) + P.shape)
        J[self._rows, self.pairs[:, 0]] = 2.0 * d
        J[self._rows, self.pairs[:, 1]] = -2.0 * d
        return np.einsum("ij,ij->i", d, d) - self.distance**2, J

    def metric(self, P):
        """``|p_i - p_j| - d`` (m) per pair, with its exact Jacobian."""
        d = P[self.pairs[:, 0]] - P[self.pairs[:, 1]]
        n = np.hypot(d[:, 0], d[:, 1])
        e = d / np.maximum(n, 1e-12)[:, None]
        J = np.zeros((len(self.pairs),) + P.shape)
        J[self._rows, self.pairs[:, 0]] = e
        J[self._rows, self.pairs[:, 1]] = -e
        return n - self.distance, J


class Halfplane(Barrier):
    """``h = n . p_i - offset`` (linear; ``n`` need not be a unit vector)."""

    def __init__(self, robot: int, normal: Sequence[float], offset: float, name: str = "half"):
        self.robot = int(robot)
        self.normal = np.asarray(normal, dtype=float).reshape(2)
        self.offset = float(offset)
        self.names, self.curvature, self.neg_curvature, self.robots_per_row = _one(
            name, 0.0, 0.0, 1
        )
        self.bounded = np.array([False])
        self.neg_bounded = np.array([False])

    def value(self, P):
        return np.array([self.normal @ P[self.robot] - self.offset])

    def evaluate(self, P):
        J = np.zeros((1,) + P.shape)
        J[0, self.robot] = self.normal
        return self.value(P), J


class Arena(Barrier):
    """The four walls for each robot: rows ``x - xmin, xmax - x, y - ymin, ymax - y`` (m).

    Row ``4 i + w`` is wall ``w`` of robot ``i``. Linear, so ``curvature = 0``.
    """

    def __init__(self, n: int, bounds: Sequence[float], robot_names: Sequence[str] | None = None):
        xmin, xmax, ymin, ymax = (float(b) for b in bounds)
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"arena must be [xmin, xmax, ymin, ymax] with min < max, got {bounds}")
        self.n = int(n)
        self.bounds = (xmin, xmax, ymin, ymax)
        names = robot_names or [f"r{i}" for i in range(n)]
        walls = ("xmin", "xmax", "ymin", "ymax")
        self.names = tuple(f"wall_{w}({r})" for r in names for w in walls)
        self.curvature = np.zeros(4 * n)
        self.neg_curvature = np.zeros(4 * n)
        self.robots_per_row = np.ones(4 * n, dtype=int)
        self.bounded = np.zeros(4 * n, dtype=bool)
        self.neg_bounded = np.zeros(4 * n, dtype=bool)
        self._sign = np.array([1.0, -1.0, 1.0, -1.0])
        self._off = np.array([-xmin, xmax, -ymin, ymax])
        self._axis = np.array([0, 0, 1, 1])

    def value(self, P):
        return (self._sign * P[:, self._axis] + self._off).reshape(-1)

    def evaluate(self, P):
        n = P.shape[0]
        J = np.zeros((n, 4, n, 2))
        idx = np.arange(n)
        for w in range(4):
            J[idx, w, idx, self._axis[w]] = self._sign[w]
        return self.value(P), J.reshape(4 * n, n, 2)
