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

Discrete time and ``alpha * dt``: with the linear class-K function the rows give
``h(x') >= (1 - alpha dt) h(x)`` at the next sample (:func:`shields.cbf.discrete_margin`),
which keeps ``h >= 0`` only if ``alpha * dt < 1``; at ``alpha * dt >= 1`` a row lets a
robot cross the boundary within one step. :class:`CBFQP` therefore *refuses* a linear
``alpha`` with ``alpha * dt >= 1`` (ValueError, message from :func:`alpha_dt_error`, the
same the scenario loader reports for ``[cbf] alpha``/``dt``); it does not silently use a
smaller effective gain. For ``alpha_kind = "cubic"`` the rate ``alpha h^3`` is the linear
one with the gain ``alpha h^2``, which vanishes at the boundary: the guarantee holds for
``h < 1/sqrt(alpha dt)``, and a row can only be crossed in one step from
``h <= |dh|`` (the most ``h`` changes in a step, ``v_max dt`` for the unit-gradient
barriers here), so no cubic ``alpha`` is refused; keep ``alpha dt (v_max dt)^2 < 1``.

A solver that raises, returns non-finite values or a wrong-shaped vector, exits
without a proof of infeasibility or returns a point off its rows is a *fault*: the step
brakes (``fallback``, rung ``"fallback"``) and ``info["fault"]`` names it; only a proof
of infeasibility moves down the ladder: to ``"relaxed"`` (eq. (14): goal rows hard,
ZCBF rows relaxed by priority, Sec. IV-B), and when that is infeasible too -- the goal
rows alone demand more than the input limits allow -- to ``"goal_relaxed"`` (goal rows
relaxed, ZCBF rows and limits hard: certified safe) instead of braking.

Hot-path design: rows of every term come from one compiled :class:`shields.fast.RowSet`
(a matrix product for all of them); the problem of each ``(safety, goal, N)`` is
compiled once (:class:`shields.problem.Problem`: sparsity pattern, octagon rows, the
``+-I`` rows that carry the bounds) and rewritten in place each step; walls and the
axis rows of the speed octagon are variable bounds, not rows. Its ``solve`` tries, in
order: ``u_ref`` itself (feasible: the minimiser), the closed-form projection onto the
one violated row or onto the box, then the solver; every candidate is checked against
the stacked rows. Each of these stages is one compiled kernel of :mod:`shields.jit`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from shields import jit
from shields.cbf import class_k
from shields.dynamics import Dynamics
from shields.problem import Problem, snapshot, unchanged
from shields.qp import QPSolver, make_solver
from shields.shieldtypes import (
    _ATOMIC,  # noqa: F401  (importable from here as before)
    TIMING_KEYS,
    GoalSpec,
    InfoDict,
    SafetyTerm,
    ShieldResult,
    StepContext,
    _new_context,
    alpha_dt_error,
)

__all__ = ["CBFQP", "SafetyTerm", "GoalSpec", "ShieldResult", "InfoDict", "TIMING_KEYS",
           "alpha_dt_error", "StepContext"]


class CBFQP:
    """Build and solve the CBF-QP for a team of robots.

    Parameters
    ----------
    dynamics : Dynamics
        The robots' model (input = labelled-point velocity, m/s).
    dt : float
        Control period, s (for the discrete-time ZCBF margin).
    alpha : float
        ZCBF gain of ``alpha(h)`` (1/s for linear; ``alpha * dt < 1`` is required for
        the linear kind, see :func:`alpha_dt_error`).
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
        err = alpha_dt_error(alpha, dt, alpha_kind)
        if err:
            raise ValueError(err)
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
        self._cache: dict[tuple, Problem] = {}
        self._arena_arr = np.zeros(0)  # (xmin, xmax, ymin, ymax) for shields.jit.crossed
        if self.arena is not None:
            self._arena_arr = np.array(self.arena, dtype=float)

    def __getstate__(self):  # compiled problems are rebuilt on first use
        d = dict(self.__dict__)
        d["_cache"] = {}
        return d

    # -- public -------------------------------------------------------------------------
    def project(
        self,
        x: np.ndarray,
        u_nom: np.ndarray | None,
        safety: Sequence[SafetyTerm],
        goal: GoalSpec | None = None,
        points: np.ndarray | None = None,
        problem: Problem | None = None,
    ) -> ShieldResult:
        """The input closest to ``u_nom`` (N, 2) that keeps every ZCBF row (and reaches
        the goal, if given). ``u_nom = None`` means zero (Algorithm 2's min-norm QP).
        A non-finite ``u_nom`` is replaced by zero and reported as a fallback.
        ``points``: ``dynamics.point(x)`` if the caller already has it (N, 2).
        ``problem``: the compiled QP of ``(safety, goal)`` (:meth:`compile`), held by the
        caller (a task holds one per objective); without it one is looked up for the
        terms. The result's ``context`` is what :meth:`would_violate` takes.
        """
        t0 = time.perf_counter()
        n = x.shape[0]
        message = ""
        bad = False
        if u_nom is None:
            u_ref = np.zeros(2 * n)
        else:
            u_ref = np.array(u_nom, dtype=float).reshape(2 * n)
            if not jit.all_finite(u_ref):
                bad = True
                message = "non-finite u_nom replaced by braking (u_nom = 0)"
                u_ref = np.zeros(2 * n)
        if problem is None:
            prob = self._problem(x, safety, goal)
        elif problem.n != n:
            raise ValueError(f"problem was compiled for {problem.n} robots, x has {n}")
        else:
            prob = problem
        if points is None:
            P = self.dynamics.point(x)
        else:
            P = np.asarray(points, dtype=float)
            if P.shape != (n, 2):
                raise ValueError(
                    f"points must be the labelled points of x, shape ({n}, 2); got {P.shape}"
                )
        lb, ub = prob.fill(x, P)
        t1 = time.perf_counter()
        res = prob.solve(self.solver, u_ref, lb, ub, self.relax, zero_ref=u_nom is None or bad)
        if bad:
            corr = math.sqrt(float(res.u @ res.u))
        elif res.extra.get("path") == "skip":  # res.u is a copy of u_ref
            corr = 0.0
        else:
            d = res.u - u_ref
            corr = math.sqrt(float(d @ d))
        out = ShieldResult(  # (positional: about half the cost of keywords per step)
            res.u.reshape(n, 2), u_ref.reshape(n, 2), res, corr,
            bad or corr > self.intervention_tol, bad or res.rung == "fallback", t1 - t0,
            message,
        )
        out.context = _new_context(StepContext, (x, P, prob, prob.h0))
        return out

    def compile(self, x: np.ndarray, safety: Sequence[SafetyTerm],
                goal: GoalSpec | None = None) -> Problem:
        """The compiled QP of ``(safety, goal)`` for the team of ``x`` (N, d), to hold
        and pass to :meth:`project` (``problem=``); terms must not change after.
        """
        return Problem(self, x, safety, goal)

    def would_violate(
        self, x: np.ndarray, u: np.ndarray, safety: Sequence[SafetyTerm], saturated: bool = False,
        context: StepContext | None = None,
    ) -> bool:
        """Whether applying ``u`` (N, 2) for one period would leave a currently safe set.

        The pre-filter cost of ``info["shield"]``: rows with ``h >= 0`` now and
        ``h < 0`` after the step; arena walls included. ``u`` is first scaled into the
        input limits, as the env applies it (``saturated=True``: it already is).
        ``context``: the :attr:`ShieldResult.context` of a projection at ``x`` with these
        ``safety`` terms; its points, problem and ``h`` are reused.
        """
        u = np.ascontiguousarray(u, dtype=float)
        if u.shape != (x.shape[0], 2):
            raise ValueError(f"u must have shape ({x.shape[0]}, 2) (m/s per robot); got {u.shape}")
        dyn = self.dynamics
        if context is not None:
            if context.points.shape != u.shape:
                raise ValueError(f"context is of a team of {len(context.points)} robots, u "
                                 f"of {len(u)}")
            P0, prob, h0 = context.points, context.problem, context.h
        else:
            P0 = dyn.point(x)
            prob = self._problem(x, safety, None)
            h0 = prob.srows.values(P0) if prob.ks else prob.h0
        if not saturated:
            if not jit.all_finite(u.reshape(-1)):
                return True
            u = dyn.saturate(x, u)
        if not dyn.point_exact:  # the points' displacement over the model's own step
            u = (dyn.advance(x, u, self.dt)[1] - P0) / self.dt
        return prob.crossed(P0, u, self.dt, self._arena_arr, h0)

    # -- building ---------------------------------------------------------------------
    def _problem(self, x: np.ndarray, safety, goal) -> Problem:
        """The compiled QP of ``(safety, goal)`` for this team size, for callers that pass
        plain terms without ``problem=`` (the env, the wrappers, Algorithm 2 and the
        Robotarium controller all pass the task's compiled problem explicitly). A
        convenience memo: it holds the objects it was built from and checks every one of
        them by identity (:func:`shields.problem.unchanged`), so a changed or new term
        recompiles and a stale problem is never served; an equal copy only costs a
        compile. Be explicit with ``problem=qp.compile(x, safety, goal)``.
        """
        key = (id(safety), id(goal), x.shape)
        prob = self._cache.get(key)
        if prob is None or not unchanged(prob.objs, safety, goal):
            if len(self._cache) >= 256:
                self._cache.clear()
            prob = Problem(self, x, safety, goal)
            prob.objs = snapshot(safety, goal)  # (holding them keeps their ids unique)
            self._cache[key] = prob
        return prob

    def _build(self, x, safety, goal):
        """The QP as separate arrays ``(lb, ub, G_hard, h_hard, G_soft, h_soft, w, names)``
        (copies; the hot path uses the compiled :class:`Problem` in place).
        """
        prob = self._problem(x, safety, goal)
        lb, ub = prob.fill(x, self.dynamics.point(x))
        lb, ub = lb.copy(), ub.copy()
        kh = prob.kg + prob.kl
        return (
            lb, ub, prob.G[:kh].copy(), prob.h[:kh].copy(), prob.G[kh:].copy(),
            prob.h[kh:].copy(), prob.weights.copy(), prob.names,
        )

