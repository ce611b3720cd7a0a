"""Compiled kernels of the input limits and the unicycle (re-exported by :mod:`shields.jit`).

:func:`head_write` / :func:`head_gauge` -- the heading-dependent limit rows;
:func:`clip_saturate`, :func:`gauges` -- saturation onto the input limits;
:func:`unicycle_advance`, :func:`nid_points` -- the unicycle's exact step and its
near-identity points (:mod:`shields.dynamics`, :mod:`shields.unicycle`). The robot-by-robot
bodies :func:`clip_one`, :func:`advance_one` and :func:`head_gauge_sc` take the heading's
sine and cosine (the batched env keeps them per robot from step to step);
:func:`goal_reach` -- the rate along a goal row the limits deliver.
"""

from __future__ import annotations

import math

import numpy as np

from shields.jit import kernel

__all__ = ["head_write", "head_gauge", "head_gauge_sc", "gauges", "clip_saturate", "clip_one",
           "nid_points", "unicycle_advance", "advance_one", "goal_reach"]


@kernel(inline="always")
def _head_at(sn, cs, cd, sd, nh, hd):  # pragma: no cover - compiled
    """``(sin ph, cos ph)`` of the wheel head ``hd``: ``ph = theta`` for one head, else
    ``theta -+ delta`` (angle addition on ``sin theta = sn``, ``cos theta = cs``).
    """
    if nh == 1:
        return sn, cs
    if hd == 0:
        return sn * cd - cs * sd, cs * cd + sn * sd
    return sn * cd + cs * sd, cs * cd - sn * sd


@kernel(inline="always")
def head_write(th, prm, buf, idx, o):  # pragma: no cover - compiled
    """Write the heading-dependent limit rows of a unicycle (``Unicycle.limit_rows``
    rows ``8:``) at heading ``th`` into ``buf[idx[o + 2k]], buf[idx[o + 2k + 1]]``;
    ``prm = (wmax dt, L / 2l, delta, heads, cos delta, sin delta)``. Returns the number
    of rows.
    """
    om_c, wk, nh = prm[0], prm[1], int(prm[3])
    sn, cs = math.sin(th), math.cos(th)
    cd, sd = prm[4], prm[5]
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
        sp, cp = _head_at(sn, cs, cd, sd, nh, hd)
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
    return head_gauge_sc(math.sin(th), math.cos(th), ux, uy, prm, hinv)


@kernel(inline="always")
def head_gauge_sc(sn, cs, ux, uy, prm, hinv):  # pragma: no cover - compiled
    """:func:`head_gauge` at the heading of ``sin = sn``, ``cos = cs``."""
    if hinv.shape[0] == 0:
        return 0.0
    om_c, wk, nh = prm[0], prm[1], int(prm[3])
    cd, sd = prm[4], prm[5]
    q = cs * uy - sn * ux  # n . u
    v = cs * ux + sn * uy  # e . u
    g = abs(q) * hinv[0]
    k = 2
    if om_c > 0.0:
        g = max(g, (abs(q) - om_c * v) * hinv[2])
        k = 4
    for hd in range(nh):
        sp, cp = _head_at(sn, cs, cd, sd, nh, hd)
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
    sn, cs = _sin_cos(th, uni and hinv.shape[0] > 0)
    return _gauge_sc(ux, uy, sn, cs, uni, inv_a, prm, hinv)


@kernel(inline="always")
def _sin_cos(th, need):  # pragma: no cover - compiled
    """``(sin th, cos th)`` where ``need``, else ``(0, 0)`` (no heading rows to use them)."""
    if need:
        return math.sin(th), math.cos(th)
    return 0.0, 0.0


