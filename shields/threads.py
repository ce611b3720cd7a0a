"""Pieces of a batch on threads: a batched kernel splits its envs into contiguous
pieces stepped on numba's threads (``parallel=True``, a ``prange`` over the pieces,
inside the same compiled call: no Python thread hand-off).

Each env of a batch is independent, so the result does not depend on the number of
pieces. ``CBF_ENVS_THREADS`` sets it (:func:`default_chunks`); unset, the batch takes
the cores the other processes leave free (:func:`auto_threads`, measured in
``docs/notes/vecspeed.md``).
"""

from __future__ import annotations

import os
import time

__all__ = ["Watch", "pieces", "default_chunks", "auto_threads", "own_load", "other_load",
           "start_pool", "MIN_BATCH", "MIN_WORK"]

#: Batches below this size run in one piece without a row count (the batched env's own
#: step: ~1.4 us per surveillance env; two pieces of 16 gain ~7 us, measured in
#: ``docs/notes/vecthreads.md``, against a launch of ~2-4 us).
MIN_BATCH = 16
#: With the rows per env given (the batched shield's QP, :func:`default_chunks`), a batch
#: runs in one piece below this much work, ``B x rows``: 8 surveillance envs (73 rows,
#: ~2.9 us of shield each), 2 swarm20 envs (370 rows).
MIN_WORK = 512

_SAMPLES: list[tuple[float, float]] = []


def _cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system


def own_load(horizon: float = 60.0) -> float:
    """CPU use of this process in cores (every thread, numba's included) over about the
    last ``horizon`` seconds (the 1-minute load average's), from samples taken at each
    call and at import; 1.0 (the calling thread) until a second has passed.
    """
    now, cpu = time.monotonic(), _cpu_seconds()
    _SAMPLES.append((now, cpu))
    while len(_SAMPLES) > 2 and now - _SAMPLES[1][0] >= horizon:
        del _SAMPLES[0]
    t0, c0 = _SAMPLES[0]
    return 1.0 if now - t0 < 1.0 else max(0.0, (cpu - c0) / (now - t0))


def other_load(window: float = 0.1) -> float | None:
    """Cores the other processes keep busy now: the machine's busy time in
    ``/proc/stat`` over ``window`` seconds, less this process's (None where there is no
    ``/proc/stat``). Unlike the 1-minute load average it does not lag: a process that
    ended a second ago is not counted. Kept for 5 s (a batched env and its shield ask
    together).
    """
    now = time.monotonic()
    if _OTHER and now - _OTHER[0] < 5.0:
        return _OTHER[1]
    try:
        hz = float(os.sysconf("SC_CLK_TCK"))
        b0, c0, t0 = _busy_ticks(), _cpu_seconds(), time.monotonic()
        time.sleep(window)
        b1, c1, t1 = _busy_ticks(), _cpu_seconds(), time.monotonic()
    except (OSError, ValueError, IndexError):
        return None
    other = max(0.0, ((b1 - b0) / hz - (c1 - c0)) / max(t1 - t0, 1e-9))
    _OTHER[:] = [time.monotonic(), other]
    return other


def _busy_ticks() -> int:
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
    return sum(v) - v[3] - v[4]  # (user .. steal, less idle and iowait)


_OTHER: list[float] = []


def auto_threads(load: float, cpus: int, cap: int = 8, own: float = 1.0) -> int:
    """Threads for a batch when ``CBF_ENVS_THREADS`` is unset: the cores the other
    processes leave free, ``cpus - (load - own)`` (``load`` the 1-minute load average,
    which counts this process's own ``own`` busy threads too), within
    ``[1, min(cpus, cap)]``. On this project's shared 2-core machine the second thread
    gained 1.4-2.2x with the machine quiet and lost 10-40 % at load 3-5
    (``docs/notes/vecspeed.md``, ``docs/notes/vecthreads.md``).
    """
    other = max(0.0, float(load) - float(own))
    free = int(round(float(cpus) - other))
    return max(1, min(int(cpus), int(cap), free))


