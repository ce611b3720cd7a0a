"""Compiled barrier rows: the hot path of :class:`shields.shield.CBFQP` and of an
environment's evaluation of its propositions.

A :class:`RowSet` is a list of barrier terms compiled once into a **row table**
(:mod:`shields.rowkernels`), so that all its rows -- whatever the number of terms and
whatever their shapes -- are evaluated by one compiled call:

* terms on the quadratic form (discs, ellipses, connectivity, pair distances and their
  negations, :meth:`Barrier.quadratic_rows`; :mod:`shields.quadform`) are stored on
  its compact form;
* terms with a compiled point kernel of their own (a rounded rectangle, any shape of
  :mod:`cbf_envs.shapes`; :meth:`Barrier.kernel_rows`) are stored as their kernel's
  code, robot and parameters: the same call reaches their kernel through a pointer;
* any other term (a half-plane, connectivity's metric, a user's :class:`Barrier`
  without a compiled form) is evaluated through its own :meth:`Barrier.evaluate` /
  :meth:`Barrier.metric` after the call (:attr:`RowSet.generic`): a RowSet accepts
  every barrier, and :attr:`RowSet.compiled` says whether every row is in the table.

That one compiled path is the only implementation of the rows; the reference the tests
compare it against is each term's own methods (``Barrier.evaluate``, ``metric``).
A set built with ``kernels=False`` runs the same kernels as Python (as under
``NUMBA_DISABLE_JIT=1``).

Rows are written into a caller's preallocated constraint matrix at fixed flat indices
(:meth:`RowSet.placement`; the sparsity pattern is fixed per RowSet).
"""

from __future__ import annotations

from collections.abc import Sequence
from types import SimpleNamespace

import numpy as np

from shields import crosskernels as _ck
from shields import jit
from shields import rowkernels as _rk
from shields.barriers import Barrier
from shields.pairbarriers import Connectivity
from shields.quadform import check_robots, compact_form

__all__ = ["RowSet", "DENSE_MAX"]

#: (kept for imports: the compact form has no size cap, nothing reads it any more)
DENSE_MAX = 60_000

_NO_IDX = np.zeros(0, dtype=np.intp)
#: the row kernels run as Python (a set built with ``kernels=False``)
_PY = SimpleNamespace(**{n: getattr(getattr(m, n), "py_func", getattr(m, n))
                         for m, n in ((_rk, "table_fill"), (_rk, "table_values_metric"),
                                      (_ck, "table_crossed"))})


def _quad_rows(b: Barrier, metric: bool) -> list[tuple] | None:
    """Parameters ``(a, b, w, cx, cy, m00, m01, m11, c0, e, d1, s)`` per row, or None
    (the term's own :meth:`Barrier.quadratic_rows`).
    """
    return b.quadratic_rows(metric)


class _Parts:
    """The terms of a set sorted by how their rows are evaluated (in row order)."""

    def __init__(self, barriers: Sequence[Barrier], metric: bool):
        self.quad: list[tuple] = []  # quadratic-form parameters per row
        self.qrow: list[int] = []
        self.point: list[tuple] = []  # (code, robot, row, sign, prm) per point row
        self.generic: list[tuple[Barrier, int, int]] = []
        # value mode: rows whose metric follows from h (the kernel's): (row, s/c0, s*scale)
        self.derive: list[tuple[int, float, float]] = []
        row = 0
        for b in barriers:
            spec = _quad_rows(b, metric)
            kr = b.kernel_rows() if spec is None else None
            if spec is not None and len(spec) == b.k:
                self._quadratic(b, spec, row, metric)
            elif kr is not None and len(kr.rob) == b.k:
                code = _rk.point_code(kr.fn)
                for r in range(b.k):
                    self.point.append((code, int(kr.rob[r]), row + r, float(kr.sgn[r]),
                                       np.asarray(kr.prm[r], dtype=float).reshape(-1)))
            else:
                self.generic.append((b, row, b.k))
            row += b.k

    def _quadratic(self, b: Barrier, spec: list[tuple], row: int, metric: bool) -> None:
        self.quad.extend(spec)
        self.qrow.extend(range(row, row + b.k))
        mspec = None if metric else _quad_rows(b, True)
        if mspec is not None and len(mspec) == 1 == len(spec):
            v, mm = spec[0], mspec[0]
            # disc / ellipse: M' c0 = M, so q' = d^T M' d = 1 - s h / c0
            if np.allclose(np.array(mm[5:8]) * v[8], v[5:8], rtol=1e-12, atol=0):
                self.derive.append((row, v[11] / v[8], mm[11] * mm[8]))


