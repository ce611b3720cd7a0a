"""Scenarios: the TOML file of DESIGN.md -> a validated :class:`Scenario`.

A scenario names the robots and their dynamics, the regions, the named propositions
and the LTL_robotic task. Every ``robot.region`` pair is a proposition with
``h(x) = region.h(p_robot)`` (eq. (29) of the paper: ``pi_i^r`` holds iff robot ``i``'s
labelled point is in region ``r``); named propositions (``kind = "connectivity"``,
eqs. (31)-(32)) have their own barrier. :func:`load_scenario` accepts a built-in name
(``cbf-envs list``) or a path, and refuses bad input with a :class:`ScenarioError`
that names the key and says how to fix it: every numeric key has a documented bound
(:mod:`cbf_envs.bounds`, printed by ``cbf-envs show``), ``[cbf] alpha * dt < 1`` (the
discrete-time ZCBF guarantee), at most ``MAX_ROBOTS`` robots (what the shield's dense QP
can hold), names a spec can reference, no unknown keys in any table, and no region
entirely outside the arena.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from cbf_envs.bounds import short
from cbf_envs.lasso import Lasso, lasso_sequence
from cbf_envs.scenario_tables import (  # noqa: F401  (the loader's steps, one per TOML table)
    _cbf_params,
    _check_alpha_dt,
    _check_start,
    _named,
    _orders,
    _priority,
    _regions,
    _robots,
    _size,
    _spec,
    _world,
)
from cbf_envs.schema import ScenarioError, _bounded, _finite, _int, _keys, _num, _text, _vec  # noqa: F401
from cbf_envs.shapes import Shape
from cbf_envs.spec import Literal, Spec, parse_spec
from shields.barriers import Arena, Barrier, Connectivity, PairDistance
from shields.dynamics import (
    Dynamics,
    dynamics_class,
    make_dynamics,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "Scenario",
    "Region",
    "ScenarioError",
    "CBFParams",
    "load_scenario",
    "builtin_scenarios",
    "scenario_from_dict",
]


@dataclass(frozen=True)
class CBFParams:
    """Controller constants (``[cbf]`` table). Rates are m/s (goal rows use distance-
    like barriers, see ``shields.barriers``).
    """

    gamma: float = 0.15  # FCBF gain, m/s^(1-rho)
    rho: float = 0.5  # FCBF exponent (individual rows / unbounded functions)
    alpha: float = 1.0  # ZCBF linear class-K gain, 1/s
    alpha_kind: str = "linear"  # or "cubic"
    composite: bool = True  # Theorem 1 composite FCBF for multi-literal goals
    solver: str = "daqp"  # QP backend (shields.available_solvers())
    relax: bool = True  # allow the relaxed QP of eq. (14)
    default_weight: float = 1.0  # slack weight of a literal with no [priority] entry
    wall_weight: float = 1e4  # slack weight of collision rows
    stall_steps: int = 300  # no progress on the current objective for this long -> stall


@dataclass(frozen=True)
class Region:
    """A named planar region; its geometry is a registered shape (:mod:`cbf_envs.shapes`).

    ``shape`` is the shape's TOML name; the shape's own fields (``radius`` of a disc,
    ``axes`` and ``angle`` of an ellipse, ...) read through the region.
    """

    name: str
    geometry: Shape

    @property
    def shape(self) -> str:
        return self.geometry.kind

    @property
    def center(self) -> tuple[float, float]:
        return self.geometry.center

    def __getattr__(self, key: str):
        if key.startswith("__") or key == "geometry":
            raise AttributeError(key)
        return getattr(self.geometry, key)

    def barrier(self, robot: int, name: str) -> Barrier:
        return self.geometry.barrier(robot, name)

    def contains(self, p: np.ndarray) -> bool:
        return self.geometry.contains(p)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Build barriers with :meth:`barrier` / :meth:`literal_barrier`."""

    name: str
    dynamics_kind: str
    dt: float
    max_steps: int
    arena: tuple[float, float, float, float]
    max_speed: float
    collision_distance: float
    projection_distance: float
    max_angular_speed: float
    spec_text: str
    robots: tuple[str, ...]
    starts: np.ndarray  # (N, d): x, y (, theta)
    regions: Mapping[str, Region]
    named: Mapping[str, dict]  # named propositions -> their table
    priority: Mapping[str, float]
    cbf: CBFParams = field(default_factory=CBFParams)
    description: str = ""
    reach_order: tuple[int, ...] | None = None
    recur_order: tuple[int, ...] | None = None
    source: str = ""
    limits: str = "ideal"  # input limits: "ideal" or "robotarium" (shields.dynamics)
    plant: str = "exact"  # or "robotarium": rps steps the robots (cbf_envs.robotarium)

    # -- derived ------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.robots)

    @property
    def spec(self) -> Spec:
        return parse_spec(self.spec_text)

    def lasso(self) -> Lasso:
        return lasso_sequence(self.spec, self.reach_order, self.recur_order)

    def make_dynamics(self) -> Dynamics:
        return make_dynamics(
            self.dynamics_kind, self.max_speed, self.projection_distance, self.max_angular_speed,
            self.dt, self.limits,
        )

    def initial_state(self) -> np.ndarray:
        """Joint state (N, d) at the start; headings default to 0 rad."""
        return np.array(self.starts, dtype=float)

    def robot_index(self, name: str) -> int:
        return self.robots.index(name)

    def propositions(self) -> list[str]:
        """Every proposition of the world: ``robot.region`` pairs, then named ones."""
        return [f"{r}.{g}" for r in self.robots for g in self.regions] + list(self.named)

    def barrier(self, prop: str) -> Barrier:
        """The barrier ``h_pi`` of a proposition (``[[pi]] = {h_pi >= 0}``)."""
        if prop in self.named:
            t = self.named[prop]
            i, j = (self.robot_index(r) for r in t["robots"])
            return Connectivity(i, j, float(t["delta1"]), float(t["delta2"]), name=prop)
        robot, _, region = prop.partition(".")
        if robot not in self.robots or region not in self.regions:
            raise ScenarioError(f"unknown proposition {prop!r} in scenario {self.name!r}")
        return self.regions[region].barrier(self.robot_index(robot), prop)

    def literal_barrier(self, lit: Literal) -> Barrier:
        """``h`` for a positive literal, ``-h`` for a negated one."""
        b = self.barrier(lit.prop)
        return b if lit.positive else b.negated()

    def collision_barrier(self) -> PairDistance | None:
        if self.collision_distance <= 0 or self.n < 2:
            return None
        return PairDistance.all_pairs(self.n, self.collision_distance, self.robots)

    def arena_barrier(self) -> Arena:
        return Arena(self.n, self.arena, self.robots)

    def weight(self, lit: Literal) -> float:
        return float(self.priority.get(str(lit), self.cbf.default_weight))

    def with_cbf(self, **changes: Any) -> Scenario:
        """A copy with some ``[cbf]`` constants changed, checked like a file's ``[cbf]``
        table (bounds, ``alpha * dt < 1``); the solver name is checked by the shield.
        """
        d = {k: getattr(self.cbf, k) for k in self.cbf.__dataclass_fields__} | changes
        d.pop("solver")
        where = self.source or self.name
        _check_alpha_dt(_cbf_params(d, where), self.dt, where)
        return replace(self, cbf=replace(self.cbf, **changes))

    def to_dict(self) -> dict:
        """A TOML-shaped dict (what ``cbf-envs show`` prints)."""
        d: dict[str, Any] = {
            "name": self.name,
            "dynamics": self.dynamics_kind,
            "dt": self.dt,
            "max_steps": self.max_steps,
            "arena": list(self.arena),
            "max_speed": self.max_speed,
            "collision_distance": self.collision_distance,
            "spec": self.spec_text,
        }
        for k in dynamics_class(self.dynamics_kind).scenario_keys:  # the model's own keys
            d[k] = getattr(self, k)
        d["cbf"] = {k: getattr(self.cbf, k) for k in self.cbf.__dataclass_fields__}
        d["robots"] = [
            {"name": r, "start": [float(v) for v in s]}
            for r, s in zip(self.robots, self.starts, strict=True)
        ]
        d["regions"] = {g: reg.geometry.to_table() for g, reg in self.regions.items()}
        if self.named:
            d["propositions"] = {k: dict(v) for k, v in self.named.items()}
        if self.priority:
            d["priority"] = dict(self.priority)
        if self.plant != "exact":
            d["plant"] = self.plant
        return d


