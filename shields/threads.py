"""Ranges of a batch on threads: the batched kernels (``nogil``) over contiguous ranges
of envs, one range on the calling thread and the others on a small persistent pool.

Each env of a batch is independent, so the result does not depend on the number of
ranges. ``CBF_ENVS_THREADS`` sets it (:func:`default_chunks`); the default is measured
in ``docs/notes/vecspeed.md``.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

__all__ = ["run_ranges", "default_chunks", "MIN_BATCH"]

#: Batches below this size run in one range (a thread hand-off costs ~10-50 us).
MIN_BATCH = 256

_pools: dict[int, ThreadPoolExecutor] = {}


def default_chunks(B: int, default: int = 1) -> int:
    """Ranges for a batch of ``B``: ``CBF_ENVS_THREADS`` (an int >= 1; unset: ``default``),
    capped by the CPU count; 1 below :data:`MIN_BATCH` envs or with the kernels off.
    """
    from shields import jit

    raw = os.environ.get("CBF_ENVS_THREADS", "").strip()
    if raw and not raw.isdigit():
        raise ValueError(f"CBF_ENVS_THREADS must be a whole number >= 1, got {raw!r}")
    want = int(raw) if raw else int(default)
    if B < MIN_BATCH or not jit.ENABLED or want <= 1:
        return 1
    return max(1, min(os.cpu_count() or 1, want))


def run_ranges(fn, B: int, chunks: int) -> None:
    """``fn(b0, b1)`` over ``chunks`` contiguous ranges of ``range(B)``, in parallel."""
    chunks = max(1, min(int(chunks), B))
    bounds = [k * B // chunks for k in range(chunks + 1)]
    if chunks == 1:
        fn(0, B)
        return
    pool = _pools.get(chunks - 1)
    if pool is None:
        pool = _pools[chunks - 1] = ThreadPoolExecutor(chunks - 1, thread_name_prefix="cbf")
    futs = [pool.submit(fn, bounds[k], bounds[k + 1]) for k in range(1, chunks)]
    try:
        fn(bounds[0], bounds[1])
    finally:
        for f in futs:
            f.result()
