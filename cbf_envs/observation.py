"""Observation encoding shared by the Gymnasium and the PettingZoo environments.

The observation is a float32 vector built from the labelled points, headings and the
task tracker: enough for a policy to solve every objective without privileged access.
Blocks (``N`` robots, ``R`` regions, ``Q`` named propositions, ``M = N R + Q``
propositions in :meth:`Scenario.propositions` order, ``K`` objectives):

=============  =======  =================================================  ==========
block          size     entries                                            units
=============  =======  =================================================  ==========
``robots``     N*s      per robot: x, y (and cos theta, sin theta: unicycle) m, 1
``regions``    N*R*3    per robot and region: c_x - p_x, c_y - p_y, d       m
``named``      Q        distance-like value of each named proposition       m
``goal``       M        +1 / -1 / 0: literal p / !p of Gamma_i / absent      1
``safety``     M        +1 / -1 / 0: literal p / !p of Sigma_i / absent      1
``stage``      K        one-hot index i of the current objective R_{i+1}    1
``targets``    N*6      per robot: has a current goal (0/1), c_x - p_x,      1, m, m,
                        c_y - p_y of it; has a next goal (0/1), its c - p   1, m, m
``progress``   3        prefix done (0/1), lasso progress, Phi (m)          1, 1, m
``local``      N*L*L    optional (``local_map=L``): per robot, the          m
                        clearance at an L x L grid of points round it
=============  =======  =================================================  ==========

``d`` is the distance-like barrier of ``robot.region`` (metres, > 0 inside). The
current objective is defined by the ``goal``, ``safety`` and ``stage`` blocks; they
change exactly when the stage changes. A robot's *current goal* is the region of its
positive literal in ``Gamma_i``, its *next goal* that of the next objective along the
lasso with a literal about it (:meth:`cbf_envs.task.Task.targets`); without one the
flag and the vector are 0. *Lasso progress* is ``1 + phi_i / D`` in ``[0, 1]``, with
``phi_i`` the lasso potential (:meth:`cbf_envs.task.Task.lasso_potential`: current
goals and idle robots' next goals) and ``D`` its bound; ``Phi`` is the potential of
the goal literals alone (minus the total remaining distance to them). Every entry is
bounded and takes the same range in every episode (no counter of cycles or steps).

``local`` (off by default; ``LassoEnv(local_map=L)``, ``L`` odd >= 3) is a robot-centred
local map, what a range sensor would give: at the points ``p_i + LOCAL_SPACING * (a, b)``,
``a, b`` in ``-(L-1)/2 .. (L-1)/2`` (rows ``b``, then columns ``a``, world axes), the
clearance of robot ``i``'s labelled point: the distance to the nearest unsafe region (a
region of a negated literal about ``i`` in some safety set of the lasso), negative
inside one, and to the arena's edge, clipped to ``[-LOCAL_CLIP, LOCAL_CLIP]`` m. It is
sampled (bilinear) from the planner's grid of region metrics (:class:`cbf_envs.grid.Grid`,
2.5 cm; an ellipse's metric is a lower bound of its distance). Where a wall is, and its
shape, is local and in the robot's frame, the same on every map: what a policy needs to go
round one (TrapLasso) without learning the map from the region list.
"""

from __future__ import annotations

import math

import numpy as np

from cbf_envs import kernels
from cbf_envs.task import Task
from shields.dynamics import dynamics_class

__all__ = ["ObservationBuilder", "LOCAL_SPACING", "LOCAL_CLIP"]

LOCAL_SPACING = 0.1  # m between the points of the local map
LOCAL_CLIP = 0.5  # m: clearances are clipped to [-LOCAL_CLIP, LOCAL_CLIP]