# -- loading ---------------------------------------------------------------------------

_TOP_KEYS = {
    "name", "description", "dynamics", "dt", "max_steps", "arena", "max_speed",
    "collision_distance", "projection_distance", "max_angular_speed", "spec", "cbf",
    "robots", "regions", "propositions", "priority", "reach_order", "recur_order", "limits",
    "plant",
}


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``cbf_envs/scenarios``."""
    d = resources.files("cbf_envs") / "scenarios"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, or a TOML file by path."""
    s = str(name_or_path)
    if not s.strip():
        raise ScenarioError(
            "the scenario path is empty; give a built-in name "
            f"({', '.join(builtin_scenarios())}) or a .toml file"
        )
    if "\0" in s:
        raise ScenarioError(f"scenario path {short(s)} contains a NUL character")
    if s in builtin_scenarios():
        text = (resources.files("cbf_envs") / "scenarios" / f"{s}.toml").read_text()
        source = f"builtin:{s}"
    else:
        p = Path(s)
        if not p.exists():
            raise ScenarioError(
                f"no scenario {s!r}: not a built-in ({', '.join(builtin_scenarios())}) "
                "and no such file"
            )
        if p.is_dir():
            raise ScenarioError(f"scenario path {s!r} is a directory; give a .toml file")
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError as e:
            raise ScenarioError(f"{s}: not a UTF-8 text file ({e.reason} at byte {e.start}); "
                                "give a TOML scenario file") from None
        source = str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: not valid TOML: {e}") from e
    except RecursionError:
        raise ScenarioError(f"{source}: not valid TOML for a scenario: arrays or tables "
                            "nested too deeply; a scenario nests at most 3 levels") from None
    return scenario_from_dict(data, source=source)