@kernel(inline="always")
def _gauge_sc(ux, uy, sn, cs, uni, inv_a, prm, hinv):  # pragma: no cover - compiled
    """:func:`_gauge` at the heading of ``sin = sn``, ``cos = cs``."""
    ax, ay = abs(ux), abs(uy)
    g = max(max(ax, ay), (ax + ay) * math.sqrt(0.5)) * inv_a
    if uni:
        gw = head_gauge_sc(sn, cs, ux, uy, prm, hinv)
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
    entry), 1 if a robot was scaled, 0 otherwise. Robot by robot :func:`clip_one`.
    """
    code = 0
    need = uni and hinv.shape[0] > 0
    for i in range(out.shape[0]):
        sn, cs = _sin_cos(x[i, 2] if uni else 0.0, need)
        ux, uy, c = clip_one(a[2 * i], a[2 * i + 1], lim, scale, sn, cs, uni, inv_a, prm,
                             hinv)
        out[i, 0] = ux
        out[i, 1] = uy
        if c < 0 or (c > 0 and code == 0):
            code = c
    return code


@kernel(inline="always")
def clip_one(ax, ay, lim, scale, sn, cs, uni, inv_a, prm, hinv):  # pragma: no cover
    """One robot of :func:`clip_saturate`: its action entries ``ax, ay``, the heading's
    ``sin = sn``, ``cos = cs``; returns ``(ux, uy, code)`` (code as clip_saturate's).
    """
    code = 0
    ux = min(max(ax, -lim), lim) * scale
    uy = min(max(ay, -lim), lim) * scale
    if not (math.isfinite(ax) and math.isfinite(ay)):
        code = -1
        if ax != ax or ay != ay:  # (min/max do not propagate NaN)
            ux = uy = np.nan
    g = _gauge_sc(ux, uy, sn, cs, uni, inv_a, prm, hinv)
    if not (g <= 1.0):
        ux /= g
        uy /= g
        if code == 0:
            code = 1
    return ux, uy, code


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
    """Exact unicycle step (see ``Unicycle.step``): state ``x1`` (N, 3), points ``P1``;
    robot by robot :func:`advance_one`.
    """
    for i in range(x.shape[0]):
        th = x[i, 2]
        x1[i, 0], x1[i, 1], x1[i, 2], P1[i, 0], P1[i, 1] = advance_one(
            x[i, 0], x[i, 1], th, math.sin(th), math.cos(th), u[i, 0], u[i, 1], dt, l)


@kernel(inline="always")
def advance_one(bx, by, th, sn, cs, ux, uy, dt, l):  # pragma: no cover - compiled
    """One robot's exact unicycle step from ``(bx, by, th)`` (``sin th = sn``, ``cos th =
    cs``) at the point velocity ``(ux, uy)``: returns ``(x, y, theta, px, py)``.

    The closed form ``tan(psi'/2) = tan(psi/2) exp(-|u| dt / l)`` (``psi`` the heading
    relative to ``u``) in half-angle algebra on ``(cos, sin)``: ``tan(psi/2) =
    sin psi / (1 + cos psi)`` for ``|psi| <= pi/2``, else ``cot(psi/2) = sin psi /
    (1 - cos psi)`` (no cancellation either way; ``psi = +-pi``, backwards, stays), so a
    robot costs one ``sin``/``cos`` of its heading, one ``exp`` and one ``atan2`` for the
    new heading (the angle form took eleven such calls; both agree to 1e-15).
    """
    k = -dt / l
    pi = math.pi
    two_pi = 2.0 * math.pi
    px = bx + l * cs + ux * dt
    py = by + l * sn + uy * dt
    speed = math.hypot(ux, uy)
    if speed == 0.0:  # the heading stays
        c1, s1 = cs, sn
        theta = (th + pi) % two_pi - pi
    else:
        cp, sp = ux / speed, uy / speed  # the direction phi of u
        cq = cs * cp + sn * sp  # cos psi, psi = theta - phi
        sq = sn * cp - cs * sp  # sin psi
        e = math.exp(speed * k)
        if cq >= 0.0:
            t = sq / (1.0 + cq) * e  # tan(psi'/2), |t| <= 1
            t2 = t * t
            d = 1.0 / (1.0 + t2)
            cn, sw = (1.0 - t2) * d, 2.0 * t * d
        else:
            w = sq / (1.0 - cq)  # cot(psi/2)
            if w == 0.0:  # psi = +-pi: straight backwards, an equilibrium
                cn, sw = -1.0, 0.0
            else:
                w = w / e  # cot(psi'/2)
                if not (abs(w) >= 1e150):  # (NaN too: it propagates)
                    w2 = w * w
                    d = 1.0 / (1.0 + w2)
                    cn, sw = (w2 - 1.0) * d, 2.0 * w * d
                else:  # (exp underflow: aligned with u)
                    cn, sw = 1.0, 0.0
        c1 = cp * cn - sp * sw  # theta' = phi + psi'
        s1 = sp * cn + cp * sw
        theta = math.atan2(s1, c1)
        if theta >= pi:  # [-pi, pi), as the wrap
            theta -= two_pi
    return px - l * c1, py - l * s1, theta, px, py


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
