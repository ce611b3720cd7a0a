"""Compiled kernels of the shield's QP fill (re-exported by :mod:`shields.jit`).

:func:`shield_fill_table` (bundle kernel :func:`_fill_shield`, inputs :class:`FillTables`
and the row table's point rows) writes the rows and bounds of
:meth:`shields.problem.Problem.fill`; :func:`body_fill` (:func:`fill_body`,
:class:`BodyRows`) the body-collision rows; :func:`zcbf_rhs` the right-hand sides of the
ZCBF rows; :func:`head_fill` the heading-dependent limit rows of every robot. See
:mod:`shields.jit` for the named-bundle convention and the debug mode.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from shields.dynkernels import head_write
from shields.jit import kernel
from shields.rowkernels import _fill

__all__ = ["FillTables", "shield_fill_table", "zcbf_rhs", "BodyRows", "fill_body",
           "body_fill", "head_fill"]


class FillTables(NamedTuple):
    """The constant inputs of :func:`_fill_shield` (one :class:`shields.problem.Problem`;
    built by ``Problem._fill_tables``): the heading-dependent limit rows (``uni``: one
    per robot at the flat indices ``om_idx`` of ``buf``, parameters ``prm``, see
    :func:`head_write`); the speed box ``box_hi``/``box_lo`` (2N,); the walls
    (``alpha (xmax, ymax, xmin, ymin)`` for a linear ``alpha``, the bounds themselves for
    the cubic one; empty: no arena); the ZCBF rows in RowSet compact form
    (``C, bz, sidx, kc, ns``; none: ``kc`` empty), placed at ``idx`` in ``buf``, with
    their ``margin``; the matrix buffer ``buf``, right-hand sides ``hx``, the number of
    general rows ``K`` and the first ZCBF row ``k0``; scratch ``Pz`` (2N + 2); the
    class-K kind (``cubic``: ``alpha h^3``, else ``alpha h``).

    The field order is the flat argument list of :func:`shield_fill_table` (the call boundary:
    numba types a tuple argument at each call, about twice the cost of its fields).
    """

    uni: bool
    om_idx: np.ndarray
    prm: np.ndarray
    box_hi: np.ndarray
    box_lo: np.ndarray
    walls: np.ndarray
    alpha: float
    C: np.ndarray
    bz: np.ndarray
    sidx: np.ndarray
    kc: np.ndarray
    ns: int
    idx: np.ndarray
    margin: np.ndarray
    buf: np.ndarray
    hx: np.ndarray
    K: int
    k0: int
    Pz: np.ndarray
    cubic: bool


@kernel(inline="always")
def _class_k(h, alpha, cubic):  # pragma: no cover - compiled
    """``alpha(h)`` of :func:`shields.cbf.class_k`: ``alpha h`` or ``alpha h^3``."""
    return alpha * h**3 if cubic else alpha * h


@kernel(inline="always")
def _fill_shield(P, x, t, ri, pf, h0, lo, hi):  # pragma: no cover - compiled
    """The rows and bounds of :meth:`shields.problem.Problem.fill` (``t``: its
    :class:`FillTables`): ``t.Pz = (P, 0, 1)``; for a unicycle (``t.uni``) the
    heading-dependent limit rows (:func:`head_write`) of each heading ``x[:, 2]``; the
    bounds ``lo``/``hi`` (2N,) from the speed box and the walls (ZCBF bounds
    ``-alpha(P - wall_lo) <= u <= alpha(wall_hi - P)``; outside the arena the lower bound
    is lowered to the upper one: brake inwards), also written to the ``+-I`` rows of
    ``t.hx``; the ZCBF rows of the row table (the compact form of ``t`` and the point rows
    ``ri, pf``, :mod:`shields.rowkernels`: ``-grad h`` into ``t.buf``, ``h`` into ``h0``,
    ``alpha(h) - margin`` into ``t.hx[k0:]``: :func:`shields.cbf.zcbf_rows`).
    """
    n = P.shape[0]
    m = 2 * n
    Pz = t.Pz
    for a in range(n):
        Pz[2 * a] = P[a, 0]
        Pz[2 * a + 1] = P[a, 1]
    Pz[m] = 0.0
    Pz[m + 1] = 1.0
    per = t.om_idx.shape[0] // n if n else 0
    for a in range(n if t.uni else 0):
        head_write(x[a, 2], t.prm, t.buf, t.om_idx, per * a)
    arena = t.walls.shape[0] == 4
    walls, alpha, cubic = t.walls, t.alpha, t.cubic
    for j in range(m):
        up, dn = t.box_hi[j], t.box_lo[j]
        if arena:  # (written so that a NaN point gives NaN bounds, as np.minimum does)
            if cubic:
                w = alpha * (walls[j % 2] - Pz[j]) ** 3
            else:
                w = walls[j % 2] - alpha * Pz[j]
            if not (up <= w):
                up = w
            if cubic:
                w = -(alpha * (Pz[j] - walls[2 + j % 2]) ** 3)
            else:
                w = walls[2 + j % 2] - alpha * Pz[j]
            if not (dn >= w):
                dn = w
            if not (dn <= up):  # outside the arena: brake inwards
                dn = up
        hi[j] = up
        lo[j] = dn
        t.hx[t.K + j] = up
        t.hx[t.K + m + j] = -dn
    nr = t.kc.shape[0] + pf.shape[0]  # (the table's rows)
    if nr:
        _fill(t.C, t.bz, t.sidx, t.kc, t.ns, ri, pf, Pz, t.idx, t.buf, -1.0, False, t.kc, h0)
        for r in range(nr):
            t.hx[t.k0 + r] = _class_k(h0[r], alpha, cubic) - t.margin[r]


@kernel
def shield_fill_table(P, x, uni, om_idx, prm, box_hi, box_lo, walls, alpha, C, bz, sidx, kc,
                      ns, idx, margin, buf, hx, K, k0, Pz, ri, pf, h0, lo, hi,
                      cubic):  # pragma: no cover - compiled
    """:func:`_fill_shield` with its :class:`FillTables` as fields and the row table's
    point rows ``ri, pf`` (``Problem.fill`` calls
    ``shield_fill_table(P, x, *tables[:-1], ri, pf, h0, lo, hi, cubic)``).
    """
    _fill_shield(P, x, FillTables(uni, om_idx, prm, box_hi, box_lo, walls, alpha, C, bz, sidx,
                                  kc, ns, idx, margin, buf, hx, K, k0, Pz, cubic), ri, pf,
                 h0, lo, hi)


@kernel
def zcbf_rhs(hg, rows, alpha, margin, k0, h0, hx, cubic=False):  # pragma: no cover
    """For the rows ``rows`` of a ZCBF set with values ``hg``: ``h0[r] = hg`` and
    ``hx[k0 + r] = alpha(hg) - margin[r]`` (the rows off the compact form,
    :meth:`shields.problem.Problem.fill`; :func:`shields.cbf.zcbf_rhs`).
    """
    for j in range(rows.shape[0]):
        r = rows[j]
        h0[r] = hg[j]
        hx[k0 + r] = _class_k(hg[j], alpha, cubic) - margin[r]



class BodyRows(NamedTuple):
    """The body-collision rows' constants (``Problem._body_setup``): row ``k`` keeps the
    body points ``b = p - beta[k] e(theta)`` of robots ``I[k]`` and ``J[k]`` more than
    ``dist[k]`` apart, with ``ratio = beta / l`` and the discrete-time ``margin``.
    """

    I: np.ndarray
    J: np.ndarray
    beta: np.ndarray
    ratio: np.ndarray
    dist: np.ndarray
    margin: np.ndarray


@kernel
def fill_body(x, P, rows, alpha, G, h, k0, cubic):  # pragma: no cover - compiled
    """The body-collision rows (``rows``: :class:`BodyRows`): row ``k0 + k`` of ``G`` gets
    ``-g_i`` at robot ``I[k]``'s columns and ``g_j`` at ``J[k]``'s,
    ``g = e_d - ratio (e_d . n) n``, and ``h[k0 + k] = alpha(|d| - dist) - margin``,
    with ``d = b_i - b_j``, ``b = p - beta e(theta)`` (``G``'s other entries of those
    rows stay zero).
    """
    for k in range(rows.I.shape[0]):
        i, j = rows.I[k], rows.J[k]
        ci, si = math.cos(x[i, 2]), math.sin(x[i, 2])
        cj, sj = math.cos(x[j, 2]), math.sin(x[j, 2])
        b = rows.beta[k]
        dx = (P[i, 0] - b * ci) - (P[j, 0] - b * cj)
        dy = (P[i, 1] - b * si) - (P[j, 1] - b * sj)
        nd = math.hypot(dx, dy)
        if nd > 1e-12:
            ex, ey = dx / nd, dy / nd
        else:
            ex, ey = 0.0, 0.0
        ti = rows.ratio[k] * (-ex * si + ey * ci)  # ratio (e_d . n_i)
        tj = rows.ratio[k] * (-ex * sj + ey * cj)
        r = k0 + k
        G[r, 2 * i] = -(ex + ti * si)
        G[r, 2 * i + 1] = -(ey - ti * ci)
        G[r, 2 * j] = ex + tj * sj
        G[r, 2 * j + 1] = ey - tj * cj
        h[r] = _class_k(nd - rows.dist[k], alpha, cubic) - rows.margin[k]


@kernel
def body_fill(x, P, I, J, beta, ratio, dist, margin, alpha, G, h, k0,
              cubic=False):  # pragma: no cover - compiled
    """:func:`fill_body` with its :class:`BodyRows` passed as fields (the call boundary)."""
    fill_body(x, P, BodyRows(I, J, beta, ratio, dist, margin), alpha, G, h, k0, cubic)


@kernel
def head_fill(x, prm, buf, om_idx):  # pragma: no cover - compiled
    """:func:`head_write` for every robot of ``x`` (N, 3) (``om_idx.size / N`` per robot)."""
    n = x.shape[0]
    per = om_idx.shape[0] // n if n else 0
    for a in range(n):
        head_write(x[a, 2], prm, buf, om_idx, per * a)

