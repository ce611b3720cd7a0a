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

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from shields import jit
from shields.cbf import _check_gamma_rho as check_gamma_rho
from shields.cbf import class_k, discrete_margin, zcbf_rhs
from shields.fast import RowSet
from shields.qp import LadderQP, QPResult, QPSolver, brake, ladder_rungs

if TYPE_CHECKING:
    from shields.shield import CBFQP

__all__ = ["Problem", "snapshot", "unchanged"]

_CLOSED_FORM_TOL = 1e-12  # residual accepted from the closed-form / clipped point
GOAL_RATE_FRACTION = 0.9  # of the rate the input limits deliver along a goal row (Problem._goal)
BODY_WEIGHT = 1e4  # slack weight of the body-collision rows (as collision rows)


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


class Problem:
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
        self.jit = qp._jit  # (the kernels of shields.jit, as the CBFQP was built)
        self.linear = qp.alpha_kind == "linear"
        self._safety_setup(safety)
        self._goal_setup(goal)
        A, b = qp.dynamics.limit_rows(x)
        self.kl = self.n * (A.shape[1] - 4)
        self._body_setup(qp.dynamics, self.n, qp)  # after the ZCBF rows, soft
        self._buffers()
        self._limits_setup(A, b)
        self._arena_setup()
        self.jrows = self._jit_rows() if self.jit else None
        self._jfill = self._jit_fill_args() if self.jrows is not None else None

    def _safety_setup(self, safety) -> None:
        """The ZCBF rows: one RowSet, slack weights, discrete-time margins."""
        qp = self.qp
        bars = [t.barrier for t in safety]  # (rows of every shape in one row table)
        self.srows = RowSet(bars, kernels=self.jit)
        self.ks = ks = self.srows.k
        self.names = self.srows.names
        if ks:
            self.weights = np.concatenate([t.weights() for t in safety]).astype(float)
            curv = np.concatenate([np.asarray(b.curvature, dtype=float) for b in bars])
            rpr = np.concatenate([np.asarray(b.robots_per_row, dtype=float) for b in bars])
        else:
            self.weights, curv, rpr = np.zeros(0), np.zeros(0), np.zeros(0)
        margin = (discrete_margin(curv, rpr, qp.dynamics.max_speed, qp.dt) if qp.discrete
                  else 0.0)
        self.margin = margin + qp.tighten
        self.h0 = np.zeros(ks)  # h of the safety rows at the last fill

    def _goal_setup(self, goal) -> None:
        """The FCBF goal rows (Theorem 1 or eq. (9)) on the terms' metrics."""
        self.kg = 0
        self.grows = None
        if goal is None or not len(goal.terms):
            return
        check_gamma_rho(goal.gamma, goal.rho)
        if goal.formulation not in ("composite", "individual"):
            raise ValueError(
                f"unknown formulation {goal.formulation!r}: expected 'composite' or "
                "'individual'"
            )
        self.grows = RowSet(goal.terms, metric=True, kernels=self.jit)
        kt, m = self.grows.k, self.m
        self.gamma, self.rho = float(goal.gamma), float(goal.rho)
        self.composite = goal.formulation == "composite"
        bnd = np.concatenate([np.asarray(t.bounded, dtype=bool) for t in goal.terms])
        w = np.ones(kt) if goal.weights is None else np.asarray(goal.weights, dtype=float)
        if self.composite and np.any(w <= 0):
            raise ValueError("composite FCBF weights alpha_i must all be > 0")
        self.bnd, self.unb = np.flatnonzero(bnd), np.flatnonzero(~bnd)
        self.all_bounded = len(self.unb) == 0
        self.wb = np.ascontiguousarray(w[bnd])
        self.neg_wb = -self.wb
        if self.composite:
            self.kg = int(bnd.any()) + len(self.unb)
            self.Jbuf = np.zeros(kt * m + 1)
            self.Jg = self.Jbuf[: kt * m].reshape(kt, m)
        else:
            self.kg = kt

    def _buffers(self) -> None:
        """The stacked matrix (goal, limit, ZCBF, body rows, then ``+-I``) in one buffer."""
        m, ks = self.m, self.ks
        self._zero_slack = np.zeros(ks + self.kb)
        self._zero_slack.flags.writeable = False  # shared by every hard-rung result
        self.K = K = self.kg + self.kl + ks + self.kb
        rows_all = K + 2 * m
        self.buf = np.zeros(rows_all * m + 1)  # + one scratch entry for unused placements
        self.Gx = self.buf[: rows_all * m].reshape(rows_all, m)
        self.G = self.Gx[:K]
        self.hx = np.zeros(rows_all)
        self.h = self.hx[:K]
        self.Gx[K : K + m] = np.eye(m)
        self.Gx[K + m :] = -np.eye(m)
        self.P_qp = 2.0 * np.eye(m)

    def _limits_setup(self, A, b) -> None:
        """The input-limit rows (rows ``4:`` of :meth:`Dynamics.limit_rows`; the axis
        rows are bounds) and where the heading-dependent ones are rewritten.
        """
        n, m, dyn = self.n, self.m, self.qp.dynamics
        ke = A.shape[1] - 4
        rows = self.kg + np.repeat(np.arange(n * ke), 2)
        cols = np.repeat(np.arange(n), ke * 2) * 2 + np.tile([0, 1], n * ke)
        self.lim_idx = rows * m + cols
        self.const_limits = dyn.constant_limits()
        # Unicycle.limit_rows: octagon (constant) + the heading-dependent rows 8: (|omega|
        # over the step, wheels), whose matrix entries are rewritten at each heading.
        self.uni = dyn.heading_limits().on  # rows that follow each robot's heading
        self._set_limits(A, b)
        if self.uni:
            nr = ke - 4
            r8 = self.kg + np.arange(n)[:, None] * ke + 4 + np.arange(nr)[None, :]  # (n, nr)
            col = 2 * np.arange(n)[:, None, None] + np.array([0, 1])[None, None, :]
            self.om_idx = (r8[:, :, None] * m + col).reshape(n, 2 * nr)
            self.om_idx_flat = np.ascontiguousarray(self.om_idx.reshape(-1))

    def _arena_setup(self) -> None:
        """The walls: ZCBF bounds on the labelled points, ``dyn.arena_margin`` inside the
        arena (for a unicycle the centres then stay inside, Unicycle.arena_margin).
        """
        qp = self.qp
        self.arena = None if qp.arena is None else qp.dynamics.point_arena(qp.arena)
        if self.arena is not None:
            xmin, xmax, ymin, ymax = self.arena
            self.ahi = class_k(np.array([xmax, ymax]), qp.alpha, "linear")
            self.alo = class_k(np.array([xmin, ymin]), qp.alpha, "linear")

    def __reduce__(self):
        # rebuilt from its terms: the buffers are views of one another (and the kernels'
        # argument tuples hold them), which pickling would turn into separate copies
        return Problem, self._args

    def _jit_rows(self) -> tuple | None:
        """The ZCBF rows' row table ``(C, bz, sidx, kc, ns, ri, pf)`` for the kernels of
        :mod:`shields.jit` (:meth:`RowSet.table`), or None when a row is off it.
        """
        srows, size = self.srows, 2 * self.n + 2
        if not (srows.compiled and srows.jit):
            return None
        rows = srows.table(size)
        # scratch of shields.jit.table_crossed: padded points, values, gradient entries
        self.jscratch = (np.empty(size), np.empty(srows.k),
                         np.empty(srows.gradient_entries(size)))
        return rows

    def _jit_fill_args(self) -> tuple | None:
        """The constant arguments of :func:`shields.jit.shield_fill_table`, or None where it
        does not apply (goal rows, a non-linear ``alpha``, state-dependent limits other
        than the unicycle's).
        """
        qp, ks = self.qp, self.ks
        if self.grows is not None or not self.linear or not (self.uni or self.const_limits):
            return None
        idx = (self.srows.placement(self.m, self.kg + self.kl, self.buf.size - 1) if ks
               else np.zeros(0, dtype=np.intp))
        walls = (np.concatenate([self.ahi, self.alo]) if qp.arena is not None
                 else np.zeros(0))
        om = self.om_idx_flat if self.uni else np.zeros(0, dtype=np.intp)
        prm = qp.dynamics._head_prm
        margin = np.ascontiguousarray(np.broadcast_to(self.margin, (ks,)), dtype=float)
        self._jmargin = margin
        return (self.uni, om, prm, np.ascontiguousarray(self.box_hi).reshape(-1),
                np.ascontiguousarray(self.box_lo).reshape(-1), walls, float(qp.alpha),
                *self.jrows[:5], idx, margin, self.buf, self.hx, self.K, self.kg + self.kl,
                np.empty(self.m + 2), *self.jrows[5:])

    def crossed(self, P0: np.ndarray, u: np.ndarray, dt: float, arena: np.ndarray,
                h0: np.ndarray | None = None) -> bool:
        """Whether the points ``P0 + u dt`` (``u`` saturated, (N, 2)) leave a ZCBF row
        with ``h0 >= 0`` (its values at ``P0``; default: those of the last fill), or an
        arena wall (``arena`` empty: none), or ``u`` is not finite (the compiled rows,
        :attr:`jrows`, must be set).
        """
        h0 = self.h0 if h0 is None else h0
        return jit.table_crossed(*self.jrows, P0, u, dt, h0, arena, *self.jscratch)

    def _set_limits(self, A, b) -> None:
        self.buf[self.lim_idx] = A[:, 4:, :].reshape(-1)
        self.h[self.kg : self.kg + self.kl] = b[:, 4:].reshape(-1)
        self.box_hi = np.ascontiguousarray(b[:, (0, 2)])
        self.box_lo = np.ascontiguousarray(-b[:, (1, 3)])

    def fill(self, x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rewrite the rows at the state ``x`` (points ``P``); return ``(lb, ub)`` views."""
        if self._jfill is not None:
            jf = self._jfill
            h0, lo, hi = np.empty(self.ks), np.empty(self.m), np.empty(self.m)
            jit.shield_fill_table(P, x, *jf, h0, lo, hi)
            self.h0 = h0
            if self.kb:  # the body-collision rows (the kernel twin of _body)
                jit.body_fill(x, P, self.bI, self.bJ, self.b_beta, self.b_ratio, self.b_dist,
                              self.b_margin, float(self.qp.alpha), self.G, self.h,
                              self.kg + self.kl + self.ks)
            return lo, hi
        qp = self.qp
        K, m = self.K, self.m
        Pz = RowSet.padded(P)
        if self.grows is not None:
            self._goal(Pz, x)
        if self.uni:  # the heading-dependent rows of Unicycle.limit_rows, in place
            if self.jit:
                jit.head_fill(x, qp.dynamics._head_prm, self.buf, self.om_idx_flat)
            else:
                self.buf[self.om_idx_flat] = qp.dynamics.heading_limit_rows(
                    qp.dynamics.heading(x)).reshape(-1)
        elif not self.const_limits:
            self._set_limits(*qp.dynamics.limit_rows(x))
        hi, lo = self.box_hi, self.box_lo
        if self.arena is not None:
            if self.linear:
                aP = qp.alpha * P
                hi = np.minimum(hi, self.ahi - aP)
                lo = np.maximum(lo, self.alo - aP)
            else:
                xmin, xmax, ymin, ymax = self.arena
                ka = qp.alpha, qp.alpha_kind
                hi = np.minimum(hi, class_k(np.array([xmax, ymax]) - P, *ka))
                lo = np.maximum(lo, -class_k(P - np.array([xmin, ymin]), *ka))
            # Outside the arena the wall bound may cross the speed bound: brake inwards.
            lo = np.minimum(lo, hi)
        lo, hi = lo.reshape(-1), hi.reshape(-1)
        hx = self.hx
        hx[K : K + m] = hi
        np.negative(lo, out=hx[K + m :])
        if self.ks:
            k0 = self.kg + self.kl
            hs = self.h0 = self.srows.fill(Pz, self.G, self.buf, k0, -1.0)
            zcbf_rhs(hs, qp.alpha, qp.alpha_kind, self.margin, out=hx[k0 : k0 + self.ks])
        if self.kb:
            if self.jit and self.linear:
                jit.body_fill(x, P, self.bI, self.bJ, self.b_beta, self.b_ratio, self.b_dist,
                              self.b_margin, float(qp.alpha), self.G, self.h,
                              self.kg + self.kl + self.ks)
            else:
                self._body(x, P)
        return lo, hi

    # -- body collision (Unicycle.body_collision) ---------------------------------------
    def _body_setup(self, dyn, n: int, qp) -> None:
        """Rows ``|b_i - b_j| >= D`` on body points ``b = c + off e(theta)`` (``c`` the
        centre) for every pair and every ``(off, D)`` of ``dyn.body_collision``.

        ``b = p - beta e(theta)``, ``beta = l - off``, moves at ``b' = (I - (beta/l) n n^T) u``
        at the sample instant (``n = (-sin, cos)``), linear in ``u``. Over the step the
        heading turns, and ``|b(dt) - b(0) - b'(0) dt| <= eps = beta (delta^2 / 2 +
        w (e^{a dt} - 1 - a dt) / a)`` (``a = v_max / l``, ``w`` the bound on ``|omega|``
        over the step, ``delta = w dt``: ``|e(th1) - e(th0) - n0 (th1 - th0)| <=
        (th1 - th0)^2 / 2`` and ``omega(t) = omega0 exp(-int v / l)`` with ``|v| <= v_max``).
        With ``h = |d| - D`` (``d = b_i - b_j``; ``|d1| >= e_d . d1``) the row
        ``e_d . d' >= -alpha h + 2 eps / dt`` gives ``h(x') >= (1 - alpha dt) h(x)``.
        """
        bc = tuple(dyn.body_collision)
        if not bc or n < 2:
            self.kb = 0
            return
        i, j = np.triu_indices(n, 1)
        self.bI, self.bJ = np.tile(i, len(bc)), np.tile(j, len(bc))
        l, dt, vmax = dyn.projection_distance, qp.dt, dyn.max_speed
        w = dyn.max_angular_speed if dyn.dt >= dt else vmax / l  # |omega| over the step
        w = min(w, vmax / l)
        a = vmax / l
        beta = np.array([l - off for off, _ in bc])
        eps = beta * (0.5 * (w * dt) ** 2 + w * (math.expm1(a * dt) - a * dt) / a)
        self.b_beta = np.repeat(beta, len(i))
        self.b_ratio = self.b_beta / l
        self.b_dist = np.repeat([float(dd) for _, dd in bc], len(i))
        self.b_margin = np.repeat(2.0 * eps / dt, len(i)) + qp.tighten
        self.kb = len(self.bI)
        self.names = tuple(self.names) + tuple(
            f"body{k}({a_},{b_})" for k in range(len(bc)) for a_, b_ in zip(i, j, strict=True)
        )
        self.weights = np.concatenate([self.weights, np.full(self.kb, BODY_WEIGHT)])

    def _body(self, x: np.ndarray, P: np.ndarray) -> None:
        """Fill the body-collision rows at the state ``x`` (points ``P``)."""
        qp = self.qp
        th = x[:, 2]
        c, s = np.cos(th), np.sin(th)
        E = np.stack([c, s], axis=1)
        Nv = np.stack([-s, c], axis=1)
        I, J = self.bI, self.bJ
        beta = self.b_beta[:, None]
        d = (P[I] - beta * E[I]) - (P[J] - beta * E[J])
        nd = np.hypot(d[:, 0], d[:, 1])
        ed = d / np.where(nd > 1e-12, nd, np.inf)[:, None]
        gi = ed - (self.b_ratio * np.einsum("kj,kj->k", ed, Nv[I]))[:, None] * Nv[I]
        gj = ed - (self.b_ratio * np.einsum("kj,kj->k", ed, Nv[J]))[:, None] * Nv[J]
        k0 = self.kg + self.kl + self.ks
        rows = np.arange(k0, k0 + self.kb)
        G = self.G
        G[k0 : k0 + self.kb] = 0.0
        G[rows, 2 * I] = -gi[:, 0]
        G[rows, 2 * I + 1] = -gi[:, 1]
        G[rows, 2 * J] = gj[:, 0]
        G[rows, 2 * J + 1] = gj[:, 1]
        hb = nd - self.b_dist
        self.hb = hb
        ka = class_k(hb, qp.alpha, qp.alpha_kind)
        self.h[k0 : k0 + self.kb] = ka - self.b_margin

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
        k, n = g.shape[0], self.n
        dyn = self.qp.dynamics
        if self.jit:
            out = np.empty(k)
            jit.goal_reach(x, np.ascontiguousarray(g), dyn._uni, dyn._inv_a, dyn._head_prm,
                           dyn._head_inv, GOAL_RATE_FRACTION, out)
            return out
        gr = g.reshape(k, n, 2)
        nr = np.hypot(gr[..., 0], gr[..., 1])
        on = nr > 1e-12
        U = np.where(on[..., None], gr / np.where(on, nr, 1.0)[..., None], 0.0)
        X = np.broadcast_to(x, (k,) + x.shape).reshape(k * n, -1)
        gauge = dyn.gauge(X, U.reshape(k * n, 2)).reshape(k, n)
        reach = np.where(on, nr / np.where(gauge > 0, gauge, np.inf), 0.0)
        return GOAL_RATE_FRACTION * reach.sum(axis=1)

    # -- solving ----------------------------------------------------------------------
    def solve(
        self, solver: QPSolver, u_ref, lb, ub, relax: bool, zero_ref: bool = False
    ) -> QPResult:
        """``min ||u - u_ref||^2`` over the rows: skip / closed form / solver / ladder.
        ``zero_ref``: ``u_ref`` is all zeros (Algorithm 2's min-norm QP).
        """
        t0 = time.perf_counter()
        Gx, hx, K = self.Gx, self.hx, self.K
        if self.jit:
            cand = np.empty(self.m)
            path, res = jit.prefilter(Gx, hx, K, u_ref, lb, ub, _CLOSED_FORM_TOL, cand)
            if path == 0:
                return self._result(cand, t0, "skip", 0.0)
            if path == 1:
                return self._result(cand, t0, "closed_form", res)
            return self._solver_rungs(solver, u_ref, lb, ub, relax, t0)
        if zero_ref:
            r = np.negative(hx)
        else:
            r = Gx @ u_ref
            r -= hx
        i = int(r.argmax())  # (the first NaN, if any)
        if r[i] <= 0.0:  # u_ref is feasible: it is the minimiser
            return self._result(u_ref.copy(), t0, "skip", 0.0)
        cand = None
        nv = int(np.count_nonzero(~(r <= 0.0)))  # violated rows (a NaN row counts)
        if nv == 1:  # one row (or bound) violated: the half-space projection
            g = Gx[i]
            gg = float(g @ g)
            ri = float(r[i])
            if gg > 1e-300 and math.isfinite(ri):
                cand = u_ref - (ri / gg) * g
        elif K == 0 or r[:K].max() <= 0.0:  # only bounds violated: the box projection
            cand = np.minimum(np.maximum(u_ref, lb), ub)
        if cand is not None:
            rc = Gx @ cand
            rc -= hx
            res = float(rc[rc.argmax()])
            if res <= _CLOSED_FORM_TOL:
                # The feasible set lies in the half-space (box): its projection, when
                # feasible, is the projection onto the feasible set.
                return self._result(cand, t0, "closed_form", max(res, 0.0))
        return self._solver_rungs(solver, u_ref, lb, ub, relax, t0)

    def _solver_rungs(self, solver: QPSolver, u_ref, lb, ub, relax: bool, t0) -> QPResult:
        """The solver on the hard rows, then the lower rungs of the ladder. A solver
        fault (see :class:`shields.qp.QPSolver`) brakes; only a proof of infeasibility
        moves down the ladder (goal rows first, with the safety rows kept hard).
        """
        Gx, hx = self.Gx, self.hx
        u = solver.solve(self.P_qp, -2.0 * u_ref, self.G, self.h, lb, ub, check=False)
        if u is not None:  # QPSolver.solve's acceptance test, on the stacked rows
            # (solve returned a finite float vector of shape (m,): the kernel's types)
            if self.jit:
                res = jit.residual(Gx, hx, u)
            else:
                rc = Gx @ u
                rc -= hx
                res = float(rc[rc.argmax()])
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
