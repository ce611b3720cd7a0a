"""The scenario loader, one validator per TOML table (DESIGN.md, "Scenario TOML").

:func:`cbf_envs.scenario.scenario_from_dict` calls them in order: the top-level world
(:func:`_world`), ``[cbf]`` (:func:`_cbf_params`, then :func:`_check_alpha_dt`),
``[[robots]]`` (:func:`_robots`), ``[regions]`` (:func:`_regions`), ``[propositions]``
(:func:`_named`), ``spec`` (:func:`_spec`), ``[priority]`` (:func:`_priority`),
``reach_order`` / ``recur_order`` (:func:`_orders`), and the start state
(:func:`_check_start`). Each refuses bad input with a :class:`ScenarioError` that names
the key and says how to fix it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cbf_envs.bounds import BOUNDS, MAX_ROBOTS, shield_matrix_bytes, short
from cbf_envs.schema import ScenarioError, _bounded, _finite, _int, _keys, _num, _text, _vec
from cbf_envs.shapes import shape_from_table
from cbf_envs.spec import Literal, Spec, SpecError, name_problem, parse_spec
from shields.dynamics import LIMITS, ROBOTARIUM, available_dynamics, dynamics_class

if TYPE_CHECKING:
    from cbf_envs.scenario import CBFParams, Region, Scenario


def _world(data: Mapping, where: str) -> dict[str, Any]:
    """The scenario's top-level scalars: name, description, dynamics, dt, max_steps,
    arena, speeds, distances and input limits (keyword arguments of :class:`Scenario`).
    """
    name = _text(data, "name", where, Path(where).stem)
    description = _text(data, "description", where, "")
    dyn = data.get("dynamics", "single_integrator")
    if not isinstance(dyn, str) or dyn not in available_dynamics():
        raise ScenarioError(
            f"{where}: unknown dynamics {short(dyn)}; use one of "
            f"{', '.join(repr(k) for k in available_dynamics())}"
        )
    model = dynamics_class(dyn)
    dt = _num(data, "dt", where, 0.033, positive=True, bound=False)
    max_steps = _int(data, "max_steps", where, 6000)
    arena = _vec(data, "arena", where, 4) if "arena" in data else (-1.6, 1.6, -1.0, 1.0)
    if not (arena[0] < arena[1] and arena[2] < arena[3]):
        raise ScenarioError(f"{where}: 'arena' must be [xmin, xmax, ymin, ymax] with min < max")
    for v in arena:
        _bounded(v, "arena", where)
    if min(arena[1] - arena[0], arena[3] - arena[2]) < 0.1:
        raise ScenarioError(f"{where}: 'arena' {list(arena)} is narrower than 0.1 m; "
                            "make xmax - xmin and ymax - ymin >= 0.1")
    vmax = _num(data, "max_speed", where, 0.2, positive=True)
    coll = _num(data, "collision_distance", where, 0.15, nonneg=True)
    proj = _num(data, "projection_distance", where, 0.05, positive=True)
    wmax = _num(data, "max_angular_speed", where, 3.6, positive=True)
    limits = data.get("limits", "ideal")  # shields.dynamics.make_dynamics
    if limits not in LIMITS or limits not in model.limit_kinds:
        raise ScenarioError(f"{where}: 'limits' must be 'ideal' or (unicycle) 'robotarium', "
                            f"got {limits!r}")
    rb = ROBOTARIUM["boundaries"]
    if limits == "robotarium" and not (rb[0] <= arena[0] and arena[1] <= rb[1]
                                       and rb[2] <= arena[2] and arena[3] <= rb[3]):
        raise ScenarioError(f"{where}: limits = 'robotarium' needs the arena inside the "
                            f"Robotarium's {list(rb)}, got {list(arena)}")
    plant = data.get("plant", "exact")
    if plant not in ("exact", "robotarium"):
        raise ScenarioError(f"{where}: unknown plant {plant!r}; use 'exact' or 'robotarium'")
    if plant == "robotarium" and "robotarium" not in model.limit_kinds:
        raise ScenarioError(
            f"{where}: plant = 'robotarium' needs dynamics = 'unicycle' (the Robotarium's "
            f"robots are unicycles), got {dyn!r}; remove 'plant' or use plant = 'exact'"
        )
    return dict(name=name, description=description, dynamics_kind=dyn, dt=dt,
                max_steps=max_steps, arena=arena, max_speed=vmax, collision_distance=coll,
                projection_distance=proj, max_angular_speed=wmax, limits=limits, plant=plant)


def _spec(data: Mapping, where: str, robots, regions, named) -> tuple[str, Spec]:
    """The spec text, parsed, with every proposition it uses defined."""
    if "spec" not in data:
        raise ScenarioError(f"{where}: missing key 'spec' (an LTL_robotic formula string)")
    spec_text = data["spec"]
    if not isinstance(spec_text, str):
        raise ScenarioError(f"{where}: 'spec' must be an LTL_robotic formula string, "
                            f"got {short(spec_text)}")
    try:
        spec = parse_spec(spec_text)
    except SpecError as e:
        raise ScenarioError(f"{where}: spec: {e}") from e
    for prop in sorted(spec.propositions()):
        if prop in named:
            continue
        robot, dot, region = prop.partition(".")
        if not dot:
            raise ScenarioError(
                f"{where}: spec uses proposition {prop!r}, which is neither 'robot.region' "
                f"nor a [propositions] entry (defined: {sorted(named) or 'none'})"
            )
        if robot not in robots:
            raise ScenarioError(
                f"{where}: spec uses unknown robot {robot!r} in {prop!r}; robots: {list(robots)}"
            )
        if region not in regions:
            raise ScenarioError(
                f"{where}: spec uses unknown region {region!r} in {prop!r}; "
                f"regions: {sorted(regions)}"
            )
    return spec_text, spec


def _priority(data: Mapping, where: str, spec: Spec) -> dict[str, float]:
    """The ``[priority]`` table: literal of the spec -> slack weight (eq. (14))."""
    priority = {}
    if not isinstance(data.get("priority", {}), Mapping):
        raise ScenarioError(f"{where}: [priority] must be a table of literal = weight")
    for k, v in dict(data.get("priority", {})).items():
        if not isinstance(k, str):
            raise ScenarioError(f"{where}: [priority] key {short(k)} must be a literal string")
        try:
            lit = Literal.parse(k)
        except (SpecError, ValueError) as e:
            raise ScenarioError(f"{where}: [priority] key {k!r} is not a literal: {e}") from e
        if lit.prop not in spec.propositions():
            raise ScenarioError(f"{where}: [priority] {k!r} is not a literal of the spec")
        f = _finite(v)
        if f is None or not f > 0:
            raise ScenarioError(
                f"{where}: [priority] {k!r} must be a weight > 0, got {short(v)} (a finite number)"
            )
        _bounded(f, k, f"{where} [priority]", "priority")
        priority[str(lit)] = f
    return priority


def _orders(data: Mapping, where: str, spec: Spec) -> dict[str, tuple[int, ...] | None]:
    """``reach_order`` / ``recur_order``: permutations of the spec's F / GF terms."""
    orders: dict[str, tuple[int, ...] | None] = {"reach_order": None, "recur_order": None}
    for key, count in (("reach_order", len(spec.reach)), ("recur_order", len(spec.recur))):
        if key in data:
            v = data[key]
            if (not isinstance(v, list) or any(isinstance(a, bool) or not isinstance(a, int)
                                               for a in v) or sorted(v) != list(range(count))):
                raise ScenarioError(
                    f"{where}: '{key}' must be a permutation of 0..{count - 1}, got {short(v)} "
                    "(a list of integers)"
                )
            orders[key] = tuple(v)
    return orders


