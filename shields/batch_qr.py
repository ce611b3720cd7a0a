"""The QR of :func:`shields.batch_qp.dual_qp`'s active rows, on the columns they touch.

``G_A^T = Q Rm`` (``Qt`` = Q transposed, ``Rm`` upper triangular; modified Gram-Schmidt,
twice) for the active rows ``act[:q]``. Every ``Q`` row lies in the span of the active
rows, so its entries outside the columns those rows touch are exactly zero; the kernels
here loop over those columns only (``sc[:ns]``, kept ascending, with the flags ``ins``)
instead of all ``m``. The shield's rows touch at most four columns, so on swarm20 (40
columns, about 7 active rows over about 15 columns) that is the QR's cost divided by
2-3. The columns are visited in ascending order and the skipped terms are exact zeros,
so every sum is the full loop's, bit for bit.

:func:`add_cols` puts a row's columns into the set (zeroing the existing ``Q`` rows
there: the scratch may hold an earlier solve's values); :func:`project` is ``g``'s
component off the active rows; :func:`rebuild_qr` the whole QR (a drop);
:func:`warm_start` the equality-constrained minimiser of a guessed active set;
:func:`disjoint_start` the same in closed form for rows on pairwise disjoint columns.
"""

from __future__ import annotations

import math

from shields.jit import kernel
from shields.qpkernels import _row_dot

__all__ = ["add_cols", "project", "back_solve", "rebuild_qr", "warm_start", "disjoint_start"]


@kernel(inline="always")
def add_cols(rp, ci, p, sc, ns, ins, Qt, q):  # pragma: no cover - compiled
    """Row ``p``'s columns into ``sc[:ns]`` (ascending; ``Qt[:q]`` zeroed there); new ns."""
    for k in range(rp[p], rp[p + 1]):
        j = ci[k]
        if ins[j]:
            continue
        ins[j] = True
        pos = ns
        while pos > 0 and sc[pos - 1] > j:
            sc[pos] = sc[pos - 1]
            pos -= 1
        sc[pos] = j
        ns += 1
        for kk in range(q):
            Qt[kk, j] = 0.0
    return ns


@kernel(inline="always")
def project(Qt, q, gp, z, w, sc, ns):  # pragma: no cover - compiled
    """``w = Q^T g``, ``z = g - Q w`` on the columns ``sc[:ns]`` (``g`` zero elsewhere;
    modified Gram-Schmidt, twice; ``gp`` may be ``z`` itself); returns ``|z|^2``.
    """
    for jj in range(ns):
        j = sc[jj]
        z[j] = gp[j]
    for k in range(q):
        w[k] = 0.0
    for _rep in range(2):
        for k in range(q):
            d = 0.0
            for jj in range(ns):
                j = sc[jj]
                d += Qt[k, j] * z[j]
            w[k] += d
            for jj in range(ns):
                j = sc[jj]
                z[j] -= d * Qt[k, j]
    zz = 0.0
    for jj in range(ns):
        j = sc[jj]
        zz += z[j] * z[j]
    return zz


@kernel(inline="always")
def back_solve(Rm, w, q):  # pragma: no cover - compiled
    """``w = Rm^{-1} w`` (upper triangular, first ``q`` rows)."""
    for k in range(q - 1, -1, -1):
        s = w[k]
        for kk in range(k + 1, q):
            s -= Rm[k, kk] * w[kk]
        w[k] = s / Rm[k, k]


@kernel(inline="always")
def rebuild_qr(rp, ci, cv, act, q, Qt, Rm, z, w, sc, ns):  # pragma: no cover - compiled
    """The QR of the active rows ``act[:q]`` (whose columns are in ``sc[:ns]``), row by
    row: each one's component off the rows before it (:func:`project`, scratch ``w``);
    False if they are dependent.
    """
    for k in range(q):
        a = act[k]
        for jj in range(ns):
            z[sc[jj]] = 0.0
        for kk in range(rp[a], rp[a + 1]):
            z[ci[kk]] = cv[kk]
        nz = math.sqrt(project(Qt, k, z, z, w, sc, ns))
        if not nz > 1e-300:
            return False
        for kk in range(k):
            Rm[kk, k] = w[kk]
            Rm[k, kk] = 0.0
        Rm[k, k] = nz
        for jj in range(ns):
            j = sc[jj]
            Qt[k, j] = z[j] / nz
    return True


