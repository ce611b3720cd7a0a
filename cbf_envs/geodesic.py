"""Geodesic distance fields of a scenario's goals, and the ``"geodesic"`` reward.

The default reward (:class:`cbf_envs.rewards.LassoReward`) shapes with the lasso potential,
whose goal terms are the distance-like barrier of each goal literal: a straight-line
distance. Behind a wall it points into the wall, so a policy that follows its shaping is a
local controller and stalls where Algorithm 2 and greedy + shield do (TrapLasso).
:class:`GeodesicReward` (``reward="geodesic"``) is the same reward with every positive
region goal literal ``r.X`` measured instead by the length of the shortest path of
robot ``r``'s labelled point into ``X`` through the free cells of the objective's safety
set -- the reduction in geodesic distance to the goal that embodied-navigation
benchmarks reward (Habitat's PointNav). It is still exactly potential-based on the
product state, so the properties of :class:`~cbf_envs.rewards.LassoReward` (reaching an
objective is rewarded, idling never is, faster is better) hold unchanged; only the
direction of the shaping changes. The reward uses the map; the observation does not.

The fields (:class:`GeodesicFields`) are computed on the planner's occupancy grid
(:class:`cbf_envs.grid.Grid`, 2.5 cm cells, unsafe regions inflated by 3.5 cm): a
multi-source Dijkstra (8-connected, no corner cutting, ``scipy.sparse.csgraph``) from
the free cells inside the goal region. A blocked cell (inside an inflated obstacle,
where a robot can still be) takes its nearest free cell's value plus the distance to
it; a cell with no path gets the cap. A point's value is the bilinear interpolation of
the cell values, and never less than the straight-line shortfall ``-d_lit`` (0 inside
the goal). Values are capped at ``cap = 2 * diag`` (the arena diagonal), so the
potential's bound is ``2 * Task.lasso_bound``. One field per (robot, region, safety
literals about the robot) is computed when a map is first seen, and shared by the
objectives that have the same ones. Needs scipy (the ``train`` extra).
"""

from __future__ import annotations

import math

import numpy as np

from cbf_envs import task_kernels
from cbf_envs.rewards import LassoReward

__all__ = ["GeodesicFields", "GeodesicReward"]

CAP_DIAGONALS = 2.0  # the cap of a field, in arena diagonals


def _scipy():
    try:
        from scipy import ndimage
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra
    except ImportError as e:  # pragma: no cover - scipy is in the train extra
        raise ImportError(
            "reward='geodesic' needs scipy: pip install 'cbf-envs[train]' or pip install scipy"
        ) from e
    return ndimage, coo_matrix, dijkstra


def _grid_graph(free: np.ndarray, res: float):
    """The 8-connected graph of the free cells (no corner cutting), edge lengths in m."""
    _, coo_matrix, _ = _scipy()
    ny, nx = free.shape
    idx = np.arange(ny * nx).reshape(ny, nx)
    rows, cols, w = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r0, r1 = 0, ny - dr
        c0, c1 = max(0, -dc), nx - max(0, dc)
        a = free[r0:r1, c0:c1] & free[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
        if dr and dc:  # a diagonal needs both side cells free
            a &= free[r0 + dr:r1 + dr, c0:c1] & free[r0:r1, c0 + dc:c1 + dc]
        s = idx[r0:r1, c0:c1][a]
        t = idx[r0 + dr:r1 + dr, c0 + dc:c1 + dc][a]
        rows += [s, t]
        cols += [t, s]
        step = res * (math.sqrt(2.0) if dr and dc else 1.0)
        w += [np.full(s.size, step)] * 2
    n = ny * nx
    return coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n)).tocsr()