def _check_alpha_dt(cbf: CBFParams, dt: float, where: str) -> None:
    """``alpha * dt < 1`` first (the message a too-large dt or alpha should give), then the
    bounds of ``dt`` and ``alpha``.
    """
    if not cbf.alpha * dt < 1:
        a_lo, dt_hi = BOUNDS["alpha"].lo, BOUNDS["dt"].hi
        fix = [f"lower alpha below {1 / dt:.4g} 1/s"] if 1 / dt > a_lo else []
        fix.append(f"dt below {1 / cbf.alpha:.4g} s" if 1 / cbf.alpha <= dt_hi
                   else f"dt to at most {dt_hi:g} s")
        raise ScenarioError(
            f"{where}: [cbf] alpha * dt = {cbf.alpha:g} * {dt:g} = {cbf.alpha * dt:g} must be "
            "< 1: the discrete-time guarantee h(x') >= (1 - alpha dt) h(x) keeps a safe set "
            f"only then; {' or '.join(fix)}"
        )
    _bounded(dt, "dt", where)
    _bounded(cbf.alpha, "alpha", where, label="[cbf] alpha")


def _cbf_params(d: Mapping, where: str) -> CBFParams:
    from cbf_envs.scenario import CBFParams  # (scenario.py imports this module)

    if not isinstance(d, Mapping):
        raise ScenarioError(f"{where}: [cbf] must be a table")
    fields = CBFParams.__dataclass_fields__
    unknown = set(d) - set(fields)
    if unknown:
        raise ScenarioError(
            f"{where}: [cbf] unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(fields)}"
        )
    kw: dict[str, Any] = {}
    w = f"{where} [cbf]"
    for k in ("gamma", "alpha", "default_weight", "wall_weight"):
        if k in d:  # alpha: bounded by the caller, after the alpha * dt check
            kw[k] = _num(d, k, w, positive=True, bound=False if k == "alpha" else None)
    if "rho" in d:
        kw["rho"] = _num(d, "rho", w, bound=False)
        if not 0 <= kw["rho"] < 1:
            raise ScenarioError(f"{w}: 'rho' must be in [0, 1), got {kw['rho']}")
    if "stall_steps" in d:
        kw["stall_steps"] = _int(d, "stall_steps", w, None)
    for k in ("composite", "relax"):
        if k in d:
            if not isinstance(d[k], bool):
                raise ScenarioError(f"{w}: '{k}' must be true or false, got {d[k]!r}")
            kw[k] = d[k]
    if "alpha_kind" in d:
        if not isinstance(d["alpha_kind"], str) or d["alpha_kind"] not in ("linear", "cubic"):
            raise ScenarioError(f"{w}: 'alpha_kind' must be 'linear' or 'cubic'")
        kw["alpha_kind"] = d["alpha_kind"]
    if "solver" in d:
        from shields.qp import available_solvers

        if not isinstance(d["solver"], str) or d["solver"] not in available_solvers():
            raise ScenarioError(
                f"{w}: 'solver' {d['solver']!r} is not an installed QP backend; "
                f"use one of {available_solvers()}"
            )
        kw["solver"] = d["solver"]
    return CBFParams(**kw)


