"""A figure of TrapLasso maps: regions, starts, the A* paths of the planner reference
and where greedy + shield ends up after ``--steps`` steps.

    python scripts/trap_figure.py --seeds 0:8 --out docs/notes/trap_maps.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cbf_envs.planner import plan_lasso  # noqa: E402
from cbf_envs.trap_maps import trap_scenario  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Draw the maps of ``--seeds`` into ``--out``."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0:8")
    p.add_argument("--difficulty", choices=["easy", "hard"], default="hard")
    p.add_argument("--steps", type=int, default=1500, help="greedy + shield steps drawn")
    p.add_argument("--out", default="trap_maps.png")
    a = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lo, hi = (int(v) for v in a.seeds.split(":"))
    seeds = list(range(lo, hi))
    cols = min(4, len(seeds))
    rows = (len(seeds) + cols - 1) // cols
    fig, axs = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.9 * rows), squeeze=False)
    for ax, k in zip(axs.ravel(), seeds, strict=False):
        sc = trap_scenario(np.random.default_rng(k), a.difficulty)
        _draw_regions(ax, sc)
        _draw_plans(ax, sc)
        _draw_greedy(ax, sc, a.steps)
        _frame(ax, sc, k)
    for ax in axs.ravel()[len(seeds):]:
        ax.axis("off")
    fig.suptitle(f"TrapLasso-v0 ({a.difficulty}): A* paths (blue r1, purple r2), "
                 f"greedy + shield for {a.steps} steps (dotted, x = end)", fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")
    return 0


def _draw_regions(ax, sc) -> None:
    """Unsafe regions red, goals green, every name but the walls'."""
    from matplotlib.patches import Circle, Ellipse

    for g, r in sc.regions.items():
        unsafe = g.startswith("W") or g == "O"
        col = "tab:red" if unsafe else "tab:green"
        if r.shape == "disc":
            ax.add_patch(Circle(r.center, r.radius, color=col, alpha=0.4, lw=0))
        else:
            ax.add_patch(Ellipse(r.center, 2 * r.axes[0], 2 * r.axes[1],
                                 angle=np.degrees(r.angle), color=col, alpha=0.4, lw=0))
        if not g.startswith("W"):
            ax.text(*r.center, g, ha="center", va="center", fontsize=7)


def _draw_plans(ax, sc) -> None:
    """The planner's A* paths of the prefix and one suffix cycle."""
    _, _, plans = plan_lasso(sc)
    for pl in plans:
        for r, path in pl.items():
            q = np.array(path)
            ax.plot(q[:, 0], q[:, 1], "-", color="tab:blue" if r == "r1" else "tab:purple",
                    lw=0.8)


def _draw_greedy(ax, sc, steps: int) -> None:
    """Greedy + shield for ``steps`` steps (dotted, x at the end) and the starts."""
    from agents import GreedyPolicy
    from cbf_envs.env import LassoEnv
    from shields.wrappers import ShieldWrapper

    env = ShieldWrapper(LassoEnv(sc))
    pol = GreedyPolicy(env)
    obs, _ = env.reset(seed=0)
    tr = [env.unwrapped.sim.points().copy()]
    for _ in range(steps):
        obs, *_ = env.step(pol.predict(obs)[0])
        tr.append(env.unwrapped.sim.points().copy())
    tr = np.array(tr)
    for i in range(sc.n):
        ax.plot(tr[:, i, 0], tr[:, i, 1], ":", color="k", lw=0.8)
        ax.plot(*tr[-1, i], "kx", ms=4)
    for name, s in zip(sc.robots, sc.starts, strict=True):
        ax.plot(*s[:2], "ko", ms=3)
        ax.text(s[0] + 0.04, s[1] + 0.04, name, fontsize=6)


def _frame(ax, sc, k: int) -> None:
    """The arena limits, no ticks, and a title with the task and the traps."""
    x0, x1, y0, y1 = sc.arena
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"seed {k}: {sc.spec_text.split(' & G (')[0]}\n"
                 f"{sc.description.split(': ', 1)[-1]}", fontsize=6)


if __name__ == "__main__":
    sys.exit(main())
