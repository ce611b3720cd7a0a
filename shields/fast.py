"""Compiled, vectorised barrier rows: the hot path of :class:`shields.shield.CBFQP`.

A :class:`RowSet` is a list of barrier terms compiled once into flat parameter arrays,
so that all its rows -- whatever the number of terms -- are evaluated by a fixed,
small number of numpy operations (no Python loop over terms or robot pairs).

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

Its gradient is ``dh/dp_a = s (2 e (p_a^x + d1) e_x - 2 M d)``, ``dh/dp_b = 2 s w M d``.
Any other term (or a subclass) is evaluated through its own :meth:`Barrier.evaluate`
(the generic path), so a RowSet accepts every barrier.

In ``metric`` mode (goal rows, eqs. (9)-(11)) single-robot disc and ellipse rows use
the distance-like function of :meth:`Barrier.metric`:
``s * scale * (1 - sqrt(d^T M' d))`` with ``M' = M / c0`` (``scale = r`` for a disc, so
it is ``r - |p - c|``; ``min(a, b)`` for an ellipse); other terms use their own
:meth:`~shields.barriers.Barrier.metric`.

Rows are written into a caller's preallocated constraint matrix at fixed flat
indices (the sparsity pattern is fixed per RowSet), so no ``(k, N, 2)`` Jacobian is
allocated for single-robot rows.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from shields.barriers import Barrier, Connectivity, Disc, Ellipse, Negated, PairDistance

__all__ = ["RowSet"]

def _quad_rows(b: Barrier, metric: bool, s: float = 1.0) -> list[tuple] | None:
    """Parameters ``(a, b, w, cx, cy, m00, m01, m11, c0, e, d1, s)`` per row, or None."""
    t = type(b)
    if t is Negated:
        return _quad_rows(b.inner, metric, -s)
    if t is Disc:
        cx, cy = (float(v) for v in b.center)
        if metric:
            r2 = b.radius**2
            return [(b.robot, b.robot, 0.0, cx, cy, 1.0 / r2, 0.0, 1.0 / r2, b.radius, 0.0,
                     0.0, s)]
        return [(b.robot, b.robot, 0.0, cx, cy, 1.0, 0.0, 1.0, b.radius**2, 0.0, 0.0, s)]
    if t is Ellipse:
        cx, cy = (float(v) for v in b.center)
        M = 0.5 * (b.M + b.M.T)
        c0 = b._scale if metric else 1.0
        return [(b.robot, b.robot, 0.0, cx, cy, M[0, 0], M[0, 1], M[1, 1], c0, 0.0, 0.0, s)]
    if metric:
        return None
    if t is Connectivity:
        return [(b.j, b.i, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0, b.delta2, 1.0, b.delta1, s)]
    if t is PairDistance:
        d2 = b.distance**2
        return [
            (int(i), int(j), 1.0, 0.0, 0.0, 1.0, 0.0, 1.0, d2, 0.0, 0.0, -s)
            for i, j in b.pairs
        ]
    return None


class RowSet:
    """The rows of several barrier terms, evaluated together (see module docstring).

    Parameters
    ----------
    barriers : sequence of Barrier
        Terms in row order (row ``r`` of the set is the ``r``-th row of the stacked terms).
    metric : bool
        Evaluate the distance-like :meth:`Barrier.metric` (goal rows) instead of ``h``.
    """

    def __init__(self, barriers: Sequence[Barrier], metric: bool = False):
        self.barriers = tuple(barriers)
        self.metric = bool(metric)
        names: list[str] = []
        quad: list[tuple] = []
        qrow: list[int] = []
        self.generic: list[tuple[Barrier, int, int]] = []
        row = 0
        for b in self.barriers:
            spec = _quad_rows(b, self.metric)
            if spec is None or len(spec) != b.k:
                self.generic.append((b, row, b.k))
            else:
                quad.extend(spec)
                qrow.extend(range(row, row + b.k))
            names.extend(b.names)
            row += b.k
        self.k = row
        self.names = tuple(names)
        self.pure = not self.generic  # every row on the vectorised path
        q = np.array(quad, dtype=float).reshape(-1, 12)
        self.qrow = np.array(qrow, dtype=np.intp)
        self.kq = kq = len(self.qrow)
        a, b, w = q[:, 0].astype(np.intp), q[:, 1].astype(np.intp), q[:, 2]
        self.has_pair = bool(np.any(w != 0))
        self.robots_per_row = np.where(w != 0, 2, 1)
        # d (interleaved x, y per row) = Pz[ia] - Pz[ib] - c, Pz = (P.ravel(), 0)
        self.ia = np.stack([2 * a, 2 * a + 1], 1).reshape(-1)
        ib = np.stack([2 * b, 2 * b + 1], 1)
        ib[w == 0] = -1  # the trailing zero of Pz
        self.ib = ib.reshape(-1)
        self.c = np.stack([q[:, 3], q[:, 4]], 1).reshape(-1)
        M = np.empty((kq, 2, 2))
        M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1] = q[:, 5], q[:, 6], q[:, 6], q[:, 7]
        self.identity = bool(np.all((q[:, 5] == 1) & (q[:, 6] == 0) & (q[:, 7] == 1)))
        self.M = M
        c0, e, d1, sg = q[:, 8], q[:, 9], q[:, 10], q[:, 11]
        self.s, self.c0 = sg, c0
        self.sc0 = sg * c0
        self.erow = np.flatnonzero(e != 0)
        self.has_e = bool(len(self.erow))
        self.ex = 2 * a[self.erow]  # x of p_a for the connectivity term
        self.d1e = d1[self.erow]
        self.se = (sg * e)[self.erow]
        # gradient coefficients per placement slot (a_x, a_y, b_x, b_y), without sign
        ga = -2.0 * sg
        gb = 2.0 * sg * w
        self.coef = np.stack([ga, gb], 1) if self.has_pair else ga[:, None]
        self.metric_coef = -sg * c0  # metric mode: grad = -s scale M' d / r
        self._place: dict[tuple[int, int, int], np.ndarray] = {}

    # -- evaluation -------------------------------------------------------------------
    @staticmethod
    def padded(P: np.ndarray) -> np.ndarray:
        """``(P.ravel(), 0)``: the flat points (2N + 1,) that :meth:`fill` takes."""
        Pz = np.empty(P.size + 1)
        Pz[:-1] = P.reshape(-1)
        Pz[-1] = 0.0
        return Pz

    def _quad(self, Pz: np.ndarray):
        """Values (kq,) of the quadratic rows, ``M d`` (kq, 2) and ``r`` (metric mode)."""
        d = Pz.take(self.ia)
        if self.has_pair:
            d -= Pz.take(self.ib)
        d -= self.c
        d = d.reshape(-1, 2)
        Md = d if self.identity else np.matmul(self.M, d[:, :, None]).reshape(-1, 2)
        qf = d * Md
        qf = qf[:, 0] + qf[:, 1]
        if self.metric:
            r = np.sqrt(np.maximum(qf, 0.0))
            return self.sc0 - self.sc0 * r, Md, r
        h = self.sc0 - self.s * qf
        if self.has_e:
            xe = Pz.take(self.ex) + self.d1e
            h[self.erow] += self.se * xe * xe
            return h, Md, xe
        return h, Md, None

    def values(self, P: np.ndarray) -> np.ndarray:
        """``h`` (or the metric) of every row (k,) at the points ``P`` (N, 2)."""
        if self.pure:
            return self._quad(self.padded(P))[0]
        out = np.empty(self.k)
        if self.kq:
            out[self.qrow] = self._quad(self.padded(P))[0]
        for bar, r0, k in self.generic:
            out[r0 : r0 + k] = bar.metric(P)[0] if self.metric else bar.value(P)
        return out

    def placement(self, m: int, row0: int, dummy: int) -> np.ndarray:
        """Flat indices into a C-ordered ``(rows, m)`` matrix whose row ``row0 + r`` holds
        row ``r``: slots ``2a, 2a+1`` (and ``2b, 2b+1``; ``dummy`` where unused).
        """
        key = (m, row0, dummy)
        idx = self._place.get(key)
        if idx is None:
            base = ((row0 + self.qrow) * m)[:, None]
            ia = self.ia.reshape(-1, 2)
            if self.has_pair:
                ib = self.ib.reshape(-1, 2)
                idx = np.where(ib >= 0, base + ib, dummy)
                idx = np.concatenate([base + ia, idx], 1)
            else:
                idx = base + ia
            idx = np.ascontiguousarray(idx).reshape(-1)
            self._place[key] = idx
        return idx

    def fill(
        self, Pz: np.ndarray, G: np.ndarray, Gflat: np.ndarray, row0: int, sign: float
    ) -> np.ndarray:
        """Write ``sign * dh/du`` of every row into rows ``row0:row0+k`` of ``G`` (whose
        flat view, with one trailing scratch entry, is ``Gflat``); return the values (k,).

        ``Pz`` is :meth:`padded` of the points; ``u`` is the stacked point velocity
        (2N,), so ``dh/du = dh/dP`` flattened.
        """
        m = G.shape[1]
        out = None if self.pure else np.empty(self.k)
        if self.kq:
            h, Md, aux = self._quad(Pz)
            if self.metric:  # grad = -s scale M' d / sqrt(d^T M' d), 0 at the centre
                f = sign * self.metric_coef / np.maximum(aux, 1e-300)
                f[aux <= 1e-12] = 0.0
                vals = Md * f[:, None]
            elif self.has_pair:
                vals = Md[:, None, :] * (sign * self.coef)[:, :, None]
            else:
                vals = Md * (sign * self.coef)
            idx = self.placement(m, row0, Gflat.size - 1)
            Gflat[idx] = vals.reshape(-1)
            if self.has_e:  # d/dp_a^x of s e (p_a^x + d1)^2
                ncol = 4 if self.has_pair else 2
                Gflat[idx[self.erow * ncol]] += (2.0 * sign) * self.se * aux
            if out is None:
                out = h
            else:
                out[self.qrow] = h
        if self.generic:
            P = Pz[:-1].reshape(-1, 2)
            for bar, r0, k in self.generic:
                v, J = bar.metric(P) if self.metric else bar.evaluate(P)
                G[row0 + r0 : row0 + r0 + k] = sign * J.reshape(k, m)
                out[r0 : r0 + k] = v
        return out
