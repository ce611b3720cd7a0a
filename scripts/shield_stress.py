"""Shield stress test (issue 3): random and adversarial policies, shielded and not.

For every built-in scenario and RandomLasso, runs ``--episodes`` episodes of
``--steps`` steps each of uniformly random actions and of the adversarial policy
through ``shields.ShieldWrapper``, and the adversarial episodes unshielded too. Prints
the total cost per (scenario, policy, shield) and exits 1 if any shielded run had cost.

    python scripts/shield_stress.py --episodes 200 --steps 500
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import gymnasium as gym
import numpy as np

import cbf_envs
from agents.policies import make_policy
from shields import ShieldWrapper


def episodes(env_id: str, policy: str, shield: bool, n: int, steps: int, seed: int) -> dict:
    """Run ``n`` episodes of one (env, policy, shield) and total their statistics."""
    kw = {"check": False} if "RandomLasso" in env_id else {}
    env = gym.make(env_id, max_episode_steps=steps, **kw)
    if shield:
        env = ShieldWrapper(env)
    pol = make_policy(policy, env, seed)
    cost = collisions = interventions = fallbacks = relaxed = total = 0
    for e in range(n):
        obs, _ = env.reset(seed=seed + e)
        for _ in range(steps):
            a, _ = pol.predict(obs)
            obs, _, term, trunc, info = env.step(a)
            total += 1
            cost += info["cost"]
            collisions += info["collision"]
            if shield:
                s = info["shield"]
                interventions += s["intervened"]
                fallbacks += s["fallback"]
                relaxed += s["rung"] == "relaxed"
            if term or trunc:
                break
    return {"env": env_id, "policy": policy, "shield": shield, "episodes": n, "steps": total,
            "cost": float(cost), "collision_steps": int(collisions),
            "interventions": int(interventions), "relaxed": int(relaxed),
            "fallbacks": int(fallbacks)}


def main(argv=None) -> int:
    """Run every combination; exit 1 if a shielded run had cost."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    ids = [cbf_envs.env_id(n) for n in cbf_envs.builtin_scenarios()] + ["cbf_envs/RandomLasso-v0"]
    rows, bad = [], False
    for env_id in ids:
        for policy, shield in (("random", True), ("adversarial", True), ("adversarial", False)):
            t = time.perf_counter()
            r = episodes(env_id, policy, shield, args.episodes, args.steps, args.seed)
            r["seconds"] = round(time.perf_counter() - t, 1)
            rows.append(r)
            bad |= shield and (r["cost"] > 0 or r["collision_steps"] > 0)
            print(f"{env_id:28s} {policy:12s} {'shield' if shield else 'raw':6s} "
                  f"episodes {r['episodes']:4d} steps {r['steps']:7d} cost {r['cost']:9.0f} "
                  f"collisions {r['collision_steps']:6d} interventions {r['interventions']:7d} "
                  f"relaxed {r['relaxed']:5d} fallback {r['fallbacks']:4d} ({r['seconds']} s)",
                  flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    print("FAIL: a shielded run had cost" if bad else "ok: every shielded run had total cost 0")
    return 1 if bad else 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