class GeodesicFields:
    """Per lasso term of a :class:`~cbf_envs.task.Task`, the geodesic field of its goal.

    ``values(i, P)`` gives, for objective ``i``'s lasso terms
    (:meth:`cbf_envs.task.Task.lasso_shortfalls` order), the shortfalls (m, <= 0): minus
    the geodesic distance of the term's robot to its region for a positive region
    literal about one robot, the straight-line ``clip(sign * d, -diag, 0)`` for any other
    literal (a negated goal, a named proposition such as connectivity).
    """

    def __init__(self, task, res: float = 0.025, margin: float = 0.035):
        from cbf_envs.grid import Grid

        ndimage, _, dijkstra = _scipy()
        self.task = task
        sc = task.scenario
        self.grid = Grid(sc, res=res, margin=margin)
        self.cap = CAP_DIAGONALS * task.diag
        g = self.grid
        self._x0 = g.x0 + 0.5 * g.res  # first cell centre
        self._y0 = g.y0 + 0.5 * g.res
        cache: dict[tuple, np.ndarray] = {}
        graphs: dict[bytes, object] = {}
        # per objective, per lasso term: (field or None, proposition, sign, robot index)
        self._terms: list[list[tuple[np.ndarray | None, int, float, int]]] = []
        props = sc.propositions()
        for i, o in enumerate(task.objectives):
            idx, sign, _, _ = task._lasso_terms[i]
            out = []
            for k, s in zip(idx.tolist(), sign.tolist(), strict=True):
                prop = props[k]
                robot, _, region = prop.partition(".")
                field, ri = None, -1
                if s > 0 and region in sc.regions and robot in sc.robots:
                    ri = sc.robot_index(robot)
                    sig = frozenset(lit for lit in o.sigma if lit.robot == robot
                                    and lit.region in sc.regions)
                    key = (robot, region, sig)
                    field = cache.get(key)
                    if field is None:
                        free = g.free(sig, robot)
                        fb = free.tobytes()
                        if fb not in graphs:
                            graphs[fb] = _grid_graph(free, g.res)
                        field = self._field(graphs[fb], free, g.metric[region] >= 0.0,
                                            ndimage, dijkstra)
                        cache[key] = field
                out.append((field, k, s, ri))
            self._terms.append(out)
        self.n_fields = len(cache)
        self._last: tuple | None = None  # (key, values) of the last call

    def _field(self, graph, free, inside, ndimage, dijkstra) -> np.ndarray:
        g = self.grid
        src = np.flatnonzero((inside & free).ravel())
        if src.size == 0:  # the goal has no free cell: straight-line only
            return np.full(free.shape, np.nan)
        d = dijkstra(graph, directed=False, indices=src, min_only=True)
        d = np.minimum(d.reshape(free.shape), self.cap)
        d[~free] = np.inf
        # a blocked cell: its nearest free cell's value plus the distance to it
        dist, (ri, ci) = ndimage.distance_transform_edt(~free, return_indices=True)
        out = d[ri, ci] + dist * g.res
        out[~np.isfinite(out)] = self.cap
        return np.minimum(out, self.cap)

    def _sample(self, field: np.ndarray, p: np.ndarray) -> float:
        g = self.grid
        fx = (p[0] - self._x0) / g.res
        fy = (p[1] - self._y0) / g.res
        c0 = int(min(max(math.floor(fx), 0), g.nx - 2))
        r0 = int(min(max(math.floor(fy), 0), g.ny - 2))
        tx = min(max(fx - c0, 0.0), 1.0)
        ty = min(max(fy - r0, 0.0), 1.0)
        f = field[r0:r0 + 2, c0:c0 + 2]
        return float((1 - ty) * ((1 - tx) * f[0, 0] + tx * f[0, 1])
                     + ty * ((1 - tx) * f[1, 0] + tx * f[1, 1]))

    def values(self, i: int, P: np.ndarray) -> np.ndarray:
        """Shortfalls (m, <= 0) of objective ``i``'s lasso terms at the points ``P`` (the
        last result is kept: a step's team and per-agent rewards ask for the same points).
        """
        key = (i, P.shape, P.tobytes())
        if self._last is not None and self._last[0] == key:
            return self._last[1].copy()
        task = self.task
        metric = task.at(P).metric
        out = np.empty(len(self._terms[i]))
        for t, (field, k, s, ri) in enumerate(self._terms[i]):
            straight = min(max(s * float(metric[k]), -task.diag), 0.0)
            if field is None or straight == 0.0 or np.isnan(field[0, 0]):
                out[t] = straight
                continue
            out[t] = -max(self._sample(field, P[ri]), -straight)
        self._last = (key, out.copy())
        return out


