"""The build of a :class:`shields.problem.Problem`: its rows compiled into tables, once.

:class:`ProblemSetup` is the part of :class:`shields.problem.Problem` that runs in its
constructor: the ZCBF rows (one :class:`shields.fast.RowSet`, slack weights,
discrete-time margins), the FCBF goal rows, the stacked matrix buffer, the input-limit
and arena rows, the body-collision rows, and the kernels' tables
(:class:`shields.jit.FillTables`, :class:`shields.jit.BodyRows`). The per-step work
(:meth:`~shields.problem.Problem.fill`, :meth:`~shields.problem.Problem.solve`) is in
:mod:`shields.problem`.
"""

from __future__ import annotations

import math

import numpy as np

from shields import jit
from shields.cbf import _check_gamma_rho as check_gamma_rho
from shields.cbf import class_k, discrete_margin
from shields.fast import RowSet

__all__ = ["ProblemSetup", "BODY_WEIGHT"]

BODY_WEIGHT = 1e4  # slack weight of the body-collision rows (as collision rows)


class ProblemSetup:
    """The constructor's steps of :class:`shields.problem.Problem` (a base class: every
    attribute it sets is documented there).
    """

    def _safety_setup(self, safety) -> None:
        """The ZCBF rows: one RowSet, slack weights, discrete-time margins."""
        qp = self.qp
        bars = [t.barrier for t in safety]  # (rows of every shape in one row table)
        self.srows = RowSet(bars)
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
        self.grows = RowSet(goal.terms, metric=True)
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
        """The stacked matrix (goal, limit, ZCBF, body rows, then ``+-I``) in one buffer,
        also read as compressed rows (``rp, ci, cv``: :func:`shields.jit.dense_pattern`).
        """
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
        # Gx as compressed rows for the QP kernels (jit.prefilter / jit.residual): every
        # entry (cv is Gx's own flat buffer, a view), and the rows' residual scratch
        self.rp, self.ci = jit.dense_pattern(rows_all, m)
        self.cv = self.buf[: rows_all * m]
        self.s0 = np.empty(rows_all)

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

    def _jit_rows(self) -> tuple | None:
        """The ZCBF rows' row table ``(C, bz, sidx, kc, ns, ri, pf)`` for the kernels of
        :mod:`shields.jit` (:meth:`RowSet.table`), or None when a row is off it.
        """
        srows, size = self.srows, 2 * self.n + 2
        if self.ks and not srows.compiled:
            # (a row off the table: RowSet.fill writes them all; the kernel checks u and
            # the walls) scratch of shields.jit.table_crossed: points, values, entries
            self.jscratch = (np.empty(size), np.empty(0), np.empty(0))
            return None
        rows = srows.table(size)
        self.jscratch = (np.empty(size), np.empty(srows.k),
                         np.empty(srows.gradient_entries(size)))
        return rows

    def _fill_tables(self) -> jit.FillTables:
        """The :class:`shields.jit.FillTables` of :func:`shields.jit.shield_fill_table`
        (the ZCBF rows' compact form, :attr:`jrows`; the point rows are
        :attr:`point_rows`; none when a row is off the row table: then :attr:`srows`
        fills them all).
        """
        qp, ks = self.qp, self.ks
        rows = self.jrows if self.jrows is not None else (
            np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.intp), np.zeros(0), 2,
            np.zeros(0, dtype=np.int64), np.zeros((0, 1)))
        #: the row table's point rows ``(ri, pf)`` (shields.rowkernels)
        self.point_rows = rows[5:]
        idx = (self.srows.placement(self.m, self.kg + self.kl, self.buf.size - 1)
               if ks and self.jrows is not None else np.zeros(0, dtype=np.intp))
        if qp.arena is None:
            walls = np.zeros(0)
        elif self.linear:
            walls = np.concatenate([self.ahi, self.alo])
        else:
            x0, x1, y0, y1 = self.arena
            walls = np.array([x1, y1, x0, y0], dtype=float)
        om = self.om_idx_flat if self.uni else np.zeros(0, dtype=np.intp)
        margin = np.ascontiguousarray(np.broadcast_to(self.margin, (ks,)), dtype=float)
        self._jmargin = margin
        self._all_rows = np.arange(ks, dtype=np.intp)
        return jit.FillTables(
            bool(self.uni), om, np.asarray(qp.dynamics._head_prm, dtype=float),
            self.box_hi.reshape(-1), self.box_lo.reshape(-1), walls, float(qp.alpha),
            *rows[:5], idx, margin, self.buf, self.hx, self.K, self.kg + self.kl,
            np.empty(self.m + 2), not self.linear)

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
        self.body = jit.BodyRows(self.bI.astype(np.intp), self.bJ.astype(np.intp),
                                 self.b_beta, self.b_ratio, self.b_dist, self.b_margin)
        self.names = tuple(self.names) + tuple(
            f"body{k}({a_},{b_})" for k in range(len(bc)) for a_, b_ in zip(i, j, strict=True)
        )
        self.weights = np.concatenate([self.weights, np.full(self.kb, BODY_WEIGHT)])
