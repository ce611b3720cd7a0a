"""QP backends: the solver table and the built-in entries (DAQP, PIQP, qpsolvers).

:class:`QPSolver` is what the shield calls: it looks a backend up in the table
(:func:`register_solver`, :func:`available_solvers`, :func:`unregister_solver`), solves
``min 1/2 u^T P_qp u + q_qp^T u`` s.t. ``G_qp u <= h_qp``, ``lb <= u <= ub``, and turns
every failure without a proof of infeasibility into a *fault* (:class:`SolverFault`, a
:class:`ShieldError`; see :mod:`shields.qp` for the ladder built on it). Everything here
is re-exported by :mod:`shields.qp`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["ShieldError", "SolverFault", "QPSolver", "register_solver", "unregister_solver",
           "available_solvers", "make_solver", "residual"]

_INF = np.inf  # every backend here takes inf bounds (piqp treats 1e20 as finite)


class ShieldError(RuntimeError):
    """Owned error type of ``shields``: the base of :class:`SolverFault`, the error a
    backend raises (itself or wrapped ``raise SolverFault(...) from e``) when it fails
    without a proof of infeasibility. :meth:`QPSolver.solve` catches it and the step
    brakes, so a shield step never raises it; a caller of a backend does.
    """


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


class SolverFault(ShieldError):
    """A backend failed *without* proving infeasibility (an exit status such as an
    iteration limit or cycling). Raised inside a backend; :meth:`QPSolver.solve` turns
    it, like any other exception, into a fault: the step brakes instead of relaxing.
    """


# -- the built-in backends (each raises SolverFault, above) ----------------------------
from shields.backends import (  # noqa: E402
    _QPSOLVERS_KW,  # noqa: F401  (importable from here as before)
    _QPSOLVERS_PROOF,
    _Daqp,
    _Piqp,
    _piqp_proof,  # noqa: F401
    _QPSolvers,
    _quadprog_proof,  # noqa: F401
)


@dataclass(frozen=True)
class _Backend:
    """One registry entry: ``make()`` returns a fresh ``impl(P, q, G, h, lb, ub)`` that
    returns the minimiser, ``None`` on *proven* infeasibility, or raises.
    """

    name: str
    make: Callable[[], Callable]
    proves_infeasibility: bool  # a None from it is a proof (documented per backend)
    user: Callable | None = None  # the user's solve(P, q, G, h) (kept when pickling)


_REGISTRY: dict[str, _Backend] = {}
_REPLACED: dict[str, _Backend] = {}  # built-ins replaced by register_solver(replace=True)
_QPSOLVERS_LOADED = False


def register_solver(name: str, solve: Callable, *, replace: bool = False) -> None:
    """Make ``solve`` available as the QP backend ``name`` (``[cbf] solver = name``,
    ``--solver name``, ``CBFQP(..., solver=name)``).

    ``solve(P, q, G, h)`` gets float arrays ``P`` (n, n), ``q`` (n,), ``G`` (k, n),
    ``h`` (k,) and returns the minimiser of ``1/2 u'Pu + q'u`` s.t. ``G u <= h`` (a
    vector of n floats), or ``None`` when it has *proved* the problem infeasible (then
    the ladder moves to its next rung). The input bounds ``lb <= u <= ub`` are passed
    as rows of ``G`` (the finite ones: ``+I`` and ``-I`` rows at the bottom). Anything
    else -- an exception, non-finite values, a vector of the wrong shape, a point that
    violates its rows by more than the tolerance -- is a *fault*: the step brakes
    (``info["shield"]["fault"]`` names it) and is never treated as infeasibility.

    ``replace=True`` allows re-registering a name (a built-in one included).
    """
    if not isinstance(name, str) or not name or name != name.strip() or " " in name:
        raise ValueError(f"solver name must be a non-empty string without spaces, got {name!r}")
    if not callable(solve):
        raise TypeError(f"solve must be callable solve(P, q, G, h), got {type(solve).__name__}")
    _load_qpsolvers()
    if name in _REGISTRY and not replace:
        raise ValueError(
            f"QP solver {name!r} is already registered; pass replace=True to replace it"
        )
    old = _REGISTRY.get(name)
    if old is not None and old.user is None:
        _REPLACED.setdefault(name, old)  # a replaced built-in comes back on unregister
    _REGISTRY[name] = _Backend(name, _user_factory(solve), True, solve)


def unregister_solver(name: str) -> None:
    """Remove a solver registered with :func:`register_solver` (a built-in one stays)."""
    entry = _REGISTRY.get(name)
    if entry is None or entry.user is None:
        raise ValueError(f"{name!r} is not a solver registered with shields.register_solver")
    del _REGISTRY[name]
    if name in _REPLACED:
        _REGISTRY[name] = _REPLACED.pop(name)


def available_solvers() -> list[str]:
    """Names of every registered QP backend: the installed built-in ones (``daqp``,
    ``piqp``, ``qpsolvers:<x>``) and those added with :func:`register_solver`.
    """
    _load_qpsolvers()
    return list(_REGISTRY)


def _lookup(name: str) -> _Backend:
    if name in _REGISTRY:
        return _REGISTRY[name]
    _load_qpsolvers()
    if name in _REGISTRY:
        return _REGISTRY[name]
    if isinstance(name, str) and name.startswith("qpsolvers:"):
        import qpsolvers

        raise ValueError(
            f"QP solver {name.split(':', 1)[1]!r} is not installed; installed: "
            f"{', '.join(qpsolvers.available_solvers)}"
        )
    raise ValueError(
        f"unknown QP solver {name!r}: use one of {available_solvers()} "
        "(see shields.available_solvers()) or add one with shields.register_solver"
    )


def _user_factory(solve: Callable) -> Callable[[], Callable]:
    def make():
        def impl(P, q, G, h, lb, ub):
            rows, rhs = [G], [h]
            n = len(q)
            for sign, b in ((1.0, ub), (-1.0, lb)):
                if b is not None:
                    fin = np.isfinite(b)
                    rows.append(sign * np.eye(n)[fin])
                    rhs.append(sign * b[fin])
            G2 = np.ascontiguousarray(np.vstack(rows), dtype=float)
            h2 = np.ascontiguousarray(np.concatenate(rhs), dtype=float)
            return solve(np.array(P, dtype=float), np.array(q, dtype=float), G2, h2)

        return impl

    return make


def _register_builtins() -> None:
    import importlib.util

    for name, cls in (("daqp", _Daqp), ("piqp", _Piqp)):
        if name not in _REGISTRY and importlib.util.find_spec(name) is not None:
            _REGISTRY[name] = _Backend(name, cls, True)


def _load_qpsolvers() -> None:
    """Register ``qpsolvers:<x>`` for every installed qpsolvers backend (on first use:
    importing qpsolvers takes a while).
    """
    global _QPSOLVERS_LOADED
    if _QPSOLVERS_LOADED:
        return
    _QPSOLVERS_LOADED = True
    try:
        import qpsolvers
    except ImportError:
        return
    for b in qpsolvers.available_solvers:
        name = f"qpsolvers:{b}"
        if name not in _REGISTRY:
            _REGISTRY[name] = _Backend(
                name, functools.partial(_QPSolvers, b), b in _QPSOLVERS_PROOF
            )


_register_builtins()


class QPSolver:
    """A QP backend by name: ``solve(P, q, G, h, lb, ub) -> u or None``; never raises.

    ``None`` comes with either ``infeasible`` True (the backend *proved* the QP
    infeasible: the ladder may move to its next rung) or ``fault`` set (the backend
    raised, returned non-finite values or a vector of the wrong shape, exited without a
    proof, or returned a point that violates its rows: the caller must brake).

    Parameters
    ----------
    name : str
        A name of :func:`available_solvers`: ``"daqp"`` (native DAQP, the default),
        ``"piqp"`` (native piqp DenseSolver), ``"qpsolvers:<solver>"`` for any solver
        qpsolvers has installed, or a name given to :func:`register_solver`.
    tol : float
        Accepted residual of the returned point on its own rows.

    Pickling and :func:`copy.deepcopy` keep the name and tolerance (and a registered
    user function, by reference) and rebuild the backend fresh (no module or native
    solver object is pickled).
    """

    def __init__(self, name: str = "daqp", tol: float = 1e-8):
        self._setup(name, float(tol), None)

    def _setup(self, name: str, tol: float, user: Callable | None) -> None:
        if not 0.0 < tol < float("inf"):
            raise ValueError(f"QPSolver: tol must be a positive finite number (the accepted "
                             f"residual, scaled by max(1, |h|)), got {tol!r}; the default "
                             f"is 1e-8")
        if user is not None:
            entry = _Backend(name, _user_factory(user), True, user)
        else:
            entry = _lookup(name)
        self.name = name
        self.tol = tol
        self.proves_infeasibility = entry.proves_infeasibility
        self._user = entry.user
        self.last_error: str = ""
        self.last_fault: str = ""
        self.last_infeasible: bool = False
        self.last_residual: float = 0.0
        self._impl: Callable = entry.make()

    def __getstate__(self):
        return {"name": self.name, "tol": self.tol, "user": self._user}

    def __setstate__(self, state):
        self._setup(state["name"], state["tol"], state["user"])

    def solve(self, P_qp, q_qp, G_qp, h_qp, lb, ub, check: bool = True) -> np.ndarray | None:
        """Solve; return the minimiser (a new float array of shape ``q_qp.shape``), or
        ``None``: proven infeasible (``last_infeasible``) or a fault (``last_fault``).

        ``check=False`` skips the residual test (the caller runs it on its own stacked
        rows and reports a failure with :meth:`mark_fault`); shape and finiteness are
        always checked.
        """
        self.last_error = self.last_fault = ""
        self.last_infeasible = False
        n = len(q_qp)
        try:
            u = self._impl(P_qp, q_qp, G_qp, h_qp, lb, ub)
        except SolverFault as e:
            return self.mark_fault(str(e))
        except Exception as e:  # a backend failure must never crash a step
            return self.mark_fault(f"raised: {type(e).__name__}: {_short(e)}")
        if u is None:
            self.last_infeasible = True
            self.last_error = f"{self.name} proved it infeasible"
            return None
        try:
            u = np.array(u, dtype=float)
        except Exception as e:
            return self.mark_fault(f"not a vector of floats ({type(e).__name__}: {_short(e)})")
        if u.shape != (n,):
            return self.mark_fault(f"wrong shape {u.shape} for {n} unknowns")
        if not np.isfinite(u).all():
            return self.mark_fault("non-finite")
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
            return self.mark_fault(f"violates its rows by {res:.1e}")
        return u

    def raw(self, P_qp, q_qp, G_qp, h_qp, lb, ub) -> np.ndarray | None:
        """The backend's own answer, unchecked (``None`` on a proof *or* any failure);
        for benchmarks that judge the points themselves. Never raises.
        """
        try:
            u = self._impl(P_qp, q_qp, G_qp, h_qp, lb, ub)
            return None if u is None else np.asarray(u, dtype=float)
        except Exception:
            return None

    def mark_fault(self, fault: str) -> None:
        """Record a fault of the last solve (returns None, for ``return``)."""
        self.last_fault = fault
        self.last_infeasible = False
        self.last_error = f"solver fault: {fault}"
        return None

    def accept_tol(self, h_qp: np.ndarray) -> float:
        """Largest residual accepted from a point on rows with right-hand side ``h_qp``."""
        return self.tol * max(1.0, float(np.abs(h_qp).max(initial=1.0)))


def _short(e: BaseException, n: int = 160) -> str:
    s = str(e).replace("\n", " ")
    return s if len(s) <= n else s[: n - 3] + "..."


def make_solver(solver: str | QPSolver | None) -> QPSolver:
    """A :class:`QPSolver` from a name (``None`` -> the default, DAQP)."""
    if isinstance(solver, QPSolver):
        return solver
    return QPSolver(solver or "daqp")


