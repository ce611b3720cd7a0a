"""``cbf-envs bench --against OLD.json``: this run's single-env figures against an earlier
run's, so "no regression beyond 10 %" is a check the bench makes, not a reading by hand.

Compared: the step and shield times of every scenario both runs measured
(``<s>.raw_env_step_us``, ``.shielded_env_step_us``, ``.shield_us``,
``.shield_filter_us``, ``.alg2_control_us``; their ``.median``) and the shield's own QP
path (``solver.fast_path.solve_us.median``). Each gets ``against.<key>.ratio`` (this run
over the old one: > 1 is slower).

A shared machine changes speed between runs (this project's has swung by 1.4-2x within
minutes), so the ratios are also divided by the machine's own: ``against.machine_ratio``,
the median ratio of the QP solvers this project does not build (every backend of
``solver.*``: DAQP and PIQP directly, cvxopt, DAQP, PIQP and quadprog through qpsolvers,
on the same instances in both runs; the median, as one of them can be off: the direct
DAQP and PIQP figures have read 9 and 19 us in runs minutes apart, the others within
10 %). A figure regresses when
its ``against.<key>.normalised`` ratio exceeds ``1 + tolerance`` (default 0.10);
``against.regressions`` counts them and ``against.regressed`` names them. The
normalisation assumes the machine slowed every code alike; the raw ratios are reported
next to it. ``cbf-envs bench --against`` exits 1 when a figure regressed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["load_reference", "compare", "machine_keys", "FIGURES"]

#: The per-scenario figures compared (``<scenario>.<figure>.median``).
FIGURES = ("raw_env_step_us", "shielded_env_step_us", "shield_us", "shield_filter_us",
           "alg2_control_us")
#: Code this project does not build, timed on the same QPs in every run: how fast the
#: machine is (``solver.<backend>.solve_us.median`` of every backend but ``fast_path``,
#: the shield's own path).
MACHINE_PREFIX, MACHINE_SUFFIX = "solver.", ".solve_us.median"


def machine_keys(res: dict) -> list[str]:
    """The figures of :data:`MACHINE_PREFIX` ... :data:`MACHINE_SUFFIX` in ``res``."""
    return [k for k in res if k.startswith(MACHINE_PREFIX) and k.endswith(MACHINE_SUFFIX)
            and k != "solver.fast_path.solve_us.median"]


def load_reference(path: str | Path) -> dict:
    """The JSON of an earlier ``cbf-envs bench --json`` run; ValueError naming what is
    wrong (no such file, not JSON, not a bench run's figures) and how to make one.
    """
    p = Path(path)
    how = "write one with: cbf-envs bench --json > old.json"
    try:
        text = p.read_text()
    except OSError as e:
        raise ValueError(f"--against {path}: cannot read it ({e.strerror}); {how}") from None
    try:
        old = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--against {path}: not JSON ({e.msg} at line {e.lineno}); "
                         f"{how}") from None
    if not isinstance(old, dict) or not _keys(old):
        raise ValueError(f"--against {path}: no single-env figures of cbf-envs bench in it "
                         f"(no '<scenario>.raw_env_step_us.median'); {how}")
    return old


def _keys(res: dict) -> list[str]:
    keys = [k for k in res if k.count(".") == 2 and k.endswith(".median")
            and k.split(".")[1] in FIGURES]
    return keys + [k for k in ("solver.fast_path.solve_us.median",) if k in res]


def _ratio(new: dict, old: dict, key: str) -> float | None:
    a, b = new.get(key), old.get(key)
    if not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in (a, b)):
        return None
    return float(a) / float(b)


def compare(new: dict, old: dict, tolerance: float = 0.10) -> dict:
    """The ``against.*`` keys (see the module docstring) of ``new`` against ``old``."""
    out: dict = {"against.commit": old.get("commit", "unknown"),
                 "against.tolerance": float(tolerance)}
    machine = [r for r in (_ratio(new, old, k) for k in machine_keys(new)) if r is not None]
    m = float(np.median(machine)) if machine else 1.0
    out["against.machine_ratio"] = m
    out["against.machine_figures"] = len(machine)
    bad = []
    for key in _keys(new):
        r = _ratio(new, old, key)
        if r is None:
            continue
        name = key[: -len(".median")]
        out[f"against.{name}.ratio"] = r
        out[f"against.{name}.normalised"] = r / m
        if r / m > 1.0 + tolerance:
            bad.append(name)
    out["against.regressions"] = len(bad)
    out["against.regressed"] = ", ".join(bad)
    return out
