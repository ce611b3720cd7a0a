"""The CBF quadratic programs and their infeasibility ladder.

Every problem here has the form (arrays named as in cbfpy, so they never clash with a
barrier ``h``)::

    minimize_u   1/2 u^T P_qp u + q_qp^T u
    subject to   G_qp u <= h_qp,   lb <= u <= ub

The shield's ``min ||u - u_nom||^2`` and Algorithm 2's min-norm QP of eq. (7) are
``P_qp = 2 I``, ``q_qp = -2 u_nom`` (``u_nom = 0`` for eq. (7)). The relaxed,
prioritised QP of eq. (14) appends one slack ``eps_r >= 0`` per soft (ZCBF) row::

    minimize_{u, eps}   ||u - u_nom||^2 + 1/2 eps^T W eps
    subject to          G_goal u <= h_goal                  (FCBF rows, eq. (10)-(11): hard)
                        G_soft u - eps <= h_soft            (ZCBF rows, eq. (3), relaxed)
                        lb <= u <= ub,  eps >= 0            (input limits: physical, hard)

:func:`solve_ladder` tries, in order: ``"hard"`` (every row hard), ``"relaxed"``
(eq. (14)), and ``"fallback"`` (braking: ``u = 0``). A relaxed solution is **not**
safe: its :class:`QPResult` says which rows were relaxed and by how much. Every
solution is checked against its own rows before it is accepted (DESIGN.md: OSQP's and
ProxQP's defaults return points that violate rows); a solver error never escapes.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ShieldError",
    "QPResult",
    "QPSolver",
    "available_solvers",
    "make_solver",
    "solve_ladder",
    "residual",
    "lower_rungs",
    "RUNGS",
]

RUNGS = ("hard", "relaxed", "fallback")
_INF = np.inf  # every backend here takes inf bounds (piqp treats 1e20 as finite)


class ShieldError(RuntimeError):
    """Owned error type of ``shields``; backend errors are wrapped with ``raise ... from``."""


def residual(G_qp, h_qp, lb, ub, u) -> float:
    """Largest violation of ``G u <= h`` and ``lb <= u <= ub`` by ``u`` (0 if feasible)."""
    r = 0.0
    if G_qp is not None and len(h_qp):
        r = max(r, float(np.max(G_qp @ u - h_qp)))
    if lb is not None:
        r = max(r, float(np.max(lb - u)))
    if ub is not None:
        r = max(r, float(np.max(u - ub)))
    return max(r, 0.0)


class QPSolver:
    """A QP backend: ``solve(P, q, G, h, lb, ub) -> u or None``; never raises.

    Parameters
    ----------
    name : str
        ``"daqp"`` (native DAQP), ``"piqp"`` (native piqp DenseSolver), or
        ``"qpsolvers:<solver>"`` for any solver qpsolvers has installed
        (``"qpsolvers:piqp"``, ``"qpsolvers:quadprog"``, ...).
    tol : float
        Accepted residual of the returned point on its own rows.
    """

    def __init__(self, name: str = "daqp", tol: float = 1e-8):
        self.name = name
        self.tol = float(tol)
        self.last_error: str = ""
        self.last_residual: float = 0.0
        self._impl: Callable = self._select(name)

    def _select(self, name: str) -> Callable:
        if name == "daqp":
            import daqp

            self._daqp = daqp
            self._daqp_key: tuple | None = None
            return self._solve_daqp
        if name == "piqp":
            import piqp

            self._piqp = piqp
            self._piqp_solver = None
            self._piqp_shape: tuple | None = None
            return self._solve_piqp
        if name.startswith("qpsolvers:"):
            import qpsolvers

            backend = name.split(":", 1)[1]
            if backend not in qpsolvers.available_solvers:
                raise ValueError(
                    f"QP solver {backend!r} is not installed; installed: "
                    f"{', '.join(qpsolvers.available_solvers)}"
                )
            self._qps = qpsolvers
            self._backend = backend
            return self._solve_qpsolvers
        raise ValueError(
            f"unknown QP solver {name!r}: use 'daqp', 'piqp' or 'qpsolvers:<name>' "
            f"(see shields.available_solvers())"
        )

    def solve(self, P_qp, q_qp, G_qp, h_qp, lb, ub, check: bool = True) -> np.ndarray | None:
        """Solve; return the minimiser, or ``None`` if infeasible / failed / inexact.

        ``check=False`` skips the residual test (the caller runs it on its own stacked
        rows); a non-finite point is still refused.
        """
        self.last_error = ""
        try:
            u = self._impl(P_qp, q_qp, G_qp, h_qp, lb, ub)
        except Exception as e:  # a backend failure must never crash a step
            self.last_error = f"{type(e).__name__}: {e}"
            return None
        if u is None or not np.isfinite(u).all():
            self.last_error = self.last_error or "no solution"
            return None
        if not check:
            return u
        tol = self.accept_tol(h_qp)
        parts = [] if G_qp is None or not len(h_qp) else [G_qp @ u - h_qp]
        if lb is not None:
            parts.append(lb - u)
        if ub is not None:
            parts.append(u - ub)
        res = float(np.max(np.concatenate(parts), initial=0.0)) if parts else 0.0
        self.last_residual = res
        if not res <= tol:  # also refuses a NaN anywhere
            self.last_error = f"solution violates its rows by {res:.2e}"
            return None
        return u

    def accept_tol(self, h_qp: np.ndarray) -> float:
        """Largest residual accepted from a point on rows with right-hand side ``h_qp``."""
        return self.tol * max(1.0, float(np.abs(h_qp).max(initial=1.0)))

    # -- backends -------------------------------------------------------------------
    def _solve_daqp(self, P, q, G, h, lb, ub):
        n = len(q)
        m = len(h)
        key = (n, m)
        if self._daqp_key != key:  # bound vectors reused while the shape stays
            self._daqp_bu, self._daqp_bl = np.empty(n + m), np.empty(n + m)
            self._daqp_bl[n:] = -_INF
            self._daqp_key = key
        bu, bl = self._daqp_bu, self._daqp_bl
        bu[:n] = ub
        bl[:n] = lb
        bu[n:] = h
        A = np.ascontiguousarray(G, dtype=float) if m else np.zeros((0, n))
        x, _fval, flag, _info = self._daqp.solve(
            np.ascontiguousarray(P, dtype=float), np.ascontiguousarray(q, dtype=float), A, bu,
            bl, primal_tol=1e-10,
        )
        if flag < 1:
            self.last_error = f"daqp exitflag {flag}"
            return None
        return np.asarray(x)

    def _solve_piqp(self, P, q, G, h, lb, ub):
        piqp = self._piqp
        shape = (len(q), len(h))
        Pf = np.asfortranarray(P)
        Gf = np.asfortranarray(G) if len(h) else None
        hu = h if len(h) else None
        if self._piqp_solver is None or self._piqp_shape != shape:
            s = piqp.DenseSolver()
            s.settings.eps_abs = 1e-10
            s.settings.eps_rel = 1e-10
            s.setup(P=Pf, c=q, G=Gf, h_u=hu, x_l=lb, x_u=ub)
            self._piqp_solver, self._piqp_shape = s, shape
        else:
            self._piqp_solver.update(P=Pf, c=q, G=Gf, h_u=hu, x_l=lb, x_u=ub)
        status = self._piqp_solver.solve()
        if status != piqp.PIQP_SOLVED:
            self.last_error = f"piqp status {status}"
            return None
        return np.array(self._piqp_solver.result.x)

    def _solve_qpsolvers(self, P, q, G, h, lb, ub):
        kw = {}
        if self._backend == "cvxopt":
            kw = {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10}
        elif self._backend == "piqp":
            kw = {"eps_abs": 1e-10, "eps_rel": 1e-10}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return self._qps.solve_qp(
                P, q, G if len(h) else None, h if len(h) else None, lb=lb, ub=ub,
                solver=self._backend, **kw,
            )


def available_solvers() -> list[str]:
    """Names accepted by :class:`QPSolver` on this installation."""
    names = []
    for mod, name in (("daqp", "daqp"), ("piqp", "piqp")):
        try:
            __import__(mod)
            names.append(name)
        except ImportError:
            pass
    try:
        import qpsolvers

        names += [f"qpsolvers:{s}" for s in qpsolvers.available_solvers]
    except ImportError:
        pass
    return names


def make_solver(solver: str | QPSolver | None) -> QPSolver:
    """A :class:`QPSolver` from a name (``None`` -> the default, DAQP)."""
    if isinstance(solver, QPSolver):
        return solver
    return QPSolver(solver or "daqp")


@dataclass
class QPResult:
    """Outcome of one ladder solve.

    Attributes
    ----------
    u : ndarray
        The input applied, shape (m,), m/s per labelled-point coordinate.
    rung : str
        ``"hard"``, ``"relaxed"`` (eq. (14): some ZCBF rows may be violated, see
        ``slack``) or ``"fallback"`` (braking, ``u = 0``).
    slack : ndarray
        Per soft row, the relaxation ``eps_r >= 0`` in the row's units (``dh/dt``);
        zeros unless ``rung == "relaxed"``.
    slack_names : tuple of str
        Names of the soft rows, aligned with ``slack``.
    hard_infeasible : bool
        The hard QP had no solution (its failure is why a lower rung was used).
    seconds : float
        Wall time of all solves in this call.
    message : str
        Why the rung above was left, if it was.
    """

    u: np.ndarray
    rung: str
    slack: np.ndarray
    slack_names: tuple[str, ...] = ()
    hard_infeasible: bool = False
    seconds: float = 0.0
    message: str = ""
    residual: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def found(self) -> bool:
        """True unless the braking fallback was used."""
        return self.rung != "fallback"

    @property
    def max_slack(self) -> float:
        """Largest relaxation of any ZCBF row (0 on the hard rung)."""
        return float(np.max(self.slack, initial=0.0))


def solve_ladder(
    solver: QPSolver,
    u_ref: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    G_hard: np.ndarray,
    h_hard: np.ndarray,
    G_soft: np.ndarray,
    h_soft: np.ndarray,
    weights: np.ndarray,
    soft_names: Sequence[str] = (),
    relax: bool = True,
    P_diag: np.ndarray | None = None,
) -> QPResult:
    """Solve ``min ||u - u_ref||^2`` over the ladder hard -> relaxed -> fallback.

    ``G_hard u <= h_hard`` are never relaxed (goal FCBF rows and any row the caller
    marks hard); ``G_soft u <= h_soft`` are the ZCBF rows, relaxed with slack weights
    ``weights`` (shape (k_soft,), eq. (14)'s diagonal W). ``lb``/``ub`` (shape (m,)) are
    the physical input bounds. ``P_diag`` (m,) optionally weights the inputs.
    """
    m = len(u_ref)
    t0 = time.perf_counter()
    pd = None if P_diag is None else 2.0 * np.asarray(P_diag, dtype=float)
    P = _two_eye(m) if pd is None else np.diag(pd)
    q = -2.0 * u_ref if pd is None else -pd * u_ref
    G = np.vstack([G_hard, G_soft]) if len(h_soft) else G_hard
    h = np.concatenate([h_hard, h_soft]) if len(h_soft) else h_hard
    k = len(h_soft)
    u = solver.solve(P, q, G, h, lb, ub)
    if u is not None:
        return QPResult(
            u, "hard", np.zeros(k), tuple(soft_names), False, time.perf_counter() - t0,
            residual=residual(G, h, lb, ub, u),
        )
    return lower_rungs(
        solver, f"hard QP infeasible ({solver.last_error})", t0, u_ref, P_diag, lb, ub,
        G_hard, h_hard, G_soft, h_soft, weights, soft_names, relax,
    )


_TWO_EYE: dict[int, np.ndarray] = {}  # cost matrices 2 I, shared (backends only read them)


def _two_eye(m: int) -> np.ndarray:
    P = _TWO_EYE.get(m)
    if P is None:
        P = _TWO_EYE[m] = 2.0 * np.eye(m)
    return P


def lower_rungs(
    solver: QPSolver,
    msg: str,
    t0: float,
    u_ref: np.ndarray,
    P_diag: np.ndarray | None,
    lb: np.ndarray,
    ub: np.ndarray,
    G_hard: np.ndarray,
    h_hard: np.ndarray,
    G_soft: np.ndarray,
    h_soft: np.ndarray,
    weights: np.ndarray,
    soft_names: Sequence[str] = (),
    relax: bool = True,
) -> QPResult:
    """The rungs below ``"hard"`` of :func:`solve_ladder`, once the hard QP has failed
    (``msg`` says why; ``t0`` is the ``perf_counter`` time the ladder started).
    """
    m = len(u_ref)
    k = len(h_soft)
    pd = np.full(m, 2.0) if P_diag is None else 2.0 * np.asarray(P_diag, dtype=float)
    if relax and k:
        n = m + k
        P2 = np.zeros((n, n))
        P2[:m, :m] = np.diag(pd)
        P2[m:, m:] = np.diag(np.maximum(np.asarray(weights, dtype=float), 1e-9))
        q2 = np.concatenate([-pd * u_ref, np.zeros(k)])
        G2 = np.zeros((len(h_hard) + k, n))
        G2[: len(h_hard), :m] = G_hard
        G2[len(h_hard) :, :m] = G_soft
        G2[len(h_hard) :, m:] = -np.eye(k)
        h2 = np.concatenate([h_hard, h_soft])
        lb2 = np.concatenate([lb, np.zeros(k)])
        ub2 = np.concatenate([ub, np.full(k, _INF)])
        v = solver.solve(P2, q2, G2, h2, lb2, ub2)
        if v is not None:
            return QPResult(
                v[:m], "relaxed", np.maximum(v[m:], 0.0), tuple(soft_names), True,
                time.perf_counter() - t0, msg, residual(G2, h2, lb2, ub2, v),
            )
        msg += f"; relaxed QP infeasible ({solver.last_error})"
    return QPResult(
        np.zeros(m), "fallback", np.zeros(k), tuple(soft_names), True,
        time.perf_counter() - t0, msg + "; braking (u = 0)",
    )
