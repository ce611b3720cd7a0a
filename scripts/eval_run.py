"""Run :func:`agents.evaluate.evaluate` and write its JSON (used by ``scripts/results.sh``).

``python scripts/eval_run.py SCENARIO POLICY [--shield] --episodes K --seed S --json F
[--max-steps N] [--stochastic] [--env-kwargs JSON]``
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from agents.evaluate import evaluate, format_table


def main() -> None:
    """Parse the command line and run."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("scenario")
    ap.add_argument("policy")
    ap.add_argument("--shield", action=argparse.BooleanOptionalAction, default=False)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--stochastic", action="store_true")
    ap.add_argument("--env-kwargs", type=json.loads, default=None)
    ap.add_argument("--json", required=True)
    a = ap.parse_args()
    t0 = time.perf_counter()
    res = evaluate(a.scenario, a.policy, a.shield, episodes=a.episodes, seed=a.seed,
                   max_steps=a.max_steps, deterministic=not a.stochastic,
                   env_kwargs=a.env_kwargs)
    res["wall_seconds"] = time.perf_counter() - t0
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
    print(format_table([res]))
    print(f"{a.json}: {res['wall_seconds']:.0f} s")


if __name__ == "__main__":
    main()
