"""The pre-filter cost's check: whether a step leaves a safe set (the rows of a
:mod:`shields.rowkernels` row table), crosses an arena wall or is not finite.

:func:`table_crossed` evaluates every row at ``P + u dt`` in one pass (the single shield,
:meth:`shields.problem.Problem.crossed`); :func:`crossed_skipping` gives the same answer
without evaluating the rows a second-order bound proves positive, from the pre-filter's
residuals at that very ``u`` (the batched shield, :mod:`shields.batch_kernel`, where
swarm20's 210 rows made the check half its kernel). Both use the same pieces: the rows'
values by :mod:`shields.rowkernels`, the point rows by their kernels, the walls.
"""

from __future__ import annotations

import math

import numpy as np

from shields.jit import kernel
from shields.rowkernels import _NO_IDX, _NO_PF, _NO_RI, _fill, call_point, rows_eval

__all__ = ["table_crossed", "crossed", "crossed_skipping", "crossed_quad", "crossed_points",
           "crossed_walls", "finite_points", "curvature_bounds"]


@kernel
def table_crossed(C, bz, sidx, kc, ns, ri, pf, P0, u, dt, h0, arena, Pz, hq,
                  g):  # pragma: no cover - compiled
    """Whether the points ``P0 + u dt`` (``u`` (N, 2)) leave a row with ``h0 >= 0``
    (``h0`` at ``P0``, in the row table's order), or cross an arena wall (``arena =
    (xmin, xmax, ymin, ymax)``, empty: none), or ``u`` is not finite: the pre-filter cost
    (:meth:`shields.problem.Problem.crossed`). Every row is evaluated, in one pass;
    :func:`crossed_skipping` answers the same without the rows a bound proves positive.
    ``Pz``, ``hq``, ``g``: scratch (``2N + 2``, rows, gradient entries).
    """
    if not finite_points(u):
        return True
    n = P0.shape[0]
    for a in range(n):
        Pz[2 * a] = P0[a, 0] + u[a, 0] * dt
        Pz[2 * a + 1] = P0[a, 1] + u[a, 1] * dt
    Pz[2 * n] = 0.0
    Pz[2 * n + 1] = 1.0
    nr = kc.shape[0] + pf.shape[0]
    if nr:
        _fill(C, bz, sidx, kc, ns, ri, pf, Pz, _NO_IDX, g, 1.0, False, kc, hq)
        for r in range(nr):
            if hq[r] < 0.0 and h0[r] >= 0.0:
                return True
    return crossed_walls(P0, u, dt, arena)


@kernel
def crossed_skipping(C, bz, sidx, kc, ns, ri, pf, P, u, dt, h0, arena, Pz, hq, g, s0, hx,
                     k0, cq):  # pragma: no cover - compiled
    """:func:`table_crossed` (the same answer) at the input ``u`` of a pre-filter whose
    residuals of the stacked rows are ``s0`` (``s0 = G u - hx``; ZCBF row ``q`` of the
    table at ``k0 + q``): the quadratic rows by :func:`crossed_quad`, which does not
    evaluate the rows provably positive at ``P + u dt`` (``cq``: their curvature
    bounds), then the point rows by their kernels and the walls. The batched shield's
    pre-filter cost (:mod:`shields.batch_kernel`; objectives without point rows call
    :func:`crossed_quad` and :func:`crossed_walls` inline). ``hq``, ``g``: scratch of the
    quadratic rows only.
    """
    if not finite_points(u):
        return True
    if crossed_quad(C, bz, sidx, kc, ns, ri, P, u, dt, h0, Pz, hq, g, s0, hx, k0, cq):
        return True
    if crossed_points(ri, pf, kc.shape[0], P, u, dt, h0):
        return True
    return crossed_walls(P, u, dt, arena)


@kernel(inline="always")
def finite_points(u):  # pragma: no cover - compiled
    """Whether every entry of ``u`` (N, 2) is finite."""
    for a in range(u.shape[0]):
        if not (math.isfinite(u[a, 0]) and math.isfinite(u[a, 1])):
            return False
    return True


