"""The CBF-QP: the minimally invasive shield and the QP behind Algorithm 2.

One class, :class:`CBFQP`, builds and solves, at the joint state ``x``::

    minimize_u   ||u - u_nom||^2                                    (shield; eq. (7) with u_nom = 0)
    subject to   Lg h_r u >= -alpha(h_r) + margin_r    for every ZCBF row r   (eq. (4))
                 goal rows of Theorem 1 / eq. (9)         (optional, FCBF, hard)
                 arena walls as ZCBF bounds on u_x, u_y, input limits (octagon, omega)

with the ladder of :func:`shields.qp.solve_ladder` (hard -> relaxed eq. (14) ->
braking). The shield (``goal=None``) is what ``ShieldWrapper`` calls; Algorithm 2
(``agents.LassoQPPolicy``) calls the same with ``u_nom = 0`` and the goal rows of the
current objective. It knows nothing of LTL: callers hand it barrier terms.

Hot-path design: rows of every term are built in vectorised numpy; the block-diagonal
index pattern of the input-limit rows is built once per team size; walls and the axis
rows of the speed octagon are variable bounds, not rows.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from shields.barriers import Arena, Barrier
from shields.cbf import class_k, discrete_margin, goal_rows, zcbf_rows
from shields.dynamics import Dynamics
from shields.qp import QPResult, QPSolver, make_solver, solve_ladder

__all__ = ["CBFQP", "SafetyTerm", "GoalSpec", "ShieldResult"]


@dataclass
class SafetyTerm:
    """A ZCBF term and the slack weight of each of its rows (eq. (14)'s ``W``)."""

    barrier: Barrier
    weight: float | np.ndarray = 1.0

    def weights(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.weight, dtype=float), (self.barrier.k,))


@dataclass
class GoalSpec:
    """Goal rows of the current objective: ``Gamma = cap_i {h_i >= 0}``.

    ``terms`` are single-row barriers (one per goal literal); ``formulation`` is
    ``"composite"`` (Theorem 1) or ``"individual"`` (eq. (9), eq. (12) with ``rho = 0``).
    Rates use each term's distance-like :meth:`Barrier.metric`, so ``gamma`` is m/s.
    """

    terms: Sequence[Barrier]
    gamma: float = 0.1
    rho: float = 0.5
    formulation: str = "composite"
    weights: np.ndarray | None = None


@dataclass
class ShieldResult:
    """What one :meth:`CBFQP.project` call did (the ``info["shield"]`` payload).

    ``u`` (N, 2) m/s; ``correction`` = ``||u - u_nom||`` (m/s); ``slack`` per relaxed
    row (``dh/dt`` units, nonzero only on the relaxed rung); ``fallback`` True when the
    braking rung was used or a non-finite ``u_nom`` was replaced.
    """

    u: np.ndarray
    u_nom: np.ndarray
    qp: QPResult
    correction: float
    intervened: bool
    fallback: bool
    build_seconds: float
    message: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def rung(self) -> str:
        return self.qp.rung

    @property
    def solve_seconds(self) -> float:
        return self.qp.seconds

    def info(self) -> dict:
        """The ``info["shield"]`` dict (floats and bools only; JSON-able)."""
        return {
            "intervened": bool(self.intervened),
            "correction_norm": float(self.correction),
            "slack": float(self.qp.max_slack),
            "slacks": {n: float(s) for n, s in zip(self.qp.slack_names, self.qp.slack) if s > 0},
            "fallback": bool(self.fallback),
            "rung": self.qp.rung,
            "hard_infeasible": bool(self.qp.hard_infeasible),
            "solve_seconds": float(self.qp.seconds),
            "build_seconds": float(self.build_seconds),
            "message": self.message or self.qp.message,
        }


