"""The built-in QP backends of the solver table (:mod:`shields.solvers`, which registers
them and re-exports these names): native DAQP (:class:`_Daqp`), native PIQP
(:class:`_Piqp`) and any backend of qpsolvers (:class:`_QPSolvers`). Each is an
``impl(P, q, G, h, lb, ub)`` that returns the minimiser, ``None`` on a *proof* of
infeasibility (documented per backend), or raises :class:`shields.solvers.SolverFault`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np

from shields.solvers import _INF, SolverFault

__all__: list[str] = []  # (private: shields.solvers registers them by name)


class _Daqp:
    """Native DAQP. Only its exit flag -1 (``DAQP_EXIT_INFEASIBLE``: the feasible set is
    empty) proves infeasibility; 1 (optimal) and 2 (soft optimal) are solutions; every
    other flag (-2 cycling, -3 unbounded, -4 iteration limit, -5 non-convex, -6
    overdetermined initial working set, -7 time limit, ...) is a fault.
    """

    FLAGS = {-2: "cycling", -3: "unbounded", -4: "iteration limit", -5: "non-convex",
             -6: "overdetermined initial working set", -7: "time limit"}

    def __init__(self):
        import daqp

        self.daqp = daqp
        self.key: tuple | None = None

    def __call__(self, P, q, G, h, lb, ub):
        n, m = len(q), len(h)
        if self.key != (n, m):  # bound vectors reused while the shape stays
            self.bu, self.bl = np.empty(n + m), np.empty(n + m)
            self.bl[n:] = -_INF
            self.key = (n, m)
        bu, bl = self.bu, self.bl
        bu[:n] = ub
        bl[:n] = lb
        bu[n:] = h
        A = np.ascontiguousarray(G, dtype=float) if m else np.zeros((0, n))
        x, _fval, flag, _info = self.daqp.solve(
            np.ascontiguousarray(P, dtype=float), np.ascontiguousarray(q, dtype=float), A, bu,
            bl, primal_tol=1e-10,
        )
        if flag == -1:
            return None
        if flag < 1:
            raise SolverFault(f"daqp exitflag {flag} ({self.FLAGS.get(flag, 'unknown')})")
        return np.asarray(x)


class _Piqp:
    """Native piqp ``DenseSolver`` (set up once per shape, then updated). Only
    ``PIQP_PRIMAL_INFEASIBLE`` proves infeasibility; any other status but
    ``PIQP_SOLVED`` (max iterations, numerics, dual infeasible, ...) is a fault.
    """

    def __init__(self):
        import piqp

        self.piqp = piqp
        self.solver = None
        self.shape: tuple | None = None

    def __call__(self, P, q, G, h, lb, ub):
        piqp = self.piqp
        shape = (len(q), len(h))
        Pf = np.asfortranarray(P)
        Gf = np.asfortranarray(G) if len(h) else None
        hu = h if len(h) else None
        if self.solver is None or self.shape != shape:
            s = piqp.DenseSolver()
            s.settings.eps_abs = 1e-10
            s.settings.eps_rel = 1e-10
            s.setup(P=Pf, c=q, G=Gf, h_u=hu, x_l=lb, x_u=ub)
            self.solver, self.shape = s, shape
        else:
            self.solver.update(P=Pf, c=q, G=Gf, h_u=hu, x_l=lb, x_u=ub)
        status = self.solver.solve()
        if status == piqp.PIQP_PRIMAL_INFEASIBLE:
            return None
        if status != piqp.PIQP_SOLVED:
            raise SolverFault(f"piqp status {status}")
        return np.array(self.solver.result.x)


def _quadprog_proof(sol, caught) -> bool:
    # qpsolvers turns quadprog's "constraints are inconsistent, no solution" into
    # found = False silently and warns for any other ValueError of quadprog.
    return not any("quadprog raised" in str(w.message) for w in caught)


def _piqp_proof(sol, caught) -> bool:
    import piqp

    info = sol.extras.get("info") if isinstance(sol.extras, dict) else None
    return getattr(info, "status", None) == piqp.PIQP_PRIMAL_INFEASIBLE


# qpsolvers' Solution does not say *why* a backend found nothing; only these backends
# leave evidence of a proof. For any other qpsolvers backend a failure is a fault.
_QPSOLVERS_PROOF: dict[str, Callable] = {"piqp": _piqp_proof, "quadprog": _quadprog_proof}
_QPSOLVERS_KW = {
    "cvxopt": {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10},
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10},
}


class _QPSolvers:
    """A backend of qpsolvers (``qpsolvers.solve_problem``)."""

    def __init__(self, backend: str):
        import qpsolvers

        self.qps = qpsolvers
        self.backend = backend
        self.kw = _QPSOLVERS_KW.get(backend, {})
        self.proof = _QPSOLVERS_PROOF.get(backend)

    def __call__(self, P, q, G, h, lb, ub):
        qps = self.qps
        problem = qps.Problem(P, q, G if len(h) else None, h if len(h) else None,
                              lb=lb, ub=ub)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            sol = qps.solve_problem(problem, solver=self.backend, **self.kw)
        if sol.found:
            return sol.x
        if self.proof is not None and self.proof(sol, caught):
            return None
        raise SolverFault(f"qpsolvers:{self.backend} found no solution (no proof of "
                          "infeasibility)")
