"""The pairwise terms of :mod:`shields.barriers` (re-exported there): two robots' points
against each other -- :class:`Connectivity` (eqs. (31)-(32)) and :class:`PairDistance`
(collision avoidance). The formulas are in :mod:`shields.barriers`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from shields.barriers import Barrier, _one, _unit

__all__ = ["Connectivity", "PairDistance"]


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