class GeodesicReward(LassoReward):
    """:class:`~cbf_envs.rewards.LassoReward` shaped with geodesic goal distances
    (``reward="geodesic"``; module docstring). Same parameters and terms; the potential
    is ``shaping * (D_g + phi_g)`` with ``phi_g`` the lasso potential whose positive
    region goal terms are geodesic, ``D_g = 2 * Task.lasso_bound`` its bound.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._fields: GeodesicFields | None = None

    def fields(self, env) -> GeodesicFields:
        """The fields of ``env``'s current task (recomputed when the task changes)."""
        task = env.sim.task
        if self._fields is None or self._fields.task is not task:
            self._fields = GeodesicFields(task)
        return self._fields

    def _terms(self, env, P):
        task = env.sim.task
        task.next_weight = self.next_weight
        i = task.index
        return self.fields(env).values(i, P) * task._lasso_weights(i), task._lasso_terms[i][3]

    def bound(self, env) -> float:
        task = env.sim.task
        task.next_weight = self.next_weight
        return CAP_DIAGONALS * task.lasso_bound

    def potential(self, env, P=None, index=None) -> float:
        task = env.sim.task
        P = env.sim.points() if P is None else P
        if index is not None and index != task.index:
            raise ValueError("GeodesicReward.potential: only the current objective")
        v, _ = self._terms(env, P)
        return task_kernels.lasso_phi(self.shaping, self.bound(env), float(v.sum()))

    def agent_potentials(self, env, P=None) -> np.ndarray:
        P = env.sim.points() if P is None else P
        v, share = self._terms(env, P)
        task = env.sim.task
        part = v @ share if len(share) else np.zeros(task.scenario.n)
        return self.shaping * (self._agent_bounds(task) + part)

    def _agent_bounds(self, task) -> np.ndarray:
        return CAP_DIAGONALS * super()._agent_bounds(task)

    def __call__(self, env, events, P: np.ndarray) -> float:
        v, _ = self._terms(env, P)
        r, self._phi = task_kernels.lasso_reward(
            self.bonus, self.shaping, self.discount, self.cost_weight, self.time_penalty,
            self.bound(env), float(v.sum()), self._phi, bool(events.switched),
            float(events.cost))
        return r



class GeodesicPolicy:
    """Each robot with a lasso term heads at full speed down its geodesic field (the
    steepest descent of the shortest-path distance to its goal round the unsafe regions;
    idle robots towards their next goal, as the lasso potential weights them), SB3's
    ``predict``. A map-aware nominal (it reads the map, as the planner reference does):
    pass it through :class:`shields.ShieldWrapper`. Robots without a term hold still.
    """

    def __init__(self, env, probe: float = 0.02):
        self.env = env
        self.probe = float(probe)
        self._fields: GeodesicFields | None = None

    def fields(self) -> GeodesicFields:
        task = self.env.unwrapped.sim.task
        if self._fields is None or self._fields.task is not task:
            fn = getattr(self.env.unwrapped, "reward_fn", None)
            self._fields = (fn.fields(self.env.unwrapped) if isinstance(fn, GeodesicReward)
                            else GeodesicFields(task))
        return self._fields

    def velocities(self) -> np.ndarray:
        """(N, 2) velocities, m/s: full speed down each robot's field."""
        base = self.env.unwrapped
        f = self.fields()
        task = base.sim.task
        sc = base.scenario
        P = base.sim.points()
        u = np.zeros((sc.n, 2))
        metric = task.at(P).metric
        taken = set()
        h = self.probe
        for field, k, _, r in f._terms[task.index]:
            if field is None or np.isnan(field[0, 0]) or r in taken:
                continue  # (a robot's first goal term leads)
            taken.add(r)
            p = P[r]
            if metric[k] >= 0.02:
                continue  # inside its goal by 2 cm: hold
            gx = f._sample(field, p + (h, 0)) - f._sample(field, p - (h, 0))
            gy = f._sample(field, p + (0, h)) - f._sample(field, p - (0, h))
            n = math.hypot(gx, gy)
            if n > 1e-9:
                u[r] = -np.array([gx, gy]) / n * sc.max_speed
        return u

    def predict(self, observation=None, state=None, episode_start=None, deterministic=True):
        base = self.env.unwrapped
        return base.action_from_velocity(self.velocities()), state