def default_chunks(B: int, default: int | None = None, rows: int | None = None) -> int:
    """Pieces for a batch of ``B``: ``CBF_ENVS_THREADS`` (a whole number >= 1), else
    ``default``, else :func:`auto_threads` at what the other processes use now
    (:func:`other_load`; without ``/proc/stat`` the load average less this process's
    own, :func:`own_load`); capped by the CPU count;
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
            other = other_load()
            want = (auto_threads(os.getloadavg()[0], cpus, own=own_load()) if other is None
                    else auto_threads(other, cpus, own=0.0))
        except OSError:  # (no load average on this platform)
            want = 1
    return max(1, min(cpus, want))


def pieces(chunks: int) -> int:
    """How many pieces a batched kernel call may run in: ``chunks`` (at most numba's
    thread count), or 1 where numba's threads should not start: without the compiled
    kernels; on numba's ``workqueue`` layer (no OpenMP or TBB found: a launch costs
    ~150 us and two Python threads launching at once would abort the process); in a
    process forked from one that already ran the ``omp`` layer (GNU OpenMP is not
    fork-safe: numba would end the child).
    """
    global _LAUNCH_PID
    if not _POOL_STARTED:  # (a batched kernel is called next: numba would start its pool)
        start_pool()
    n = int(chunks)
    if n <= 1:
        return 1
    ok = _VERDICT.get(os.getpid())  # (known once the first launch chose numba's layer)
    if ok is None:
        ok = _parallel_ok()
    if not ok:
        return 1
    if _LAUNCH_PID is None:
        _LAUNCH_PID = os.getpid()
    return min(n, _max_threads())


def start_pool() -> None:
    """Start numba's thread pool now (once; :func:`pieces` calls it before the first
    batched kernel), keeping this thread's OpenMP thread count as it was. A forked child
    inherits the started pool and the count, so it has nothing to do.

    numba's ``omp`` layer sets that count (``omp_set_num_threads``) to its own thread
    count when it starts its pool, at the first call of any ``parallel=True`` kernel,
    even one that then runs serially. PyTorch on the same GNU OpenMP reads the same
    count, so ``torch.set_num_threads(1)`` (what ``cbf-envs train`` sets for its small
    MLPs) silently became 2 at the first batched ``reset``: every PPO update then ran on
    two threads that met at a barrier after each small op: 11x slower training here
    (``docs/notes/vecthreads.md``). numba's own calls name their thread count, so they
    do not need it. Without the compiled kernels, or without ``/proc/self/maps`` to find
    the OpenMP libraries loaded, only numba's pool is started.
    """
    global _POOL_STARTED
    if _POOL_STARTED:
        return
    _POOL_STARTED = True
    from shields import jit

    if not jit.ENABLED:
        return
    from numba.np.ufunc import parallel

    kept = [(lib, lib.omp_get_max_threads()) for lib in _openmp_libs()]
    parallel._launch_threads()
    for lib, n in kept:
        if lib.omp_get_max_threads() != n:
            lib.omp_set_num_threads(n)


def _openmp_libs() -> list:
    """The OpenMP runtimes mapped into this process (``ctypes`` handles of the loaded
    ``libgomp``/``libomp``/``libiomp`` files; PyTorch wheels bring their own), [] where
    ``/proc/self/maps`` cannot be read.
    """
    import ctypes

    try:
        with open("/proc/self/maps") as f:
            paths = {c[5].strip() for c in (line.split(None, 5) for line in f) if len(c) == 6}
    except OSError:
        return []
    libs = []
    for path in sorted(paths):
        name = os.path.basename(path)
        if not name.startswith(("libgomp", "libomp", "libiomp")) or ".so" not in name:
            continue
        try:
            lib = ctypes.CDLL(path)
            lib.omp_get_max_threads.restype = ctypes.c_int
            lib.omp_set_num_threads.argtypes = [ctypes.c_int]
        except (OSError, AttributeError):
            continue
        libs.append(lib)
    return libs


def _parallel_ok() -> bool:
    """:func:`pieces`' test (kept per process in ``_VERDICT`` once the layer is known)."""
    from shields import jit

    if not jit.ENABLED:
        return False
    if _LAUNCH_PID is None:  # (no launch yet: numba picks its layer at the first)
        return True
    import numba

    try:
        layer = numba.threading_layer()
    except ValueError:  # (the first launch has not finished)
        return True
    ok = layer != "workqueue" and (layer != "omp" or _LAUNCH_PID == os.getpid())
    _VERDICT[os.getpid()] = ok
    return ok