class RowSet:
    """The rows of several barrier terms, evaluated together (see module docstring).

    Parameters
    ----------
    barriers : sequence of Barrier
        Terms in row order (row ``r`` of the set is the ``r``-th row of the stacked terms).
    metric : bool
        Evaluate the distance-like :meth:`Barrier.metric` (goal rows) instead of ``h``.
    kernels : bool, optional
        Run the row kernels compiled (default: ``shields.jit.ENABLED`` when the set is
        built) or as Python (the same code; slow, for debugging and tests).
    """

    def __init__(
        self, barriers: Sequence[Barrier], metric: bool = False, kernels: bool | None = None
    ):
        self.barriers = tuple(barriers)
        self.metric = bool(metric)
        self.names = tuple(n for b in self.barriers for n in b.names)
        self.k = len(self.names)
        parts = _Parts(self.barriers, self.metric)
        self.generic = parts.generic
        self._derive = parts.derive
        self._mplan: dict[int, tuple] = {}
        self._mterms: dict[int, tuple] = {}
        self._quad_setup(parts)
        self._point_setup(parts.point)
        #: every row in the row table (quadratic form or a point kernel): one call
        self.compiled = not self.generic
        self.pure = self.compiled and not self.kp  # every row on the quadratic form
        self.jit = jit.ENABLED if kernels is None else bool(kernels)
        self._place: dict[tuple[int, int, int], np.ndarray] = {}
        self._dense: dict[int, tuple] = {}
        self._tables: dict[int, tuple] = {}
        self._scratch: dict[int, tuple] = {}

    def __getstate__(self):
        # the point rows' codes are addresses of compiled kernels in this process: a
        # pickle carries the terms and rebuilds the set (and its codes) where it loads
        return {"barriers": self.barriers, "metric": self.metric, "jit": self.jit}

    def __setstate__(self, state: dict) -> None:
        # (also an older pickle's whole __dict__: rebuilt from its terms, never its codes)
        self.__init__(state["barriers"], state["metric"], state["jit"])

    def _quad_setup(self, parts: _Parts) -> None:
        q = self._q = np.array(parts.quad, dtype=float).reshape(-1, 12)
        self.qrow = np.array(parts.qrow, dtype=np.intp)
        self.kq = len(self.qrow)
        a, b, w = q[:, 0].astype(np.intp), q[:, 1].astype(np.intp), q[:, 2]
        self.has_pair = bool(np.any(w != 0))
        # slots of each row (x, y of p_a; of p_b for a pair row, -2: the padded 0)
        self.ia = np.stack([2 * a, 2 * a + 1], 1).reshape(-1)
        ib = np.stack([2 * b, 2 * b + 1], 1)
        ib[w == 0] = -2
        self.ib = ib.reshape(-1)
        self.sc0 = np.ascontiguousarray(q[:, 11] * q[:, 8])  # s c0 (metric: s scale)

    def _point_setup(self, point: list[tuple]) -> None:
        self.kp = kp = len(point)
        width = max((len(p[4]) for p in point), default=0)
        self._pf = np.zeros((kp, 1 + width))
        for j, (_, _, _, sg, prm) in enumerate(point):
            self._pf[j, 0] = sg
            self._pf[j, 1 : 1 + len(prm)] = prm
        self.prow = np.array([p[2] for p in point], dtype=np.intp)
        self.prob = np.array([p[1] for p in point], dtype=np.intp)
        plain = not kp and np.array_equal(self.qrow, np.arange(self.kq))
        tri = np.array([p[:3] for p in point], dtype=np.int64).reshape(-1)
        self._ri = (np.zeros(0, dtype=np.int64) if plain
                    else np.concatenate([self.qrow.astype(np.int64), tri]))

    @property
    def _k(self):
        """Where the row kernels are read: :mod:`shields.jit`, or their Python form."""
        return jit if self.jit else _PY

    # -- the row table ---------------------------------------------------------------
    def _dense_form(self, size: int) -> tuple:
        """``(C, bz, sidx, kc, half, ns)``: the quadratic rows' compact form for padded
        points of length ``size`` (:func:`shields.quadform.compact_form`).
        """
        d = self._dense.get(size)
        if d is None:
            self._check_robots((size - 2) // 2)
            d = self._dense[size] = compact_form(self._q, self.metric, size)
        return d

    def table(self, size: int) -> tuple:
        """The row table ``(C, bz, sidx, kc, ns, ri, pf)`` of the kernels of
        :mod:`shields.rowkernels`, for padded points of length ``size``.
        """
        t = self._tables.get(size)
        if t is None:
            C, bz, sidx, kc, _, ns = self._dense_form(size)
            t = self._tables[size] = (C, bz, sidx, kc, ns, self._ri, self._pf)
        return t

    def gradient_entries(self, size: int) -> int:
        """The number of gradient entries the table writes (a scratch's size)."""
        return self.kq * self._dense_form(size)[5] + 2 * self.kp

    def _check_robots(self, n: int) -> None:
        """Raise ``ValueError`` if a row refers to a robot outside a team of ``n``."""
        q = self._q
        pair = q[:, 2] != 0
        used = np.concatenate([q[:, 0], q[pair, 1], self.prob]).astype(np.intp)
        rows = np.concatenate([self.qrow, self.qrow[pair], self.prow])
        check_robots(used, rows, self.names, n)

    @staticmethod
    def padded(P: np.ndarray) -> np.ndarray:
        """``(P.ravel(), 0, 1)``: the flat points (2N + 2,) that :meth:`fill` takes."""
        Pz = np.empty(P.size + 2)
        Pz[:-2] = P.reshape(-1)
        Pz[-2] = 0.0
        Pz[-1] = 1.0
        return Pz

    def _scratch_for(self, size: int) -> tuple:
        s = self._scratch.get(size)
        if s is None:
            s = self._scratch[size] = (np.empty(size), np.empty(self.gradient_entries(size)))
        return s

    # -- evaluation -------------------------------------------------------------------
    def values(self, P: np.ndarray) -> np.ndarray:
        """``h`` (or the metric) of every row (k,) at the points ``P`` (N, 2)."""
        Pz = self.padded(P)
        h = np.empty(self.k)
        g = self._scratch_for(len(Pz))[1]
        self._k.table_fill(*self.table(len(Pz)), Pz, _NO_IDX, g, 1.0, self.metric, self.sc0, h)
        for bar, r0, k in self.generic:
            h[r0 : r0 + k] = bar.metric_value(P) if self.metric else bar.value(P)
        return h

    def fill(
        self, Pz: np.ndarray, G: np.ndarray, Gflat: np.ndarray, row0: int, sign: float
    ) -> np.ndarray:
        """Write ``sign * dh/du`` of every row into rows ``row0:row0+k`` of ``G`` (whose
        flat view, with one trailing scratch entry, is ``Gflat``); return the values (k,).

        ``Pz`` is :meth:`padded` of the points; ``u`` is the stacked point velocity
        (2N,), so ``dh/du = dh/dP`` flattened.
        """
        m = G.shape[1]
        h = np.empty(self.k)
        idx = self.placement(m, row0, Gflat.size - 1)
        self._k.table_fill(*self.table(len(Pz)), Pz, idx, Gflat, sign, self.metric, self.sc0,
                           h)
        if self.generic:
            P = Pz[:-2].reshape(-1, 2)
            for bar, r0, k in self.generic:
                v, J = bar.metric(P) if self.metric else bar.evaluate(P)
                G[row0 + r0 : row0 + r0 + k] = sign * J.reshape(k, m)
                h[r0 : r0 + k] = v
        return h

    def placement(self, m: int, row0: int, dummy: int) -> np.ndarray:
        """Flat indices into a C-ordered ``(rows, m)`` matrix whose row ``row0 + r`` holds
        row ``r``, in the order of the table's gradient entries: per quadratic row slots
        ``2a, 2a+1`` (and ``2b, 2b+1``; ``dummy`` where unused), per point row its
        robot's two columns.
        """
        key = (m, row0, dummy)
        idx = self._place.get(key)
        if idx is None:
            base = ((row0 + self.qrow) * m)[:, None]
            idx = base + self.ia.reshape(-1, 2)
            if self.has_pair:
                ib = self.ib.reshape(-1, 2)
                idx = np.concatenate([idx, np.where(ib >= 0, base + ib, dummy)], 1)
            pb = (row0 + self.prow) * m + 2 * self.prob
            idx = np.concatenate([idx.reshape(-1), np.stack([pb, pb + 1], 1).reshape(-1)])
            idx = self._place[key] = np.ascontiguousarray(idx, dtype=np.intp)
        return idx

    # -- propositions: values and metrics at once --------------------------------------
    def _metric_plan(self, k: int) -> tuple:
        """``(idx, inv, sc, generic)`` for the metric of rows ``:k``: the rows whose
        metric follows from ``h`` with their factors, and the terms evaluated by their
        own :meth:`Barrier.metric_value` (not in the table's metric; built once per ``k``).
        """
        plan = self._mplan.get(k)
        if plan is None:
            der = [r for r in self._derive if r[0] < k]
            idx = np.array([r[0] for r in der], dtype=np.intp)
            done = set(idx.tolist()) | set(self.prow.tolist())
            row, gen = 0, []
            for b in self.barriers:
                if row < k and row not in done:
                    gen.append((b, row, min(b.k, k - row)))
                row += b.k
            plan = self._mplan[k] = (
                idx, np.array([r[1] for r in der]), np.array([r[2] for r in der]), gen)
        return plan

    def values_metric(self, P: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(metric of rows :k, h of every row)`` at the points ``P`` (value mode): one
        compiled call (:func:`shields.rowkernels.table_values_metric`: disc and ellipse
        metrics follow from ``h``, point rows run their kernel in metric mode); terms off
        the table use their own :meth:`Barrier.value` / :meth:`Barrier.metric_value`.
        """
        if self.metric:
            raise ValueError("values_metric needs a value-mode RowSet (metric=False)")
        midx, inv, sc, _ = self._metric_plan(k)
        Pz, g = self._scratch_for(P.size + 2)
        h, met = np.empty(self.k), np.empty(k)
        self._k.table_values_metric(*self.table(P.size + 2), P, Pz, g, h, midx, inv, sc, met)
        for bar, r0, kk in self.generic:
            h[r0 : r0 + kk] = bar.value(P)
        conn, rest = self.metric_terms(k)
        if conn.shape[0]:
            _rk.connectivity_metric(conn, P, met)
        for b, r0, kk in rest:
            met[r0 : r0 + kk] = b.metric_value(P)[:kk]
        return met, h

    def metric_terms(self, k: int) -> tuple[np.ndarray, list]:
        """The terms of rows ``:k`` whose metric does not follow from ``h``: the
        connectivity rows as a table ``(row, i, j, delta1, delta2)`` for
        :func:`shields.rowkernels.connectivity_metric`, and the others ``(term, row,
        rows)``, evaluated by their own :meth:`Barrier.metric_value` (built once per ``k``).
        """
        out = self._mterms.get(k)
        if out is None:
            conn, rest = [], []
            for b, r0, kk in self._metric_plan(k)[3]:
                if type(b) is Connectivity and kk == 1:
                    conn.append((r0, b.i, b.j, b.delta1, b.delta2))
                else:
                    rest.append((b, r0, kk))
            out = self._mterms[k] = (np.array(conn, dtype=float).reshape(-1, 5), rest)
        return out
