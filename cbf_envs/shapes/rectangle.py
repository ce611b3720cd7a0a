"""``shape = "rectangle"``: ``center``, ``size = [w, h]``, ``angle`` (rad), optional
``corner_radius`` (m, default :data:`DEFAULT_CORNER_RADIUS`, at most ``min(w, h) / 2``).

The region is the rectangle of width ``w`` and height ``h`` (metres, rotated by
``angle`` about its centre) with corners rounded to the radius ``rc``: the points within
``rc`` of the *inner* rectangle ``B`` of half sizes ``(w/2 - rc, h/2 - rc)``. With
``d_B(p)`` the distance from ``p`` to ``B`` (0 inside ``B``):

* the proposition's barrier is ``h = rc^2 - d_B(p)^2`` (m^2; a disc's ``r^2 - |p - c|^2``
  is the case ``B`` = a point). ``d_B^2`` is convex with a 2-Lipschitz gradient
  ``2 (p - proj_B p)``, so ``-h`` is convex (``neg_curvature = 0``: the discrete-time
  margin of an *unsafe* rectangle is exact without any margin) and ``h`` is concave with
  ``-Hessian(h) <= 2 I`` (``curvature = 2``, the disc's: the margin of a rectangle one
  must stay in), whatever the corner radius -- the rows of :mod:`shields.cbf` keep
  ``h(x') >= (1 - alpha dt) h(x)`` at every sample;
* the goal metric is ``m = -sdf(p)``, the signed distance to the boundary (m, > 0
  inside): ``rc - d_B`` outside ``B`` and ``rc + depth`` inside it, same zero set as
  ``h``, gradient of norm 1 everywhere except on the medial axis of ``B`` (deep inside,
  where the goal already holds).

Why a corner radius (and why it must be > 0): for a sharp rectangle ``B`` would be the
whole rectangle and ``h = -d_B^2 <= 0`` would vanish on all of it: the negated literal
``-h >= 0`` would hold inside too, so an unsafe set could be entered. Any ``rc > 0``
makes ``{h >= 0}`` the rounded rectangle and ``{-h >= 0}`` its closed complement; the
bound keeps ``rc >= 1 mm`` so the values inside (``rc^2``) stay far above the violation
tolerance of 1e-9 m^2. The curvature bound does not depend on ``rc``.

Compiled form: :func:`rect_point`, the point kernel of one row
(:class:`shields.barriers.KernelRows`); a :class:`shields.fast.RowSet` evaluates the
rectangle rows in the same compiled call as its other rows. :class:`RoundedRectangle`'s
numpy methods are its reference (tests compare them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbf_envs.bounds import Bound
from cbf_envs.schema import ScenarioError, bounded, num, vec
from cbf_envs.shapes.base import Shape, register_shape
from shields.barriers import Barrier, KernelRows
from shields.jit import kernel

__all__ = ["Rectangle", "RoundedRectangle", "rect_point", "DEFAULT_CORNER_RADIUS"]

DEFAULT_CORNER_RADIUS = 0.02  # m (capped at min(w, h) / 2)


@kernel(inline="always")
def rect_point(prm, px, py, metric):  # pragma: no cover - compiled
    """The point kernel (:class:`shields.barriers.KernelRows`) of a rectangle row:
    ``(v, dv/dx, dv/dy)`` at ``(px, py)``, ``v`` = ``h`` or (``metric``) ``-sdf``;
    ``prm = (cx, cy, cos, sin, bx, by, rc)``.
    """
    dx, dy = px - prm[0], py - prm[1]
    co, si, rc = prm[2], prm[3], prm[6]
    qx = co * dx + si * dy
    qy = co * dy - si * dx
    ax = abs(qx) - prm[4]
    ay = abs(qy) - prm[5]
    sx = 1.0 if qx >= 0.0 else -1.0
    sy = 1.0 if qy >= 0.0 else -1.0
    ox = 0.0 if ax <= 0.0 else sx * ax  # (a NaN point stays NaN)
    oy = 0.0 if ay <= 0.0 else sy * ay
    d2 = ox * ox + oy * oy
    if not metric:
        v, lx, ly = rc * rc - d2, -2.0 * ox, -2.0 * oy
    elif d2 > 0.0:
        d = math.sqrt(d2)
        v, lx, ly = rc - d, -ox / d, -oy / d
    elif ax >= ay:  # inside B: the nearest side is an x side
        v, lx, ly = rc - ax, -sx, 0.0
    else:
        v, lx, ly = rc - ay, 0.0, -sy
    return v, co * lx - si * ly, si * lx + co * ly



class RoundedRectangle(Barrier):
    """``h = rc^2 - d_B(p_i)^2`` of robot ``i``'s point (module docstring); metres, rad."""

    def __init__(self, robot: int, center, size, angle: float = 0.0,
                 corner_radius: float = DEFAULT_CORNER_RADIUS, name: str = "rectangle"):
        w, hh = (float(v) for v in size)
        rc = float(corner_radius)
        if not (w > 0 and hh > 0 and 0 < rc <= min(w, hh) / 2):
            raise ValueError(f"rectangle needs size > 0 and 0 < corner_radius <= min(size)/2 "
                             f"(m), got size {tuple(size)!r}, corner_radius {corner_radius!r}")
        self.robot = int(robot)
        self.center = np.asarray(center, dtype=float).reshape(2)
        self.angle = float(angle)
        self.R = np.array([[math.cos(angle), -math.sin(angle)],
                           [math.sin(angle), math.cos(angle)]])
        self.b = np.array([w / 2 - rc, hh / 2 - rc])
        self.rc = rc
        self.prm = np.array([[*self.center, self.R[0, 0], self.R[1, 0], *self.b, rc]])
        self.names = (name,)
        self.curvature, self.neg_curvature = np.array([2.0]), np.array([0.0])
        self.robots_per_row = np.array([1])

    bounded = np.array([True])
    neg_bounded = np.array([False])

    def _local(self, P):
        q = self.R.T @ (P[self.robot] - self.center)
        a = np.abs(q) - self.b
        o = np.where(a > 0, np.sign(q) * a, 0.0)  # p - proj_B p, in the rectangle's frame
        return q, a, o

    def _jac(self, P, g_local):
        J = np.zeros((1,) + P.shape)
        J[0, self.robot] = self.R @ g_local
        return J

    def evaluate(self, P):
        _, _, o = self._local(P)
        return np.array([self.rc**2 - o @ o]), self._jac(P, -2.0 * o)

    def metric(self, P):
        q, a, o = self._local(P)
        d = float(np.hypot(*o))
        if d > 0:
            return np.array([self.rc - d]), self._jac(P, -o / d)
        k = int(a[1] > a[0])
        g = np.zeros(2)
        g[k] = -1.0 if q[k] >= 0 else 1.0
        return np.array([self.rc - a[k]]), self._jac(P, g)

    def kernel_rows(self):
        return KernelRows(rect_point, self.prm, np.array([self.robot], dtype=np.intp),
                          np.ones(1))