@kernel(inline="always")
def _start_cols(rp, ci, r, u, act, q0, sc, ins, Qt):  # pragma: no cover - compiled
    """A start's prologue: ``u = r``, the column set emptied, then the columns of the
    rows ``act[:q0]`` into ``sc`` (ascending); their count ``ns``.
    """
    for j in range(u.shape[0]):
        ins[j] = False
        u[j] = r[j]
    ns = 0
    for k in range(q0):
        ns = add_cols(rp, ci, act[k], sc, ns, ins, Qt, 0)
    return ns


@kernel(inline="always")
def warm_start(rp, ci, cv, h, r, u, act, q0, lam, Qt, Rm, z, w, sc, ins):  # pragma: no cover
    """``u``, ``lam`` of the equality-constrained problem on ``act[:q0]``
    (``u = r - G_A^T lam``, ``G_A G_A^T lam = G_A r - h_A``); ``(q, ns)``: the size of
    the active set kept (0: the start is not dual feasible, ``u = r``) and of the
    column set it leaves (empty when it is not kept).
    """
    if q0 > u.shape[0]:
        q0 = 0
    ns = _start_cols(rp, ci, r, u, act, max(q0, 0), sc, ins, Qt)
    if q0 <= 0:
        return 0, 0
    ok = rebuild_qr(rp, ci, cv, act, q0, Qt, Rm, z, w, sc, ns)
    if ok:
        for k in range(q0):  # Rm^T y = G_A r - h_A (forward), then Rm lam = y (back)
            a = act[k]
            s = _row_dot(rp, ci, cv, a, r) - h[a]
            for kk in range(k):
                s -= Rm[kk, k] * w[kk]
            w[k] = s / Rm[k, k]
        for k in range(q0):
            lam[k] = w[k]
        back_solve(Rm, lam, q0)
        for k in range(q0):
            if not lam[k] > 0.0:
                ok = False
    if not ok:
        for jj in range(ns):
            ins[sc[jj]] = False
        return 0, 0
    for jj in range(ns):  # u = r - Q Rm lam = r - Q w (r elsewhere)
        j = sc[jj]
        s = r[j]
        for k in range(q0):
            s -= Qt[k, j] * w[k]
        u[j] = s
    return q0, ns


@kernel(inline="always")
def disjoint_start(rp, ci, cv, r, s0, u, act, q0, lam, Qt, Rm, sc, ins):  # pragma: no cover
    """:func:`warm_start` on rows ``act[:q0]`` with pairwise disjoint columns, each
    nonzero and violated at ``r`` (residual ``s0 > 0``), in closed form: their ``Q`` rows
    are the rows scaled to unit length (already orthogonal), ``Rm`` is diagonal (their
    norms), each multiplier ``s0 / |g|^2 > 0`` and ``u`` is ``r`` with each row's own
    projection. Always kept: returns ``(q0, ns)``.
    """
    ns = _start_cols(rp, ci, r, u, act, q0, sc, ins, Qt)
    for k in range(q0):
        a = act[k]
        for jj in range(ns):
            Qt[k, sc[jj]] = 0.0
        gg = 0.0
        for kk in range(rp[a], rp[a + 1]):
            gg += cv[kk] * cv[kk]
        nz = math.sqrt(gg)
        f = s0[a] / gg
        for kk in range(rp[a], rp[a + 1]):
            j = ci[kk]
            Qt[k, j] = cv[kk] / nz
            u[j] -= f * cv[kk]
        for kk in range(q0):
            Rm[k, kk] = 0.0
        Rm[k, k] = nz
        lam[k] = f
    return q0, ns
