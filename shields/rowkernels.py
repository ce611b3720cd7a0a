"""The compiled row kernels: every row of a :class:`shields.fast.RowSet` in one call,
whatever the shapes of its terms (re-exported by :mod:`shields.jit`).

A set's rows are given to the kernels as its **row table**
``(C, bz, sidx, kc, ns, ri, pf)``:

* the *quadratic rows* (discs, ellipses, connectivity, pair distances, their
  negations) on the compact form of :mod:`shields.fast`: ``C`` (kq * ns, ns + 2: the
  last column each row's kind, :mod:`shields.quadform`; without it every row is generic),
  ``bz`` (kq * ns), ``sidx`` (kq * ns), ``kc`` (kq), ``ns`` -- gradient entry
  ``i = r ns + t`` of row ``r`` is ``C[i, :ns] . Pz[sidx[r ns : r ns + ns]] + C[i, ns]``
  (:func:`_row`);
* the *point rows* (any other single-robot shape, a rounded rectangle say): each one a
  call of its shape's **point kernel** ``(prm, px, py, metric) -> (v, dv/dx, dv/dy)``
  (:class:`shields.barriers.KernelRows`). ``ri`` (int64) holds the row positions of the
  quadratic rows (kq), then per point row ``(code, robot, position)``; ``pf`` (kp, 1 + p)
  its sign and parameters. An empty ``ri`` means "no point rows, quadratic row ``r`` is
  row ``r``" (the compact form alone, as :mod:`shields.batch` and
  :mod:`cbf_envs.vector_kernels` pass it).

A point kernel is reached by a **code** (:func:`point_code`): the address of the C
entry point numba compiles for it with :data:`POINT_SIGNATURE`, called through a
pointer from inside the row kernels (:func:`call_point`), so a shape's code stays in
its own file and is not compiled into these kernels. A pointer call costs a few ns,
the same for every shape: the number of compiled calls of a fill, a pre-filter check
or a world evaluation does not depend on which shapes a map has. The codes are
runtime data (not compiled in), so numba's disk cache of these kernels, and of the
kernels that call them, stays valid whatever shapes are registered. Without numba
(or with ``NUMBA_DISABLE_JIT=1``, or a set built with ``kernels=False``) the same
functions run as Python and the code is a key of a table of Python functions.
"""

from __future__ import annotations

import math

import numpy as np

from shields.jit import _njit, kernel

__all__ = ["POINT_SIGNATURE", "point_code", "call_point", "table_fill",
           "table_values_metric", "rows_eval", "rows_fill",
           "rows_fill_metric", "rows_values_metric"]

_NO_IDX = np.zeros(0, dtype=np.intp)
_NO_RI = np.zeros(0, dtype=np.int64)
_NO_PF = np.zeros((0, 1))

#: code -> the Python-callable point kernel (the interpreted path of call_point)
_POINT_PY: dict[int, object] = {}
_CODES: dict[object, int] = {}

#: what a point kernel is compiled for: ``(prm, px, py, metric) -> (v, v_x, v_y)``
#: (a numba signature; None without numba)
POINT_SIGNATURE = None


def _is_dispatcher(fn) -> bool:
    from numba.core.dispatcher import Dispatcher

    return isinstance(fn, Dispatcher)


def point_code(fn) -> int:
    """The code of the point kernel ``fn`` in a row table (compiled on first use).

    ``fn(prm, px, py, metric) -> (v, dv/dx, dv/dy)``: the barrier value (``metric``
    False) or its distance-like metric (True) of one row at the point ``(px, py)``,
    ``prm`` the row's parameters (a float64 vector). Raises TypeError when numba
    cannot compile ``fn`` for that signature (the message says why).
    """
    code = _CODES.get(fn)
    if code is not None:
        return code
    if _njit is not None and _is_dispatcher(fn):
        from numba.experimental.function_type import _get_wrapper_address

        try:
            fn.compile(POINT_SIGNATURE)
        except Exception as exc:
            raise TypeError(f"point kernel {getattr(fn, '__name__', fn)!r} does not compile as "
                            f"(prm, px, py, metric) -> (v, dv/dx, dv/dy): {exc}") from exc
        code = int(_get_wrapper_address(fn, POINT_SIGNATURE))
    else:  # interpreted kernels: a key of the table
        code = len(_POINT_PY) + 1
    _POINT_PY[code] = getattr(fn, "py_func", fn)
    _CODES[fn] = code
    return code


