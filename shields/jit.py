"""Compiled kernels of the hot path (numba), and the switch that turns them off.

On teams of a few robots the shield's and the env's work is a few dozen numbers, and
numpy's cost is per call (0.3-1 us), not per entry: a step made of forty numpy calls
costs forty calls. The kernels here do one such stage in one call of compiled code:

* :func:`table_fill` -- every row of a :class:`shields.fast.RowSet` (its row table:
  quadratic rows on the compact form, any other shape's rows through its point kernel,
  in the same call; :mod:`shields.rowkernels`), writing the gradients into the QP's
  matrix in place (:func:`rows_eval` / :func:`rows_fill` / :func:`rows_fill_metric`:
  the compact form alone);
* :func:`shield_fill_table` (:func:`shield_fill`: the compact form alone) -- all of
  :meth:`shields.problem.Problem.fill` for a shield;
* :func:`prefilter` -- :meth:`shields.problem.Problem.solve`'s first tries: ``u_ref``
  itself, the projection onto the one violated row or onto the box, each checked
  against the stacked rows;
* :func:`table_crossed` (:func:`crossed`) -- the pre-filter check of
  :meth:`shields.shield.CBFQP.would_violate`;
* :func:`clip_saturate` and :func:`unicycle_advance` -- the input limits and the
  unicycle's exact step (:mod:`shields.dynamics`);
* :func:`table_values_metric` (:func:`rows_values_metric`) -- every row's value and
  metric at once (an environment's evaluation of its propositions);
* :func:`all_finite`.

:func:`kernel` is the decorator, for kernels of the layers above (an environment's
observation, say).

Each kernel has a numpy (or Python-float) twin that stays the reference: the tests
check the two against each other, and the twin runs wherever a kernel does not apply.
Set ``CBF_ENVS_JIT=0`` to run the twins only (numba is then not imported); without
numba installed they run too. Kernels compile on first use and are cached on disk
(numba's ``cache=True``), so a new process loads them in milliseconds.
"""

from __future__ import annotations

import math
import os

import numpy as np

__all__ = ["ENABLED", "kernel", "rows_eval", "rows_fill", "rows_fill_metric",
           "rows_values_metric", "shield_fill", "residual", "prefilter", "crossed",
           "all_finite", "clip_saturate", "unicycle_advance", "head_write", "head_gauge",
           "body_fill", "head_fill", "goal_reach", "zcbf_rhs", "table_fill", "shield_fill_table",
           "table_values_metric", "table_crossed"]


