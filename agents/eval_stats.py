"""The statistics and the table of :mod:`agents.evaluate`: Student-t intervals of the
numeric metrics, Wilson intervals of the rates (:func:`summarize`), and the Markdown
table that compares results (:func:`format_table`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

_CONFIDENCE = 0.95


def t_interval(values, confidence: float = _CONFIDENCE) -> dict[str, Any]:
    """Mean, median and Student-t interval (``scipy.stats.t``) of ``values``; ``None``
    entries are dropped.

    With one value (or none) the interval is that value (or None): no spread is known;
    with no spread at all it is the mean.
    """
    from scipy import stats

    x = np.asarray([v for v in values if v is not None], dtype=float)
    n = len(x)
    if n == 0:
        return {"mean": None, "median": None, "lo": None, "hi": None, "n": 0, "method": "t"}
    m, med = float(x.mean()), float(np.median(x))
    sd = float(x.std(ddof=1)) if n > 1 else 0.0
    if n == 1 or sd == 0.0:
        return {"mean": m, "median": med, "lo": m, "hi": m, "n": n, "method": "t"}
    lo, hi = stats.t.interval(confidence, n - 1, loc=m, scale=sd / math.sqrt(n))
    return {"mean": m, "median": med, "lo": float(lo), "hi": float(hi), "n": n, "method": "t"}


def wilson_interval(successes: int, n: int, confidence: float = _CONFIDENCE) -> dict[str, Any]:
    """Rate ``successes / n`` and its Wilson score interval
    (``scipy.stats.binomtest(...).proportion_ci(method="wilson")``).
    """
    from scipy import stats

    if n == 0:
        return {"mean": None, "lo": None, "hi": None, "n": 0, "method": "wilson"}
    ci = stats.binomtest(int(successes), int(n)).proportion_ci(confidence, method="wilson")
    return {"mean": successes / n, "lo": max(0.0, float(ci.low)), "hi": min(1.0, float(ci.high)),
            "n": n, "method": "wilson"}


_NUMERIC = ("final_stage", "cycles", "steps_to_prefix", "cost", "collisions", "effort",
            "intervention_rate", "mean_correction", "relaxed", "fallback", "infeasible",
            "return", "steps")


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Means with 95 % t-intervals and rates with 95 % Wilson intervals (docstring)."""
    n = len(rows)
    out: dict[str, Any] = {"episodes": n}
    for key in _NUMERIC:
        if rows and key in rows[0]:
            out[key] = t_interval([r[key] for r in rows])
    flags = {
        "prefix_done": [r["prefix_done"] for r in rows],
        "stalled": [r["stalled"] for r in rows],
        "any_cost": [r["cost"] > 0 for r in rows],
    }
    if rows and "infeasible" in rows[0]:
        flags["any_infeasible"] = [r["infeasible"] > 0 for r in rows]
        flags["deadlock_or_infeasible"] = [
            r["infeasible"] > 0 or r["stalled"] for r in rows
        ]
    if rows and "success" in rows[0]:
        flags["success"] = [r["success"] for r in rows]
    for key, v in flags.items():
        out[key + "_rate"] = wilson_interval(int(sum(v)), n)
    return out


# -- the table ---------------------------------------------------------------------------
def _fmt(s: dict | None, digits: int = 2, pct: bool = False) -> str:
    if not s or s.get("mean") is None:
        return "-"
    f = 100.0 if pct else 1.0
    tiny = 0.5 * 10.0**-digits  # so that -0.001 prints as 0.0, not -0.0
    m, lo, hi = (0.0 if abs(v * f) < tiny else v * f for v in (s["mean"], s["lo"], s["hi"]))
    spec = f".{digits}f" if abs(m) < 1e4 else ".3g"
    if s["n"] <= 1 or abs(hi - lo) < 10 ** -(digits + 1):
        return f"{m:{spec}}"
    return f"{m:{spec}} [{lo:{spec}}, {hi:{spec}}]"


def format_table(results: list[dict[str, Any]]) -> str:
    """A Markdown table comparing evaluation results (mean [95 % interval])."""
    head = ("scenario", "policy", "shield", "ep", "prefix done %", "success %", "final stage",
            "cycles",
            "steps to prefix", "cost", "collisions", "interv. %", "corr. m/s",
            "effort (m/s)^2", "stall %", "QP not hard %")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for res in results:
        s = res["summary"]
        pol = str(res["policy"])
        if pol.endswith(".zip"):
            pol = Path(pol).parent.name or Path(pol).name
            if not res.get("deterministic", True):
                pol += " (stochastic)"
        cells = (
            str(res["scenario"]), pol, "yes" if res["shield"] else "no", str(s["episodes"]),
            _fmt(s.get("prefix_done_rate"), 0, pct=True), _fmt(s.get("success_rate"), 0, pct=True),
            _fmt(s.get("final_stage"), 1),
            _fmt(s.get("cycles"), 1),
            _fmt(s.get("steps_to_prefix"), 0), _fmt(s.get("cost"), 1),
            _fmt(s.get("collisions"), 1), _fmt(s.get("intervention_rate"), 1, pct=True),
            _fmt(s.get("mean_correction"), 3), _fmt(s.get("effort"), 4),
            _fmt(s.get("stalled_rate"), 0, pct=True),
            _fmt(s.get("any_infeasible_rate"), 0, pct=True),
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
