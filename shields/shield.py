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

Hot-path design: rows of every term come from one compiled :class:`shields.fast.RowSet`
(a matrix product for all of them); the problem of each ``(safety, goal, N)`` is
compiled once (sparsity pattern, octagon rows, the ``+-I`` rows that carry the bounds)
and rewritten in place each step; walls and the axis rows of the speed octagon are
variable bounds, not rows. :meth:`_Problem.solve` tries, in order: ``u_ref`` itself
(feasible: the minimiser), the closed-form projection onto the one violated row or onto
the box, then the solver; every candidate is checked against the stacked rows.
Teams of at most :data:`shields.dynamics.SMALL_TEAM` robots take scalar paths for the
per-robot ``|omega|`` rows.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from shields.barriers import Barrier
from shields.cbf import _check_gamma_rho as check_gamma_rho
from shields.cbf import class_k, discrete_margin
from shields.dynamics import SMALL_TEAM, Dynamics, SingleIntegrator, Unicycle
from shields.fast import RowSet
from shields.qp import QPResult, QPSolver, lower_rungs, make_solver

__all__ = ["CBFQP", "SafetyTerm", "GoalSpec", "ShieldResult", "InfoDict"]

_ATOMIC = (float, int, bool, str, type(None))


class InfoDict(dict):
    """A ``dict`` whose :func:`copy.deepcopy` copies immutable scalar values by reference.

    Step infos are mostly floats, bools and strings, and SB3's ``DummyVecEnv``
    deep-copies every env's info on every step; the generic deepcopy visits each value
    through its dispatch table. This one copies scalars (and tuples of strings) as they
    are and deep-copies anything else (nested dicts, arrays), so the result is a deep
    copy all the same. It pickles and JSON-encodes as a ``dict``.
    """

    __slots__ = ()

    def __deepcopy__(self, memo):
        out = InfoDict()
        for k, v in self.items():
            t = type(v)
            if t in _ATOMIC or (t is tuple and all(type(e) is str for e in v)):
                out[k] = v
            else:
                out[k] = copy.deepcopy(v, memo)
        return out

    def __reduce__(self):  # unpickles as a plain dict (no import of shields needed)
        return dict, (dict(self),)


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

    def _slacks(self) -> dict:
        if self.qp.rung != "relaxed":  # slacks are zero on the other rungs
            return {}
        return {
            n: float(s) for n, s in zip(self.qp.slack_names, self.qp.slack, strict=False) if s > 0
        }

    def info(self) -> dict:
        """The ``info["shield"]`` dict (floats and bools only; JSON-able)."""
        relaxed = self.qp.rung == "relaxed"  # slacks are zero on the other rungs
        return InfoDict({
            "intervened": bool(self.intervened),
            "correction_norm": float(self.correction),
            "slack": float(self.qp.max_slack) if relaxed else 0.0,
            "slacks": self._slacks() if relaxed else {},
            "fallback": bool(self.fallback),
            "rung": self.qp.rung,
            "hard_infeasible": bool(self.qp.hard_infeasible),
            "solve_seconds": float(self.qp.seconds),
            "build_seconds": float(self.build_seconds),
            "message": self.message or self.qp.message,
        })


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
        self._cache: dict[tuple, _Problem] = {}
        self._last: tuple | None = None  # (x, safety, P, problem) of the last project
        if self.arena is not None:
            a = self.arena
            self._arena_lo_hi = (np.array([a[0], a[2]]), np.array([a[1], a[3]]))

    # -- public -------------------------------------------------------------------------
    def project(
        self,
        x: np.ndarray,
        u_nom: np.ndarray | None,
        safety: Sequence[SafetyTerm],
        goal: GoalSpec | None = None,
        points: np.ndarray | None = None,
    ) -> ShieldResult:
        """The input closest to ``u_nom`` (N, 2) that keeps every ZCBF row (and reaches
        the goal, if given). ``u_nom = None`` means zero (Algorithm 2's min-norm QP).
        A non-finite ``u_nom`` is replaced by zero and reported as a fallback.
        ``points``: ``dynamics.point(x)`` if the caller already has it (N, 2).
        """
        t0 = time.perf_counter()
        n = x.shape[0]
        message = ""
        bad = False
        if u_nom is None:
            u_ref = np.zeros(2 * n)
        else:
            u_ref = np.array(u_nom, dtype=float).reshape(2 * n)
            if not np.isfinite(u_ref).all():
                bad = True
                message = "non-finite u_nom replaced by braking (u_nom = 0)"
                u_ref = np.zeros(2 * n)
        prob = self._problem(x, safety, goal)
        P = self.dynamics.point(x) if points is None else points
        lb, ub = prob.fill(x, P)
        self._last = (x, safety, P, prob)  # would_violate reuses P and h at x
        t1 = time.perf_counter()
        res = prob.solve(self.solver, u_ref, lb, ub, self.relax, zero_ref=u_nom is None or bad)
        d = res.u - u_ref
        corr = math.sqrt(float(d @ d))
        if bad:
            corr = math.sqrt(float(res.u @ res.u))
        return ShieldResult(
            u=res.u.reshape(n, 2),
            u_nom=u_ref.reshape(n, 2),
            qp=res,
            correction=corr,
            intervened=bad or corr > self.intervention_tol,
            fallback=bad or res.rung == "fallback",
            build_seconds=t1 - t0,
            message=message,
        )

    def would_violate(
        self, x: np.ndarray, u: np.ndarray, safety: Sequence[SafetyTerm], saturated: bool = False
    ) -> bool:
        """Whether applying ``u`` (N, 2) for one period would leave a currently safe set.

        The pre-filter cost of ``info["shield"]``: rows with ``h >= 0`` now and
        ``h < 0`` after the step; arena walls included. ``u`` is first scaled into the
        input limits, as the env applies it (``saturated=True``: it already is).
        """
        u = np.asarray(u, dtype=float)
        if not np.isfinite(u).all():
            return True
        dyn = self.dynamics
        if not saturated:
            u = dyn.saturate(x, u)
        last = self._last
        # the last projection's points and h, if made at this very (read-only) state
        reuse = (last is not None and last[0] is x and last[1] is safety
                 and not x.flags.writeable)
        P0 = last[2] if reuse else dyn.point(x)
        if type(dyn) in _POINT_EXACT:  # p' = p + u dt exactly (shields.dynamics docstring)
            P1 = P0 + u * self.dt
        else:
            P1 = dyn.point(dyn.step(x, u, self.dt))
        if safety:
            prob = last[3] if reuse else self._problem(x, safety, None)
            h1 = prob.srows.values(P1)
            if h1[h1.argmin()] < 0:  # (argmin: cheaper than a reduction)
                h0 = prob.h0 if reuse else prob.srows.values(P0)  # h at x (from the fill)
                if (h1[h0 >= 0] < 0).any():
                    return True
        if self.arena is not None:
            lo, hi = self._arena_lo_hi
            if len(P0) <= SMALL_TEAM:  # a wall crossed this step (scalar, small teams)
                x0, x1, y0, y1 = self.arena
                for (a, b), (c, d) in zip(P0.tolist(), P1.tolist(), strict=True):
                    if ((a >= x0 > c) or (a <= x1 < c) or (b >= y0 > d) or (b <= y1 < d)):
                        return True
                return False
            if ((P0 >= lo) & (P1 < lo)).any() or ((P0 <= hi) & (P1 > hi)).any():
                return True
        return False

    # -- building ---------------------------------------------------------------------
    def _problem(self, x: np.ndarray, safety, goal) -> _Problem:
        """The compiled QP of ``(safety, goal)`` for this team size (cached)."""
        key = (id(safety), id(goal), x.shape)
        prob = self._cache.get(key)
        if prob is None or not _unchanged(prob.objs, safety, goal):
            if len(self._cache) >= 256:
                self._cache.clear()
            prob = _Problem(self, x, safety, goal)
            prob.objs = _snapshot(safety, goal)  # (holding them keeps their ids unique)
            self._cache[key] = prob
        return prob

    def _build(self, x, safety, goal):
        """The QP as separate arrays ``(lb, ub, G_hard, h_hard, G_soft, h_soft, w, names)``
        (copies; the hot path uses the compiled :class:`_Problem` in place).
        """
        prob = self._problem(x, safety, goal)
        lb, ub = prob.fill(x, self.dynamics.point(x))
        lb, ub = lb.copy(), ub.copy()
        kh = prob.kg + prob.kl
        return (
            lb, ub, prob.G[:kh].copy(), prob.h[:kh].copy(), prob.G[kh:].copy(),
            prob.h[kh:].copy(), prob.weights.copy(), prob.names,
        )