def _numba_njit():
    if os.environ.get("CBF_ENVS_JIT", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    try:
        from numba import njit
    except ImportError:  # pragma: no cover - numba is a dependency
        return None
    return njit


_njit = _numba_njit()
#: Whether the compiled kernels are in use (objects read it when they are built).
ENABLED: bool = _njit is not None


def kernel(f=None, **options):
    """``numba.njit(cache=True)`` when enabled (without the disk cache where numba finds
    no writable place for it); the plain function otherwise.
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


@kernel
def shield_fill(P, x, uni, om_idx, prm, box_hi, box_lo, walls, alpha, C, bz, sidx, kc, ns,
                idx, margin, buf, hx, K, k0, Pz, h0, lo, hi):  # pragma: no cover - compiled
    """:func:`shield_fill_table` of the compact form alone (:mod:`shields.batch`)."""
    shield_fill_table(P, x, uni, om_idx, prm, box_hi, box_lo, walls, alpha, C, bz, sidx, kc,
                      ns, idx, margin, buf, hx, K, k0, Pz, _NO_RI, _NO_PF, h0, lo, hi)


@kernel(inline="always")  # (shield_fill gets its copy on the compact form alone)
def shield_fill_table(P, x, uni, om_idx, prm, box_hi, box_lo, walls, alpha, C, bz, sidx, kc,
                      ns, idx, margin, buf, hx, K, k0, Pz, ri, pf, h0, lo,
                      hi):  # pragma: no cover - compiled
    """:meth:`shields.problem.Problem.fill` of a shield problem (no goal rows, linear
    ``alpha``): ``Pz = (P, 0, 1)``; for a unicycle (``uni``) the heading-dependent
    limit rows (:func:`head_write`, parameters ``prm``) of each heading ``x[:, 2]`` at
    the flat indices ``om_idx`` (``om_idx.size / N`` per robot) of ``buf``; the
    bounds ``lo``/``hi`` (2N,) from the speed box and the walls
    (``walls = alpha (xmax, ymax, xmin, ymin)``, empty: no arena), also written to the
    ``+-I`` rows of ``hx``; the ZCBF rows (``-grad h`` into ``buf`` at ``idx``, ``h``
    into ``h0``, ``alpha h - margin`` into ``hx[k0:K]``) of the row table
    ``(C, bz, sidx, kc, ns, ri, pf)`` (:mod:`shields.rowkernels`; ``ri, pf`` after the
    scratch ``Pz``, so that the compact form keeps its place for :mod:`shields.batch`).
    """
    n = P.shape[0]
    m = 2 * n
    for a in range(n):
        Pz[2 * a] = P[a, 0]
        Pz[2 * a + 1] = P[a, 1]
    Pz[m] = 0.0
    Pz[m + 1] = 1.0
    per = om_idx.shape[0] // n if n else 0
    for a in range(n if uni else 0):
        head_write(x[a, 2], prm, buf, om_idx, per * a)
    arena = walls.shape[0] == 4
    for j in range(m):
        up, dn = box_hi[j], box_lo[j]
        if arena:  # (written so that a NaN point gives NaN bounds, as np.minimum does)
            w = walls[j % 2] - alpha * Pz[j]
            if not (up <= w):
                up = w
            w = walls[2 + j % 2] - alpha * Pz[j]
            if not (dn >= w):
                dn = w
            if not (dn <= up):  # outside the arena: brake inwards
                dn = up
        hi[j] = up
        lo[j] = dn
        hx[K + j] = up
        hx[K + m + j] = -dn
    if h0.shape[0]:
        _fill(C, bz, sidx, kc, ns, ri, pf, Pz, idx, buf, -1.0, False, kc, h0)
        for r in range(h0.shape[0]):
            hx[k0 + r] = alpha * h0[r] - margin[r]


@kernel
def zcbf_rhs(hg, rows, alpha, margin, k0, h0, hx):  # pragma: no cover - compiled
    """For the rows ``rows`` of a ZCBF set with values ``hg``: ``h0[r] = hg`` and
    ``hx[k0 + r] = alpha hg - margin[r]`` (the rows on a term's own kernel,
    :meth:`shields.problem.Problem.fill`).
    """
    for j in range(rows.shape[0]):
        r = rows[j]
        h0[r] = hg[j]
        hx[k0 + r] = alpha * hg[j] - margin[r]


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


@kernel
def clip_saturate(a, lim, scale, x, uni, inv_a, prm, hinv, out):  # pragma: no cover - compiled
    """``out`` (N, 2) = ``clip(a, -lim, lim) * scale`` (``a`` flat, 2N), each robot
    scaled into its input limits along its own direction (``Dynamics.saturate``).

    The octagon gauge is ``max(|u_x|, |u_y|, (|u_x| + |u_y|) / sqrt 2) * inv_a``; for a
    unicycle (``uni``; headings ``x[:, 2]``) also its heading-dependent rows
    (:func:`head_gauge`; ``prm``, ``hinv`` from the model); a robot with gauge > 1 is
    divided by it. ``lim = inf`` skips the clip. Returns -1 (``out`` unset) if an entry of
    ``a`` is not finite, 1 if a robot was scaled, 0 otherwise.
    """
    n = out.shape[0]
    for j in range(2 * n):
        if not math.isfinite(a[j]):
            return -1
    s2 = math.sqrt(0.5)
    scaled = 0
    for i in range(n):
        ux = min(max(a[2 * i], -lim), lim) * scale
        uy = min(max(a[2 * i + 1], -lim), lim) * scale
        ax, ay = abs(ux), abs(uy)
        gmax = max(max(ax, ay), (ax + ay) * s2) * inv_a
        if uni:
            gw = head_gauge(x[i, 2], ux, uy, prm, hinv)
            if gw > gmax:
                gmax = gw
        if gmax > 1.0:
            ux /= gmax
            uy /= gmax
            scaled = 1
        out[i, 0] = ux
        out[i, 1] = uy
    return scaled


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


@kernel
def body_fill(x, P, I, J, beta, ratio, dist, margin, alpha, G, h, k0):  # pragma: no cover
    """The body-collision rows of :meth:`shields.problem.Problem._body` (linear
    ``alpha``): row ``k0 + k`` of ``G`` gets ``-g_i`` at robot ``I[k]``'s columns and
    ``g_j`` at ``J[k]``'s, ``g = e_d - ratio (e_d . n) n``, and ``h[k0 + k] =
    alpha (|d| - dist) - margin``, with ``d = b_i - b_j``, ``b = p - beta e(theta)``.
    """
    for k in range(I.shape[0]):
        i, j = I[k], J[k]
        ci, si = math.cos(x[i, 2]), math.sin(x[i, 2])
        cj, sj = math.cos(x[j, 2]), math.sin(x[j, 2])
        b = beta[k]
        dx = (P[i, 0] - b * ci) - (P[j, 0] - b * cj)
        dy = (P[i, 1] - b * si) - (P[j, 1] - b * sj)
        nd = math.hypot(dx, dy)
        if nd > 1e-12:
            ex, ey = dx / nd, dy / nd
        else:
            ex, ey = 0.0, 0.0
        ti = ratio[k] * (-ex * si + ey * ci)  # ratio (e_d . n_i)
        tj = ratio[k] * (-ex * sj + ey * cj)
        r = k0 + k
        G[r, 2 * i] = -(ex + ti * si)
        G[r, 2 * i + 1] = -(ey - ti * ci)
        G[r, 2 * j] = ex + tj * sj
        G[r, 2 * j + 1] = ey - tj * cj
        h[r] = alpha * (nd - dist[k]) - margin[k]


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
    s2 = math.sqrt(0.5)
    n = g.shape[1] // 2
    for k in range(g.shape[0]):
        acc = 0.0
        for r in range(n):
            gx, gy = g[k, 2 * r], g[k, 2 * r + 1]
            nr = math.hypot(gx, gy)
            if not nr > 1e-12:
                continue
            ux, uy = gx / nr, gy / nr
            ax, ay = abs(ux), abs(uy)
            gm = max(max(ax, ay), (ax + ay) * s2) * inv_a
            if uni:
                gm = max(gm, head_gauge(x[r, 2], ux, uy, prm, hinv))
            if gm > 0.0:
                acc += nr / gm
        out[k] = frac * acc
