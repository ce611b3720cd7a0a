"""The region terms of :mod:`shields.barriers` (re-exported there): one robot's point
against a fixed set -- :class:`Disc`, :class:`Ellipse`, :class:`Halfplane` -- and the
arena walls (:class:`Arena`). The shapes' formulas are in :mod:`shields.barriers`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from shields.barriers import Barrier, _one, _unit

__all__ = ["Disc", "Ellipse", "Halfplane", "Arena"]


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