@register_shape
@dataclass(frozen=True)
class Rectangle(Shape):
    """A rectangle with rounded corners (see the module docstring)."""

    center: tuple[float, float]
    size: tuple[float, float]
    angle: float = 0.0
    corner_radius: float = DEFAULT_CORNER_RADIUS

    kind = "rectangle"
    keys = ("size", "angle", "corner_radius")
    bounds = {
        "size": Bound(2e-3, 200.0, "m", "rectangle width and height"),
        "corner_radius": Bound(1e-3, 100.0, "m", "rectangle corner radius, <= min(size) / 2"),
    }

    @classmethod
    def parse(cls, table, where):
        size = vec(table, "size", where, 2)
        for v in size:
            bounded(v, "size", where)
        rc = num(table, "corner_radius", where, min(DEFAULT_CORNER_RADIUS, min(size) / 2))
        if rc > min(size) / 2:
            raise ScenarioError(f"{where}: 'corner_radius' = {rc:g} must be at most half the "
                                f"shorter side, {min(size) / 2:g} m; lower it")
        return cls(vec(table, "center", where, 2), size, num(table, "angle", where, 0.0), rc)

    def barrier(self, robot, name):
        return RoundedRectangle(robot, self.center, self.size, self.angle, self.corner_radius,
                                name=name)

    def half_extent(self):
        (w, h), co, si = self.size, abs(math.cos(self.angle)), abs(math.sin(self.angle))
        return (0.5 * (w * co + h * si), 0.5 * (w * si + h * co))

    def reach(self):
        return 0.5 * math.hypot(*self.size)

    def distance(self, pts):
        """The signed distance to the boundary, exact (``rc - d_B`` outside the inner
        rectangle ``B``, ``rc + depth`` inside it; see the module docstring).
        """
        d = np.asarray(pts, float) - self.center
        co, si = math.cos(self.angle), math.sin(self.angle)
        qx = np.abs(co * d[..., 0] + si * d[..., 1])
        qy = np.abs(co * d[..., 1] - si * d[..., 0])
        rc = self.corner_radius
        ax, ay = qx - (self.size[0] / 2 - rc), qy - (self.size[1] / 2 - rc)
        out = np.hypot(np.maximum(ax, 0.0), np.maximum(ay, 0.0))
        return rc - out - np.minimum(np.maximum(ax, ay), 0.0)

    def inradius(self):
        return min(self.size) / 2

    def outline(self, per_corner: int = 8) -> np.ndarray:
        """The boundary as a closed polygon (K, 2), metres."""
        (w, h), rc = self.size, self.corner_radius
        bx, by = w / 2 - rc, h / 2 - rc
        pts = []
        for k, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
            t = np.linspace(k * math.pi / 2, (k + 1) * math.pi / 2, per_corner)
            pts.append(np.stack([sx * bx + rc * np.cos(t), sy * by + rc * np.sin(t)], 1))
        q = np.concatenate(pts)
        co, si = math.cos(self.angle), math.sin(self.angle)
        return q @ np.array([[co, si], [-si, co]]) + np.asarray(self.center)

    def patch(self, **kw):
        from matplotlib.patches import Polygon

        return Polygon(self.outline(), closed=True, **kw)

    def table(self):
        return {"size": list(self.size), "angle": self.angle,
                "corner_radius": self.corner_radius}