def call_point(code, prm, px, py, metric):
    """``(v, dv/dx, dv/dy)`` of the point kernel of ``code`` (:func:`point_code`)."""
    return _POINT_PY[int(code)](prm, px, py, metric)


def _bind_compiled() -> None:
    """The compiled form of :func:`call_point`: a call through the code as a pointer to
    the C entry point of :data:`POINT_SIGNATURE` (numba is imported here, not at module
    level: a Robotarium bundle has no numba).
    """
    global POINT_SIGNATURE
    from llvmlite import ir
    from numba import types as nt
    from numba.extending import intrinsic, overload

    ret = nt.UniTuple(nt.float64, 3)
    POINT_SIGNATURE = ret(nt.Array(nt.float64, 1, "A"), nt.float64, nt.float64, nt.boolean)

    @intrinsic
    def call_ptr(typingctx, code, prm, px, py, metric):
        if not (isinstance(prm, nt.Array) and prm.ndim == 1 and prm.dtype == nt.float64):
            return None
        sig = ret(nt.int64, prm, nt.float64, nt.float64, nt.boolean)

        def codegen(context, builder, signature, args):
            addr, p, x, y, m = args
            arg_ty = context.get_value_type(POINT_SIGNATURE.args[0])  # (same for any layout)
            fnty = ir.FunctionType(context.get_value_type(ret),
                                   [arg_ty, ir.DoubleType(), ir.DoubleType(),
                                    context.get_value_type(nt.boolean)])
            return builder.call(builder.inttoptr(addr, fnty.as_pointer()), [p, x, y, m])

        return sig, codegen

    @overload(call_point)
    def _call_point_compiled(code, prm, px, py, metric):
        def impl(code, prm, px, py, metric):  # pragma: no cover - compiled
            return call_ptr(code, prm, px, py, metric)

        return impl


if _njit is not None:
    _bind_compiled()


@kernel(inline="always")
def _pair(k, Pz, sidx, b):  # pragma: no cover - compiled
    """A pair-distance row's slot coordinates and gradient ``k 2 (p_a - p_b)``, whose
    other half is its negation: the numbers of :func:`_row`'s loop on its coefficients
    ``k 2 [[I, -I], [-I, I]]`` (the loop's other terms add exact zeros).
    """
    p0 = Pz[sidx[b]]
    p1 = Pz[sidx[b + 1]]
    p2 = Pz[sidx[b + 2]]
    p3 = Pz[sidx[b + 3]]
    return p0, p1, p2, p3, k * (2.0 * (p0 - p2)), k * (2.0 * (p1 - p3))


@kernel(inline="always")
def _pair_value(p0, p1, p2, p3, g0, g1, bz, b, c):  # pragma: no cover - compiled
    """Its value, ``(g + bz) . z / 2 + c``, summed in :func:`_row`'s order."""
    acc = (g0 + bz[b]) * p0
    acc += (g1 + bz[b + 1]) * p1
    acc += (-g0 + bz[b + 2]) * p2
    acc += (-g1 + bz[b + 3]) * p3
    return 0.5 * acc + c


@kernel(inline="always")
def _point(C, Pz, sidx, b):  # pragma: no cover - compiled
    """A one-point row's slot coordinates and its two gradient entries (kind 2: slots 2,
    3 are the zero pad, with zero coefficients): :func:`_row`'s loop on its nonzero
    coefficients, with the exact zeros the loop adds (``+ 0.0``: the sign of a zero sum
    too).
    """
    p0 = Pz[sidx[b]]
    p1 = Pz[sidx[b + 1]]
    s0 = C[b, 4] + C[b, 0] * p0 + C[b, 1] * p1 + 0.0
    s1 = C[b + 1, 4] + C[b + 1, 0] * p0 + C[b + 1, 1] * p1 + 0.0
    return p0, p1, s0, s1


