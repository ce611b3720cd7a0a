"""Compiled kernels of the hot path (numba): the one implementation of each stage.

On teams of a few robots the shield's and the env's work is a few dozen numbers, and
numpy's cost is per call (0.3-1 us), not per entry: a step made of forty numpy calls
costs forty calls. The kernels here do one such stage in one call of compiled code:

* :func:`table_fill` -- every row of a :class:`shields.fast.RowSet` (its row table:
  quadratic rows on the compact form, any other shape's rows through its point kernel,
  in the same call; :mod:`shields.rowkernels`), writing the gradients into the QP's
  matrix in place (:func:`rows_eval` / :func:`rows_fill` / :func:`rows_fill_metric`:
  the compact form alone);
* :func:`shield_fill_table` -- the rows
  and bounds of :meth:`shields.problem.Problem.fill` (its inputs: a :class:`FillTables`
  bundle and the row table's point rows), :func:`body_fill` (a :class:`BodyRows`
  bundle), :func:`zcbf_rhs`, :func:`goal_reach`;
* :func:`prefilter` / :func:`residual` -- :meth:`shields.problem.Problem.solve`'s first
  tries: ``u_ref`` itself, the projection onto the one violated row or onto the box,
  each checked against the stacked rows, on compressed rows (the single shield's dense
  matrix through :func:`dense_pattern`; the batched shield's sparsity pattern: the same
  compiled functions);
* :func:`table_crossed` (:func:`crossed`: the compact form alone) -- the pre-filter
  check of :meth:`shields.shield.CBFQP.would_violate`;
* :func:`clip_saturate`, :func:`gauges`, :func:`unicycle_advance`, :func:`nid_points`
  -- the input limits and the unicycle's exact step (:mod:`shields.dynamics`);
* :func:`table_values_metric` (:func:`rows_values_metric`) -- every row's value and
  metric at once (an environment's evaluation of its propositions);
* :func:`all_finite`.

The kernels live in one module per concept and are re-exported here (call them as
``jit.<kernel>``): :mod:`shields.rowkernels` (barrier rows), :mod:`shields.fillkernels`
(the QP fill), :mod:`shields.qpkernels` (the QP's first tries),
:mod:`shields.dynkernels` (input limits and the unicycle).

:func:`kernel` is the decorator, for kernels of the layers above (an environment's
observation, say).

**Named bundles.** A kernel with many constant inputs reads them from a ``NamedTuple``
of arrays (:class:`FillTables`, :class:`BodyRows`; ``cbf_envs.kernels.ObsPlan``): the
bundle kernel (:func:`_fill_shield`, :func:`fill_body`) is the implementation, and a thin
compiled wrapper (:func:`shield_fill_table`, :func:`body_fill`) takes the bundle's fields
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

**The disk cache covers the kernels a kernel calls.** numba keys a cached kernel on its
own file only, so after an edit of a kernel it inlines from another file (say
``cbf_envs/kernels.py``, inlined into ``cbf_envs/vector_kernels.py``'s step) it kept
serving the old machine code, silently. :func:`kernel` adds a hash of every source file
of ``shields`` and ``cbf_envs`` (:func:`sources_stamp`) to the cache's key, so any edit
of them recompiles (``tests/test_jit_cache.py``).
"""

from __future__ import annotations

import functools
import hashlib
import os
import warnings

