"""RLlib training's bookkeeping: the :class:`SafetyMetrics` callback and the per-iteration
rows, TensorBoard scalars and ``metrics.json`` summary of :func:`agents.rllib.train`.

:class:`SafetyMetrics` (an ``RLlibCallback``) sums, per episode, ``info["cost"]``, the
shield's interventions and relaxed / braking steps, and records the lasso progress at
the end; the env runners' means land in each result under ``env_runners/cbf/...``.
Ray is never imported here at module level (the callback's base class is looked up
lazily and is ``object`` without Ray).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


# -- callback ----------------------------------------------------------------------------
def _callback_base():
    try:
        from ray.rllib.callbacks.callbacks import RLlibCallback
    except ImportError:  # pragma: no cover - ray absent: the class is never used
        return object
    return RLlibCallback


class SafetyMetrics(_callback_base()):
    """Cost, shield use and lasso progress as RLlib custom metrics (``("cbf", key)``).

    Each env runner counts, over the steps it sampled since its last report
    (``on_sample_end``; summed over env runners, per iteration): ``steps``, ``cost``
    (sum of ``info["cost"]``), ``interventions`` (steps the shield changed the action),
    ``relaxed`` (steps with a relaxed safety row), ``fallback`` (steps on the braking
    rung), ``prefix_steps`` (steps with the prefix done) and ``stage_sum`` (sum of the
    objective index), with lifetime sums ``cost_total``, ``interventions_total`` and
    ``steps_total``. At each episode end (means over the last 100 episodes):
    ``episode_cost``, ``episode_interventions``, ``final_stage``, ``prefix_done``
    (0/1), ``cycles``; ``episodes`` is a lifetime sum. :func:`train` derives
    ``intervention_rate``, ``stage`` (mean index) and ``prefix_rate`` per iteration.
    """

    _COUNTS = ("steps", "cost", "interventions", "relaxed", "fallback", "prefix_steps",
               "stage_sum")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._window = dict.fromkeys(self._COUNTS, 0.0)

    def on_episode_start(self, *, episode, **kwargs):
        episode.custom_data["cbf"] = {"cost": 0.0, "interventions": 0}

    def on_episode_step(self, *, episode, **kwargs):
        info = _team_info(episode)
        if info is None:
            return
        w = self._window
        cost = float(info.get("cost", 0.0))
        sh = info.get("shield")
        hit = int(bool(sh["intervened"])) if sh is not None else 0
        w["steps"] += 1
        w["cost"] += cost
        w["interventions"] += hit
        if sh is not None:
            w["relaxed"] += int(float(sh["slack"]) > 0)
            w["fallback"] += int(bool(sh["fallback"]))
        w["prefix_steps"] += int(bool(info.get("prefix_done", False)))
        w["stage_sum"] += float(info.get("stage", 0))
        acc = episode.custom_data.setdefault("cbf", {"cost": 0.0, "interventions": 0})
        acc["cost"] += cost
        acc["interventions"] += hit
        acc["last"] = {k: info[k] for k in ("stage", "prefix_done", "cycles") if k in info}

    def on_episode_end(self, *, episode, metrics_logger=None, **kwargs):
        acc = episode.custom_data.get("cbf")
        if acc is None or metrics_logger is None:
            return
        last = acc.get("last", {})
        values = {
            "episode_cost": acc["cost"], "episode_interventions": acc["interventions"],
            "final_stage": float(last.get("stage", 0)),
            "prefix_done": float(bool(last.get("prefix_done", False))),
            "cycles": float(last.get("cycles", 0)),
        }
        for k, v in values.items():
            metrics_logger.log_value(("cbf", k), float(v), reduce="mean", window=100)
        metrics_logger.log_value(("cbf", "episodes"), 1, reduce="lifetime_sum")

    def on_sample_end(self, *, metrics_logger=None, **kwargs):
        if metrics_logger is None:
            return
        w, self._window = self._window, dict.fromkeys(self._COUNTS, 0.0)
        for k, v in w.items():
            metrics_logger.log_value(("cbf", k), float(v), reduce="sum")
        for k in ("cost", "interventions", "steps"):
            metrics_logger.log_value(("cbf", f"{k}_total"), float(w[k]), reduce="lifetime_sum")


def _team_info(episode) -> dict | None:
    """The team's info of the last step (every agent carries the same joint info)."""
    infos = episode.get_infos(-1)
    for info in infos.values():
        if info:
            return info
    return None


def _gcs_address(ray) -> str | None:
    try:
        return ray.get_runtime_context().gcs_address
    except Exception:  # noqa: BLE001 - informational only
        return None


def _version(pkg: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return "not installed"


def _tb_writer(path: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard missing: metrics.json still has everything
        return None
    return SummaryWriter(str(path))


def _get(d: dict, *keys, default=None):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def _scalars(d: dict, prefix: str = ""):
    """Every finite numeric leaf of a result as ``(path/with/slashes, value)``."""
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _scalars(v, key + "/")
        elif isinstance(v, bool):
            continue
        elif isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(float(v)):
            yield key, float(v)


def _row(res: dict, steps: int, seconds: float) -> dict[str, Any]:
    er = res.get("env_runners", {})
    cbf = er.get("cbf", {})
    sampled = _get(er, "num_env_steps_sampled", default=None)
    row = {
        "iteration": int(res.get("training_iteration", 0)),
        "env_steps": steps,
        "seconds": seconds,
        "env_steps_this_iter": None if sampled is None else int(sampled),
        "episode_return_mean": er.get("episode_return_mean"),
        "episodes": cbf.get("episodes"),
    }
    row["env_steps_per_s"] = (row["env_steps_this_iter"] or 0) / seconds if seconds > 0 else 0.0
    n = cbf.get("steps") or 0
    for k in ("cost", "cost_total", "interventions", "interventions_total", "steps_total",
              "relaxed", "fallback", "episode_cost", "final_stage", "prefix_done", "cycles"):
        row[k] = cbf.get(k)
    for k, v in row.items():  # RLlib reports NaN for episode means when none ended
        if isinstance(v, float) and not math.isfinite(v):
            row[k] = None
    row["intervention_rate"] = cbf.get("interventions", 0) / n if n else None
    row["stage"] = cbf.get("stage_sum", 0) / n if n else None
    row["prefix_rate"] = cbf.get("prefix_steps", 0) / n if n else None
    return row


def _progress_line(row: dict) -> str:
    def f(v, spec=".3g"):
        return "-" if v is None else format(float(v), spec)

    return (f"iter {row['iteration']:3d}  env steps {row['env_steps']:8d}  "
            f"{row['seconds']:6.1f} s  {row['env_steps_per_s']:7.1f} steps/s  "
            f"return {f(row['episode_return_mean'])}  cost {f(row['cost'])}  "
            f"interv. {f(row['intervention_rate'])}  stage {f(row['stage'])}  "
            f"prefix {f(row['prefix_rate'])}  cycles {f(row['cycles'])}")


def _summary(history: list[dict], wall: float, steps: int) -> dict[str, Any]:
    last = history[-1] if history else {}
    return {
        "engine": "rllib",
        "timesteps": steps,
        "iterations": len(history),
        "wall_seconds": wall,
        "total_cost": last.get("cost_total") or 0.0,
        "interventions": last.get("interventions_total") or 0,
        "sampled_steps": last.get("steps_total") or 0,
        "episodes": last.get("episodes") or 0,
        "history": history,
    }
