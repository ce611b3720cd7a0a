"""The quadratic form of barrier rows and its compact compiled form (used by
:class:`shields.fast.RowSet`).

Every disc, ellipse, connectivity and pair-distance row (and their negations) is one
instance of the quadratic form, in the labelled points ``P`` (N, 2), metres::

    h_r(P) = s_r (c0_r + e_r (p_a^x + d1_r)^2 - d_r^T M_r d_r),
    d_r = p_a - w_r p_b - c_r

* :class:`~shields.barriers.Disc`: ``a = b = robot``, ``w = 0``, ``c`` the centre,
  ``M = I``, ``c0 = r^2``, ``e = 0``, ``s = 1``;
* :class:`~shields.barriers.Ellipse`: as a disc with ``M`` its shape matrix, ``c0 = 1``;
* :class:`~shields.barriers.Connectivity` (eqs. (31)-(32)): ``a = j``, ``b = i``,
  ``w = 1``, ``c = 0``, ``M = I``, ``c0 = delta2``, ``e = 1``, ``d1 = delta1``;
* :class:`~shields.barriers.PairDistance`: ``a = i``, ``b = j``, ``w = 1``, ``M = I``,
  ``c0 = d^2``, ``e = 0``, ``s = -1``;
* :class:`~shields.barriers.Negated` flips ``s``.

Each term states its own parameters ``(a, b, w, cx, cy, m00, m01, m11, c0, e, d1, s)``
(:meth:`Barrier.quadratic_rows`; a subclass that changes ``h`` overrides it). In
``metric`` mode (goal rows) single-robot disc and ellipse rows use the distance-like
``s * scale * (1 - sqrt(d^T M' d))`` with ``M' = M / c0`` (``scale = r`` for a disc,
``min(a, b)`` for an ellipse): the polynomial is then ``q = d^T M' d``.

**Compact form.** Every such row is a quadratic polynomial of its slot coordinates
``z = (p_a, p_b)``: ``h = k + b^T z + z^T Q z``, so its gradient ``2 Q z + b`` is
*linear* in the padded points ``Pz = (P.ravel(), 0, 1)`` and ``h = k + (grad + b)^T z
/ 2``. Each gradient entry is stored as its at most four slot coefficients and a
constant (``C``, ``(rows x slots, slots + 2)``, slot indices ``sidx``), so a compiled
loop evaluates every row and writes its gradient into the QP's matrix
(:func:`shields.rowkernels.table_fill`), with no size cap. The last column is the row's
**kind**: ``+-1`` where its coefficients are exactly ``+-`` those of a plain pair distance
(``C = +-2 [[I, -I], [-I, I]]``, no constant; the collision rows, 190 of swarm20's 210
ZCBF rows), 2 where a four-slot table holds a one-point row (a disc's, an ellipse's: its
slots 2, 3 are the zero pad), 0 otherwise. The row kernels evaluate a row of kind ``+-1``
by its closed form ``g = k 2 (p_a - p_b, p_b - p_a)``, which gives the generic loop's
numbers (the same operations on the nonzero coefficients; the value sums the same
products in the same order) with a quarter of its work, and a row of kind 2 on its two
slots with the loop's bits (:func:`shields.rowkernels._row`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["compact_form", "check_robots"]


def compact_form(q: np.ndarray, metric: bool, size: int) -> tuple:
    """``(C, bz, sidx, kc, half, ns)`` of the rows ``q`` (kq, 12) for padded points of
    length ``size`` (module docstring): gradient entry ``(r, t)`` is
    ``C[r ns + t, :ns] . Pz[sidx[r ns : r ns + ns]] + C[r ns + t, ns]``, the value
    ``(g + bz) . Pz[sidx] / 2 + kc[r]``, ``C[r ns + t, ns + 1]`` the row's kind;
    ``half = (0.5,) * ns``.
    """
    kq = len(q)
    ns = 4 if np.any(q[:, 2] != 0) else 2
    C = np.zeros((kq, ns, ns + 2))
    bz = np.zeros((kq, ns))
    kc = np.zeros(kq)
    sidx = np.full((kq, ns), size - 2, dtype=np.intp)  # unused slots read the 0
    e0 = np.zeros(ns)
    e0[0] = 1.0
    for r in range(kq):
        a, b, w, cx, cy, m00, m01, m11, c0, e, d1, sg = q[r]
        M = np.array([[m00, m01], [m01, m11]])
        c = np.array([cx, cy])
        D = np.zeros((2, ns))
        D[:, :2] = np.eye(2)
        sidx[r, :2] = (2 * int(a), 2 * int(a) + 1)
        if w != 0:
            D[:, 2:] = -w * np.eye(2)
            sidx[r, 2:] = (2 * int(b), 2 * int(b) + 1)
        cst = c0
        if metric:  # q = d^T M' d: no sign, scale or connectivity term
            sg, e, d1, cst = -1.0, 0.0, 0.0, 0.0  # (the value form has -s d^T M d)
        Qr = sg * (e * np.outer(e0, e0) - D.T @ M @ D)
        br = sg * (2.0 * e * d1 * e0 + 2.0 * D.T @ M @ c)
        kc[r] = sg * (cst + e * d1 * d1 - c @ M @ c)
        C[r, :, :ns] = 2.0 * Qr
        C[r, :, ns] = br
        C[r, :, ns + 1] = _kind(C[r, :, : ns + 1], ns, w != 0)
        bz[r] = br
    C += 0.0  # (no -0.0 coefficient: a kind-2 row's pad then adds exactly +0.0)
    bz += 0.0
    return (C.reshape(kq * ns, ns + 2), bz.reshape(-1), sidx.reshape(-1), kc,
            np.full(ns, 0.5), ns)


_PAIR = 2.0 * np.block([[np.eye(2), -np.eye(2)], [-np.eye(2), np.eye(2)]])


def _kind(blk: np.ndarray, ns: int, two_points: bool) -> float:
    """A row's kind (module docstring): +-1 for +-the pair-distance coefficients and no
    constant (``blk[:, ns]``, which is also the row's ``bz``); 2 for a one-point row in a
    four-slot table (its slots 2, 3 the zero pad, every coefficient on them 0); else 0.
    """
    if ns != 4:
        return 0.0
    if not two_points:
        pad_free = not blk[2:, : ns + 1].any() and not blk[:, 2:ns].any()
        return 2.0 if pad_free else 0.0
    if blk[:, ns].any():
        return 0.0
    for k in (1.0, -1.0):
        if np.array_equal(blk[:, :ns], k * _PAIR):
            return k
    return 0.0


def check_robots(used: np.ndarray, row_of: np.ndarray, names: tuple, n: int) -> None:
    """Raise ``ValueError`` if a robot index of ``used`` (row ``row_of`` of the same
    entry, whose name is in ``names``) is outside a team of ``n``.
    """
    bad = np.flatnonzero((used < 0) | (used >= n))
    if len(bad):
        j = int(bad[0])
        raise ValueError(
            f"barrier row {names[int(row_of[j])]!r} refers to robot {int(used[j])}, but the "
            f"team has {n} robots (indices 0..{n - 1})"
        )