class CBFQP:
    """Build and solve the CBF-QP for a team of robots.

    Parameters
    ----------
    dynamics : Dynamics
        The robots' model (input = labelled-point velocity, m/s).
    dt : float
        Control period, s (for the discrete-time ZCBF margin).
    alpha : float
        ZCBF gain of ``alpha(h)`` (1/s for linear).
    alpha_kind : str
        ``"linear"`` or ``"cubic"``.
    arena : sequence of 4 floats, optional
        ``[xmin, xmax, ymin, ymax]`` in m: walls enforced as ZCBF bounds (hard).
    solver : str or QPSolver
        Backend (default native DAQP; see :func:`shields.qp.available_solvers`).
    relax : bool
        Allow the relaxed rung (eq. (14)); otherwise hard -> braking.
    discrete : bool
        Add the discrete-time margin (see :func:`shields.cbf.discrete_margin`).
    intervention_tol : float
        ``||u - u_nom||`` (m/s) above which the shield counts as having intervened.
    tighten : float
        Extra margin (``dh/dt`` units) on every ZCBF row, so that rounding of the
        applied action (a float32 action space) cannot push an active row below zero.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        dt: float,
        alpha: float = 1.0,
        alpha_kind: str = "linear",
        arena: Sequence[float] | None = None,
        solver: str | QPSolver | None = None,
        relax: bool = True,
        discrete: bool = True,
        intervention_tol: float = 1e-6,
        tighten: float = 1e-6,
    ):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        if not alpha > 0:
            raise ValueError(f"ZCBF gain alpha must be > 0, got {alpha!r}")
        class_k(np.zeros(1), alpha, alpha_kind)  # validates the kind
        self.dynamics = dynamics
        self.dt = float(dt)
        self.alpha = float(alpha)
        self.alpha_kind = alpha_kind
        self.arena = None if arena is None else tuple(float(v) for v in arena)
        self.solver = make_solver(solver)
        self.relax = relax
        self.discrete = discrete
        self.intervention_tol = intervention_tol
        self.tighten = float(tighten)
        self._pattern: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    # -- public -------------------------------------------------------------------------
    def project(
        self,
        x: np.ndarray,
        u_nom: np.ndarray | None,
        safety: Sequence[SafetyTerm],
        goal: GoalSpec | None = None,
    ) -> ShieldResult:
        """The input closest to ``u_nom`` (N, 2) that keeps every ZCBF row (and reaches
        the goal, if given). ``u_nom = None`` means zero (Algorithm 2's min-norm QP).
        A non-finite ``u_nom`` is replaced by zero and reported as a fallback."""
        t0 = time.perf_counter()
        n = x.shape[0]
        message = ""
        bad = False
        if u_nom is None:
            u_ref = np.zeros((n, 2))
        else:
            u_ref = np.asarray(u_nom, dtype=float).reshape(n, 2)
            if not np.all(np.isfinite(u_ref)):
                bad = True
                message = "non-finite u_nom replaced by braking (u_nom = 0)"
                u_ref = np.zeros((n, 2))
        lb, ub, G_hard, h_hard, G_soft, h_soft, w, names = self._build(x, safety, goal)
        t1 = time.perf_counter()
        res = solve_ladder(
            self.solver, u_ref.reshape(-1), lb, ub, G_hard, h_hard, G_soft, h_soft, w, names,
            relax=self.relax,
        )
        u = res.u.reshape(n, 2)
        corr = float(np.linalg.norm(u - u_ref)) if not bad else float("nan")
        if bad:
            corr = float(np.linalg.norm(u))
        return ShieldResult(
            u=u,
            u_nom=u_ref,
            qp=res,
            correction=corr,
            intervened=bad or corr > self.intervention_tol,
            fallback=bad or res.rung == "fallback",
            build_seconds=t1 - t0,
            message=message,
        )

    def would_violate(
        self, x: np.ndarray, u: np.ndarray, safety: Sequence[SafetyTerm]
    ) -> bool:
        """Would applying ``u`` (N, 2) for one period leave a currently safe set?

        The pre-filter cost of ``info["shield"]``: rows with ``h >= 0`` now and
        ``h < 0`` after the step; arena walls included.
        """
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)):
            return True
        u = self.dynamics.saturate(x, u)
        P0 = self.dynamics.point(x)
        P1 = self.dynamics.point(self.dynamics.step(x, u, self.dt))
        terms = [t.barrier for t in safety]
        if self.arena is not None:
            terms.append(Arena(x.shape[0], self.arena))
        for b in terms:
            h0, h1 = b.value(P0), b.value(P1)
            if np.any((h0 >= 0) & (h1 < 0)):
                return True
        return False

    # -- building ---------------------------------------------------------------------
    def _limit_pattern(self, n: int, ke: int) -> tuple[np.ndarray, np.ndarray]:
        key = (n, ke)
        if key not in self._pattern:
            rows = np.repeat(np.arange(n * ke), 2)
            cols = (np.repeat(np.arange(n), ke * 2) * 2 + np.tile([0, 1], n * ke)).astype(int)
            self._pattern[key] = (rows, cols)
        return self._pattern[key]

    def _build(self, x, safety, goal):
        dyn = self.dynamics
        n = x.shape[0]
        m = 2 * n
        P = dyn.point(x)
        A, b = dyn.limit_rows(x)
        # Axis rows 0..3 -> bounds; walls -> bounds (ZCBF on linear h, exact in discrete time).
        ubx, lbx = b[:, 0], -b[:, 1]
        uby, lby = b[:, 2], -b[:, 3]
        if self.arena is not None:
            xmin, xmax, ymin, ymax = self.arena
            ka = self.alpha, self.alpha_kind
            ubx = np.minimum(ubx, class_k(xmax - P[:, 0], *ka))
            lbx = np.maximum(lbx, -class_k(P[:, 0] - xmin, *ka))
            uby = np.minimum(uby, class_k(ymax - P[:, 1], *ka))
            lby = np.maximum(lby, -class_k(P[:, 1] - ymin, *ka))
            # Outside the arena the wall bound may cross the speed bound: brake-towards-inside.
            lbx, lby = np.minimum(lbx, ubx), np.minimum(lby, uby)
        ub = np.empty(m)
        lb = np.empty(m)
        ub[0::2], ub[1::2] = ubx, uby
        lb[0::2], lb[1::2] = lbx, lby
        ke = A.shape[1] - 4
        rows, cols = self._limit_pattern(n, ke)
        G_lim = np.zeros((n * ke, m))
        G_lim[rows, cols] = A[:, 4:, :].reshape(-1)
        h_lim = b[:, 4:].reshape(-1)
        # ZCBF rows.
        Gs, hs, ws, names = [], [], [], []
        for term in safety:
            bar = term.barrier
            h, J = bar.evaluate(P)
            margin = (
                discrete_margin(bar.curvature, bar.robots_per_row, dyn.max_speed, self.dt)
                if self.discrete
                else 0.0
            ) + self.tighten
            G, hq = zcbf_rows(h, J.reshape(bar.k, m), self.alpha, self.alpha_kind, margin=margin)
            Gs.append(G)
            hs.append(hq)
            ws.append(term.weights())
            names.extend(bar.names)
        if Gs:
            G_soft, h_soft, w = np.vstack(Gs), np.concatenate(hs), np.concatenate(ws)
        else:
            G_soft, h_soft, w = np.zeros((0, m)), np.zeros(0), np.zeros(0)
        if goal is not None and len(goal.terms):
            hg, Jg, bnd = [], [], []
            for t in goal.terms:
                v, J = t.metric(P)
                hg.append(v)
                Jg.append(J.reshape(t.k, m))
                bnd.append(np.asarray(t.bounded, dtype=bool))
            G_goal, h_goal = goal_rows(
                np.concatenate(hg), np.vstack(Jg), goal.gamma, goal.rho, goal.formulation,
                goal.weights, np.concatenate(bnd),
            )
            G_hard = np.vstack([G_goal, G_lim])
            h_hard = np.concatenate([h_goal, h_lim])
        else:
            G_hard, h_hard = G_lim, h_lim
        return lb, ub, G_hard, h_hard, G_soft, h_soft, w, tuple(names)


def octagon_inradius(max_speed: float) -> float:
    """Speed reachable in every direction under the octagon limit (m/s)."""
    return max_speed * math.cos(math.pi / 8)
