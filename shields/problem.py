"""The compiled CBF-QP of one ``(safety, goal, team size)``: built once, refilled per step.

:class:`Problem` holds the stacked constraint matrix of the QP that
:class:`shields.shield.CBFQP` solves, with its fixed sparsity pattern, and rewrites
the nonzeros and right-hand sides in place at each state (:meth:`Problem.fill`);
:meth:`Problem.solve` tries ``u_ref`` itself, then the closed-form projection onto the
one violated row or onto the box, then the solver, then the lower rungs of the ladder.
:func:`snapshot` / :func:`unchanged` tell whether the terms a problem was compiled
from are still the same objects (a changed term recompiles).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from shields import jit
from shields.problemsetup import BODY_WEIGHT, ProblemSetup
from shields.qp import LadderQP, QPResult, QPSolver, brake, ladder_rungs

if TYPE_CHECKING:
    from shields.shield import CBFQP

__all__ = ["Problem", "snapshot", "unchanged", "BODY_WEIGHT"]

_CLOSED_FORM_TOL = 1e-12  # residual accepted from the closed-form / clipped point
GOAL_RATE_FRACTION = 0.9  # of the rate the input limits deliver along a goal row (Problem._goal)


def snapshot(safety, goal) -> tuple:
    """Objects whose identity keys a compiled problem (a changed term recompiles)."""
    objs: list = [safety, goal, len(safety)]
    for t in safety:
        objs += (t, t.barrier, t.weight)
    if goal is not None:
        objs += (goal.gamma, goal.rho, goal.formulation, goal.weights, goal.terms,
                 len(goal.terms))
        objs.extend(goal.terms)
    return tuple(objs)


def unchanged(objs: tuple, safety, goal) -> bool:
    """Whether ``(safety, goal)`` still consists of the objects of :func:`snapshot`."""
    if objs[0] is not safety or objs[1] is not goal or objs[2] != len(safety):
        return False
    i = 3
    for t in safety:
        if objs[i] is not t or objs[i + 1] is not t.barrier or objs[i + 2] is not t.weight:
            return False
        i += 3
    if goal is None:
        return True
    terms = goal.terms
    if (objs[i] is not goal.gamma or objs[i + 1] is not goal.rho
            or objs[i + 2] is not goal.formulation or objs[i + 3] is not goal.weights
            or objs[i + 4] is not terms or objs[i + 5] != len(terms)):
        return False
    return all(a is b for a, b in zip(objs[i + 6 :], terms, strict=True))


class Problem(ProblemSetup):
    """The CBF-QP of one ``(safety, goal, N)``, compiled once (see :mod:`shields.shield`).

    Rows of the stacked constraint matrix ``G`` (K, m), ``m = 2N``: ``kg`` goal rows
    (hard), ``kl`` input-limit rows (hard, per robot the rows ``4:`` of
    :meth:`Dynamics.limit_rows`), ``ks`` ZCBF rows (soft). Below them, in the same
    buffer, ``+I`` and ``-I`` rows carry the bounds ``u <= ub``, ``-u <= -lb``, so one
    product checks a candidate against everything. The sparsity pattern is fixed;
    every step rewrites the nonzeros and the right-hand sides in place.
    """

    def __init__(self, qp: CBFQP, x: np.ndarray, safety, goal):
        self._args = (qp, np.array(x, dtype=float), list(safety), goal)  # (__reduce__)
        self.qp = qp
        self.n, self.m = x.shape[0], 2 * x.shape[0]
        self.linear = qp.alpha_kind == "linear"
        self._safety_setup(safety)
        self._goal_setup(goal)
        A, b = qp.dynamics.limit_rows(x)
        self.kl = self.n * (A.shape[1] - 4)
        self._body_setup(qp.dynamics, self.n, qp)  # after the ZCBF rows, soft
        self._buffers()
        self._limits_setup(A, b)
        self._arena_setup()
        self.jrows = self._jit_rows()
        self.tables = self._fill_tables()
        self._fill_args = tuple(self.tables[:-1])  # (flat: the kernel's call boundary)

    def __reduce__(self):
        # rebuilt from its terms: the buffers are views of one another (and the kernels'
        # argument tuples hold them), which pickling would turn into separate copies
        return Problem, self._args

    @property
    def _jfill(self) -> jit.FillTables | None:
        """:attr:`tables` where they are the whole of :meth:`fill` (the batched shield,
        :mod:`shields.batch`, reads it): no goal rows, a linear ``alpha``, every ZCBF row
        in the row table (quadratic or point rows, :attr:`point_rows`), limits constant
        or the unicycle's; else None.
        """
        if (self.grows is not None or not self.linear or self.jrows is None
                or not (self.uni or self.const_limits)):
            return None
        return self.tables

    def crossed(self, P0: np.ndarray, u: np.ndarray, dt: float, arena: np.ndarray,
                h0: np.ndarray | None = None) -> bool:
        """Whether the points ``P0 + u dt`` (``u`` saturated, (N, 2)) leave a ZCBF row
        with ``h0 >= 0`` (its values at ``P0``; default: those of the last fill), or an
        arena wall (``arena`` empty: none), or ``u`` is not finite
        (:func:`shields.jit.crossed` on the compact rows and the walls; the rows off the
        compact form by :meth:`RowSet.values`).
        """
        h0 = self.h0 if h0 is None else h0
        if self.jrows is not None:  # every row in the row table: one call
            return jit.table_crossed(*self.jrows, P0, u, dt, h0, arena, *self.jscratch)
        t = self.tables  # (a row off the table: the kernel checks u and the walls)
        if jit.table_crossed(t.C, t.bz, t.sidx, t.kc, t.ns, *self.point_rows, P0, u, dt, h0,
                             arena, *self.jscratch):
            return True
        if not self.ks:
            return False
        h1 = self.srows.values(P0 + u * dt)
        return bool(h1[h1.argmin()] < 0 and np.any((h1 < 0) & (h0 >= 0)))

    def _set_limits(self, A, b) -> None:
        """The limit rows of :meth:`Dynamics.limit_rows` ``(A, b)``: rows ``4:`` into the
        matrix, the axis rows as the speed box (written in place once it exists: the
        fill tables hold it).
        """
        self.buf[self.lim_idx] = A[:, 4:, :].reshape(-1)
        self.h[self.kg : self.kg + self.kl] = b[:, 4:].reshape(-1)
        if not hasattr(self, "box_hi"):
            self.box_hi = np.empty((self.n, 2))
            self.box_lo = np.empty((self.n, 2))
        self.box_hi[:] = b[:, (0, 2)]
        self.box_lo[:] = -b[:, (1, 3)]

    def fill(self, x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rewrite the rows at the state ``x`` (points ``P``); return ``(lb, ub)``.

        One kernel writes the limit rows, the bounds and every ZCBF row of the row table,
        whatever its shape (:func:`shields.jit.shield_fill_table`); the rows off the
        table (if any: then :attr:`srows` fills them all), the goal rows and the
        body-collision rows follow.
        """
        t = self.tables
        if not (self.uni or self.const_limits):  # a model's state-dependent limits
            self._set_limits(*self.qp.dynamics.limit_rows(x))
        h0, lo, hi = np.empty(self.ks), np.empty(self.m), np.empty(self.m)
        jit.shield_fill_table(P, x, *self._fill_args, *self.point_rows, h0, lo, hi, t.cubic)
        self.h0 = h0
        if self.ks and self.jrows is None:  # every ZCBF row by its RowSet
            k0 = self.kg + self.kl
            hs = self.srows.fill(t.Pz, self.G, self.buf, k0, -1.0)
            jit.zcbf_rhs(hs, self._all_rows, t.alpha, self._jmargin, k0, h0, self.hx, t.cubic)
        if self.grows is not None:
            self._goal(t.Pz, x)
        if self.kb:  # the body-collision rows
            jit.body_fill(x, P, *self.body, t.alpha, self.G, self.h,
                          self.kg + self.kl + self.ks, t.cubic)
        return lo, hi

    def _goal(self, Pz: np.ndarray, x: np.ndarray) -> None:
        """FCBF goal rows: Theorem 1 (eqs. (10)-(11)) or individual (eq. (9)), on unit
        gradients and with rates the input limits can deliver.

        Each literal's distance-like metric ``m_i`` (:meth:`Barrier.metric`) is used
        through ``m_i / |grad m_i|`` and ``grad m_i / |grad m_i|`` at the current point:
        a first-order signed distance with a unit gradient (for an ellipse,
        ``min(a, b) (1 - r)`` has ``|grad| = b/a`` on the major axis; divided by it,
        the row asks for the rate in m/s along the true direction). A demanded approach
        rate (``s = -1``, or a negative FCBF right-hand side) is capped at
        :data:`GOAL_RATE_FRACTION` times what the input limits deliver along the row:
        ``sum_robots |g_r| / gauge_r(g_r / |g_r|)`` (the robot's limit polytope,
        ``Dynamics.gauge``: the octagon, ``|omega|`` and wheels over the step), so the
        goal row alone is always feasible with the limits.
        """
        G, h, gamma, rho = self.G, self.h, self.gamma, self.rho
        if not self.composite:
            hg = self.grows.fill(Pz, G, self.buf, 0, -1.0)
            Gg = G[: self.kg]
            nrm = np.sqrt(np.einsum("ij,ij->i", Gg, Gg))
            inv = np.where(nrm > 1e-12, 1.0 / np.maximum(nrm, 1e-300), 0.0)
            Gg *= inv[:, None]
            hd = np.where(nrm > 1e-12, hg * inv, hg)
            rate = gamma * np.abs(hd) ** rho
            neg = hd < 0
            if neg.any():
                rate[neg] = np.minimum(rate[neg], self._deliverable(x, -Gg[neg]))
            h[: self.kg] = np.sign(hd) * rate
            return
        hg = self.grows.fill(Pz, self.Jg, self.Jbuf, 0, 1.0)
        Jg = self.Jg
        nrm = np.sqrt(np.einsum("ij,ij->i", Jg, Jg))
        inv = np.where(nrm > 1e-12, 1.0 / np.maximum(nrm, 1e-300), 0.0)
        Jg *= inv[:, None]
        r = 0
        if self.all_bounded:
            s = 1.0 if hg[hg.argmin()] > 0 else -1.0  # on the boundary keep pushing inwards
            np.dot(self.neg_wb, Jg, out=G[0])
            h[0] = gamma * s if s > 0 else -min(gamma, self._deliverable(x, -G[:1])[0])
            return
        if len(self.bnd):
            s = 1.0 if hg[self.bnd].min() > 0 else -1.0
            G[0] = -(self.wb @ Jg[self.bnd])
            h[0] = gamma * s if s > 0 else -min(gamma, self._deliverable(x, -G[:1])[0])
            r = 1
        hu = np.where(nrm > 1e-12, hg * inv, hg)[self.unb]
        G[r : self.kg] = -Jg[self.unb]
        rate = gamma * np.abs(hu) ** rho
        neg = hu < 0
        if neg.any():
            rate[neg] = np.minimum(rate[neg], self._deliverable(x, Jg[self.unb][neg]))
        h[r : self.kg] = np.sign(hu) * rate

    def _deliverable(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """:data:`GOAL_RATE_FRACTION` times the largest ``g_k . u`` (k,) the input limits
        certainly allow, for rows ``g`` (k, m): ``u_r = t g_r / |g_r|`` per robot, at the
        gauge ``t = 1 / gauge_r(g_r / |g_r|)``.
        """
        dyn = self.qp.dynamics
        out = np.empty(g.shape[0])
        jit.goal_reach(dyn._heading_state(x, np.empty((self.n, 2))), np.ascontiguousarray(g),
                       dyn._uni, dyn._inv_a, dyn._head_prm, dyn._head_inv,
                       GOAL_RATE_FRACTION, out)
        return out

    # -- solving ----------------------------------------------------------------------
    def solve(
        self, solver: QPSolver, u_ref, lb, ub, relax: bool, zero_ref: bool = False
    ) -> QPResult:
        """``min ||u - u_ref||^2`` over the rows: skip / closed form / solver / ladder.
        ``zero_ref``: ``u_ref`` is all zeros (Algorithm 2's min-norm QP).
        """
        t0 = time.perf_counter()
        hx, K = self.hx, self.K
        cand = np.empty(self.m)
        path, res = jit.prefilter(self.rp, self.ci, self.cv, hx, K, u_ref, _CLOSED_FORM_TOL,
                                  cand, self.s0)  # (the box: hx's +-I rows, = lb, ub)
        if path == 0:
            return self._result(cand, t0, "skip", 0.0)
        if path == 1:  # the half-space (box) projection, feasible: the minimiser
            return self._result(cand, t0, "closed_form", res)
        return self._solver_rungs(solver, u_ref, lb, ub, relax, t0)

    def _solver_rungs(self, solver: QPSolver, u_ref, lb, ub, relax: bool, t0) -> QPResult:
        """The solver on the hard rows, then the lower rungs of the ladder. A solver
        fault (see :class:`shields.qp.QPSolver`) brakes; only a proof of infeasibility
        moves down the ladder (goal rows first, with the safety rows kept hard).
        """
        hx = self.hx
        u = solver.solve(self.P_qp, -2.0 * u_ref, self.G, self.h, lb, ub, check=False)
        if u is not None:  # QPSolver.solve's acceptance test, on the stacked rows
            # (solve returned a finite float vector of shape (m,): the kernel's types)
            res = jit.residual(self.rp, self.ci, self.cv, hx, u)
            if res <= solver.accept_tol(self.h):
                solver.last_residual = res
                return self._result(u, t0, "solver", max(res, 0.0))
            solver.mark_fault(f"violates its rows by {res:.1e}")
        if solver.last_fault:
            return brake(self.m, self.ks, self.names, t0, "hard QP", solver.last_fault, False)
        kh = self.kg + self.kl
        G, h = self.G, self.h
        return ladder_rungs(solver, f"hard QP infeasible ({solver.last_error})", t0, LadderQP(
            u_ref, lb, ub, G[:kh], h[:kh], G[kh:], h[kh:], self.weights, self.names, relax,
            None, self.kg))

    def _result(self, u, t0, path: str, res: float) -> QPResult:
        return QPResult(
            u, "hard", self._zero_slack, self.names, False, time.perf_counter() - t0,
            residual=res, extra={"path": path},
        )