_POINT_EXACT = (SingleIntegrator, Unicycle)
_CLOSED_FORM_TOL = 1e-12  # residual accepted from the closed-form / clipped point


def _snapshot(safety, goal) -> tuple:
    """Objects whose identity keys a compiled problem (a changed term recompiles)."""
    objs: list = [safety, goal, len(safety)]
    for t in safety:
        objs += (t, t.barrier, t.weight)
    if goal is not None:
        objs += (goal.gamma, goal.rho, goal.formulation, goal.weights, goal.terms,
                 len(goal.terms))
        objs.extend(goal.terms)
    return tuple(objs)


def _unchanged(objs: tuple, safety, goal) -> bool:
    """Whether ``(safety, goal)`` still consists of the objects of :func:`_snapshot`."""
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


class _Problem:
    """The CBF-QP of one ``(safety, goal, N)``, compiled once (see the module docstring).

    Rows of the stacked constraint matrix ``G`` (K, m), ``m = 2N``: ``kg`` goal rows
    (hard), ``kl`` input-limit rows (hard, per robot the rows ``4:`` of
    :meth:`Dynamics.limit_rows`), ``ks`` ZCBF rows (soft). Below them, in the same
    buffer, ``+I`` and ``-I`` rows carry the bounds ``u <= ub``, ``-u <= -lb``, so one
    product checks a candidate against everything. The sparsity pattern is fixed;
    every step rewrites the nonzeros and the right-hand sides in place.
    """

    def __init__(self, qp: CBFQP, x: np.ndarray, safety, goal):
        self.qp = qp
        dyn = qp.dynamics
        n = x.shape[0]
        m = 2 * n
        self.n, self.m = n, m
        bars = [t.barrier for t in safety]
        self.srows = RowSet(bars)
        ks = self.srows.k
        self.names = self.srows.names
        if ks:
            self.weights = np.concatenate([t.weights() for t in safety]).astype(float)
            curv = np.concatenate([np.asarray(b.curvature, dtype=float) for b in bars])
            rpr = np.concatenate([np.asarray(b.robots_per_row, dtype=float) for b in bars])
        else:
            self.weights, curv, rpr = np.zeros(0), np.zeros(0), np.zeros(0)
        margin = discrete_margin(curv, rpr, dyn.max_speed, qp.dt) if qp.discrete else 0.0
        self.margin = margin + qp.tighten
        self.linear = qp.alpha_kind == "linear"
        # goal rows
        self.kg = 0
        self.grows = None
        if goal is not None and len(goal.terms):
            check_gamma_rho(goal.gamma, goal.rho)
            if goal.formulation not in ("composite", "individual"):
                raise ValueError(
                    f"unknown formulation {goal.formulation!r}: expected 'composite' or "
                    "'individual'"
                )
            self.grows = RowSet(goal.terms, metric=True)
            kt = self.grows.k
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
        # input-limit rows
        A, b = dyn.limit_rows(x)
        ke = A.shape[1] - 4
        self.kl = n * ke
        self.ks = ks
        self.h0 = np.zeros(ks)  # h of the safety rows at the last fill
        self._zero_slack = np.zeros(ks)
        self._zero_slack.flags.writeable = False  # shared by every hard-rung result
        self.K = K = self.kg + self.kl + ks
        rows_all = K + 2 * m
        self.buf = np.zeros(rows_all * m + 1)  # + one scratch entry for unused placements
        self.Gx = self.buf[: rows_all * m].reshape(rows_all, m)
        self.G = self.Gx[:K]
        self.hx = np.zeros(rows_all)
        self.h = self.hx[:K]
        self.Gx[K : K + m] = np.eye(m)
        self.Gx[K + m :] = -np.eye(m)
        rows = self.kg + np.repeat(np.arange(n * ke), 2)
        cols = np.repeat(np.arange(n), ke * 2) * 2 + np.tile([0, 1], n * ke)
        self.lim_idx = rows * m + cols
        self.const_limits = type(dyn).limit_rows is Dynamics.limit_rows
        # Unicycle.limit_rows: octagon (constant) + the |omega| pair (-sin, cos) rows 8, 9.
        self.uni = type(dyn) is Unicycle and ke == 6
        self._set_limits(A, b)
        if self.uni:
            r8 = self.kg + np.arange(n) * ke + 4
            self.om_idx = np.stack([r8 * m + 2 * np.arange(n), r8 * m + 2 * np.arange(n) + 1,
                                    (r8 + 1) * m + 2 * np.arange(n),
                                    (r8 + 1) * m + 2 * np.arange(n) + 1], 1)
            self.om_sign = np.array([-1.0, 1.0, 1.0, -1.0])  # (-s, c), (s, -c)
            self._sc = np.empty((n, 2))
            self._om_cols = np.array([0, 1, 0, 1])
            self._om_tmp = np.empty((n, 4))
            self.om_idx_flat = self.om_idx.reshape(-1)
        self.P_qp = 2.0 * np.eye(m)
        if qp.arena is not None:
            xmin, xmax, ymin, ymax = qp.arena
            self.ahi = class_k(np.array([xmax, ymax]), qp.alpha, "linear")
            self.alo = class_k(np.array([xmin, ymin]), qp.alpha, "linear")

    def _set_limits(self, A, b) -> None:
        self.buf[self.lim_idx] = A[:, 4:, :].reshape(-1)
        self.h[self.kg : self.kg + self.kl] = b[:, 4:].reshape(-1)
        self.box_hi = np.ascontiguousarray(b[:, (0, 2)])
        self.box_lo = np.ascontiguousarray(-b[:, (1, 3)])

    def fill(self, x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rewrite the rows at the state ``x`` (points ``P``); return ``(lb, ub)`` views."""
        qp = self.qp
        K, m = self.K, self.m
        Pz = RowSet.padded(P)
        if self.grows is not None:
            self._goal(Pz)
        if self.uni:  # the |omega| rows of Unicycle.limit_rows, written in place
            if self.n <= SMALL_TEAM:
                om = []
                for th in x[:, 2].tolist():
                    sn, cs = math.sin(th), math.cos(th)
                    om += (-sn, cs, sn, -cs)
                self.buf[self.om_idx_flat] = om
            else:
                th = x[:, 2]
                sc = self._sc
                np.sin(th, out=sc[:, 0])
                np.cos(th, out=sc[:, 1])
                np.multiply(sc[:, self._om_cols], self.om_sign, out=self._om_tmp)
                self.buf[self.om_idx] = self._om_tmp
        elif not self.const_limits:
            self._set_limits(*qp.dynamics.limit_rows(x))
        hi, lo = self.box_hi, self.box_lo
        if qp.arena is not None:
            if self.linear:
                aP = qp.alpha * P
                hi = np.minimum(hi, self.ahi - aP)
                lo = np.maximum(lo, self.alo - aP)
            else:
                xmin, xmax, ymin, ymax = qp.arena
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
            if self.linear:
                np.multiply(hs, qp.alpha, out=hx[k0:K])
            else:
                hx[k0:K] = class_k(hs, qp.alpha, qp.alpha_kind)
            hx[k0:K] -= self.margin
        return lo, hi

    def _goal(self, Pz: np.ndarray) -> None:
        """FCBF goal rows: Theorem 1 (eqs. (10)-(11)) or individual (eq. (9))."""
        G, h, gamma, rho = self.G, self.h, self.gamma, self.rho
        if not self.composite:
            hg = self.grows.fill(Pz, G, self.buf, 0, -1.0)
            h[: self.kg] = gamma * np.sign(hg) * np.abs(hg) ** rho
            return
        hg = self.grows.fill(Pz, self.Jg, self.Jbuf, 0, 1.0)
        r = 0
        if self.all_bounded:
            s = 1.0 if hg[hg.argmin()] > 0 else -1.0  # on the boundary keep pushing inwards
            np.dot(self.neg_wb, self.Jg, out=G[0])
            h[0] = gamma * s
            return
        if len(self.bnd):
            s = 1.0 if hg[self.bnd].min() > 0 else -1.0
            G[0] = -(self.wb @ self.Jg[self.bnd])
            h[0] = gamma * s
            r = 1
        hu = hg[self.unb]
        G[r : self.kg] = -self.Jg[self.unb]
        h[r : self.kg] = gamma * np.sign(hu) * np.abs(hu) ** rho

    # -- solving ----------------------------------------------------------------------
    def solve(
        self, solver: QPSolver, u_ref, lb, ub, relax: bool, zero_ref: bool = False
    ) -> QPResult:
        """``min ||u - u_ref||^2`` over the rows: skip / closed form / solver / ladder.
        ``zero_ref``: ``u_ref`` is all zeros (Algorithm 2's min-norm QP).
        """
        t0 = time.perf_counter()
        Gx, hx, K = self.Gx, self.hx, self.K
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
        u = solver.solve(self.P_qp, -2.0 * u_ref, self.G, self.h, lb, ub, check=False)
        if u is not None:  # QPSolver.solve's acceptance test, on the stacked rows
            rc = Gx @ u
            rc -= hx
            res = float(rc[rc.argmax()])
            if res <= solver.tol * max(1.0, float(np.abs(self.h).max(initial=1.0))):
                solver.last_residual = res
                return self._result(u, t0, "solver", max(res, 0.0))
            solver.last_error = f"solution violates its rows by {res:.2e}"
        kh = self.kg + self.kl
        G, h = self.G, self.h
        return lower_rungs(
            solver, f"hard QP infeasible ({solver.last_error})", t0, u_ref, None, lb, ub,
            G[:kh], h[:kh], G[kh:], h[kh:], self.weights, self.names, relax,
        )

    def _result(self, u, t0, path: str, res: float) -> QPResult:
        return QPResult(
            u, "hard", self._zero_slack, self.names, False, time.perf_counter() - t0,
            residual=res, extra={"path": path},
        )


def octagon_inradius(max_speed: float) -> float:
    """Speed reachable in every direction under the octagon limit (m/s)."""
    return max_speed * math.cos(math.pi / 8)
