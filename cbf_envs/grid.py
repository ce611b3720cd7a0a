"""The occupancy grid of the planner (:mod:`cbf_envs.planner`): cell centres, every
region's distance-like metric at them (:func:`region_metric`), the free cells of an
objective for one robot, the deepest target cell in its goal regions, and A* between
points (8-connected, octile heuristic).
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from cbf_envs.scenario import Region, Scenario

SQRT2 = math.sqrt(2.0)


def region_metric(reg: Region, pts: np.ndarray) -> np.ndarray:
    """Signed distance-like value of ``reg`` at ``pts`` (..., 2), m, > 0 inside: its
    shape's :meth:`~cbf_envs.shapes.Shape.distance` (exact for discs and rectangles, a
    lower bound of the distance outside an ellipse: conservative for obstacles).
    """
    return reg.geometry.distance(pts)


class Grid:
    """The occupancy grid of one scenario: cell centres and every region's metric."""

    def __init__(self, scenario: Scenario, res: float = 0.025, margin: float = 0.035):
        self.sc = scenario
        self.res, self.margin = float(res), float(margin)
        x0, x1, y0, y1 = scenario.arena
        self.x0, self.y0 = x0, y0
        self.nx, self.ny = int(round((x1 - x0) / res)), int(round((y1 - y0) / res))
        xs = x0 + (np.arange(self.nx) + 0.5) * res
        ys = y0 + (np.arange(self.ny) + 0.5) * res
        X, Y = np.meshgrid(xs, ys)  # (ny, nx)
        self.pts = np.stack([X, Y], axis=-1)
        self.metric = {g: region_metric(r, self.pts) for g, r in scenario.regions.items()}
        inner = (X - x0 >= margin) & (x1 - X >= margin) & (Y - y0 >= margin) & (y1 - Y >= margin)
        self.arena_ok = inner

    def cell(self, p) -> tuple[int, int]:
        """(row, col) of the cell containing point ``p`` (clipped into the grid)."""
        c = int((p[0] - self.x0) / self.res)
        r = int((p[1] - self.y0) / self.res)
        return min(max(r, 0), self.ny - 1), min(max(c, 0), self.nx - 1)

    def point(self, rc: tuple[int, int]) -> np.ndarray:
        return self.pts[rc[0], rc[1]].copy()

    def free(self, sigma, robot: str, avoid: list[tuple[np.ndarray, float]] = ()) -> np.ndarray:
        """Free cells of ``robot`` under the region literals of ``sigma`` (see module)."""
        ok = self.arena_ok.copy()
        for lit in sigma:
            if lit.robot != robot or lit.region not in self.metric:
                continue
            m = self.metric[lit.region]
            ok &= (m >= self.margin) if lit.positive else (m <= -self.margin)
        for c, r in avoid:
            ok &= np.linalg.norm(self.pts - c, axis=-1) >= r
        return ok

    def astar(self, free: np.ndarray, start, goal_rc: tuple[int, int]) -> list[np.ndarray] | None:
        """A* (8-connected, no corner cutting) from the cell of point ``start`` to
        ``goal_rc``; the path as points (start first), or None. A blocked start cell
        is left through its nearest free cell.
        """
        ny, nx = free.shape
        fr = free.ravel().tolist()
        s_rc = self.cell(start)
        s = s_rc[0] * nx + s_rc[1]
        g = goal_rc[0] * nx + goal_rc[1]
        if not fr[g]:
            return None
        if not fr[s]:
            d = np.where(free, np.linalg.norm(self.pts - np.asarray(start), axis=-1), np.inf)
            k = int(np.argmin(d))
            if not np.isfinite(d.ravel()[k]) or d.ravel()[k] > 0.15:
                return None
            s = k
        gr, gc = divmod(g, nx)
        steps = ((0, 1, 1.0), (0, -1, 1.0), (1, 0, 1.0), (-1, 0, 1.0),
                 (1, 1, SQRT2), (1, -1, SQRT2), (-1, 1, SQRT2), (-1, -1, SQRT2))
        best = {s: 0.0}
        parent = {s: -1}
        sr, sc_ = divmod(s, nx)
        heap = [(math.hypot(sr - gr, sc_ - gc), 0.0, s)]
        closed = set()
        while heap:
            _, cost, k = heapq.heappop(heap)
            if k in closed:
                continue
            if k == g:
                break
            closed.add(k)
            r, c = divmod(k, nx)
            for dr, dc, w in steps:
                rr, cc = r + dr, c + dc
                if not (0 <= rr < ny and 0 <= cc < nx):
                    continue
                kk = rr * nx + cc
                if not fr[kk] or kk in closed:
                    continue
                if dr and dc and not (fr[r * nx + cc] and fr[rr * nx + c]):
                    continue
                nc = cost + w
                if nc < best.get(kk, math.inf):
                    best[kk] = nc
                    parent[kk] = k
                    heapq.heappush(heap, (nc + math.hypot(rr - gr, cc - gc), nc, kk))
        else:
            return None
        out = []
        k = g
        while k != -1:
            out.append(self.pts.reshape(-1, 2)[k].copy())
            k = parent[k]
        out.reverse()
        return out

    def target(self, free: np.ndarray, gamma, robot: str, depth: float,
               away: np.ndarray | None = None, spread: float = 0.2,
               off_centre: bool = False) -> tuple[int, int] | None:
        """The deepest free cell inside every goal region of ``robot`` (by ``depth``),
        at least ``spread`` m from ``away`` if given, or (``off_centre``: a region two
        robots share) ``spread / 2`` m from the deepest point; None if there is none.
        """
        inside = free.copy()
        score = np.full(free.shape, np.inf)
        any_goal = False
        for lit in gamma:
            if lit.robot != robot or lit.region not in self.metric:
                continue
            m = self.metric[lit.region] if lit.positive else -self.metric[lit.region]
            any_goal = True
            inside &= m >= depth
            score = np.minimum(score, m)
        if not any_goal:
            return None
        if away is not None:
            inside &= np.linalg.norm(self.pts - away, axis=-1) >= spread
        elif off_centre and inside.any():
            c = self.pts.reshape(-1, 2)[int(np.argmax(np.where(inside, score, -np.inf)))]
            inside &= np.linalg.norm(self.pts - c, axis=-1) >= spread / 2
        if not inside.any():
            return None
        k = int(np.argmax(np.where(inside, score, -np.inf)))
        return divmod(k, free.shape[1])

