"""Ranges of a batch on threads: the batched kernels (``nogil``) over contiguous ranges
of envs, one range on the calling thread and the others on a small persistent pool.

Each env of a batch is independent, so the result does not depend on the number of
ranges. ``CBF_ENVS_THREADS`` sets it (:func:`default_chunks`); unset, the batch takes
the cores the other processes leave free (:func:`auto_threads`, measured in
``docs/notes/vecspeed.md``).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["run_ranges", "default_chunks", "auto_threads", "MIN_BATCH", "MIN_WORK"]

#: Batches below this size run in one range (a thread hand-off costs ~10-50 us).
MIN_BATCH = 256
#: With the rows per env given (the batched shield's QP, :func:`default_chunks`), a batch
#: runs in one range below this much work, ``B x rows``: the batch of
#: :data:`MIN_BATCH` surveillance envs (73 rows, ~2.5 us of shield per env), so a
#: batch of 64 swarm20 envs (370 rows, ~19 us per env: 1.2 ms per call) may split.
MIN_WORK = MIN_BATCH * 73

_pools: dict[int, ThreadPoolExecutor] = {}


def auto_threads(load: float, cpus: int, cap: int = 8) -> int:
    """Threads for a batch when ``CBF_ENVS_THREADS`` is unset: one per core the other
    processes leave free (``cpus - load``, the 1-minute load average, which counts this
    process too) plus this one, within ``[1, min(cpus, cap)]``. On this project's
    shared 2-core machine the second thread gained 1.4-1.8x with the machine quiet and
    lost 10-40 % at load 3-5 (``docs/notes/vecspeed.md``).
    """
    free = int(round(float(cpus) - float(load)))
    return max(1, min(int(cpus), int(cap), free + 1))


def default_chunks(B: int, default: int | None = None, rows: int | None = None) -> int:
    """Ranges for a batch of ``B``: ``CBF_ENVS_THREADS`` (a whole number >= 1), else
    ``default``, else :func:`auto_threads` at the current load; capped by the CPU count;
    1 below :data:`MIN_BATCH` envs (``rows`` given, the rows per env of the batched
    shield's QP: below :data:`MIN_WORK` ``= B x rows``) or with the kernels off. The
    result of a step does not depend on it.
    """
    from shields import jit

    raw = os.environ.get("CBF_ENVS_THREADS", "").strip()
    if raw and not raw.isdigit():
        raise ValueError(f"CBF_ENVS_THREADS must be a whole number >= 1, got {raw!r}")
    cpus = os.cpu_count() or 1
    small = B < MIN_BATCH if rows is None else B < 2 or B * int(rows) < MIN_WORK
    if small or not jit.ENABLED:
        return 1
    if raw:
        want = int(raw)
    elif default is not None:
        want = int(default)
    else:
        try:
            want = auto_threads(os.getloadavg()[0], cpus)
        except OSError:  # (no load average on this platform)
            want = 1
    return max(1, min(cpus, want))


class _Job:
    """Pieces of a batch taken one at a time by whichever thread is free (the caller
    included): a pool thread that wakes late finds nothing left and returns, so the
    caller never waits for a thread the OS has not scheduled yet.
    """

    def __init__(self, fn, bounds: list[int]):
        self.fn, self.bounds, self.n = fn, bounds, len(bounds) - 1
        self.next = self.done = 0
        self.err: BaseException | None = None
        self.cv = threading.Condition()

    def work(self) -> None:
        while True:
            with self.cv:
                k = self.next
                if k >= self.n:
                    return
                self.next = k + 1
            try:
                self.fn(self.bounds[k], self.bounds[k + 1])
            except BaseException as e:  # (re-raised in the caller)
                self.err = e
            with self.cv:
                self.done += 1
                if self.done == self.n:
                    self.cv.notify_all()

    def wait(self) -> None:
        with self.cv:
            while self.done < self.n:
                self.cv.wait()
        if self.err is not None:
            raise self.err


def run_ranges(fn, B: int, chunks: int, pieces_per_thread: int = 2) -> None:
    """``fn(b0, b1)`` over contiguous ranges of ``range(B)`` on ``chunks`` threads (the
    caller and ``chunks - 1`` pool threads), ``pieces_per_thread`` ranges each, taken
    dynamically (a thread slowed by other processes takes fewer). Each piece is one
    call of a kernel with about 70 array arguments, ~5.5 us of dispatch under the GIL:
    2 pieces per thread stepped surveillance at B = 1024 in 840-874 us, 4 in 904-914
    (idle machine, 2 threads).
    """
    chunks = max(1, min(int(chunks), B))
    if chunks == 1:
        fn(0, B)
        return
    n = min(B, chunks * max(1, int(pieces_per_thread)))
    job = _Job(fn, [k * B // n for k in range(n + 1)])
    pool = _pools.get(chunks - 1)
    if pool is None:
        pool = _pools[chunks - 1] = ThreadPoolExecutor(chunks - 1, thread_name_prefix="cbf")
    for _ in range(chunks - 1):
        pool.submit(job.work)
    job.work()
    job.wait()
