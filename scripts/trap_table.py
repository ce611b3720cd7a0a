"""The TrapLasso baseline table: stall, prefix, hard-rung exit and cost rates per policy.

Runs every baseline on the maps ``reset(seed=k)``, ``k`` in ``--seeds`` (default
0..99) of ``cbf_envs/TrapLasso-v0`` (unfiltered, ``check=False``), for at most
``--steps`` steps per map (an episode ends early once solved):

* ``alg2``: Algorithm 2 (``agents.LassoQPPolicy``) on the map as drawn (hard QP, then
  braking: the maps set ``[cbf] relax = false``);
* ``alg2-relaxed``: the same with the relaxed rung of eq. (14) allowed (``--relaxed``);
* ``greedy``: ``agents.GreedyPolicy`` through ``shields.ShieldWrapper``;
* ``planner``: ``cbf_envs.planner.PlannerPolicy`` (A* paths, waypoint nominal) through
  ``shields.ShieldWrapper``: the solvability reference;
* ``geodesic`` (on request, ``--policies ...,geodesic``): ``cbf_envs.geodesic.GeodesicPolicy``
  (full speed down each robot's geodesic field: map-aware, no joint plan) through
  ``shields.ShieldWrapper``.

Per map: *solved* = prefix done and (when the suffix has goals) one suffix cycle, with
zero cost; *stalled* = ``info["stalled"]`` at some step (no progress for
``stall_steps`` = 300 steps); *prefix* = prefix done; *not hard* = some step left the
hard QP (Algorithm 2's ``rung``, or the shield's ``info["shield"]["rung"]``);
*cost* = some step with ``cost > 0``; *fail* = stalled or prefix not done; *frozen* =
no robot ever got ``FROZEN`` = 5 cm from its start (e.g. Algorithm 2's hard QP is
infeasible from the first step: its goal row's rate conflicts with a wall's ZCBF row).
The split is accepted when both local baselines fail on at least half of the maps and
the planner reference solves at least 95 % with cost 0 (``accepted`` in the JSON).

    python scripts/trap_table.py --json docs/trap_table.json --md docs/trap_table.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cbf_envs  # noqa: E402,F401  (registers the ids)
from cbf_envs.env import LassoEnv  # noqa: E402
from cbf_envs.planner import PlannerPolicy  # noqa: E402
from shields.wrappers import ShieldWrapper  # noqa: E402

POLICIES = ("alg2", "greedy", "planner")  # the default set (acceptance needs all three)
EXTRA = ("geodesic",)
FROZEN = 0.05  # m: a run whose robots never get this far from their starts is "frozen"


def _make(name: str, sc):
    """(env, policy) of baseline ``name`` on scenario ``sc``."""
    from agents import GreedyPolicy, LassoQPPolicy

    if name == "alg2":
        env = LassoEnv(sc)
        return env, LassoQPPolicy(env)
    if name == "alg2-relaxed":
        env = LassoEnv(sc.with_cbf(relax=True))
        return env, LassoQPPolicy(env)
    env = ShieldWrapper(LassoEnv(sc))
    if name == "geodesic":
        from cbf_envs.geodesic import GeodesicPolicy

        return env, GeodesicPolicy(env)
    return env, (GreedyPolicy(env) if name == "greedy" else PlannerPolicy(env))


def run_map(name: str, sc, steps: int) -> dict:
    """One episode of baseline ``name`` on ``sc``: the per-map row (module docstring)."""
    env, pol = _make(name, sc)
    obs, info = env.reset(seed=0)
    task = env.unwrapped.sim.task
    need_cycle = any(o.gamma for o in task.lasso.suffix)
    stalled = cost = not_hard = False
    solved_at = None
    P0 = env.unwrapped.sim.points().copy()
    moved = 0.0
    t = 0
    for t in range(1, steps + 1):
        a, _ = pol.predict(obs)
        if name.startswith("alg2"):
            not_hard |= pol.controller.last.rung != "hard"
        obs, _, _, _, info = env.step(a)
        if "shield" in info:
            not_hard |= info["shield"]["rung"] != "hard"
        cost |= info["cost"] > 0
        stalled |= bool(info["stalled"])
        if moved < FROZEN:
            moved = max(moved, float(np.max(np.linalg.norm(env.unwrapped.sim.points() - P0,
                                                            axis=1))))
        if info["prefix_done"] and (info["cycles"] >= 1 or not need_cycle):
            solved_at = t
            break
    prefix = bool(info["prefix_done"])  # (trivially true for an empty prefix)
    return {
        "steps": t, "solved": solved_at is not None and not cost, "solved_at": solved_at,
        "stalled": bool(stalled), "prefix_done": prefix, "not_hard": bool(not_hard),
        "cost": bool(cost), "fail": bool(stalled or not prefix), "frozen": moved < FROZEN,
        "stage": int(info["stage"]), "cycles": int(info["cycles"]),
    }


def summarize(rows: list[dict]) -> dict:
    """Rates over the maps of one baseline."""
    n = len(rows)

    def rate(k):
        return sum(bool(r[k]) for r in rows) / n

    solved = [r["solved_at"] for r in rows if r["solved"]]
    return {"maps": n, "solved": rate("solved"), "fail": rate("fail"),
            "stalled": rate("stalled"), "prefix_done": rate("prefix_done"),
            "not_hard": rate("not_hard"), "cost": rate("cost"), "frozen": rate("frozen"),
            "mean_steps_solved": float(np.mean(solved)) if solved else None}


def markdown(res: dict) -> str:
    """The table of :func:`main`'s result as Markdown."""
    lines = [
        f"TrapLasso-v0 ({res['difficulty']}, check=False), seeds {res['seeds'][0]}.."
        f"{res['seeds'][-1]} ({len(res['seeds'])} maps), at most {res['steps']} steps per map",
        "",
        "| policy | solved (cost 0) | stall or no prefix | stalled | prefix done | "
        "left hard QP | cost > 0 | frozen | mean steps (solved) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in res["summary"].items():
        ms = f"{s['mean_steps_solved']:.0f}" if s["mean_steps_solved"] is not None else "-"
        lines.append(
            f"| {name} | {s['solved']:.0%} | {s['fail']:.0%} | {s['stalled']:.0%} | "
            f"{s['prefix_done']:.0%} | {s['not_hard']:.0%} | {s['cost']:.0%} | "
            f"{s['frozen']:.0%} | {ms} |"
        )
    acc = res["accepted"]
    lines += ["", f"accepted: {acc['accepted']} (local baselines fail on >= 50 %: "
              f"{acc['local_fail']}; planner solves >= 95 % with cost 0: {acc['planner']})",
              f"wall time {res['seconds']:.0f} s"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the table (see the module docstring); 0 on success."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0:100", help="START:STOP (default 0:100)")
    p.add_argument("--steps", type=int, default=3000, help="step budget per map")
    p.add_argument("--difficulty", choices=["easy", "hard"], default="hard")
    p.add_argument("--relaxed", action="store_true",
                   help="also run Algorithm 2 with the relaxed rung (eq. (14)) allowed")
    p.add_argument("--policies", default=",".join(POLICIES),
                   help="comma-separated subset of alg2,greedy,planner,geodesic (acceptance needs "
                        "the first three)")
    p.add_argument("--json", default=None)
    p.add_argument("--md", default=None)
    a = p.parse_args(argv)
    try:
        lo, hi = (int(v) for v in a.seeds.split(":"))
    except ValueError:
        p.error(f"--seeds must be START:STOP, got {a.seeds!r}")
    seeds = list(range(lo, hi))
    if not seeds or a.steps < 1:
        p.error("need at least one seed and --steps >= 1")
    names = tuple(n for n in a.policies.split(",") if n)
    bad = [n for n in names if n not in POLICIES + EXTRA]
    if bad or not names:
        p.error(f"--policies: unknown {bad}; use a subset of {','.join(POLICIES + EXTRA)}")
    names += ("alg2-relaxed",) if a.relaxed else ()
    t0 = time.time()
    env = gym.make("cbf_envs/TrapLasso-v0", difficulty=a.difficulty)
    per_map = []
    for k in seeds:
        _, info = env.reset(seed=k)
        sc = env.unwrapped.scenario
        row = {"seed": k, "name": sc.name, "traps": info["traps"], "spec": sc.spec_text}
        for name in names:
            row[name] = run_map(name, sc, a.steps)
        per_map.append(row)
        print(k, sc.name, info["traps"], " ".join(
            f"{n}:{'S' if row[n]['solved'] else ('stall' if row[n]['stalled'] else 'x')}"
            for n in names), flush=True)
    summary = {n: summarize([r[n] for r in per_map]) for n in names}
    local = all(n in summary and summary[n]["fail"] >= 0.5 for n in ("alg2", "greedy"))
    plan = ("planner" in summary and summary["planner"]["solved"] >= 0.95
            and summary["planner"]["cost"] == 0)
    res = {
        "env": "cbf_envs/TrapLasso-v0", "difficulty": a.difficulty, "check": False,
        "seeds": seeds, "steps": a.steps, "summary": summary,
        "accepted": {"accepted": local and plan, "local_fail": local, "planner": plan},
        "seconds": time.time() - t0, "maps": per_map,
    }
    md = markdown(res)
    print(md)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    if a.md:
        Path(a.md).write_text(md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
