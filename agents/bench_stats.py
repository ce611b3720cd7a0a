"""How a timing series becomes the bench's figures (:func:`_stats`), and what machine
and commit measured them (:func:`_machine`).
"""

from __future__ import annotations

import os
import platform
import subprocess

import numpy as np

CHUNKS = 5  # a timing series is cut into this many consecutive chunks (see _stats)


def _stats(key: str, seconds, out: dict) -> None:
    """``key.median``: the lowest of the medians of :data:`CHUNKS` consecutive chunks of
    the series (like ``timeit``'s best of repeats: on a shared machine a burst of other
    load inflates a chunk, never deflates one); ``key.median_all``: the median of every
    sample; ``key.p99``: the 99th percentile of every sample. Microseconds.
    """
    a = np.asarray(seconds, dtype=float) * 1e6
    if not len(a):
        out[f"{key}.median"] = out[f"{key}.median_all"] = out[f"{key}.p99"] = float("nan")
        return
    chunks = [c for c in np.array_split(a, min(CHUNKS, len(a))) if len(c)]
    out[f"{key}.median"] = float(min(np.median(c) for c in chunks))
    out[f"{key}.median_all"] = float(np.median(a))
    out[f"{key}.p99"] = float(np.percentile(a, 99))


def _machine() -> dict:
    out = {}
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    out["machine.cpu"] = cpu
    out["machine.cores"] = os.cpu_count() or 0
    out["machine.python"] = platform.python_version()
    out["machine.numpy"] = np.__version__
    from shields import jit

    out["machine.jit"] = bool(jit.ENABLED)  # the shields.jit kernels (NUMBA_DISABLE_JIT=1: off)
    for mod in ("numba", "daqp", "piqp", "qpsolvers", "quadprog", "cvxopt", "gymnasium"):
        try:
            from importlib.metadata import version

            out[f"machine.{mod}"] = version(mod)
        except Exception:  # not installed
            out[f"machine.{mod}"] = ""
    try:
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        out["commit"] = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5,
        ).stdout.strip()
        dirty = subprocess.run(  # the measured code only (not e.g. docs/bench.json)
            ["git", "status", "--porcelain", "--untracked-files=no", "--",
             "shields", "cbf_envs", "agents", "pyproject.toml"], cwd=root,
            capture_output=True, text=True, timeout=5,
        ).stdout.strip()
        out["commit_dirty"] = bool(dirty)  # uncommitted changes to the measured code
    except Exception:
        out["commit"] = ""
    return out

