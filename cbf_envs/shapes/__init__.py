"""Region shapes: a table from the TOML ``shape = "..."`` to one class per shape.

A shape class (a subclass of :class:`Shape`, one file each) owns everything about its
shape: the keys of its ``[regions.X]`` table and their bounds (:meth:`Shape.from_table`,
errors through :mod:`cbf_envs.schema`), its barrier ``h`` and distance-like goal metric
with their compiled form (:meth:`Shape.barrier`, a :class:`shields.barriers.Barrier`
offering :meth:`~shields.barriers.Barrier.quadratic_rows` or
:meth:`~shields.barriers.Barrier.kernel_rows`, a compiled point kernel that
:class:`shields.fast.RowSet` calls in the same compiled call as the quadratic rows),
its extent (arena check, random maps, label placement) and its drawing
(:meth:`Shape.patch`). Nothing outside the class switches on the shape's name.

Adding a shape: write ``cbf_envs/shapes/<name>.py`` with the class decorated by
``@register_shape``, and add its module to the import line below (or import your own
module before loading a scenario that uses it).
"""

from __future__ import annotations

from cbf_envs.shapes import disc, ellipse, rectangle  # noqa: F401  (each registers its shape)
from cbf_envs.shapes.base import SHAPES, Shape, available_shapes, register_shape, shape_from_table

__all__ = ["SHAPES", "Shape", "available_shapes", "register_shape", "shape_from_table"]
