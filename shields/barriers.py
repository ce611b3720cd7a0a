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


# -- the concrete terms, one module per kind (each imports Barrier, above) ------------------
from shields.pairbarriers import Connectivity, PairDistance  # noqa: E402
from shields.regionbarriers import Arena, Disc, Ellipse, Halfplane  # noqa: E402