@kernel(inline="always")
def _point_value(p0, p1, s0, s1, bz, b, c):  # pragma: no cover - compiled
    """Its value, ``(g + bz) . z / 2 + c``, summed in :func:`_row`'s order (the pad's
    terms are ``+ 0.0``).
    """
    acc = 0.0 + (s0 + bz[b]) * p0
    acc += (s1 + bz[b + 1]) * p1
    acc += 0.0
    return 0.5 * acc + c


@kernel(inline="always")  # (a call per row would cost more than the row)
def _row(C, bz, sidx, kc, ns, Pz, r, out, idx, sign):  # pragma: no cover - compiled
    """Row ``r`` of the compact form: ``sign * g[i]`` into ``out[idx[i]]`` (``out[i]``
    for an empty ``idx``) for its entries ``i = r*ns + t``, where
    ``g[i] = C[i, :ns] . Pz[sidx[r*ns : r*ns+ns]] + C[i, ns]``; returns its polynomial
    value ``(g + bz)[r*ns : r*ns+ns] . Pz[sidx[...]] / 2 + kc[r]``. A row of kind
    ``k = +-1`` (a pair distance, :mod:`shields.quadform`) by its closed form, with the
    same numbers and a quarter of the work; a row of kind 2 (one point: a disc's, an
    ellipse's) on its two slots, with the same bits.
    """
    b = r * ns
    # a pair-distance row (its kind C[b, ns + 1] = k = +-1, shields.quadform) by its closed
    # form; (two branches: with a branch on idx inside one, the whole fill ran 10x slower)
    if ns == 4 and idx.shape[0] > 0 and C.shape[1] > 5 and abs(C[b, 5]) == 1.0:
        p0, p1, p2, p3, g0, g1 = _pair(C[b, 5], Pz, sidx, b)
        out[idx[b]] = sign * g0
        out[idx[b + 1]] = sign * g1
        out[idx[b + 2]] = sign * -g0
        out[idx[b + 3]] = sign * -g1
        return _pair_value(p0, p1, p2, p3, g0, g1, bz, b, kc[r])
    if ns == 4 and idx.shape[0] == 0 and C.shape[1] > 5 and abs(C[b, 5]) == 1.0:
        p0, p1, p2, p3, g0, g1 = _pair(C[b, 5], Pz, sidx, b)
        out[b] = sign * g0
        out[b + 1] = sign * g1
        out[b + 2] = sign * -g0
        out[b + 3] = sign * -g1
        return _pair_value(p0, p1, p2, p3, g0, g1, bz, b, kc[r])
    # a one-point row of a four-slot table (kind 2, shields.quadform): its two slots
    if ns == 4 and idx.shape[0] > 0 and C.shape[1] > 5 and C[b, 5] == 2.0:
        p0, p1, s0, s1 = _point(C, Pz, sidx, b)
        out[idx[b]] = sign * s0
        out[idx[b + 1]] = sign * s1
        out[idx[b + 2]] = sign * 0.0
        out[idx[b + 3]] = sign * 0.0
        return _point_value(p0, p1, s0, s1, bz, b, kc[r])
    if ns == 4 and idx.shape[0] == 0 and C.shape[1] > 5 and C[b, 5] == 2.0:
        p0, p1, s0, s1 = _point(C, Pz, sidx, b)
        out[b] = sign * s0
        out[b + 1] = sign * s1
        out[b + 2] = sign * 0.0
        out[b + 3] = sign * 0.0
        return _point_value(p0, p1, s0, s1, bz, b, kc[r])
    acc = 0.0
    for t in range(ns):
        i = b + t
        s = C[i, ns]
        for v in range(ns):
            s += C[i, v] * Pz[sidx[b + v]]
        out[idx[i] if idx.shape[0] else i] = sign * s
        acc += (s + bz[i]) * Pz[sidx[i]]
    return 0.5 * acc + kc[r]