def _max_threads() -> int:
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


class Watch:
    """Watches the parallel calls of one batched env (or shield) against a serial one
    and steps serially for a while when the threads do not pay: numba's threads split a
    batch statically, so a thread that another process keeps off its core holds the
    whole call up (with both cores busy elsewhere, 64 surveillance envs took 10x the
    serial time on average; ``docs/notes/vecthreads.md``). The load is read when the env
    is built (:func:`default_chunks`); this covers the load that comes later.

    ``n = watch.pieces(chunks)`` before a call, ``watch.record(seconds, n)`` after it.
    Every :attr:`EVERY` parallel calls, one call runs serially (a probe of what the same
    work costs now). A window loses when its parallel calls took longer on average than
    the probe; after two losing windows in a row (one can be a quiet machine's odd
    interruption) the env steps serially for ``backoff``
    seconds (10 s, doubled at every trip in a row up to 5 min, back to 10 s after a
    window the threads win). The first 4 calls, which load the kernels, are not judged.
    ``trips`` counts the serial spells, ``serial`` the calls it made serial (a benchmark
    reads them: a spell explains a figure near the one-thread one). The result of a step
    does not depend on it.
    """

    EVERY = 64
    __slots__ = ("times", "skip", "probing", "lost", "until", "backoff", "trips", "serial")

    def __init__(self) -> None:
        self.times: list[float] = []
        self.skip = 4
        self.probing = False
        self.lost = 0
        self.until = 0.0
        self.backoff = 10.0
        self.trips = 0  # serial spells so far
        self.serial = 0  # calls it made serial (probes and spells), so far

    def pieces(self, chunks: int) -> int:
        """The pieces for the next call (:func:`pieces`; 1 for a probe or a serial spell)."""
        if chunks <= 1:
            return 1
        if self.until:
            if time.monotonic() < self.until:
                self.serial += 1
                return 1
            self.until = 0.0
        if len(self.times) >= self.EVERY:
            self.probing = True
            self.serial += 1
            return 1
        return pieces(chunks)

    def record(self, seconds: float, n: int) -> None:
        """Note a call of ``n`` pieces that took ``seconds``."""
        if n > 1:
            if self.skip:
                self.skip -= 1
            else:
                self.times.append(seconds)
            return
        if not self.probing:
            return
        mean = sum(self.times) / max(len(self.times), 1)
        self.probing, self.times = False, []
        if mean <= seconds:  # (the threads won)
            self.lost, self.backoff = 0, 10.0
            return
        self.lost += 1
        if self.lost >= 2:
            self.lost = 0
            self.trips += 1
            self.until = time.monotonic() + self.backoff
            self.backoff = min(2.0 * self.backoff, 300.0)


#: Whether :func:`start_pool` ran (in this process or in the parent it was forked from).
_POOL_STARTED = False
#: The process that first ran a batched kernel on numba's threads (see :func:`pieces`).
_LAUNCH_PID: int | None = None
#: Per process id, whether its batched kernels may use numba's threads.
_VERDICT: dict[int, bool] = {}


own_load()  # (the first sample: this process's CPU time at import)