def scenario_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Validate a TOML-shaped dict (see DESIGN.md) and build a :class:`Scenario`.

    In steps: the top-level keys and the world (dynamics, period, arena, speeds and
    limits), the ``[cbf]`` constants, the robots, regions and named propositions, the
    spec and the names it uses, the priorities and lasso orders, and the start state.
    """
    where = source
    if not isinstance(data, Mapping):
        raise ScenarioError(f"{where}: a scenario must be a table (dict), got {short(data)}")
    _keys(data, _TOP_KEYS, where)
    world = _world(data, where)
    cbf = _cbf_params(data.get("cbf", {}), where)
    _check_alpha_dt(cbf, world["dt"], where)
    robots, starts = _robots(data, where, dynamics_class(world["dynamics_kind"]).STATE_DIM,
                             world["arena"])
    regions = _regions(data.get("regions", {}), where, world["arena"])
    named = _named(data.get("propositions", {}), where, robots, regions)
    spec_text, spec = _spec(data, where, robots, regions, named)
    sc = Scenario(
        **world, spec_text=spec_text, robots=robots, starts=starts, regions=regions,
        named=named, priority=_priority(data, where, spec), cbf=cbf, source=source,
        **_orders(data, where, spec),
    )
    _check_start(sc, spec, where)
    return sc