@kernel
def table_fill(C, bz, sidx, kc, ns, ri, pf, Pz, idx, out, sign, metric, sc0,
               h):  # pragma: no cover - compiled
    """Every row of the row table at ``Pz`` (:func:`_fill`)."""
    _fill(C, bz, sidx, kc, ns, ri, pf, Pz, idx, out, sign, metric, sc0, h)


@kernel(inline="always")  # (each caller gets a copy specialised on its constants)
def _fill(C, bz, sidx, kc, ns, ri, pf, Pz, idx, out, sign, metric, sc0,
          h):  # pragma: no cover - compiled
    """:func:`_fill_ns`; four slots (a pair row in the table) get their own copy, with a
    constant trip count (unrolled by the compiler; the same operations in the same order,
    so the same bits: 270 swarm20 world rows 4.78 -> 3.07 us).
    """
    if ns == 4:
        _fill_ns(C, bz, sidx, kc, 4, ri, pf, Pz, idx, out, sign, metric, sc0, h)
    else:
        _fill_ns(C, bz, sidx, kc, ns, ri, pf, Pz, idx, out, sign, metric, sc0, h)


@kernel(inline="always")
def _fill_ns(C, bz, sidx, kc, ns, ri, pf, Pz, idx, out, sign, metric, sc0,
             h):  # pragma: no cover - compiled
    """Every row of the row table at the padded points ``Pz``: its value (``metric``:
    its distance-like metric) into ``h`` at its position, ``sign *`` its gradient into
    ``out[idx[i]]`` (``out[i]`` for an empty ``idx``), entries ``i``: the quadratic
    rows' ``kq * ns``, then two per point row.

    Metric mode of a quadratic row: the polynomial is ``q = d^T M' d``, the value
    ``sc0 (1 - sqrt(q))`` and the gradient ``-sc0 grad(q) / (2 sqrt(q))`` (0 at the
    centre); a point row's kernel is called with ``metric``.
    """
    kq = kc.shape[0]
    plain = ri.shape[0] == 0
    use = idx.shape[0] > 0
    for r in range(kq):
        q = _row(C, bz, sidx, kc, ns, Pz, r, out, idx, 1.0 if metric else sign)
        pos = r if plain else ri[r]
        if metric:
            rq = math.sqrt(q) if q > 0.0 else (0.0 if q <= 0.0 else q)  # (NaN stays NaN)
            f = 0.0 if rq <= 1e-12 else (-0.5 * sign) * sc0[r] / rq
            for t in range(ns):
                i = r * ns + t
                out[idx[i] if use else i] *= f
            h[pos] = sc0[r] - sc0[r] * rq
        else:
            h[pos] = q
    o = kq * ns
    for j in range(pf.shape[0]):
        b = kq + 3 * j
        a = ri[b + 1]
        v, gx, gy = call_point(ri[b], pf[j, 1:], Pz[2 * a], Pz[2 * a + 1], metric)
        s = pf[j, 0]
        h[ri[b + 2]] = s * v
        f = sign * s
        i = o + 2 * j
        out[idx[i] if use else i] = f * gx
        out[idx[i + 1] if use else i + 1] = f * gy


@kernel
def table_values_metric(C, bz, sidx, kc, ns, ri, pf, P, Pz, g, h, midx, inv, sc,
                        met):  # pragma: no cover - compiled
    """:func:`_values_metric`."""
    _values_metric(C, bz, sidx, kc, ns, ri, pf, P, Pz, g, h, midx, inv, sc, met)


