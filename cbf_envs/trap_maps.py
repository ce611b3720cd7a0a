"""Trap maps: random maps where a local CBF controller deadlocks but a planner does not.

``cbf_envs/TrapLasso-v0`` draws a new map per ``reset(seed=k)`` from
``numpy.random.default_rng(k)`` only, so map ``k`` is the same in every process.
Distribution (arena, robots and constants as :mod:`cbf_envs.random_maps`: 2 single
integrators, 0.2 m/s, ``dt`` 0.033 s, collision distance 0.15 m):

* Goal discs ``A, B, C`` (radius [0.15, 0.22] m), an obstacle ellipse ``O`` and
  ``N_WALLS = 20`` wall discs ``W0 .. W19`` (two walls of 10 overlapping discs), every
  one of ``O, W*`` an unsafe region of the spec: ``G (!r1.O & !r2.O & !r1.W0 & ...)``.
  A named connectivity proposition ``conn`` is always defined (fixed observation).
* A task from the RandomLasso templates 1-4, template 5 ``F (r1.X & r2.X)`` (a
  rendezvous in one region, which both robots must detour to) or template 6
  ``F (r1.X & r2.Y) & G conn``: a connected pair that must go round a bar of wall
  discs together (see :func:`_conn_layout`; the planner plans it as a leader-follower
  pair, :func:`cbf_envs.planner.pair_schedule`).
* Every robot that has a goal in the first objectives gets a *trap* between its start
  and that goal, one of

  - ``cup-start``: a U of discs around the start, its bottom facing the goal (the
    straight line leads into the bottom of the U; the way out is backwards);
  - ``cup-goal``: a U around the goal, opening away from the robot (the robot meets the
    outside of the bottom);
  - ``ell-start``: an L around the start, its corner between start and goal;
  - ``gap``: a straight wall across the segment with a gap "barely wider than the
    collision distance" (surface to surface [0.16, 0.22] m hard, [0.24, 0.32] easy)
    away from the straight line.

  ``difficulty="hard"`` (default) traps both robots, each trap facing the straight
  line; ``"easy"`` traps one robot, turns its trap by an angle uniform in
  [-180, 180] deg (a gap wall slides along itself by up to 0.6 m), so that it blocks
  the straight line only on some maps, and lays the other wall out of the way
  (a straight bar). Template 6 is the same in both but for a shorter bar in easy.
* Starts are safe: outside every unsafe region by 0.05 m, 0.3 m apart, outside goals.
* Every kept map passes :func:`cbf_envs.planner.plan_lasso`: A* finds a path for every
  objective of the prefix and one suffix cycle (unsafe regions inflated by the
  planner's margin). Maps that fail are redrawn from the same generator.

With ``check=True`` a map is also kept only if the planner reference (planner paths
tracked through the CBF-QP shield, :class:`cbf_envs.planner.PlannerPolicy`) solves it
in ``check_steps`` steps with zero cost; the default ``check=False`` keeps the
A*-proven (unfiltered) draws, which is the split of the baseline table
(``scripts/trap_table.py``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cbf_envs.env import LassoEnv
from cbf_envs.planner import Grid, plan_lasso
from cbf_envs.random_maps import ARENA, TEMPLATES
from cbf_envs.scenario import Scenario, scenario_from_dict
from cbf_envs.trap_layouts import (  # noqa: F401  (re-exported: the map geometry)
    TRAP_KINDS,
    WALL,
    _along,
    _bar,
    _conn_layout,
    _cup,
    _ell,
    _first_goals,
    _gap,
    _inside,
    _rot,
    _trap_layout,
)

__all__ = ["trap_scenario", "TrapLassoEnv", "N_WALLS", "N_STAGES", "DIFFICULTIES",
           "TRAP_TEMPLATES", "reference_solves"]

N_STAGES = 4
N_WALLS = 2 * WALL
DIFFICULTIES = ("easy", "hard")
TRAP_TEMPLATES = TEMPLATES + ("F (r1.{X} & r2.{X})", "F (r1.{X} & r2.{Y}) & G conn")


def trap_scenario(rng: np.random.Generator, difficulty: str = "hard",
                  template: int | None = None, max_tries: int = 400) -> Scenario:
    """Draw one A*-proven trap map (module docstring) from ``rng``."""
    if difficulty not in DIFFICULTIES:
        raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {difficulty!r}")
    if template is not None and not 0 <= int(template) < len(TRAP_TEMPLATES):
        raise ValueError(f"template must be in 0..{len(TRAP_TEMPLATES) - 1}, got {template!r}")
    hard = difficulty == "hard"
    last = "no draw"
    # the template is drawn once per map, so rejections do not skew the template mix
    k = int(rng.integers(len(TRAP_TEMPLATES))) if template is None else int(template)
    for _ in range(max_tries):
        sc, last = _draw(rng, hard, k)
        if sc is not None:
            return sc
    raise RuntimeError(f"could not draw a trap map in {max_tries} tries (last: {last})")


def _draw(rng, hard, template) -> tuple[Scenario | None, str]:
    """One draw of template ``template``: the scenario if it passes every check (walls
    inside the arena and off starts and goals, an obstacle placed, a safe start, an A*
    plan of the lasso), else None and why not.
    """
    k = int(template)
    X, Y, Z = (str(v) for v in rng.permutation(["A", "B", "C"]))
    ra, rb = (str(v) for v in rng.permutation(["r1", "r2"]))
    first = _first_goals(k, X, Y, Z, ra, rb)
    if k == 5:
        lay = _conn_layout(rng, hard, X, Y, Z)
    else:
        lay = _trap_layout(rng, hard, first)
        lay = lay if isinstance(lay, str) else lay + ((2.0, 0.25),)
    if isinstance(lay, str):
        return None, lay
    goals, starts, walls, kinds, used_goal_cup, conn = lay
    wall_discs = [(c, rw) for pts, rw in walls for c in pts]
    why = _wall_problem(wall_discs, goals, starts, used_goal_cup)
    if why:
        return None, why
    obstacle = _obstacle(rng, goals, starts, wall_discs)
    if obstacle is None:
        return None, "obstacle"
    obstacle += (float(rng.uniform(0, math.pi)),)  # its angle (drawn after the placement)
    unsafe = ["O"] + [f"W{j}" for j in range(N_WALLS)]
    lits = " & ".join(f"!{r}.{g}" for g in unsafe for r in ("r1", "r2"))
    spec = TRAP_TEMPLATES[k].format(a=ra, b=rb, X=X, Y=Y, Z=Z) + f" & G ({lits})"
    d = _map_dict(k, spec, kinds, starts, goals, obstacle, wall_discs, conn)
    sc = scenario_from_dict(d, source="trap")
    if not start_is_safe(sc):
        return None, "unsafe start"
    ok, why, _ = plan_lasso(sc, Grid(sc))
    if not ok:
        return None, why
    return sc, "ok"


def _wall_problem(wall_discs, goals, starts, used_goal_cup) -> str | None:
    """Why the walls are refused (outside the arena, on a start, on a goal they do not
    enclose), or None.
    """
    for c, _rw in wall_discs:
        if not _inside(c, 0.0, 0.02):
            return "wall outside arena"
    # walls keep off the goals they do not enclose and off every start
    for c, rw in wall_discs:
        for s in starts.values():
            if np.linalg.norm(c - s) < rw + 0.06:
                return "start on a wall"
        for g, (gc, gr) in goals.items():
            if g in used_goal_cup:
                continue
            if np.linalg.norm(c - gc) < rw + gr * 0.5:
                return "wall on a goal"
    return None


def _obstacle(rng, goals, starts, wall_discs) -> tuple | None:
    """The obstacle ellipse ``O`` ``(center, a, b)``, away from starts, goals and walls
    (None after 100 tries); :func:`_draw` then draws its angle.
    """
    x0, x1, y0, y1 = ARENA
    for _ in range(100):
        a, b = float(rng.uniform(0.12, 0.22)), float(rng.uniform(0.06, 0.12))
        oc = np.array([rng.uniform(x0 + 0.4, x1 - 0.4), rng.uniform(y0 + 0.3, y1 - 0.3)])
        if (all(np.linalg.norm(oc - c) >= a + r + 0.15 for c, r in goals.values())
                and all(np.linalg.norm(oc - s) >= a + 0.15 for s in starts.values())
                and all(np.linalg.norm(oc - c) >= a + rw + 0.12 for c, rw in wall_discs)):
            return oc, a, b
    return None


def _map_dict(k, spec, kinds, starts, goals, obstacle, wall_discs, conn) -> dict[str, Any]:
    """The TOML-shaped dict of a drawn map (:func:`cbf_envs.scenario.scenario_from_dict`)."""
    oc, a, b, angle = obstacle
    delta1, delta2 = conn
    regions: dict[str, Any] = {
        g: {"shape": "disc", "center": [float(c[0]), float(c[1])], "radius": float(r)}
        for g, (c, r) in goals.items()
    }
    regions["O"] = {"shape": "ellipse", "center": [float(oc[0]), float(oc[1])],
                    "axes": [a, b], "angle": angle}
    for j, (c, rw) in enumerate(wall_discs):
        regions[f"W{j}"] = {"shape": "disc", "center": [float(c[0]), float(c[1])],
                            "radius": float(rw)}
    return {
        "name": f"trap-t{k + 1}",
        "description": "TrapLasso map; traps: " + ", ".join(kinds),
        "dynamics": "single_integrator",
        "dt": 0.033,
        "max_steps": 3000,
        "arena": list(ARENA),
        "max_speed": 0.2,
        "collision_distance": 0.15,
        "spec": spec,
        "cbf": {"gamma": 0.15, "rho": 0.5, "alpha": 1.0, "composite": True, "relax": False},
        "robots": [{"name": "r1", "start": [float(v) for v in starts["r1"]]},
                   {"name": "r2", "start": [float(v) for v in starts["r2"]]}],
        "regions": regions,
        "propositions": {"conn": {"kind": "connectivity", "robots": ["r1", "r2"],
                                  "delta1": float(delta1), "delta2": float(delta2)}},
    }


def start_is_safe(sc: Scenario, tol: float = 0.0) -> bool:
    """Whether every safety literal of the first objective (the ``G`` literals and any
    other literal of ``Sigma_1``) and every collision row has ``h >= tol`` at the
    starts (later objectives' persistence literals, e.g. ``FG r.Z``, hold only later).
    """
    from cbf_envs.task import Task

    task = Task(sc)
    P = np.array(sc.starts, dtype=float)[:, :2]
    return all(float(np.min(term.barrier.value(P))) >= tol for term in task.safety_terms(0))


def reference_solves(sc: Scenario, steps: int) -> tuple[bool, str]:
    """Run the planner reference through the shield for ``steps``; (solved, reason):
    prefix done and (when the suffix has goals) one suffix cycle, with zero cost.
    """
    from cbf_envs.planner import PlannerPolicy
    from shields.wrappers import ShieldWrapper

    env = ShieldWrapper(LassoEnv(sc))
    pol = PlannerPolicy(env)
    obs, info = env.reset(seed=0)
    need_cycle = any(o.gamma for o in env.unwrapped.sim.task.lasso.suffix)
    for t in range(steps):
        a, _ = pol.predict(obs)
        obs, _, _, _, info = env.step(a)
        if info["cost"] > 0:
            return False, f"cost at step {t + 1}"
        if info["prefix_done"] and (info["cycles"] >= 1 or not need_cycle):
            return True, f"solved in {t + 1} steps"
    return False, f"not solved in {steps} steps"


class TrapLassoEnv(LassoEnv):
    """``cbf_envs/TrapLasso-v0``: :class:`LassoEnv` on a new trap map per reset.

    Map ``k`` comes from ``numpy.random.default_rng(k)`` alone (``reset(seed=k)``; a
    reset without a seed draws the next map from the env's generator). Arguments:
    ``difficulty`` (``"hard"`` default or ``"easy"``; also ``reset(options=
    {"difficulty": ...})``), ``check`` (default False: A*-proven maps, unfiltered by any
    controller; True: also tracked by the planner reference through the shield),
    ``check_steps`` (3000), ``max_attempts`` (20), ``template`` (0-4).
    ``info["map_attempts"]``, ``info["map_check"]``, ``info["spec"]`` and
    ``info["traps"]`` say how the map was made.
    """

    RESET_OPTIONS = ("difficulty",)

    def __init__(self, render_mode: str | None = None, difficulty: str = "hard",
                 check: bool = False, check_steps: int = 3000, max_attempts: int = 20,
                 template: int | None = None, **kwargs):
        if difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {difficulty!r}")
        self.difficulty = difficulty
        self.check, self.check_steps = bool(check), int(check_steps)
        self.max_attempts, self.template = int(max_attempts), template
        kwargs.setdefault("n_stages", N_STAGES)
        self._map_rng = np.random.default_rng(0)
        sc = trap_scenario(np.random.default_rng(0), difficulty, template)
        super().__init__(sc, render_mode=render_mode, **kwargs)
        self._map_info: dict[str, Any] = {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super(LassoEnv, self).reset(seed=seed)  # seeds self.np_random (unused for maps)
        options = dict(options or {})
        unknown = set(options) - set(self.RESET_OPTIONS)
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; TrapLasso takes "
                             "'difficulty'")
        diff = options.get("difficulty", self.difficulty)
        if diff not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {diff!r}")
        if seed is not None:
            self._map_rng = np.random.default_rng(seed)
        why, attempts = "A* proven (unchecked)", 0
        for _ in range(self.max_attempts):
            attempts += 1
            sc = trap_scenario(self._map_rng, diff, self.template)
            if not self.check:
                break
            ok, why = reference_solves(sc, self.check_steps)
            if ok:
                break
        else:
            raise RuntimeError(
                f"no trap map solved by the planner reference in {self.max_attempts} draws "
                f"(last: {why}); raise max_attempts or pass check=False"
            )
        self._set_scenario(sc)
        self._map_info = {"map_attempts": attempts, "map_check": why, "spec": sc.spec_text,
                          "difficulty": diff, "traps": sc.description.split(": ", 1)[-1]}
        obs, info = self._start_episode()
        info.update(self._map_info)
        return obs, info