class ObservationBuilder:
    """Encode the world and the task as fixed-layout float32 vectors.

    Parameters
    ----------
    task : Task
    n_stages : int, optional
        Size ``K`` of the one-hot stage block (default: the lasso's length). Random maps
        fix it to their largest lasso so the space does not change between maps.
    local_map : int, optional
        Side ``L`` (odd, >= 3) of each robot's local map block (module docstring); None
        (default): no such block.
    """

    def __init__(self, task: Task, n_stages: int | None = None, local_map: int | None = None):
        sc = task.scenario
        self.task = task
        self.n = sc.n
        # the model advertises a heading: cos, sin of it are features (Dynamics.has_heading)
        self.unicycle = dynamics_class(sc.dynamics_kind).has_heading
        self.s = 4 if self.unicycle else 2
        self.regions = list(sc.regions)
        self.region_xy = np.array([sc.regions[g].center for g in self.regions]).reshape(-1, 2)
        self.named = list(sc.named)
        # Region and named values come from the task's one evaluation per step
        # (Task.world: robot.region propositions first, then named ones).
        self.props = sc.propositions()
        self.K = n_stages or len(task.objectives)
        if len(task.objectives) > self.K:
            raise ValueError(f"lasso has {len(task.objectives)} objectives > n_stages={self.K}")
        self._flags = [self._objective_flags(i) for i in range(len(task.objectives))]
        xmin, xmax, ymin, ymax = sc.arena
        self.diag = float(math.hypot(xmax - xmin, ymax - ymin))
        self.extent = float(max(abs(xmin), abs(xmax), abs(ymin), abs(ymax)))
        self.base_size = (
            self.n * self.s + self.n * len(self.regions) * 3 + len(self.named)
            + 2 * len(self.props) + self.K + 6 * self.n + 3
        )
        self._local = _LocalMap(task, local_map) if local_map is not None else None
        self.local_size = 0 if self._local is None else self._local.size
        self.size = self.base_size + self.n * self.local_size
        self._layout = self._make_layout()
        self._mine = [self._agent_props(i) for i in range(self.n)]
        n = self.n  # agent i's others: every j != i, in order (agent_views)
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)],
                                dtype=np.intp).reshape(n, n - 1)
        lo, hi = self.bounds()
        self._lo, self._hi = lo[: self.base_size], hi[: self.base_size]
        self._compile()

    def _compile(self) -> None:
        """Index plans for :meth:`encode`: a template per objective (static entries),
        the affine entries (positions, region offsets ``c - p``: ``val * P.flat[col] +
        const`` at ``idx``), and the slots of the metrics and headings.
        """
        n, R, s = self.n, len(self.regions), self.s
        lay = self._layout
        rob0, reg0 = lay["robots"].start, lay["regions"].start
        cols, vals, const, idx = [], [], [], []  # one row of A per affine entry
        for i in range(n):
            for c in range(2):  # p_i
                cols.append(2 * i + c)
                vals.append(1.0)
                const.append(0.0)
                idx.append(rob0 + s * i + c)
            for g in range(R):  # c_g - p_i
                for c in range(2):
                    cols.append(2 * i + c)
                    vals.append(-1.0)
                    const.append(float(self.region_xy[g, c]))
                    idx.append(reg0 + 3 * (i * R + g) + c)
        self._plans = []  # per objective: the affine rows, plus c - p of the targets
        tg0 = lay["targets"].start
        for k in range(len(self._flags)):
            cur, nxt = self.task.targets(k)
            c2, v2, k2, i2 = list(cols), list(vals), list(const), list(idx)
            for i in range(n):
                for slot, reg in ((0, cur[i]), (3, nxt[i])):
                    if reg is None:
                        continue
                    for c in range(2):
                        c2.append(2 * i + c)
                        v2.append(-1.0)
                        k2.append(float(self.task.scenario.regions[reg].center[c]))
                        i2.append(tg0 + 6 * i + slot + 1 + c)
            self._plans.append((np.array(c2, dtype=np.intp), np.array(v2), np.array(k2),
                                np.array(i2, dtype=np.intp)))
        met = [reg0 + 3 * k + 2 for k in range(n * R)]  # robot.region metrics
        met += list(range(lay["named"].start, lay["named"].stop))
        self._met_idx = np.array(met, dtype=np.intp)
        self._cs_idx = np.array([rob0 + s * i + 2 + c for i in range(n) for c in range(2)]
                                if self.unicycle else [], dtype=np.intp)
        self._templates = []  # goal and safety flags, stage one-hot: fixed per objective
        for i, flags in enumerate(self._flags):
            o = np.zeros(self.base_size, dtype=np.float32)
            o[lay["goal"].start : lay["safety"].stop] = flags
            o[lay["stage"].start + i] = 1.0
            cur, nxt = self.task.targets(i)
            for r in range(n):
                o[lay["targets"].start + 6 * r] = float(cur[r] is not None)
                o[lay["targets"].start + 6 * r + 3] = float(nxt[r] is not None)
            self._templates.append(o)
        # the kernel's inputs per objective (cbf_envs.kernels.ObsPlan)
        self._obs_plans = [kernels.ObsPlan(tm, *pl, self._met_idx, bool(self.unicycle),
                                           self._cs_idx, self._lo, self._hi)
                           for tm, pl in zip(self._templates, self._plans, strict=True)]

    def _objective_flags(self, i: int) -> np.ndarray:
        o = self.task.objectives[i]
        idx = {p: k for k, p in enumerate(self.props)}
        g = np.zeros(len(self.props))
        s = np.zeros(len(self.props))
        for lit in o.gamma:
            g[idx[lit.prop]] = 1.0 if lit.positive else -1.0
        for lit in o.sigma:
            s[idx[lit.prop]] = 1.0 if lit.positive else -1.0
        return np.concatenate([g, s])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Finite ``low``/``high`` of the Box (positions are kept inside the arena)."""
        lo, hi = [], []
        big = self.diag + self.extent  # distance-like values are bounded by the arena
        for _ in range(self.n):
            lo += [-self.extent, -self.extent] + ([-1.0, -1.0] if self.unicycle else [])
            hi += [self.extent, self.extent] + ([1.0, 1.0] if self.unicycle else [])
        k = self.n * len(self.regions) * 3 + len(self.named)
        lo += [-big] * k
        hi += [big] * k
        k = 2 * len(self.props)
        lo += [-1.0] * k + [0.0] * self.K + [0.0, -big, -big, 0.0, -big, -big] * self.n
        hi += [1.0] * k + [1.0] * self.K + [1.0, big, big, 1.0, big, big] * self.n
        lo += [0.0, 0.0, -big * max(1, len(self.props))]
        hi += [1.0, 1.0, 0.0]
        lo += [-LOCAL_CLIP] * (self.n * self.local_size)
        hi += [LOCAL_CLIP] * (self.n * self.local_size)
        return np.array(lo, dtype=np.float32), np.array(hi, dtype=np.float32)

    def layout(self) -> dict[str, slice]:
        """Slices of each block in the joint vector."""
        return self._layout

    def _agent_props(self, i: int) -> np.ndarray:
        """1 for every proposition about agent ``i`` (its regions, its named props)."""
        name = self.task.scenario.robots[i]
        mine = np.array([1.0 if p.split(".")[0] == name and "." in p else 0.0
                         for p in self.props])
        for q, t in self.task.scenario.named.items():
            if name in t["robots"]:
                mine[self.props.index(q)] = 1.0
        return mine

    def _make_layout(self) -> dict[str, slice]:
        out, k = {}, 0
        for name, size in (
            ("robots", self.n * self.s),
            ("regions", self.n * len(self.regions) * 3),
            ("named", len(self.named)),
            ("goal", len(self.props)),
            ("safety", len(self.props)),
            ("stage", self.K),
            ("targets", 6 * self.n),
            ("progress", 3),
            ("local", self.n * self.local_size),
        ):
            out[name] = slice(k, k + size)
            k += size
        return out

    def objective_slice(self) -> slice:
        """Entries that define the current objective (goal, safety and stage blocks)."""
        lay = self.layout()
        return slice(lay["goal"].start, lay["stage"].stop)

    def encode(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Joint observation for state ``x`` (N, d) with labelled points ``P`` (N, 2),
        clipped to :meth:`bounds` (a new float32 array; written block by block).
        """
        t = self.task
        P = np.ascontiguousarray(P, dtype=float)
        x = np.ascontiguousarray(x, dtype=float)
        if P.shape != (self.n, 2) or x.shape != (self.n, 3 if self.unicycle else 2):
            raise ValueError(f"encode needs the state ({self.n}, {3 if self.unicycle else 2})"
                             f" and points ({self.n}, 2) of the team; got {x.shape}, {P.shape}")
        D = t.lasso_bound
        prog = (1.0 if t.prefix_done else 0.0,
                1.0 + t.lasso_potential(P) / D if D > 0 else 1.0, t.phi)
        o = np.empty(self.size, dtype=np.float32)
        if self._local is None:
            kernels.encode(*self._obs_plans[t.index], P, t.world(P)[0], x, kernels.NO_SC, prog,
                           o)
            return o
        kernels.encode(*self._obs_plans[t.index], P, t.world(P)[0], x, kernels.NO_SC, prog,
                       o[: self.base_size])
        o[self.base_size:] = self._local.encode(P).reshape(-1)
        return o

    def encode_agent(
        self, i: int, x: np.ndarray, P: np.ndarray, full: np.ndarray | None = None
    ) -> np.ndarray:
        """Agent ``i``'s view (PettingZoo): own state, its regions, the others relative to
        it, named propositions, the shared objective, its part in it, and progress.

        Layout: own ``s`` | regions ``R*3`` | others ``(N-1)*2`` (p_j - p_i, m) |
        named ``Q`` | goal ``M`` | safety ``M`` | mine ``M`` (1 where the proposition is
        about agent i) | stage ``K`` | targets ``6`` (its row of the ``targets`` block) |
        progress ``3`` | its local map ``L*L`` (with ``local_map``). ``full``: the joint
        observation of
        the same state, if already encoded (it is sliced, not recomputed).
        """
        if full is None:
            full = self.encode(x, P)
        return self.agent_views(full, P)[i]

    def agent_views(self, full: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Every agent's view (:meth:`encode_agent`'s layout), ``(..., N, D_agent)``
        float32 (not clipped), from joint observations ``full`` (..., D) and the points
        ``P`` (..., N, 2) of the same states: one team, or a batch of teams
        (:class:`cbf_envs.parallel_vector.LassoParallelVectorEnv`).
        """
        lay, n = self._layout, self.n
        full = np.asarray(full)
        P = np.asarray(P, dtype=float)
        lead = full.shape[:-1]

        def per(block, w):  # (..., N, w): agent i's row of a per-robot block
            return full[..., lay[block]].reshape(lead + (n, w))

        def shared(block):  # (..., N, w): the same entries for every agent
            v = full[..., lay[block]]
            return np.broadcast_to(v[..., None, :], lead + (n, v.shape[-1]))

        rel = P[..., self._others, :] - P[..., :, None, :]  # (..., N, N-1, 2): p_j - p_i
        mine = np.broadcast_to(np.asarray(self._mine, dtype=float), lead + (n, len(self.props)))
        return np.concatenate(
            [per("robots", self.s), per("regions", 3 * len(self.regions)),
             rel.reshape(lead + (n, 2 * (n - 1))), shared("named"), shared("goal"),
             shared("safety"), mine, shared("stage"), per("targets", 6), shared("progress"),
             per("local", self.local_size)], axis=-1).astype(np.float32)

    def mirror_agents(self, views: np.ndarray, sx: float, sy: float) -> np.ndarray:
        """Agent views ``(..., D)`` of the state mirrored in the world axes (``x -> sx x``,
        ``y -> sy y``, ``sx, sy`` in ``{1, -1}``; the map, regions and robots mirrored
        with it, a connectivity proposition with its offset ``delta1`` times ``sx``): the
        view that :meth:`encode_agent` gives in the mirrored world, for data augmentation
        (the arena must be symmetric about the origin in each flipped axis).
        Positions, offsets and vectors flip, headings flip with them (``cos``: ``sx``,
        ``sin``: ``sy``), distance-like values and flags stay, each local map is mirrored
        along its flipped axes. The matching action is the velocity ``(sx vx, sy vy)``.
        """
        if sx not in (1, -1) or sy not in (1, -1):
            raise ValueError(f"sx and sy must be 1 or -1, got {sx!r}, {sy!r}")
        x0, x1, y0, y1 = self.task.scenario.arena
        if (sx == -1 and not math.isclose(x0, -x1)) or (sy == -1 and not math.isclose(y0, -y1)):
            raise ValueError(f"mirroring needs an arena symmetric about 0 in each flipped "
                             f"axis; this one is {self.task.scenario.arena}")
        v = np.array(views, dtype=np.float32, copy=True)
        f = np.ones(v.shape[-1], dtype=np.float32)
        R, M, L = len(self.regions), len(self.props), self.local_size
        pairs = [0] + [self.s + 3 * g for g in range(R)]  # own x, y; each c - p
        k = self.s + 3 * R
        pairs += [k + 2 * j for j in range(self.n - 1)]  # p_j - p_i
        t0 = k + 2 * (self.n - 1) + len(self.named) + 3 * M + self.K  # targets row
        pairs += [t0 + 1, t0 + 4]
        for j in pairs:
            f[j], f[j + 1] = sx, sy
        if self.unicycle:
            f[2], f[3] = sx, sy
        v *= f
        if L:
            side = self._local.side
            grid = v[..., v.shape[-1] - L:].reshape(v.shape[:-1] + (side, side))
            if sx == -1:
                grid = grid[..., ::-1]  # columns a (x)
            if sy == -1:
                grid = grid[..., ::-1, :]  # rows b (y)
            v[..., v.shape[-1] - L:] = grid.reshape(v.shape[:-1] + (L,))
        return v

    def agent_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.bounds()
        lay = self.layout()
        s, R, M = self.s, len(self.regions), len(self.props)
        parts_lo = [lo[lay["robots"]][:s], lo[lay["regions"]][: R * 3],
                    np.full((self.n - 1) * 2, -self.diag), lo[lay["named"]],
                    lo[lay["goal"]], lo[lay["safety"]], np.zeros(M), lo[lay["stage"]],
                    lo[lay["targets"]][:6], lo[lay["progress"]],
                    lo[lay["local"]][: self.local_size]]
        parts_hi = [hi[lay["robots"]][:s], hi[lay["regions"]][: R * 3],
                    np.full((self.n - 1) * 2, self.diag), hi[lay["named"]],
                    hi[lay["goal"]], hi[lay["safety"]], np.ones(M), hi[lay["stage"]],
                    hi[lay["targets"]][:6], hi[lay["progress"]],
                    hi[lay["local"]][: self.local_size]]
        return (np.concatenate(parts_lo).astype(np.float32),
                np.concatenate(parts_hi).astype(np.float32))


class _LocalMap:
    """The ``local`` block's sampler (module docstring): per robot, a clearance grid."""

    def __init__(self, task: Task, side: int):
        from cbf_envs.grid import Grid

        if isinstance(side, bool) or not isinstance(side, (int, np.integer)) \
                or side < 3 or side % 2 == 0:
            raise ValueError(f"local_map must be an odd int >= 3 (the side of each robot's "
                             f"local map, in points {LOCAL_SPACING} m apart), got {side!r}")
        sc = task.scenario
        self.side = int(side)
        self.size = self.side * self.side
        h = (self.side - 1) // 2
        a = np.arange(-h, h + 1) * LOCAL_SPACING
        ox, oy = np.meshgrid(a, a)  # rows b (y), columns a (x)
        self.offsets = np.stack([ox.ravel(), oy.ravel()], axis=1)  # (L*L, 2)
        g = Grid(sc, res=0.025, margin=0.0)
        self.x0, self.y0, self.res = g.x0 + 0.5 * g.res, g.y0 + 0.5 * g.res, g.res
        self.nx, self.ny = g.nx, g.ny
        self.arena = tuple(float(v) for v in sc.arena)
        unsafe: list[set[str]] = [set() for _ in range(sc.n)]
        for o in task.objectives:
            for lit in o.sigma:
                if not lit.positive and lit.region in sc.regions and lit.robot in sc.robots:
                    unsafe[sc.robot_index(lit.robot)].add(lit.region)
        far = np.full((g.ny, g.nx), LOCAL_CLIP)
        self.fields = np.stack([
            np.clip(np.min([-g.metric[r] for r in sorted(u)] + [far], axis=0),
                    -LOCAL_CLIP, LOCAL_CLIP) for u in unsafe])  # (N, ny, nx)

    def encode(self, P: np.ndarray) -> np.ndarray:
        """(..., N, L*L) clearances at the points round each robot of ``P`` (..., N, 2):
        one team (N, 2), or a batch of teams (B, N, 2) (:class:`cbf_envs.vector.
        LassoVectorEnv`), entry by entry the same numbers.
        """
        n = P.shape[-2]
        Q = P[..., :, None, :] + self.offsets  # (..., N, L*L, 2)
        fx = (Q[..., 0] - self.x0) / self.res
        fy = (Q[..., 1] - self.y0) / self.res
        c0 = np.clip(np.floor(fx).astype(np.intp), 0, self.nx - 2)
        r0 = np.clip(np.floor(fy).astype(np.intp), 0, self.ny - 2)
        tx = np.clip(fx - c0, 0.0, 1.0)
        ty = np.clip(fy - r0, 0.0, 1.0)
        i = np.arange(n)[:, None]
        F = self.fields
        v = ((1 - ty) * ((1 - tx) * F[i, r0, c0] + tx * F[i, r0, c0 + 1])
             + ty * ((1 - tx) * F[i, r0 + 1, c0] + tx * F[i, r0 + 1, c0 + 1]))
        x0, x1, y0, y1 = self.arena
        edge = np.minimum(np.minimum(Q[..., 0] - x0, x1 - Q[..., 0]),
                          np.minimum(Q[..., 1] - y0, y1 - Q[..., 1]))
        return np.clip(np.minimum(v, edge), -LOCAL_CLIP, LOCAL_CLIP)