@kernel(inline="always")
def _values_metric(C, bz, sidx, kc, ns, ri, pf, P, Pz, g, h, midx, inv, sc,
                   met):  # pragma: no cover - compiled
    """``h`` of every row at the points ``P`` (N, 2), and the metric of the first
    ``met.size`` rows: ``met[midx[j]] = sc[j] (1 - sqrt(max(1 - h inv[j], 0)))`` for the
    disc and ellipse rows (``d^T M' d = 1 - s h / c0``, :meth:`shields.fast.RowSet.
    values_metric`), the point rows' own metric for theirs. ``Pz``, ``g``: scratch
    (``2N + 2``, gradient entries).
    """
    n = P.shape[0]
    for a in range(n):
        Pz[2 * a] = P[a, 0]
        Pz[2 * a + 1] = P[a, 1]
    Pz[2 * n] = 0.0
    Pz[2 * n + 1] = 1.0
    _fill(C, bz, sidx, kc, ns, ri, pf, Pz, _NO_IDX, g, 1.0, False, kc, h)
    for j in range(midx.shape[0]):
        q = 1.0 - h[midx[j]] * inv[j]
        if q < 0.0:
            q = 0.0
        met[midx[j]] = sc[j] - sc[j] * math.sqrt(q)
    kq, k = kc.shape[0], met.shape[0]
    for j in range(pf.shape[0]):
        b = kq + 3 * j
        pos = ri[b + 2]
        if pos < k:
            a = ri[b + 1]
            met[pos] = pf[j, 0] * call_point(ri[b], pf[j, 1:], P[a, 0], P[a, 1], True)[0]


# -- the compact form alone (the callers in shields.batch and cbf_envs.vector_kernels) ----
@kernel
def rows_eval(C, bz, sidx, kc, ns, Pz, hq, g):  # pragma: no cover - compiled
    """Polynomial value ``hq[r]`` of every quadratic row and its gradient entries ``g``."""
    _fill(C, bz, sidx, kc, ns, _NO_RI, _NO_PF, Pz, _NO_IDX, g, 1.0, False, kc, hq)


@kernel
def rows_fill(C, bz, sidx, kc, ns, Pz, idx, Gflat, sign, hq):  # pragma: no cover - compiled
    """:func:`rows_eval`, writing ``sign * g[i]`` to ``Gflat[idx[i]]`` (value mode)."""
    _fill(C, bz, sidx, kc, ns, _NO_RI, _NO_PF, Pz, idx, Gflat, sign, False, kc, hq)


@kernel
def rows_fill_metric(C, bz, sidx, kc, ns, Pz, idx, Gflat, sign, sc0, hq):  # pragma: no cover
    """Metric mode of :func:`rows_fill` (see :func:`table_fill`)."""
    _fill(C, bz, sidx, kc, ns, _NO_RI, _NO_PF, Pz, idx, Gflat, sign, True, sc0, hq)


@kernel
def rows_values_metric(C, bz, sidx, kc, ns, P, Pz, g, h, midx, inv, sc, met):  # pragma: no cover
    """:func:`table_values_metric` of the compact form alone."""
    _values_metric(C, bz, sidx, kc, ns, _NO_RI, _NO_PF, P, Pz, g, h, midx, inv, sc, met)


@kernel
def connectivity_metric(conn, P, met):  # pragma: no cover - compiled
    """:meth:`shields.pairbarriers.Connectivity.metric_value` of every row of ``conn``
    (rows ``(row, i, j, delta1, delta2)``) into ``met[row]``: ``sqrt((x_j + delta1)^2 +
    delta2) - |p_j - p_i|`` (m). The metric is not a function of ``h`` for this row, so
    the world evaluation of the single env (:meth:`shields.fast.RowSet.values_metric`)
    and of the batched env (:func:`cbf_envs.vector_kernels.world_eval`) add it here.
    """
    for r in range(conn.shape[0]):
        row, i, j = int(conn[r, 0]), int(conn[r, 1]), int(conn[r, 2])
        xi, yi, xj, yj = P[i, 0], P[i, 1], P[j, 0], P[j, 1]
        xs = xj + conn[r, 3]
        met[row] = math.sqrt(xs * xs + conn[r, 4]) - math.hypot(xj - xi, yj - yi)
