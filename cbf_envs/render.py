"""Rendering: ``rgb_array`` frames for the environments and the ``--plot`` figure of a run.

Headless by construction: everything is drawn on a :class:`matplotlib.figure.Figure` with
its own :class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`; pyplot (and its global
figure manager) is never imported, so ``MPLBACKEND`` and ``DISPLAY`` do not matter.

* :class:`Renderer` draws one frame of a world: the arena, every region (light fill and
  its name), the regions of the current objective's ``Sigma_i`` that a robot must avoid
  (hatched red) or stay in (dashed blue), the goal regions of ``Gamma_i`` (thick green
  outline, with the robots that must reach them), connectivity propositions (a dashed
  line between their robots, green when ``h >= 0``, red otherwise), the robots at their
  labelled points (heading ticks for unicycles), their recent trails, and a line naming
  the objective. The static part is rendered once per objective and cached; a frame
  restores it and redraws only the moving artists (blitting).
* :func:`cbf_envs.plot.plot_run` (the ``--plot`` figure of a run) shares the region
  styling below.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch, Rectangle

from cbf_envs.render_window import WindowMixin
from cbf_envs.scenario import Region, Scenario
from cbf_envs.spec import Literal
from cbf_envs.task import Task
from shields.dynamics import dynamics_class

__all__ = ["Renderer", "ROBOT_COLORS"]

# Okabe-Ito, colour-blind safe; red and green are kept for unsafe / goal.
ROBOT_COLORS = (
    "#0072B2", "#E69F00", "#CC79A7", "#56B4E9", "#D55E00", "#000000", "#F0E442", "#999999",
)
_INK = "#222222"
_REGION_FACE = "#e9ecef"
_REGION_EDGE = "#9aa0a6"
_UNSAFE_FACE = "#fbe3e1"
_UNSAFE_EDGE = "#c62828"
_GOAL_FACE = "#e3f4e5"
_GOAL_EDGE = "#2e7d32"
_KEEP_EDGE = "#1565c0"
_OK = "#2e7d32"
_BAD = "#c62828"
_LABEL_BOX = {"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.7}


def _robot_color(i: int) -> str:
    return ROBOT_COLORS[i % len(ROBOT_COLORS)]


def _region_patch(region: Region, **kw):
    """A matplotlib patch of a region (its shape draws itself, :meth:`Shape.patch`)."""
    return region.geometry.patch(**kw)


def _label_positions(regions: Mapping[str, Region]) -> dict[str, tuple[float, float]]:
    """Where each region's name goes: its centre, unless the region holds another
    region's centre (nested or overlapping regions); then towards its far side.
    """
    out = {}
    for g, reg in regions.items():
        c = np.asarray(reg.center, dtype=float)
        inside = [
            np.asarray(o.center, dtype=float)
            for h, o in regions.items()
            if h != g and reg.contains(o.center)
        ]
        if inside:
            away = c - np.mean(inside, axis=0)
            nrm = np.linalg.norm(away)
            away = away / nrm if nrm > 1e-9 else np.array([0.0, 1.0])
            c = c + reg.geometry.label_offset() * away
        out[g] = (float(c[0]), float(c[1]))
    return out


def _literal_regions(lits: Iterable[Literal]) -> dict[str, list[str]]:
    """Region name -> robots of the ``robot.region`` literals in ``lits``."""
    out: dict[str, list[str]] = {}
    for lit in sorted(lits):
        if lit.region is not None:
            out.setdefault(lit.region, []).append(lit.robot)
    return out


def _style_region(patch, unsafe: bool, goal: bool, keep: bool) -> None:
    face, edge, lw, ls, hatch = _REGION_FACE, _REGION_EDGE, 1.0, "-", None
    if unsafe:
        face, edge, lw, hatch = _UNSAFE_FACE, _UNSAFE_EDGE, 1.2, "////"
    if keep:
        edge, lw, ls = _KEEP_EDGE, 1.6, "--"
    if goal:
        face = _GOAL_FACE if not unsafe else face
        edge, lw, ls = _GOAL_EDGE, 2.6, "-"
    patch.set_facecolor(face)
    patch.set_edgecolor(edge)
    patch.set_linewidth(lw)
    patch.set_linestyle(ls)
    patch.set_hatch(hatch)


def _arena_axes(ax, scenario: Scenario, pad: float = 0.04) -> None:
    x0, x1, y0, y1 = scenario.arena
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.add_patch(
        Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor="white", edgecolor=_INK, lw=1.2, zorder=0)
    )


class Renderer(WindowMixin):
    """Frames of a scenario's world for ``render()`` (``rgb_array``) and ``human`` mode.

    Parameters
    ----------
    scenario : Scenario
        The world to draw (arena, regions, named propositions, dynamics).
    size : tuple of int
        ``(width, height)`` of a frame in pixels.
    trail : int
        How many of the most recent points of ``points_history`` each robot's trail shows.

    The figure is built once; :meth:`frame` moves the robots, trails and connectivity
    lines and re-renders only those over a cached background (one per objective).
    :meth:`close` releases the figure (and a ``human`` window, if one was opened).
    """

    _DPI = 100

    def __init__(
        self, scenario: Scenario, size: tuple[int, int] = (640, 400), trail: int = 300
    ):
        w, h = (int(v) for v in size)
        if w < 64 or h < 64:
            raise ValueError(f"render size must be at least (64, 64) pixels, got {tuple(size)!r}")
        if int(trail) < 0:
            raise ValueError(f"trail must be >= 0 points, got {trail!r}")
        self.scenario = scenario
        self.size = (w, h)
        self.trail = int(trail)
        self._dynamics = scenario.make_dynamics()
        self._unicycle = dynamics_class(scenario.dynamics_kind).has_heading  # heading ticks
        self._named = {p: scenario.barrier(p) for p in scenario.named}
        self._warned: set[str] = set()
        self._window = None  # pygame surface once shown; False after a refusal
        self._clock = None
        self._build()

    # -- construction ---------------------------------------------------------------------
    def _build(self) -> None:
        w, h = self.size
        fig = Figure(figsize=(w / self._DPI, h / self._DPI), dpi=self._DPI, facecolor="white")
        self._canvas = FigureCanvasAgg(fig)
        self._fig = fig
        top = 1.0 - 24.0 / h  # a 24 px strip for the objective line
        ax = fig.add_axes((0.005, 0.005, 0.99, top - 0.01))
        ax.set_axis_off()
        _arena_axes(ax, self.scenario)
        self._ax = ax
        sc = self.scenario
        span = min(sc.arena[1] - sc.arena[0], sc.arena[3] - sc.arena[2])
        self._body = max(0.5 * sc.collision_distance, 0.025 * span)
        self._patches: dict[str, Patch] = {}
        self._labels = {}
        pos = _label_positions(sc.regions)
        for g, reg in sc.regions.items():
            p = _region_patch(reg, zorder=1)
            _style_region(p, False, False, False)
            ax.add_patch(p)
            self._patches[g] = p
            self._labels[g] = ax.text(
                *pos[g], g, ha="center", va="center", fontsize=9, color="#555555", zorder=2,
                bbox=_LABEL_BOX,
            )
        anim = {"animated": True}
        self._trails = []
        self._bodies = []
        self._heads = []
        self._names = []
        for i, r in enumerate(sc.robots):
            c = _robot_color(i)
            (tr,) = ax.plot([], [], color=c, lw=1.4, alpha=0.75, zorder=3, **anim)
            body = Circle((0, 0), self._body, facecolor=c, edgecolor=_INK, lw=0.8, zorder=5,
                          **anim)
            ax.add_patch(body)
            (hd,) = ax.plot([], [], color=_INK, lw=1.8, solid_capstyle="round", zorder=6, **anim)
            nm = ax.text(0, 0, r, fontsize=8, color=_INK, ha="left", va="bottom", zorder=7,
                         **anim)
            self._trails.append(tr)
            self._bodies.append(body)
            self._heads.append(hd)
            self._names.append(nm)
        self._conn = {}
        for p in self._named:
            (ln,) = ax.plot([], [], ls=(0, (4, 3)), lw=1.6, color=_OK, zorder=4, **anim)
            tx = ax.text(0, 0, "", fontsize=7, ha="center", va="center", zorder=7,
                         bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none",
                               "alpha": 0.8}, **anim)
            self._conn[p] = (ln, tx)
        self._title = fig.text(0.01, 1.0 - 12.0 / h, "", ha="left", va="center", fontsize=10,
                               color=_INK, **anim)
        self._clock_text = fig.text(0.99, 1.0 - 12.0 / h, "", ha="right", va="center",
                                    fontsize=9, color="#555555", **anim)
        self._animated = (
            self._trails + self._conn_artists() + self._bodies + self._heads + self._names
        )
        self._backgrounds: dict[int, object] = {}
        self._closed = False

    def _conn_artists(self) -> list:
        return [a for pair in self._conn.values() for a in pair]

    def _background(self, task: Task, stage: int):
        bg = self._backgrounds.get(stage)
        if bg is not None:
            return bg
        o = task.objectives[stage]
        unsafe = _literal_regions(lit for lit in o.sigma if not lit.positive)
        keep = _literal_regions(lit for lit in o.sigma if lit.positive)
        goal = _literal_regions(lit for lit in o.gamma if lit.positive)
        for g, p in self._patches.items():
            _style_region(p, g in unsafe, g in goal, g in keep)
            lab = self._labels[g]
            if g in goal:
                lab.set_text(f"{g} \u2190 {', '.join(goal[g])}")
                lab.set_color(_GOAL_EDGE)
                lab.set_fontweight("bold")
            else:
                lab.set_text(g)
                lab.set_color(_UNSAFE_EDGE if g in unsafe else "#555555")
                lab.set_fontweight("normal")
        self._canvas.draw()
        bg = self._canvas.copy_from_bbox(self._fig.bbox)
        self._backgrounds[stage] = bg
        return bg

    # -- frames -------------------------------------------------------------------------
    def frame(
        self,
        states: np.ndarray,
        points_history: Sequence[np.ndarray] | np.ndarray,
        stage: int,
        task: Task,
    ) -> np.ndarray:
        """Draw one frame.

        Parameters
        ----------
        states : ndarray
            Joint state, shape (N, d): x, y in m (and heading theta in rad for unicycles).
        points_history : sequence of ndarray
            Recent labelled points, each (N, 2) in m, oldest first (an array (K, N, 2) too);
            the last ``trail`` of them are drawn.
        stage : int
            Index of the current objective in ``task.objectives``.
        task : Task
            The task tracker (objectives, cycle count, step count).

        Returns
        -------
        ndarray
            The image, shape (H, W, 3), uint8.
        """
        if self._closed:
            raise RuntimeError("Renderer.frame() called after close()")
        sc = self.scenario
        x = np.asarray(states, dtype=float).reshape(sc.n, -1)
        if not 0 <= stage < len(task.objectives):
            raise ValueError(f"stage {stage} out of range 0..{len(task.objectives) - 1}")
        P = self._dynamics.point(x)
        hist = np.asarray(points_history[-self.trail:] if self.trail else [], dtype=float)
        self._move_robots(x, P, hist.reshape(-1, sc.n, 2))
        self._move_links(P)
        self._set_title(task, stage)
        bg = self._background(task, stage)
        self._canvas.restore_region(bg)
        for a in self._animated:
            self._ax.draw_artist(a)
        self._fig.draw_artist(self._title)
        self._fig.draw_artist(self._clock_text)
        img = np.asarray(self._canvas.buffer_rgba())[:, :, :3]
        return np.ascontiguousarray(img[: self.size[1], : self.size[0]])

    def _move_robots(self, x: np.ndarray, P: np.ndarray, hist: np.ndarray) -> None:
        """Each robot's trail (``hist`` (K, N, 2) then ``P``), body, heading tick
        (unicycles) and name at its labelled point.
        """
        for i in range(self.scenario.n):
            pi = P[i]
            if len(hist):
                tr = np.vstack([hist[:, i], pi[None]])
                self._trails[i].set_data(tr[:, 0], tr[:, 1])
            else:
                self._trails[i].set_data([], [])
            self._bodies[i].set_center((pi[0], pi[1]))
            if self._unicycle:
                th = x[i, 2]
                tip = pi + 1.9 * self._body * np.array([np.cos(th), np.sin(th)])
                self._heads[i].set_data([pi[0], tip[0]], [pi[1], tip[1]])
            self._names[i].set_position((pi[0] + 0.8 * self._body, pi[1] + 0.8 * self._body))

    def _move_links(self, P: np.ndarray) -> None:
        """Each connectivity proposition's line and ``h`` label (green iff ``h >= 0``)."""
        for p, (ln, tx) in self._conn.items():
            b = self._named[p]
            hv = float(b.value(P)[0])
            a, c = P[b.i], P[b.j]
            col = _OK if hv >= 0 else _BAD
            ln.set_data([a[0], c[0]], [a[1], c[1]])
            ln.set_color(col)
            m = 0.5 * (a + c)
            tx.set_position((m[0], m[1]))
            tx.set_text(f"{p} {hv:+.2f}")
            tx.set_color(col)

    def _set_title(self, task: Task, stage: int) -> None:
        """The objective line (prefix, suffix cycle or hold) and the clock."""
        o = task.objectives[stage]
        if not o.in_suffix:
            where = "prefix"
        elif o.gamma:
            where = f"cycle {task.cycles + 1}"
        else:
            where = "hold"
        self._title.set_text(f"{o.name}: Gamma = {o.goal_text}  ({where})")
        self._clock_text.set_text(f"t = {task.steps * self.scenario.dt:.1f} s")

    def pixel(self, x: float, y: float) -> tuple[int, int]:
        """``(row, column)`` of the frame pixel at the arena point ``(x, y)``, m."""
        if self._closed:
            raise RuntimeError("Renderer.pixel() called after close()")
        if not self._backgrounds:
            self._ax.apply_aspect()
        u, v = self._ax.transData.transform((x, y))
        return int(self.size[1] - v), int(u)

    def close(self) -> None:
        """Release the figure and any window; :meth:`frame` refuses afterwards."""
        if self._closed:
            return
        self._closed = True
        self._backgrounds.clear()
        self._fig.clear()
        self._fig = None
        self._canvas = None
        if self._window not in (None, False):
            import pygame

            pygame.display.quit()
        self._window = None
