"""The Robotarium figures of docs/notes/robotarium.md: every unicycle built-in, each policy,
3000 steps on the exact plant and on rps; rps's error counts, the drift between the
plants, and the task results (prefix step, suffix cycles, cost) on both.

``python scripts/robotarium_table.py [--steps 3000] [--limits ideal robotarium]
[--json FILE]`` (needs rps: ``pip install -e '.[robotarium]'``): each built-in
with ``limits = "ideal"`` (the old limits) and ``"robotarium"`` (shields.dynamics). Also counts
collisions by the current upstream simulator's rule (centres offset 0.025 m along the
heading, 0.135 m), which the PyPI release 0.0.0 does not use yet.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

import cbf_envs
from agents.cli import _toml, run_scenario
from agents.export import _scenario_data
from cbf_envs.scenario import load_scenario

RUNS = (("baseline", False), ("greedy", True), ("greedy-lookahead", True), ("random", True))


def upstream_collisions(states: np.ndarray, offset: float = 0.025, dist: float = 0.135) -> int:
    """Steps (of the states before each rps step) with a collision by upstream's rule."""
    c = states[:-1, :, :2] + offset * np.stack(
        [np.cos(states[:-1, :, 2]), np.sin(states[:-1, :, 2])], axis=-1)
    n = c.shape[1]
    hit = np.zeros(len(c), dtype=bool)
    for i in range(n):
        for j in range(i + 1, n):
            hit |= np.linalg.norm(c[:, i] - c[:, j], axis=1) <= dist
    return int(hit.sum())


def main() -> None:
    """Run the table."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--limits", nargs="+", default=["ideal", "robotarium"],
                    choices=["ideal", "robotarium"])
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rows = []
    tmp = Path(tempfile.mkdtemp())
    for sc in cbf_envs.builtin_scenarios():
        if load_scenario(sc).dynamics_kind != "unicycle":
            continue
        for limits, (pol, sh) in ((lim, r) for lim in args.limits for r in RUNS):
            data = _scenario_data(load_scenario(sc))
            data["limits"] = limits
            path = tmp / f"{sc}_{limits}.toml"
            path.write_text("\n".join(_toml(data)) + "\n")
            row = {"scenario": sc, "limits": limits, "policy": pol + (" + shield" if sh else "")}
            for plant in ("exact", "robotarium"):
                res = run_scenario(str(path), pol, sh, steps=args.steps, plant=plant)
                rep = res["report"]
                row[plant] = {"prefix_done_step": rep.prefix_done_step, "cycles": rep.cycles,
                              "cost": res["cost"]}
                if plant == "robotarium":
                    row[plant]["robotarium_errors"] = res["robotarium_errors"]
                    row[plant]["upstream_collisions"] = upstream_collisions(
                        res["traj"]["states"])
                    row[plant]["drift_mm"] = {k: res["drift"][k] * 1e3 for k in ("mean", "max")}
            rows.append(row)
            e, x = row["robotarium"], row["exact"]
            print(f"{sc:13s} limits {limits:10s} {row['policy']:16s} "
                  f"rps errors {e['robotarium_errors']} "
                  f"(upstream collision rule: {e['upstream_collisions']}); "
                  f"prefix {x['prefix_done_step']} -> {e['prefix_done_step']}, "
                  f"cycles {x['cycles']} -> {e['cycles']}, cost {x['cost']:g} -> {e['cost']:g}; "
                  f"drift mean {e['drift_mm']['mean']:.4f} mm, max {e['drift_mm']['max']:.4f} mm")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
