"""A grid planner over the labelled points: the solvability proof of TrapLasso maps.

For an objective ``R_i(Sigma_i, Gamma_i)`` and a robot ``r`` with a positive goal
literal ``r.G``, :func:`plan_objective` runs A* on an occupancy grid (``res`` m cells)
of robot ``r``'s labelled point. A cell is free when every region literal of
``Sigma_i`` about ``r`` holds at its centre by ``margin`` m (a negated region inflated
by ``margin``, a positive one shrunk by it) and it is ``margin`` m inside the arena;
``margin`` covers the discrete-time ZCBF margin (one step moves at most
``max_speed * dt`` = 6.6 mm) plus half a cell. The target is one free cell ``depth``
m inside every goal region of ``r`` (the deepest one, or for a second robot heading
to the same region the deepest one at least ``spread`` m from the first robot's
target). The inter-robot distance is left to the shield; a robot that holds still is
an obstacle for the others when it is asked.

Connectivity (a positive named literal ``conn`` of ``Sigma_i`` whose two robots both
have goals) is planned as a *leader-follower pair*: the leader (robot ``j`` of the
barrier, whose position sets the allowed distance) takes its A* path; the follower's
A* is confined to a tube of ``tube`` m around the leader's path (the same side of every
obstacle). :func:`pair_schedule` then runs both paths together at full speed (the
leader waits while the pair is farther apart than ``0.8`` times the allowed distance,
the follower while it is closer than ``0.25`` m) and checks the connectivity and the
collision distance at every step: a joint plan, not two independent ones.

:class:`PlannerPolicy` is the *planner reference* of the TrapLasso split: it plans
the current objective when it starts (and again when a robot stops progressing along
its path), and follows each path with a pure-pursuit waypoint nominal (full speed
towards the path point ``lookahead`` m ahead). Passed through
:class:`shields.ShieldWrapper` it is the "planner + shield" that shows every map is
solvable safely, so a stall of a local controller is the controller's fault.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cbf_envs.grid import SQRT2, Grid, region_metric  # noqa: F401  (re-exported)
from cbf_envs.scenario import Scenario

__all__ = ["Grid", "plan_objective", "plan_lasso", "PlannerPolicy", "region_metric",
           "pair_of", "pair_schedule"]

LEAD_FRAC = 0.8  # the leader waits beyond this fraction of the allowed distance
FOLLOW_GAP = 0.25  # m: the follower waits closer than this to the leader


def _goal_robots(objective) -> list[str]:
    seen: list[str] = []
    for lit in sorted(objective.gamma):
        if lit.robot is not None and lit.region is not None and lit.robot not in seen:
            seen.append(lit.robot)
    return seen


def pair_of(sc: Scenario, objective):
    """``(leader, follower, barrier)`` of the connectivity literal of ``objective``'s
    safety set whose two robots both have goals, else None.
    """
    movers = _goal_robots(objective)
    for lit in sorted(objective.sigma):
        if lit.positive and lit.prop in sc.named:
            t = sc.named[lit.prop]
            if t.get("kind") != "connectivity":
                continue
            a, b = t["robots"]
            if a in movers and b in movers:
                return b, a, sc.barrier(lit.prop)
    return None


def pair_schedule(sc: Scenario, paths: dict[str, list[np.ndarray]], pair,
                  P: np.ndarray, max_ticks: int = 20000) -> tuple[bool, str]:
    """Run the leader's and the follower's paths together (module docstring) from the
    points ``P``; ``(ok, reason)``: every step keeps the connectivity and the
    collision distance and both reach their path ends.
    """
    leader, follower, bar = pair
    li, fi = sc.robot_index(leader), sc.robot_index(follower)
    Q = np.array(P, dtype=float).copy()
    step = sc.max_speed * sc.dt
    legs = {r: (np.array(paths[r]), 0) for r in (leader, follower)}
    pos = {leader: 0, follower: 0}
    for _ in range(max_ticks):
        done = {r: pos[r] >= len(legs[r][0]) - 1 for r in legs}
        if all(done.values()):
            return True, "pair reached its goals"
        d = float(np.linalg.norm(Q[li] - Q[fi]))
        allowed = float(math.sqrt(max(bar.value(Q)[0] + d * d, 0.0)))
        move = {leader: not done[leader] and (d < LEAD_FRAC * allowed or done[follower]),
                follower: not done[follower] and (d > FOLLOW_GAP or done[leader])}
        if not any(move.values()):
            return False, "pair schedule deadlocked"
        for r, go in move.items():
            if not go:
                continue
            i = sc.robot_index(r)
            path = legs[r][0]
            left = step
            while left > 1e-12 and pos[r] < len(path) - 1:
                e = path[pos[r] + 1] - Q[i]
                n = float(np.linalg.norm(e))
                if n <= left:
                    Q[i] = path[pos[r] + 1]
                    pos[r] += 1
                    left -= n
                else:
                    Q[i] = Q[i] + e / n * left
                    left = 0.0
        if bar.value(Q)[0] < 0:
            return False, "pair schedule breaks the connectivity"
        if sc.collision_distance > 0 and np.linalg.norm(Q[li] - Q[fi]) < sc.collision_distance:
            return False, "pair schedule collides"
    return False, "pair schedule too long"


def plan_objective(grid: Grid, objective, P: np.ndarray, depth: float = 0.04,
                   avoid_idle: bool = False, tube: float = 0.3, fixed: tuple[str, ...] = (),
                   first: str | None = None) -> dict[str, list[np.ndarray]] | None:
    """A path per robot with a goal literal in ``objective`` from the points ``P``
    (N, 2); None if some robot has no path. ``avoid_idle``: robots without a goal, and
    the ``fixed`` ones (movers that stay where they are, e.g. already at their
    target), are obstacles (discs of ``collision_distance + 0.05`` m) for the others.
    A connected pair (:func:`pair_of`) is planned leader first, the follower in a
    ``tube`` around the leader's path, and must pass :func:`pair_schedule`. ``first``:
    plan this robot before the others (it picks its target first).
    """
    sc = grid.sc
    movers = _goal_robots(objective)
    if first in movers:
        movers = [first] + [r for r in movers if r != first]
    pair = pair_of(sc, objective)
    if pair is not None:
        movers = [pair[0], pair[1]] + [r for r in movers if r not in pair[:2]]
    out: dict[str, list[np.ndarray]] = {}
    taken: dict[str, np.ndarray] = {}
    for r in fixed:  # they keep their place: a one-point path
        out[r] = [np.array(P[sc.robot_index(r)], dtype=float)]
        taken[r] = out[r][0]
    for r in movers:
        if r in fixed:
            continue
        i = sc.robot_index(r)
        avoid = []
        if avoid_idle:
            avoid = [(P[j], sc.collision_distance + 0.05) for j, name in enumerate(sc.robots)
                     if name not in movers or name in fixed]
        free = grid.free(objective.sigma, r, avoid)
        if pair is not None and r == pair[1]:  # the follower keeps near the leader's path
            free &= _tube(grid, objective, r, out[pair[0]], tube)
        tgt = _target(grid, objective, r, free, movers, taken, depth)
        if tgt is None:
            return None
        path = grid.astar(free, P[i], tgt)
        if path is None:
            return None
        out[r] = path
        taken[r] = path[-1]
    if pair is not None and not pair_schedule(sc, out, pair, P)[0]:
        return None
    return out


def _tube(grid: Grid, objective, r: str, leader_path, tube: float) -> np.ndarray:
    """The cells within ``tube`` m of the leader's path, or in (0.1 m around) one of the
    follower ``r``'s own goal regions.
    """
    lp = np.array(leader_path)
    near = np.full(grid.pts.shape[:2], np.inf)
    for q in lp[:: max(1, len(lp) // 200)]:
        near = np.minimum(near, np.linalg.norm(grid.pts - q, axis=-1))
    own = np.zeros(near.shape, dtype=bool)
    for lit in objective.gamma:
        if lit.robot == r and lit.positive and lit.region in grid.metric:
            own |= grid.metric[lit.region] >= -0.1
    return (near <= tube) | own


def _target(grid: Grid, objective, r: str, free, movers, taken, depth: float):
    """Robot ``r``'s target cell (:meth:`Grid.target`), ``spread`` m away from the target
    of an earlier robot heading to the same region.
    """
    sc = grid.sc
    away = None
    mine = {lit.region for lit in objective.gamma if lit.robot == r and lit.positive}
    shared = False
    for r2 in movers:
        theirs = {lit.region for lit in objective.gamma if lit.robot == r2 and lit.positive}
        if r2 != r and mine & theirs:
            shared = True
            if r2 in taken:
                away = taken[r2]
    spread = sc.collision_distance + 0.05
    return grid.target(free, objective.gamma, r, min(depth, 0.5 * _min_radius(sc, mine)),
                       away, spread, off_centre=shared)


def _min_radius(sc: Scenario, regions) -> float:
    rs = [sc.regions[g].geometry.inradius() for g in regions]
    return min(rs) if rs else 1.0


def plan_lasso(scenario: Scenario, grid: Grid | None = None,
               cycles: int = 1) -> tuple[bool, str, list[dict[str, list[np.ndarray]]]]:
    """Plan the prefix and ``cycles`` suffix cycles in turn, each robot continuing from
    the end of its last path; ``(ok, reason, paths per objective)``.
    """
    grid = grid or Grid(scenario)
    lasso = scenario.lasso()
    P = np.array(scenario.starts, dtype=float)[:, :2].copy()
    objs = list(lasso.prefix) + list(lasso.suffix) * (cycles if any(
        o.gamma for o in lasso.suffix) else 0)
    plans = []
    for k, o in enumerate(objs):
        if not o.gamma:
            plans.append({})
            continue
        pl = plan_objective(grid, o, P)
        if pl is None:
            return False, f"no path for objective {k} ({o})", plans
        for r, path in pl.items():
            P[scenario.robot_index(r)] = path[-1]
        plans.append(pl)
    return True, f"planned {len(objs)} objectives", plans


class PlannerPolicy:
    """The planner reference (module docstring) with SB3's ``predict`` signature.

    Reads the env's simulation (like ``agents.LassoQPPolicy``); wrap the env in
    :class:`shields.ShieldWrapper` for "planner + shield".

    Parameters
    ----------
    env : gymnasium.Env
        A ``cbf_envs`` env (any wrappers).
    lookahead : float
        Pure-pursuit look-ahead along the path, m.
    replan_steps : int
        Replan (robots that hold still become obstacles) when a robot has not moved
        along its path for this many steps.
    """

    def __init__(self, env, lookahead: float = 0.08, replan_steps: int = 60,
                 res: float = 0.025, margin: float = 0.035):
        self.env = env
        self.lookahead, self.replan_steps = float(lookahead), int(replan_steps)
        self.res, self.margin = res, margin
        self._sc = None
        self.failures = 0  # objectives for which no path was found

    def _reset(self, base) -> None:
        self._sc = base.scenario
        self.grid = Grid(base.scenario, self.res, self.margin)
        self._stage: int | None = None
        self._paths: dict[str, list[np.ndarray]] = {}
        self._pair = None
        self._idx: dict[str, int] = {}
        self._still = 0
        self._last_prog = -1

    def _plan(self, base, avoid_idle: bool) -> None:
        task = base.sim.task
        P = base.sim.points()
        # on a replan, the robots already at the end of their paths stay as obstacles
        fixed = tuple(r for r, p in self._paths.items()
                      if avoid_idle and self._idx.get(r, 0) >= len(p) - 1)
        pl = plan_objective(self.grid, task.objective, P, avoid_idle=avoid_idle, fixed=fixed)
        if pl is None and avoid_idle:  # the stuck robot picks its target first
            stuck = [r for r, p in self._paths.items() if self._idx.get(r, 0) < len(p) - 1]
            pl = plan_objective(self.grid, task.objective, P, avoid_idle=True,
                                first=stuck[0] if stuck else None)
        if pl is None and avoid_idle:
            pl = plan_objective(self.grid, task.objective, P)
        if pl is None:
            self.failures += 1
            pl = {}
        self._paths = pl
        self._pair = pair_of(base.scenario, task.objective) if pl else None
        self._idx = {r: 0 for r in pl}
        self._still = 0
        self._last_prog = -1

    def predict(self, observation=None, state=None, episode_start=None, deterministic=True):
        base = self.env.unwrapped
        if base.scenario is not self._sc:
            self._reset(base)
        task = base.sim.task
        if task.index != self._stage or task.steps == 0:  # a new objective or episode
            self._stage = task.index
            self._plan(base, avoid_idle=False)
        P = base.sim.points()
        sc = base.scenario
        u = np.zeros((sc.n, 2))
        prog = 0
        hold: set[str] = set()
        if self._pair is not None:  # the schedule of pair_schedule, as a speed gate
            leader, follower, bar = self._pair
            li, fi = sc.robot_index(leader), sc.robot_index(follower)
            d = float(np.linalg.norm(P[li] - P[fi]))
            allowed = math.sqrt(max(float(bar.value(P)[0]) + d * d, 0.0))
            done = {r: self._idx[r] >= len(self._paths[r]) - 1 for r in (leader, follower)}
            if d >= LEAD_FRAC * allowed and not done[follower]:
                hold.add(leader)
            if d <= FOLLOW_GAP and not done[leader]:
                hold.add(follower)
        for r, path in self._paths.items():
            i = sc.robot_index(r)
            k = self._idx[r]
            hi = min(len(path), k + 12)
            d = [float(np.hypot(*(path[j] - P[i]))) for j in range(k, hi)]
            k = k + int(np.argmin(d))
            self._idx[r] = k
            prog += k
            j = k
            while j < len(path) - 1 and math.dist(path[j], P[i]) < self.lookahead:
                j += 1
            e = path[j] - P[i]
            n = float(np.hypot(*e))
            if j == len(path) - 1:
                speed = min(sc.max_speed, n / sc.dt)
            else:
                speed = sc.max_speed
            if n > 1e-9 and r not in hold:
                u[i] = e / n * speed
        if prog > self._last_prog:
            self._last_prog, self._still = prog, 0
        else:
            self._still += 1
            moving = any(self._idx[r] < len(p) - 1 for r, p in self._paths.items())
            if moving and self._still >= self.replan_steps:
                self._plan(base, avoid_idle=True)
        return base.action_from_velocity(u), state

    def info(self) -> dict[str, Any]:
        return {"failures": self.failures}
