"""Training curves from runs' ``metrics.json``: completion and cost against timesteps.

``python scripts/plot_curves.py OUT.png LABEL=RUN_DIR ...`` (matplotlib Agg). Panels:
prefix completion of the training episodes (fraction of the last 10 finished episodes),
mean objective index ``task/stage`` per logged window, and cumulative training cost
``safety/cost_total`` (symlog axis: a shielded run is the flat line at 0).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def main(argv: list[str]) -> None:
    """Plot the runs given as LABEL=RUN_DIR into OUT.png."""
    out, runs = argv[0], [a.split("=", 1) for a in argv[1:]]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for label, run in runs:
        m = json.loads((Path(run) / "metrics.json").read_text())
        eps = m["episode_log"]
        if eps:
            t = np.array([e["timesteps"] for e in eps])
            done = np.array([float(e["prefix_done"]) for e in eps])
            k = min(10, len(done))
            roll = np.convolve(done, np.ones(k) / k, mode="valid")
            axes[0].plot(t[k - 1:], roll, label=label)
        h = m["history"]
        t = np.array([r["timesteps"] for r in h])
        stage = np.array([r["task/stage"] for r in h])
        k = min(5, len(stage))
        axes[1].plot(t[k - 1:], np.convolve(stage, np.ones(k) / k, mode="valid"), label=label)
        axes[2].plot(t, [r["safety/cost_total"] for r in h], label=label,
                     ls="--" if "+shield" in label else "-")
    axes[0].set(title="prefix completed (training episodes, rolling 10)",
                xlabel="timesteps", ylabel="fraction", ylim=(-0.05, 1.05))
    axes[1].set(title="mean objective index (task/stage, rolling 5 logs)", xlabel="timesteps",
                ylabel="stage")
    axes[2].set(title="cumulative training cost (safety/cost_total)", xlabel="timesteps",
                ylabel="violated literals x steps")
    axes[2].set_yscale("symlog", linthresh=1.0)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1:])
