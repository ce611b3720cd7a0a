"""``shape = "disc"``: ``center``, ``radius``; ``h = r^2 - |p - c|^2`` (m^2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbf_envs.schema import num, vec
from cbf_envs.shapes.base import Shape, register_shape
from shields import barriers

__all__ = ["Disc"]


@register_shape
@dataclass(frozen=True)
class Disc(Shape):
    """A disc (metres). Barrier :class:`shields.barriers.Disc`, metric ``r - |p - c|``."""

    center: tuple[float, float]
    radius: float

    kind = "disc"
    keys = ("radius",)

    @classmethod
    def parse(cls, table, where):
        return cls(vec(table, "center", where, 2), num(table, "radius", where, positive=True))

    def barrier(self, robot, name):
        return barriers.Disc(robot, self.center, self.radius, name=name)

    def half_extent(self):
        return (self.radius, self.radius)

    def reach(self):
        return self.radius

    def distance(self, pts):
        return self.radius - np.linalg.norm(np.asarray(pts, float) - self.center, axis=-1)

    def inradius(self):
        return self.radius

    def patch(self, **kw):
        from matplotlib.patches import Circle

        return Circle(self.center, self.radius, **kw)

    def table(self):
        return {"radius": self.radius}
