"""Compiled kernels of the hot path (numba): the one implementation of each stage.

On teams of a few robots the shield's and the env's work is a few dozen numbers, and
numpy's cost is per call (0.3-1 us), not per entry: a step made of forty numpy calls
costs forty calls. The kernels here do one such stage in one call of compiled code:

* :func:`table_fill` -- every row of a :class:`shields.fast.RowSet` (its row table:
  quadratic rows on the compact form, any other shape's rows through its point kernel,
  in the same call; :mod:`shields.rowkernels`), writing the gradients into the QP's
  matrix in place (:func:`rows_eval` / :func:`rows_fill` / :func:`rows_fill_metric`:
  the compact form alone);
* :func:`shield_fill_table` (:func:`shield_fill`: the compact form alone) -- the rows
  and bounds of :meth:`shields.problem.Problem.fill` (its inputs: a :class:`FillTables`
  bundle and the row table's point rows), :func:`body_fill` (a :class:`BodyRows`
  bundle), :func:`zcbf_rhs`, :func:`goal_reach`;
* :func:`prefilter` / :func:`residual` -- :meth:`shields.problem.Problem.solve`'s first
  tries: ``u_ref`` itself, the projection onto the one violated row or onto the box,
  each checked against the stacked rows;
* :func:`table_crossed` (:func:`crossed`: the compact form alone) -- the pre-filter
  check of :meth:`shields.shield.CBFQP.would_violate`;
* :func:`clip_saturate`, :func:`gauges`, :func:`unicycle_advance`, :func:`nid_points`
  -- the input limits and the unicycle's exact step (:mod:`shields.dynamics`);
* :func:`table_values_metric` (:func:`rows_values_metric`) -- every row's value and
  metric at once (an environment's evaluation of its propositions);
* :func:`all_finite`.

:func:`kernel` is the decorator, for kernels of the layers above (an environment's
observation, say).

**Named bundles.** A kernel with many constant inputs reads them from a ``NamedTuple``
of arrays (:class:`FillTables`, :class:`BodyRows`; ``cbf_envs.kernels.ObsPlan``): the
bundle kernel (:func:`fill_shield`, :func:`fill_body`) is the implementation, and a thin
compiled wrapper (:func:`shield_fill`, :func:`body_fill`) takes the bundle's fields
flat, in its field order, so that Python calls it as ``f(..., *bundle, ...)``: numba
types a tuple argument at every call (1.7 us for a bundle of 13 fields against 1.0 us
for the same fields flat, measured), and the batched kernels call the wrappers with
their own per-env slices.

**One implementation.** There are no numpy twins: each kernel is the only code of its
stage, and the tests check it against the readable statements of the maths
(:mod:`shields.cbf`, :meth:`shields.barriers.Barrier.evaluate`,
:meth:`shields.dynamics.Dynamics.limit_rows`, the QP definitions of
:mod:`shields.qp`), never against a second production path. Kernels are written over
arrays (a team of N robots; the batched env and shield, :mod:`cbf_envs.vector_kernels`
and :mod:`shields.batch`, call the same functions per env inside their compiled loops).

**Debugging and coverage: ``NUMBA_DISABLE_JIT=1``.** numba then returns every kernel as
the plain Python function it decorates, so the same code runs interpreted: breakpoints,
tracebacks and line coverage work inside the kernels (slowly: a shielded step takes
milliseconds). ``tests/test_kernels.py`` checks that a shielded episode gives the same
positions both ways. Without numba installed (a Robotarium bundle,
:mod:`agents.export`) the kernels run as Python in the same way. The former switch
``CBF_ENVS_JIT=0`` is gone: it only warns. :data:`ENABLED` says whether the kernels
are compiled. Kernels compile on first use and are cached on disk (numba's
``cache=True``), so a new process loads them in milliseconds.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import NamedTuple

import numpy as np

__all__ = ["ENABLED", "kernel", "rows_eval", "rows_fill", "rows_fill_metric",
           "rows_values_metric", "shield_fill", "residual", "prefilter", "crossed",
           "all_finite", "clip_saturate", "gauges", "unicycle_advance", "nid_points",
           "head_write", "head_gauge", "body_fill", "head_fill", "goal_reach", "zcbf_rhs",
           "FillTables", "fill_shield", "BodyRows", "fill_body", "table_fill",
           "table_values_metric", "table_crossed", "shield_fill_table"]


def _numba_njit():
    flag = os.environ.get("CBF_ENVS_JIT")
    if flag is not None:
        warnings.warn(
            f"CBF_ENVS_JIT={flag} is ignored: the compiled kernels are the only "
            "implementation; set NUMBA_DISABLE_JIT=1 to run them as Python (debugging, "
            "coverage)", DeprecationWarning, stacklevel=3)
    try:
        from numba import config, njit
    except ImportError:  # pragma: no cover - numba is a dependency (not on a Robotarium)
        return None, False
    return njit, not config.DISABLE_JIT


_njit, _compiled = _numba_njit()
#: Whether the kernels are compiled (False with ``NUMBA_DISABLE_JIT=1`` or without
#: numba: the same functions then run as Python). Read by the batched env to choose
#: its loop mode; the single env's code paths do not depend on it.
ENABLED: bool = _compiled


def kernel(f=None, **options):
    """``numba.njit(cache=True)`` (without the disk cache where numba finds no writable
    place for it); the plain function without numba. ``NUMBA_DISABLE_JIT=1``: numba
    itself returns the plain function.
    """
    if f is None:  # @kernel(inline="always") and the like: numba.njit options
        return lambda g: kernel(g, **options)
    if _njit is None:
        return f
    try:
        return _njit(cache=True, nogil=True, error_model="numpy", **options)(f)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return _njit(nogil=True, error_model="numpy", **options)(f)


# -- barrier rows: shields.rowkernels (the row table, point kernels of any shape) --------
from shields.rowkernels import (  # noqa: E402  (they use kernel, above)
    _fill,
    crossed,
    rows_eval,
    rows_fill,
    rows_fill_metric,
    rows_values_metric,
    table_crossed,
    table_fill,
    table_values_metric,
)

_NO_RI = np.zeros(0, dtype=np.int64)
_NO_PF = np.zeros((0, 1))


class FillTables(NamedTuple):
    """The constant inputs of :func:`fill_shield` (one :class:`shields.problem.Problem`;
    built by ``Problem._fill_tables``): the heading-dependent limit rows (``uni``: one
    per robot at the flat indices ``om_idx`` of ``buf``, parameters ``prm``, see
    :func:`head_write`); the speed box ``box_hi``/``box_lo`` (2N,); the walls
    (``alpha (xmax, ymax, xmin, ymin)`` for a linear ``alpha``, the bounds themselves for
    the cubic one; empty: no arena); the ZCBF rows in RowSet compact form
    (``C, bz, sidx, kc, ns``; none: ``kc`` empty), placed at ``idx`` in ``buf``, with
    their ``margin``; the matrix buffer ``buf``, right-hand sides ``hx``, the number of
    general rows ``K`` and the first ZCBF row ``k0``; scratch ``Pz`` (2N + 2); the
    class-K kind (``cubic``: ``alpha h^3``, else ``alpha h``).

    The field order is the flat argument list of :func:`shield_fill` (the call boundary:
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


@kernel
def fill_shield(P, x, t, h0, lo, hi):  # pragma: no cover - compiled
    """:func:`_fill_shield` of the compact form alone (``t``: a :class:`FillTables`)."""
    _fill_shield(P, x, t, _NO_RI, _NO_PF, h0, lo, hi)


@kernel(inline="always")  # (each caller gets its copy, fill_shield one without point rows)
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
def shield_fill(P, x, uni, om_idx, prm, box_hi, box_lo, walls, alpha, C, bz, sidx, kc, ns,
                idx, margin, buf, hx, K, k0, Pz, h0, lo, hi, cubic=False):  # pragma: no cover
    """:func:`fill_shield` with its :class:`FillTables` passed as fields (in the tuple's
    order; the batched shield calls it inside its compiled loop).
    """
    fill_shield(P, x, FillTables(uni, om_idx, prm, box_hi, box_lo, walls, alpha, C, bz, sidx,
                                 kc, ns, idx, margin, buf, hx, K, k0, Pz, cubic), h0, lo, hi)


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


# -- the QP's first tries -----------------------------------------------------------------
@kernel
def residual(Gx, hx, u):  # pragma: no cover - compiled
    """``max_i (Gx u - hx)_i`` (NaN if a row is NaN)."""
    R, m = Gx.shape
    res = -np.inf
    for i in range(R):
        s = -hx[i]
        for j in range(m):
            s += Gx[i, j] * u[j]
        if s != s:
            return s
        if s > res:
            res = s
    return res


@kernel
def prefilter(Gx, hx, K, u_ref, lb, ub, tol, out):  # pragma: no cover - compiled
    """``(path, residual)``: 0 = ``u_ref`` meets every row; 1 = the closed-form point
    (half-space or box projection) written to ``out`` meets them to ``tol``; 2 = neither
    (call the solver). Rows are ``Gx u <= hx`` (bounds included as ``+-I`` rows; the
    first ``K`` are general rows). A NaN row counts as violated.
    """
    R, m = Gx.shape
    imax = 0
    rmax = -np.inf
    nv = 0
    kv = 0
    for i in range(R):
        s = -hx[i]
        for j in range(m):
            s += Gx[i, j] * u_ref[j]
        if not (s <= 0.0):
            nv += 1
            if i < K:
                kv += 1
            if s != s:  # NaN: first one wins, as argmax does
                if rmax == rmax:
                    rmax = s
                    imax = i
                continue
        if s > rmax:
            rmax = s
            imax = i
    if nv == 0:
        for j in range(m):
            out[j] = u_ref[j]
        return 0, 0.0
    if nv == 1:
        gg = 0.0
        for j in range(m):
            gg += Gx[imax, j] * Gx[imax, j]
        if not (gg > 1e-300 and math.isfinite(rmax)):
            return 2, 0.0
        f = rmax / gg
        for j in range(m):
            out[j] = u_ref[j] - f * Gx[imax, j]
    elif kv == 0:
        for j in range(m):
            out[j] = min(max(u_ref[j], lb[j]), ub[j])
    else:
        return 2, 0.0
    res = residual(Gx, hx, out)
    if res <= tol:
        return 1, max(res, 0.0)
    return 2, 0.0


@kernel
def all_finite(a):  # pragma: no cover - compiled
    """Whether every entry of the flat array ``a`` is finite."""
    for j in range(a.shape[0]):
        if not math.isfinite(a[j]):
            return False
    return True


# -- dynamics -----------------------------------------------------------------------------
@kernel(inline="always")
def head_write(th, prm, buf, idx, o):  # pragma: no cover - compiled
    """Write the heading-dependent limit rows of a unicycle (``Unicycle.limit_rows``
    rows ``8:``) at heading ``th`` into ``buf[idx[o + 2k]], buf[idx[o + 2k + 1]]``;
    ``prm = (wmax dt, L / 2l, delta, heads)``. Returns the number of rows.
    """
    om_c, wk, dl, nh = prm[0], prm[1], prm[2], int(prm[3])
    sn, cs = math.sin(th), math.cos(th)
    buf[idx[o]] = -sn
    buf[idx[o + 1]] = cs
    buf[idx[o + 2]] = sn
    buf[idx[o + 3]] = -cs
    k = 2
    if om_c > 0.0:
        buf[idx[o + 4]] = -sn - om_c * cs
        buf[idx[o + 5]] = cs - om_c * sn
        buf[idx[o + 6]] = sn - om_c * cs
        buf[idx[o + 7]] = -cs - om_c * sn
        k = 4
    for hd in range(nh):
        ph = th if nh == 1 else (th - dl if hd == 0 else th + dl)
        sp, cp = math.sin(ph), math.cos(ph)
        a1x, a1y = cp - wk * sp, sp + wk * cp  # e + wk n
        a2x, a2y = cp + wk * sp, sp - wk * cp  # e - wk n
        j = o + 2 * k
        buf[idx[j]] = a1x
        buf[idx[j + 1]] = a1y
        buf[idx[j + 2]] = -a1x
        buf[idx[j + 3]] = -a1y
        buf[idx[j + 4]] = a2x
        buf[idx[j + 5]] = a2y
        buf[idx[j + 6]] = -a2x
        buf[idx[j + 7]] = -a2y
        k += 4
    return k


@kernel(inline="always")
def head_gauge(th, ux, uy, prm, hinv):  # pragma: no cover - compiled
    """``max_k (A_k u) / b_k`` over the heading-dependent rows (:func:`head_write`'s
    order; ``hinv = 1 / b``); 0 without rows.
    """
    if hinv.shape[0] == 0:
        return 0.0
    om_c, wk, dl, nh = prm[0], prm[1], prm[2], int(prm[3])
    sn, cs = math.sin(th), math.cos(th)
    q = cs * uy - sn * ux  # n . u
    v = cs * ux + sn * uy  # e . u
    g = abs(q) * hinv[0]
    k = 2
    if om_c > 0.0:
        g = max(g, (abs(q) - om_c * v) * hinv[2])
        k = 4
    for hd in range(nh):
        ph = th if nh == 1 else (th - dl if hd == 0 else th + dl)
        sp, cp = math.sin(ph), math.cos(ph)
        v2 = cp * ux + sp * uy
        q2 = cp * uy - sp * ux
        g = max(g, max(abs(v2 + wk * q2), abs(v2 - wk * q2)) * hinv[k])
        k += 4
    return g


@kernel(inline="always")
def _gauge(ux, uy, th, uni, inv_a, prm, hinv):  # pragma: no cover - compiled
    """One robot's gauge in its limit polytope: the octagon's
    ``max(|u_x|, |u_y|, (|u_x| + |u_y|) / sqrt 2) * inv_a`` and, for a unicycle (``uni``,
    heading ``th``), its heading-dependent rows (:func:`head_gauge`).
    """
    ax, ay = abs(ux), abs(uy)
    g = max(max(ax, ay), (ax + ay) * math.sqrt(0.5)) * inv_a
    if uni:
        gw = head_gauge(th, ux, uy, prm, hinv)
        if gw > g or gw != gw:
            g = gw
    return g


@kernel
def gauges(x, u, uni, inv_a, prm, hinv, out):  # pragma: no cover - compiled
    """``out[i]`` = the gauge of robot ``i``'s input ``u[i]`` (N, 2) in its limit polytope
    (``max_k A_k u_i / b_k`` over :meth:`shields.dynamics.Dynamics.limit_rows`; <= 1
    inside); headings ``x[:, 2]`` for a unicycle (``uni``).
    """
    for i in range(u.shape[0]):
        out[i] = _gauge(u[i, 0], u[i, 1], x[i, 2] if uni else 0.0, uni, inv_a, prm, hinv)


@kernel
def clip_saturate(a, lim, scale, x, uni, inv_a, prm, hinv, out):  # pragma: no cover - compiled
    """``out`` (N, 2) = ``clip(a, -lim, lim) * scale`` (``a`` flat, 2N), each robot
    divided by its gauge (:func:`gauges`) where that exceeds 1: scaled into its input
    limits along its own direction (``Dynamics.saturate``); headings ``x[:, 2]`` for a
    unicycle (``uni``). ``lim = inf`` skips the clip. Returns -1 if an entry of ``a`` is
    not finite (``out`` then holds ``u / max(gauge, 1)``: NaN for a robot with a NaN
    entry), 1 if a robot was scaled, 0 otherwise.
    """
    n = out.shape[0]
    code = 0
    for i in range(n):
        ax, ay = a[2 * i], a[2 * i + 1]
        ux = min(max(ax, -lim), lim) * scale
        uy = min(max(ay, -lim), lim) * scale
        if not (math.isfinite(ax) and math.isfinite(ay)):
            code = -1
            if ax != ax or ay != ay:  # (min/max do not propagate NaN)
                ux = uy = np.nan
        g = _gauge(ux, uy, x[i, 2] if uni else 0.0, uni, inv_a, prm, hinv)
        if not (g <= 1.0):
            ux /= g
            uy /= g
            if code == 0:
                code = 1
        out[i, 0] = ux
        out[i, 1] = uy
    return code


@kernel
def nid_points(x, l, out):  # pragma: no cover - compiled
    """The unicycle's labelled points ``out`` (N, 2) = ``(x, y) + l (cos theta, sin theta)``
    of the states ``x`` (N, 3).
    """
    for i in range(x.shape[0]):
        out[i, 0] = x[i, 0] + l * math.cos(x[i, 2])
        out[i, 1] = x[i, 1] + l * math.sin(x[i, 2])


@kernel
def unicycle_advance(x, u, dt, l, x1, P1):  # pragma: no cover - compiled
    """Exact unicycle step (see ``Unicycle.step``): state ``x1`` (N, 3), points ``P1``."""
    k = -dt / l
    pi = math.pi
    two_pi = 2.0 * math.pi
    for i in range(x.shape[0]):
        bx, by, th = x[i, 0], x[i, 1], x[i, 2]
        ux, uy = u[i, 0], u[i, 1]
        px = bx + l * math.cos(th) + ux * dt
        py = by + l * math.sin(th) + uy * dt
        speed = math.hypot(ux, uy)
        if speed == 0.0:
            theta = th
        else:
            phi = math.atan2(uy, ux)
            psi = (th - phi + pi) % two_pi - pi
            if abs(abs(psi) - pi) >= 1e-12:  # psi = +-pi (backwards) stays
                psi = 2.0 * math.atan(math.tan(0.5 * psi) * math.exp(speed * k))
            theta = phi + psi
        theta = (theta + pi) % two_pi - pi
        x1[i, 0] = px - l * math.cos(theta)
        x1[i, 1] = py - l * math.sin(theta)
        x1[i, 2] = theta
        P1[i, 0] = px
        P1[i, 1] = py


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


@kernel
def goal_reach(x, g, uni, inv_a, prm, hinv, frac, out):  # pragma: no cover - compiled
    """``out[k] = frac * sum_r |g_r| / gauge_r(g_r / |g_r|)`` for the rows ``g`` (k, 2N):
    the rate along each row the input limits deliver
    (:meth:`shields.problem.Problem._deliverable`; gauge as :func:`clip_saturate`).
    """
    n = g.shape[1] // 2
    for k in range(g.shape[0]):
        acc = 0.0
        for r in range(n):
            gx, gy = g[k, 2 * r], g[k, 2 * r + 1]
            nr = math.hypot(gx, gy)
            if not nr > 1e-12:
                continue
            gm = _gauge(gx / nr, gy / nr, x[r, 2] if uni else 0.0, uni, inv_a, prm, hinv)
            if gm > 0.0:
                acc += nr / gm
        out[k] = frac * acc
