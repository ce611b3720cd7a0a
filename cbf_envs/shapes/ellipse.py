"""``shape = "ellipse"``: ``center``, ``axes = [a, b]`` (semi-axes), ``angle`` (rad);
``h = 1 - (p-c)^T R diag(1/a^2, 1/b^2) R^T (p-c)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbf_envs.schema import ScenarioError, bounded, num, vec
from cbf_envs.shapes.base import Shape, register_shape
from shields import barriers

__all__ = ["Ellipse"]


@register_shape
@dataclass(frozen=True)
class Ellipse(Shape):
    """An ellipse (metres, radians). Barrier :class:`shields.barriers.Ellipse`."""

    center: tuple[float, float]
    axes: tuple[float, float]
    angle: float = 0.0

    kind = "ellipse"
    keys = ("axes", "angle")

    @classmethod
    def parse(cls, table, where):
        ax = vec(table, "axes", where, 2)
        if min(ax) <= 0:
            raise ScenarioError(f"{where}: 'axes' must both be > 0, got {list(ax)}")
        for v in ax:
            bounded(v, "axes", where)
        return cls(vec(table, "center", where, 2), ax, num(table, "angle", where, 0.0))

    def barrier(self, robot, name):
        return barriers.Ellipse(robot, self.center, self.axes, self.angle, name=name)

    def half_extent(self):
        (a, b), co, si = self.axes, math.cos(self.angle), math.sin(self.angle)
        return (math.hypot(a * co, b * si), math.hypot(a * si, b * co))

    def reach(self):
        return max(self.axes)

    def distance(self, pts):
        """``min(a, b) * (1 - s)``, ``s`` the ellipse's scaled radius: exact on a circle,
        a lower bound of the distance outside.
        """
        d = np.asarray(pts, float) - self.center
        (a, b), c, s = self.axes, math.cos(self.angle), math.sin(self.angle)
        u = (d[..., 0] * c + d[..., 1] * s) / a
        v = (-d[..., 0] * s + d[..., 1] * c) / b
        return min(a, b) * (1.0 - np.sqrt(u * u + v * v))

    def inradius(self):
        return min(self.axes)

    def label_offset(self):
        return 0.65 * max(self.axes)

    def patch(self, **kw):
        from matplotlib.patches import Ellipse as EllipsePatch

        a, b = self.axes
        return EllipsePatch(self.center, 2 * a, 2 * b, angle=math.degrees(self.angle), **kw)

    def table(self):
        return {"axes": list(self.axes), "angle": self.angle}