@kernel(inline="always")
def crossed_quad(C, bz, sidx, kc, ns, ri, P, u, dt, h0, Pz, hq, g, s0, hx, k0,
                 cq):  # pragma: no cover - compiled
    """Whether ``P + u dt`` leaves a quadratic row (of the compact form ``C, bz, sidx,
    kc, ns``) with ``h0 >= 0``. Compact row ``r`` is row ``ri[r]`` of the row table that
    ``h0``, ``s0`` and ``hx`` follow (``r`` when ``ri`` is empty). A row whose value at
    ``P + u dt`` is provably positive is not evaluated: the row's
    polynomial is exact to second order, ``h(P + d) = h0 + g.d + d^T C_r d / 2``, its
    slope ``g.u = -(s0[k0 + q] + hx[k0 + q])`` (its matrix row is ``-g``) and
    ``|d^T C_r d| <= cq[r] |d|_inf^2`` (``cq[r] < 0``: no bound, evaluated); the others
    are evaluated one row each (:func:`rows_eval`).
    """
    n = P.shape[0]
    umax = 0.0
    for a in range(n):
        umax = max(umax, abs(u[a, 0]), abs(u[a, 1]))
    d2 = dt * dt * umax * umax
    tab = ri.shape[0] > 0
    ready = False
    for r in range(kc.shape[0]):
        q = ri[r] if tab else r
        if not h0[q] >= 0.0:
            continue
        if cq[r] >= 0.0:
            gu = -(s0[k0 + q] + hx[k0 + q])
            low = h0[q] + dt * gu - 0.5 * cq[r] * d2
            tol = 1e-9 * (1.0 + abs(h0[q]) + abs(kc[r]) + dt * (abs(s0[k0 + q]) + abs(
                hx[k0 + q])) + cq[r] * d2)
            if low > tol:
                continue
        if not ready:
            for a in range(n):
                Pz[2 * a] = P[a, 0] + u[a, 0] * dt
                Pz[2 * a + 1] = P[a, 1] + u[a, 1] * dt
            Pz[2 * n] = 0.0
            Pz[2 * n + 1] = 1.0
            ready = True
        b = r * ns
        rows_eval(C[b: b + ns], bz[b: b + ns], sidx[b: b + ns], kc[r: r + 1], ns, Pz,
                  hq[r: r + 1], g[b: b + ns])
        if hq[r] < 0.0:
            return True
    return False


@kernel(inline="always")
def crossed_points(ri, pf, kq, P, u, dt, h0):  # pragma: no cover - compiled
    """Whether ``P + u dt`` leaves a point row (``ri``, ``pf``: the row table's, after its
    ``kq`` quadratic rows) with ``h0 >= 0``, each by its own kernel.
    """
    for j in range(pf.shape[0]):
        t = kq + 3 * j
        a = ri[t + 1]
        if h0[ri[t + 2]] >= 0.0:
            px, py = P[a, 0] + u[a, 0] * dt, P[a, 1] + u[a, 1] * dt
            if pf[j, 0] * call_point(ri[t], pf[j, 1:], px, py, False)[0] < 0.0:
                return True
    return False


@kernel(inline="always")
def crossed_walls(P, u, dt, arena):  # pragma: no cover - compiled
    """Whether ``P + u dt`` crosses an arena wall (``arena`` empty: none)."""
    if arena.shape[0] == 4:
        x0, x1, y0, y1 = arena[0], arena[1], arena[2], arena[3]
        for a in range(P.shape[0]):
            px, py = P[a, 0], P[a, 1]
            qx, qy = P[a, 0] + u[a, 0] * dt, P[a, 1] + u[a, 1] * dt
            if (px >= x0 > qx) or (px <= x1 < qx) or (py >= y0 > qy) or (py <= y1 < qy):
                return True
    return False


@kernel
def crossed(C, bz, sidx, kc, ns, P0, u, dt, h0, arena, Pz, hq, g):  # pragma: no cover
    """:func:`table_crossed` of the compact form alone."""
    return table_crossed(C, bz, sidx, kc, ns, _NO_RI, _NO_PF, P0, u, dt, h0, arena, Pz, hq, g)


def curvature_bounds(C, bz, sidx, nq: int, ns: int, m: int) -> np.ndarray:
    """Per quadratic row of a compact form: ``||C_r||_F * (robot slots)``, the bound of
    ``|d^T C_r d| / |d|_inf^2`` that :func:`crossed_quad` uses, where
    the row's polynomial is ``h = y^T C y / 2 + c.y + k`` (``C_r`` symmetric, ``bz = c``:
    then its gradient is the row's ``g`` and ``h(y + d) = h + g.d + d^T C d / 2``
    exactly); -1 where it is not. Computed where the batched shield's tables are built
    (:func:`shields.batch_tables.compile_shield`), not per :class:`Problem`.
    """
    out = np.full(nq, -1.0)
    for r in range(nq):
        blk = np.asarray(C[r * ns: (r + 1) * ns], dtype=float)
        lin, c = blk[:, :ns], blk[:, ns]
        if np.array_equal(lin, lin.T) and np.array_equal(np.asarray(bz[r * ns: (r + 1) * ns]),
                                                         c):
            slots = np.asarray(sidx[r * ns: (r + 1) * ns])
            out[r] = float(np.sqrt((lin ** 2).sum())) * int(np.count_nonzero(slots < m))
    return out