__all__ = ["ENABLED", "kernel", "rows_eval", "rows_fill", "rows_fill_metric",
           "rows_values_metric", "residual", "prefilter", "dense_pattern",
           "crossed",
           "all_finite", "clip_saturate", "gauges", "unicycle_advance", "nid_points",
           "head_write", "head_gauge", "body_fill", "head_fill", "goal_reach", "zcbf_rhs",
           "FillTables", "BodyRows", "fill_body", "table_fill",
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


def _numba_prange():
    """The ``prange`` of numba (the parallel loop of the batched launchers); ``range``
    without numba (a Robotarium bundle).
    """
    try:
        from numba import prange as p
    except ImportError:  # pragma: no cover - numba is a dependency (not on a Robotarium)
        return range
    return p


prange = _numba_prange()
#: Whether the kernels are compiled (False with ``NUMBA_DISABLE_JIT=1`` or without
#: numba: the same functions then run as Python). The batched env and shield read it
#: for their thread count (one thread without it); a RowSet built without it calls its
#: kernels' Python functions (the same code).
ENABLED: bool = _compiled


def kernel(f=None, *, counted=True, **options):
    """``numba.njit(cache=True)`` (without the disk cache where numba finds no writable
    place for it); the plain function without numba. ``NUMBA_DISABLE_JIT=1``: numba
    itself returns the plain function.

    ``counted=False`` compiles the kernel without numba's reference counting (its
    runtime's atomic ``NRT_incref`` / ``NRT_decref`` on every array view and every array
    passed to an inlined step): for the batched loops over envs, where they were 26 % of
    surveillance's B = 1024 env step and 23 % of the shielded one (perf). Such a kernel
    must not allocate (numba refuses to compile ``np.empty`` there), nor may the kernels
    compiled for it (they inherit the setting: numba's ``nrt`` flag); its caller
    allocates the scratch and holds every array for the call
    (:func:`cbf_envs.vector_kernels.step_range`, :func:`shields.batch_kernel.shield_range`).
    """
    if f is None:  # @kernel(inline="always") and the like: numba.njit options
        return lambda g: kernel(g, counted=counted, **options)
    if _njit is None:
        return f
    if not counted:
        options["_nrt"] = False
    try:
        d = _njit(cache=True, nogil=True, error_model="numpy", **options)(f)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return _njit(nogil=True, error_model="numpy", **options)(f)
    cache = getattr(getattr(d, "_cache", None), "_cache_file", None)
    if hasattr(cache, "_source_stamp"):  # (numba's own stamp: the kernel's file alone)
        cache._source_stamp = (cache._source_stamp, sources_stamp())
    return d


@functools.cache
def sources_stamp() -> str:
    """sha256 of every ``.py`` file of the ``shields`` and ``cbf_envs`` packages (paths
    and contents), computed once per process: part of every cached kernel's key.
    """
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    paths = []
    for pkg in ("shields", "cbf_envs"):
        for top, dirs, files in os.walk(os.path.join(root, pkg)):
            dirs[:] = [d for d in dirs if d != "__pycache__"]
            paths += [os.path.join(top, f) for f in files if f.endswith(".py")]
    h = hashlib.sha256()
    for path in sorted(paths):
        h.update(os.path.relpath(path, root).encode())
        with open(path, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()


# -- the kernels, one module per concept (each imports kernel, above) ---------------------
from shields.crosskernels import (  # noqa: E402  (the pre-filter cost: a row crossed)
    crossed,
    table_crossed,
)
from shields.dynkernels import (  # noqa: E402  (input limits, saturation, the unicycle)
    _gauge,  # noqa: F401  (private names: importable from here as before)
    clip_saturate,
    gauges,
    goal_reach,
    head_gauge,
    head_write,
    nid_points,
    unicycle_advance,
)
from shields.fillkernels import (  # noqa: E402  (the shield's QP fill)
    BodyRows,
    FillTables,
    _class_k,  # noqa: F401
    _fill_shield,  # noqa: F401
    body_fill,
    fill_body,
    head_fill,
    shield_fill_table,
    zcbf_rhs,
)
from shields.qpkernels import (  # noqa: E402  (QP first tries, on compressed rows)
    all_finite,
    dense_pattern,
    prefilter,
    residual,
)
from shields.rowkernels import (  # noqa: E402  (barrier rows: the row table, any shape)
    _fill,  # noqa: F401
    rows_eval,
    rows_fill,
    rows_fill_metric,
    rows_values_metric,
    table_fill,
    table_values_metric,
)
