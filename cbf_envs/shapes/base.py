"""The :class:`Shape` protocol and the shape table (see :mod:`cbf_envs.shapes`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from cbf_envs.bounds import BOUNDS, Bound, short
from cbf_envs.schema import ScenarioError, bounded, vec
from shields.barriers import Barrier

__all__ = ["Shape", "SHAPES", "register_shape", "available_shapes", "shape_from_table"]


class Shape:
    """A planar region's geometry (metres, radians). Subclasses are frozen dataclasses
    with a ``center`` field and set the class attributes below.

    Class attributes
    ----------------
    kind : str
        The TOML name (``shape = kind``).
    keys : tuple of str
        The table's keys besides ``shape`` and ``center``.
    bounds : dict of str to Bound
        The documented bounds of those keys, added to :data:`cbf_envs.bounds.BOUNDS`
        (``cbf-envs show`` prints them) when the shape is registered.
    """

    kind: ClassVar[str] = ""
    keys: ClassVar[tuple[str, ...]] = ()
    bounds: ClassVar[dict[str, Bound]] = {}
    center: tuple[float, float]

    @classmethod
    def parse(cls, table: Mapping, where: str) -> Shape:
        """The shape of a ``[regions.X]`` table whose ``center`` and keys are checked."""
        raise NotImplementedError

    def barrier(self, robot: int, name: str) -> Barrier:
        """``h(p)`` of robot ``robot``'s labelled point: ``>= 0`` inside (with
        :meth:`Barrier.metric`, the distance-like goal function of the same zero set).
        """
        raise NotImplementedError

    def half_extent(self) -> tuple[float, float]:
        """Half width and half height (m) of the axis-aligned bounding box."""
        raise NotImplementedError

    def reach(self) -> float:
        """Radius (m) of a circle about the centre that holds the region."""
        hx, hy = self.half_extent()
        return math.hypot(hx, hy)

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """Signed distance-like value (m, > 0 inside) at points ``pts`` (..., 2): exact or
        a lower bound of the Euclidean distance to the boundary outside (the grid planner,
        :mod:`cbf_envs.grid`, keeps clear of unsafe regions by it).
        """
        raise NotImplementedError(
            f"shape {self.kind!r} has no distance(): the planner (cbf_envs.grid) needs it; "
            "add it to the shape's class")

    def inradius(self) -> float:
        """Radius (m) of the largest disc inside the region (how deep a goal can be)."""
        raise NotImplementedError(
            f"shape {self.kind!r} has no inradius(): the planner needs it; add it to the "
            "shape's class")

    def label_offset(self) -> float:
        """How far (m) from the centre a label moves to leave a nested region visible."""
        return 0.65 * max(self.half_extent())

    def patch(self, **kw):
        """A matplotlib patch of the region (``kw``: patch properties)."""
        raise NotImplementedError

    def table(self) -> dict[str, Any]:
        """The keys of the TOML table besides ``shape`` and ``center`` (``cbf-envs show``)."""
        raise NotImplementedError

    def to_table(self) -> dict[str, Any]:
        return {"shape": self.kind, "center": list(self.center)} | self.table()

    def contains(self, p) -> bool:
        """Whether the point ``p`` (2,) is in the region (``h >= 0``)."""
        P = np.asarray(p, dtype=float).reshape(1, 2)
        return bool(self.barrier(0, "_").value(P)[0] >= 0)


#: shape name -> class (:func:`register_shape`)
SHAPES: dict[str, type[Shape]] = {}


def register_shape(cls: type[Shape]) -> type[Shape]:
    """Make ``shape = cls.kind`` loadable; its bounds join :data:`cbf_envs.bounds.BOUNDS`.

    Raises ValueError for an empty name, a name taken by another class, or a bound that
    contradicts one already documented under the same key.
    """
    if not (isinstance(cls, type) and issubclass(cls, Shape)) or not cls.kind:
        raise ValueError(f"a shape is a Shape subclass with a non-empty 'kind', got {cls!r}")
    if SHAPES.get(cls.kind, cls) is not cls:
        raise ValueError(f"shape {cls.kind!r} is already registered ({SHAPES[cls.kind]!r})")
    for k, b in cls.bounds.items():
        if BOUNDS.get(k, b) != b:
            raise ValueError(f"shape {cls.kind!r}: bound of {k!r} {b} contradicts {BOUNDS[k]}")
        BOUNDS[k] = b
    SHAPES[cls.kind] = cls
    return cls


def available_shapes() -> list[str]:
    """The registered shape names."""
    return sorted(SHAPES)


def shape_from_table(table: Mapping, where: str) -> Shape:
    """Check a ``[regions.X]`` table and build its shape (ScenarioError naming the key)."""
    kind = table.get("shape")
    cls = SHAPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ScenarioError(f"{where}: unknown shape {short(kind)}; use one of "
                            f"{', '.join(repr(k) for k in available_shapes())}")
    extra = set(table) - {"shape", "center", *cls.keys}
    if extra:
        raise ScenarioError(
            f"{where}: unknown key(s) {short(sorted(map(str, extra)))} for "
            f"{'an' if kind[0] in 'aeiou' else 'a'} {kind}; "
            f"allowed: {sorted({'shape', 'center', *cls.keys})}"
        )
    c = vec(table, "center", where, 2)
    for v in c:
        bounded(v, "center", where)
    return cls.parse(table, where)