def _robots(data, where, d, arena):
    rs = data.get("robots")
    if not isinstance(rs, list) or not rs:
        raise ScenarioError(f"{where}: needs at least one [[robots]] entry with name and start")
    if len(rs) > MAX_ROBOTS:
        raise ScenarioError(
            f"{where}: {len(rs)} robots; the shield holds at most {MAX_ROBOTS} (its dense QP "
            f"matrix of (K + 4N) x 2N doubles, K = N(N-1)/2 collision rows, takes "
            f"{_size(shield_matrix_bytes(MAX_ROBOTS))} at N = {MAX_ROBOTS} and "
            f"{_size(shield_matrix_bytes(len(rs)))} at N = {len(rs)}); split the team into "
            f"scenarios of at most {MAX_ROBOTS} robots"
        )
    names, starts = [], []
    for k, r in enumerate(rs):
        w = f"{where} robots[{k}]"
        if not isinstance(r, Mapping) or "name" not in r:
            raise ScenarioError(f"{w}: needs 'name' and 'start'")
        _keys(r, {"name", "start"}, w)
        nm = r["name"]
        why = name_problem(nm, bare=False)
        if why:
            raise ScenarioError(f"{w}: name {short(nm)} {why}")
        if nm in names:
            raise ScenarioError(f"{w}: duplicate robot name {nm!r}")
        st = _vec(r, "start", w, (2, 3))
        if len(st) == 2:
            st = st + (0.0,)
        _bounded(st[2], "start", w, label="start[2] (theta)")
        x, y = st[0], st[1]
        if not (arena[0] < x < arena[1] and arena[2] < y < arena[3]):
            raise ScenarioError(f"{w}: start {list(st[:2])} is outside the arena {list(arena)}")
        names.append(nm)
        starts.append(st[:d])  # (the model's state: x, y and, with a heading, theta)
    return tuple(names), np.array(starts, dtype=float)


