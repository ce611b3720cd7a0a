"""Compiled kernels of the environment's step (see :mod:`shields.jit`).

* :func:`to_action` -- velocities back to a normalised float32 action
  (``LassoEnv.action_from_velocity``);
* :func:`outside` -- the arena wall check of ``Simulation.step``;
* :func:`signed_min` and :func:`neg_sum_min` -- the task's cost, collision and goal
  checks (:class:`cbf_envs.task.Task`);
* :func:`encode` -- the joint observation (``ObservationBuilder.encode``; its inputs an
  :class:`ObsPlan` bundle, read by :func:`encode_plan`).

``neg_sum_min``, ``outside`` and ``encode`` are ``inline="always"``: the batched env's
step (:mod:`cbf_envs.vector_kernels`) gets them inlined (a numba call of a kernel with
array arguments costs ~0.1 us: references counted, arguments passed), the single env
calls the same dispatchers from Python. Each is the one implementation of its step (no
numpy twin at the call site; run them as Python with ``NUMBA_DISABLE_JIT=1``, see
:mod:`shields.jit`); ``tests/test_kernels.py`` checks them against plain statements of
what they compute.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from shields.jit import kernel

__all__ = ["signed_min", "neg_sum_min", "to_action", "outside", "encode", "encode_plan",
           "ObsPlan", "NO_SC"]


@kernel
def signed_min(v, idx, sign, k0):  # pragma: no cover - compiled
    """``min(v[idx] * sign)`` with ``idx`` (intp) and ``sign``, or, for empty ``idx``,
    ``min(v[k0:])``; ``inf`` when there is nothing to take (a NaN entry is returned).
    """
    out = np.inf
    if idx.shape[0]:
        for j in range(idx.shape[0]):
            w = v[idx[j]] * sign[j]
            if w != w:
                return w
            if w < out:
                out = w
        return out
    for j in range(k0, v.shape[0]):
        if v[j] != v[j]:
            return v[j]
        if v[j] < out:
            out = v[j]
    return out


@kernel(inline="always")
def neg_sum_min(v, idx, sign):  # pragma: no cover - compiled
    """``(sum of the negative entries, min)`` of ``v[idx] * sign`` (``min = inf`` if
    ``idx`` is empty): Algorithm 2's progress potential and goal test.
    """
    tot = 0.0
    low = np.inf
    for j in range(idx.shape[0]):
        w = v[idx[j]] * sign[j]
        if w < 0.0:
            tot += w
        if w < low or w != w:
            low = w
    return tot, low


@kernel
def to_action(u, inv_scale, out):  # pragma: no cover - compiled
    """``out`` (float32, flat) = ``clip(u * inv_scale, -1, 1)`` for ``u`` (N, 2)."""
    for i in range(u.shape[0]):
        for c in range(2):
            out[2 * i + c] = min(max(u[i, c] * inv_scale, -1.0), 1.0)


@kernel(inline="always")
def outside(P, arena):  # pragma: no cover - compiled
    """Whether a point of ``P`` (N, 2) is outside ``arena = (xmin, xmax, ymin, ymax)``."""
    for a in range(P.shape[0]):
        px, py = P[a, 0], P[a, 1]
        if not (arena[0] <= px <= arena[1] and arena[2] <= py <= arena[3]):
            return True
    return False


class ObsPlan(NamedTuple):
    """What :func:`encode_plan` needs of one objective's observation
    (``ObservationBuilder._compile``): the template (float32, static entries), the affine
    entries ``aff_val * P.flat[aff_col] + aff_c`` at ``aff_idx``, the slots of the
    metrics (``met_idx``) and, for a model with a heading (``uni``), of its cos, sin
    (``cs_idx``), and the bounds ``lo``/``hi``.
    """

    tmpl: np.ndarray
    aff_col: np.ndarray
    aff_val: np.ndarray
    aff_c: np.ndarray
    aff_idx: np.ndarray
    met_idx: np.ndarray
    uni: bool
    cs_idx: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


#: ``sc`` of :func:`encode` when the caller has no sines and cosines of the headings.
NO_SC = np.empty((0, 2))


@kernel(inline="always")
def encode_plan(p, P, met, x, sc, prog, out):  # pragma: no cover - compiled
    """:meth:`cbf_envs.observation.ObservationBuilder.encode` into ``out`` (float32) by the
    :class:`ObsPlan` ``p``: the template; the affine entries; the metrics ``met``; the
    headings' cos, sin (``sc[i] = sin, cos`` of ``x[i, 2]`` where the caller keeps
    them, else an empty ``sc``: computed here); the three progress entries ``prog``
    last; clipped to ``[lo, hi]`` (one pass over the whole, which the compiler
    vectorises: measured no slower than a clip at each scattered write).
    """
    k = out.shape[0]
    for j in range(k):
        out[j] = p.tmpl[j]
    for r in range(p.aff_idx.shape[0]):
        c = p.aff_col[r]
        out[p.aff_idx[r]] = p.aff_val[r] * P[c // 2, c % 2] + p.aff_c[r]
    for r in range(p.met_idx.shape[0]):
        out[p.met_idx[r]] = met[r]
    if p.uni:
        for i in range(x.shape[0]):
            if sc.shape[0]:
                out[p.cs_idx[2 * i]] = sc[i, 1]
                out[p.cs_idx[2 * i + 1]] = sc[i, 0]
            else:
                out[p.cs_idx[2 * i]] = math.cos(x[i, 2])
                out[p.cs_idx[2 * i + 1]] = math.sin(x[i, 2])
    for j in range(3):
        out[k - 3 + j] = prog[j]
    lo, hi = p.lo, p.hi
    for j in range(k):  # (one unconditional store: a store under each test compiled to
        v = out[j]      # masked vector stores, 10 % of the batched env step on this CPU)
        if v > hi[j]:
            v = hi[j]
        if v < lo[j]:
            v = lo[j]
        out[j] = v


@kernel(inline="always")
def encode(tmpl, aff_col, aff_val, aff_c, aff_idx, met_idx, uni, cs_idx, lo, hi, P, met, x,
           sc, prog, out):  # pragma: no cover - compiled
    """:func:`encode_plan` with its :class:`ObsPlan` passed as fields (the call boundary:
    ``encode(*plan, P, met, x, sc, prog, out)``).
    """
    encode_plan(ObsPlan(tmpl, aff_col, aff_val, aff_c, aff_idx, met_idx, uni, cs_idx, lo, hi),
                P, met, x, sc, prog, out)
