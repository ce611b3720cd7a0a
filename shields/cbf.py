"""CBF rows: zeroing (ZCBF), finite-time (FCBF) and the composite FCBF of Theorem 1.

All rows are returned as ``G_qp u <= h_qp`` over the stacked input ``u`` (shape (m,)),
given barrier values ``h`` (k,), Lie derivatives ``Lf`` (k,) and ``Lg`` (k, m).

* ZCBF, eq. (3)/(4): ``Lf h + Lg h u >= -alpha(h) + margin``, with
  ``alpha(h) = alpha h`` (linear, default) or ``alpha h^3`` (cubic). ``margin`` (k,)
  is the discrete-time correction of :func:`discrete_margin`.
* FCBF, eqs. (5)-(6): ``Lf h + Lg h u >= -gamma sign(h) |h|^rho``.
* Individual goal rows, eqs. (9)/(12): one FCBF row per goal literal (eq. (12) is the
  case ``rho = 0``).
* Composite FCBF, Theorem 1, eqs. (10)-(11): for the bounded functions
  ``i <= q'``, one row ``sum_i alpha_i (Lf h_i + Lg h_i u) + gamma sign(min_i h_i) >= 0``;
  for the unbounded ones, the FCBF row of eq. (11) each.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "class_k",
    "zcbf_rows",
    "zcbf_rhs",
    "fcbf_rows",
    "composite_fcbf_rows",
    "goal_rows",
    "discrete_margin",
]


def class_k(h: np.ndarray, alpha: float, kind: str = "linear") -> np.ndarray:
    """Extended class-K function ``alpha(h)``: ``alpha h`` or ``alpha h^3``."""
    if kind == "linear":
        return alpha * h
    if kind == "cubic":
        return alpha * h**3
    raise ValueError(f"unknown class-K function {kind!r}: expected 'linear' or 'cubic'")


def discrete_margin(
    curvature: np.ndarray, robots_per_row: np.ndarray, max_speed: float, dt: float
) -> np.ndarray:
    """Margin (k,) in ``dh/dt`` units that makes a ZCBF row exact in discrete time.

    Under a zero-order hold the labelled points move by ``Delta = u dt`` with
    ``|Delta_i| <= v_max dt``. For a row whose ``-Hessian`` is bounded by ``kappa``,
    ``h(P + Delta) >= h + grad h . Delta - kappa/2 |Delta|^2``, so asking
    ``grad h . u >= -alpha h + kappa n v_max^2 dt / 2`` (``n`` robots in the row) gives
    ``h(x') >= (1 - alpha dt) h(x)``: a set that is safe stays safe at every sample.
    """
    return 0.5 * curvature * robots_per_row * max_speed**2 * dt


def zcbf_rows(
    h: np.ndarray,
    Lg: np.ndarray,
    alpha: float = 1.0,
    kind: str = "linear",
    Lf: np.ndarray | None = None,
    margin: np.ndarray | float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``-Lg u <= Lf + alpha(h) - margin`` (eq. (4)); returns ``(G_qp, h_qp)``.

    This is the statement of the shield's ZCBF rows: :meth:`shields.problem.Problem.fill`
    writes ``-Lg`` in place (``Lg = dh/dP`` for point velocities, ``Lf = 0``) and the
    right-hand side with :func:`zcbf_rhs` (its kernel, :func:`shields.jit.shield_fill_table`,
    computes the same; ``tests/test_cbf.py`` checks the filled rows against this).
    """
    rhs = zcbf_rhs(h, alpha, kind, margin)
    if Lf is not None:
        rhs = rhs + Lf
    return -Lg, rhs


def zcbf_rhs(h: np.ndarray, alpha: float = 1.0, kind: str = "linear",
             margin: np.ndarray | float = 0.0, out: np.ndarray | None = None) -> np.ndarray:
    """The right-hand side ``alpha(h) - margin`` of eq. (4)'s rows (driftless models),
    into ``out`` if given.
    """
    if out is None:
        return class_k(h, alpha, kind) - margin
    if kind == "linear":
        np.multiply(h, alpha, out=out)
    else:
        out[:] = class_k(h, alpha, kind)
    out -= margin
    return out


def fcbf_rows(
    h: np.ndarray, Lg: np.ndarray, gamma: float, rho: float, Lf: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``-Lg u <= Lf + gamma sign(h) |h|^rho`` (eq. (6)), one row per function."""
    _check_gamma_rho(gamma, rho)
    rhs = gamma * np.sign(h) * np.abs(h) ** rho
    if Lf is not None:
        rhs = rhs + Lf
    return -Lg, rhs


def composite_fcbf_rows(
    h: np.ndarray,
    Lg: np.ndarray,
    gamma: float,
    rho: float,
    weights: np.ndarray | None = None,
    bounded: np.ndarray | None = None,
    Lf: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Theorem 1: one weighted-sum row for the bounded functions (eq. (10)) plus an
    FCBF row (eq. (11)) for each unbounded one.

    ``weights`` are the ``alpha_i > 0`` (default 1), ``bounded`` (k,) marks the
    functions with ``h_i < M_i`` on the workspace (default: all).
    """
    _check_gamma_rho(gamma, rho)
    k = len(h)
    w = np.ones(k) if weights is None else np.asarray(weights, dtype=float)
    if np.any(w <= 0):
        raise ValueError("composite FCBF weights alpha_i must all be > 0")
    bnd = np.ones(k, dtype=bool) if bounded is None else np.asarray(bounded, dtype=bool)
    lf = np.zeros(k) if Lf is None else Lf
    rows, rhs = [], []
    if bnd.any():
        s = np.sign(np.min(h[bnd]))
        s = -1.0 if s == 0 else s  # on the boundary, keep pushing inwards
        rows.append(-(w[bnd] @ Lg[bnd]))
        rhs.append(w[bnd] @ lf[bnd] + gamma * s)
    if (~bnd).any():
        G2, h2 = fcbf_rows(h[~bnd], Lg[~bnd], gamma, rho, lf[~bnd])
        rows.extend(G2)
        rhs.extend(h2)
    return np.array(rows).reshape(-1, Lg.shape[1]), np.array(rhs, dtype=float)


def goal_rows(
    h: np.ndarray,
    Lg: np.ndarray,
    gamma: float,
    rho: float,
    formulation: str = "composite",
    weights: np.ndarray | None = None,
    bounded: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Goal rows for ``Gamma = cap_i {h_i >= 0}``: ``"composite"`` (Theorem 1) or
    ``"individual"`` (one FCBF each, eq. (9); eq. (12) with ``rho = 0``).
    """
    if len(h) == 0:
        return np.zeros((0, Lg.shape[1])), np.zeros(0)
    if formulation == "composite":
        return composite_fcbf_rows(h, Lg, gamma, rho, weights, bounded)
    if formulation == "individual":
        return fcbf_rows(h, Lg, gamma, rho)
    raise ValueError(f"unknown formulation {formulation!r}: expected 'composite' or 'individual'")


def _check_gamma_rho(gamma: float, rho: float) -> None:
    if not gamma > 0:
        raise ValueError(f"FCBF gain gamma must be > 0, got {gamma!r}")
    if not 0.0 <= rho < 1.0:
        raise ValueError(f"FCBF exponent rho must be in [0, 1), got {rho!r}")