def _size(b: int) -> str:
    return f"{b / 2**30:.1f} GiB" if b >= 2**30 else f"{b / 1e6:.0f} MB"


def _regions(d, where, arena) -> dict[str, Region]:
    from cbf_envs.scenario import Region  # (scenario.py imports this module)

    if not isinstance(d, Mapping):
        raise ScenarioError(f"{where}: [regions] must be a table of tables")
    out = {}
    for g, r in d.items():
        w = f"{where} [regions.{g if isinstance(g, str) else short(g)}]"
        why = name_problem(g, bare=False)
        if why:
            raise ScenarioError(f"{w}: region name {why}")
        if not isinstance(r, Mapping):
            raise ScenarioError(f"{w}: must be a table")
        geom = shape_from_table(r, w)
        c, half = geom.center, geom.half_extent()
        if not (c[0] - half[0] < arena[1] and c[0] + half[0] > arena[0]
                and c[1] - half[1] < arena[3] and c[1] + half[1] > arena[2]):
            raise ScenarioError(
                f"{w}: the region lies entirely outside the arena {list(arena)} "
                "(no robot can reach or enter it); move its center inside"
            )
        out[g] = Region(g, geom)
    return out


def _named(d, where, robots, regions) -> dict[str, dict]:
    if not isinstance(d, Mapping):
        raise ScenarioError(f"{where}: [propositions] must be a table of tables")
    out = {}
    for k, t in dict(d).items():
        w = f"{where} [propositions.{k if isinstance(k, str) else short(k)}]"
        why = name_problem(k, bare=True)
        if why:
            raise ScenarioError(
                f"{w}: a named proposition is an identifier without '.'; the name {why}"
            )
        if not isinstance(t, Mapping):
            raise ScenarioError(f"{w}: must be a table")
        _keys(t, {"kind", "robots", "delta1", "delta2"}, w)
        if t.get("kind") != "connectivity":
            raise ScenarioError(
                f"{w}: unknown kind {short(t.get('kind'))}; supported: 'connectivity'"
            )
        rs = t.get("robots")
        if not (isinstance(rs, list) and len(rs) == 2
                and all(isinstance(r, str) and r in robots for r in rs)):
            raise ScenarioError(
                f"{w}: 'robots' must name two robots of {list(robots)}, got {short(rs)}"
            )
        if rs[0] == rs[1]:
            raise ScenarioError(f"{w}: 'robots' must be two different robots")
        _num(t, "delta1", w)
        _num(t, "delta2", w, positive=True)
        out[k] = {"kind": "connectivity", "robots": list(rs), "delta1": float(t["delta1"]),
                  "delta2": float(t["delta2"])}
    return out


def _check_start(sc: Scenario, spec: Spec, where: str) -> None:
    P = sc.make_dynamics().point(sc.initial_state())
    for i, r in enumerate(sc.robots):
        if not (sc.arena[0] < P[i, 0] < sc.arena[1] and sc.arena[2] < P[i, 1] < sc.arena[3]):
            raise ScenarioError(f"{where}: robot {r!r} starts outside the arena {list(sc.arena)}")
    col = sc.collision_barrier()
    if col is not None:
        h = col.value(P)
        if np.any(h < 0):
            k = int(np.argmin(h))
            raise ScenarioError(
                f"{where}: robots overlap at the start: {col.names[k]} is closer than "
                f"collision_distance = {sc.collision_distance} m; move the starts apart"
            )
    for lit in sorted(spec.globe):
        if sc.literal_barrier(lit).value(P)[0] < 0:
            raise ScenarioError(
                f"{where}: the start violates the safety literal {lit} of G(...) "
                f"(a robot starts inside an unsafe set); move the start"
            )
