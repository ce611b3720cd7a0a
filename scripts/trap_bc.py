r"""Experiment: behaviour cloning plus DAgger of the geodesic expert on TrapLasso.

The expert is :class:`cbf_envs.geodesic.GeodesicPolicy` through the shield (map-aware:
full speed down each robot's geodesic field; 80 % prefix on held-out hard maps). The
learner is a ``--mode shared`` PPO model (one robot's view in, its action out) made by
``cbf-envs train`` (``--base``: its run directory, any ``--local-map``); only its actor
(features, MLP, action head) is fitted, by mean squared error of the deterministic action
to the expert's normalised action of every robot, Adam 1e-3 (a fresh one per fit),
batches of 1024, ``torch.manual_seed(0)``:

1. roll the expert + shield on maps ``0..maps-1`` (until the prefix is done or
   ``max_steps``), fit 20 epochs;
2. ``--dagger`` times: roll the *learner* + shield on ``dagger_maps`` new maps (seeds
   drawn from 2000..101999, never the evaluation seeds 1000..1049), label every visited
   state with the expert's action, add the samples, fit 10 epochs on everything.

``--augment``: every batch of a fit is mirrored at random, each sample in x, y, both or
neither (:meth:`cbf_envs.observation.ObservationBuilder.mirror_agents`: TrapLasso's arena
is symmetric and single integrators mirror exactly; a label ``(a_x, a_y)`` becomes
``(sx a_x, sy a_y)``), so each epoch costs the same and the learner sees four mirror maps
per map. ``--cache FILE.npz`` keeps the expert's samples (the same for every seed) and
reuses them. ``torch.manual_seed`` is the base run's seed.

The result is saved as ``--out`` (a copy of the base run with the fitted model and a
``"bc"`` entry in ``config.json``), so ``cbf-envs evaluate trap --policy OUT --shield
--episodes 50 --seed 1000`` evaluates it on held-out maps::

    cbf-envs train trap --shield --mode shared --agent-rewards own --reward geodesic \
        --local-map 11 --timesteps 2048 --seed 0 --out runs/bcbase
    python scripts/trap_bc.py --base runs/bcbase --out runs/bc --maps 1000 --dagger 2
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cbf_envs  # noqa: E402,F401
from cbf_envs.geodesic import GeodesicPolicy  # noqa: E402
from shields import ShieldWrapper  # noqa: E402


def main(argv=None) -> int:
    """Run the experiment (module docstring); 0 on success."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True, help="run directory of a --mode shared model")
    p.add_argument("--out", required=True)
    p.add_argument("--maps", type=int, default=1000)
    p.add_argument("--dagger", type=int, default=2)
    p.add_argument("--dagger-maps", type=int, default=None, help="default max(maps // 3, 20)")
    p.add_argument("--max-steps", type=int, default=2000)
    p.add_argument("--augment", action="store_true", help="random x / y mirrors per batch")
    p.add_argument("--cache", default=None, help="npz of the expert samples (made if absent)")
    p.add_argument("--count-only", action="store_true",
                   help="stop after the last DAgger rollouts and print the training cost "
                        "(to count it for a run made before the count; nothing is saved)")
    p.add_argument("--log-std", type=float, default=None,
                   help="set the saved policy's log std (its noise when fine-tuned by PPO)")
    a = p.parse_args(argv)
    import torch
    from stable_baselines3 import PPO

    from agents.shared import mark_mode

    base_run, out_run = Path(a.base), Path(a.out)
    torch.set_num_threads(1)
    model = PPO.load(base_run / "model.zip", device="cpu")
    pol = model.policy
    ekw = json.loads((base_run / "config.json").read_text()).get("env_kwargs", {})
    kw = {"local_map": ekw["local_map"]} if ekw.get("local_map") else {}
    env = ShieldWrapper(gym.make("cbf_envs/TrapLasso-v0", **kw))
    expert = GeodesicPolicy(env)
    b = env.unwrapped

    cost = {"expert": [0.0, 0], "dagger": [0.0, 0]}  # info["cost"] summed, steps

    def cost_line() -> str:
        return (f"training cost (info['cost'] summed over the shielded rollouts): expert "
                f"{cost['expert'][0]} in {cost['expert'][1]} steps, DAgger "
                f"{cost['dagger'][0]} in {cost['dagger'][1]} steps")

    def collect(seeds, learner: bool):
        X, Y, ok = [], [], 0
        tally = cost["dagger" if learner else "expert"]
        for k in seeds:
            env.reset(seed=int(k))
            info = {"prefix_done": False}
            for _ in range(a.max_steps):
                views = b.agent_observations()
                ua = b.action_from_velocity(expert.velocities()).reshape(b.scenario.n, 2)
                X.append(views)
                Y.append(ua)
                if learner:
                    with torch.no_grad():
                        act = model.predict(views, deterministic=True)[0].reshape(-1)
                else:
                    act = ua.reshape(-1)
                _, _, term, trunc, info = env.step(act.astype(np.float32))
                tally[0] += float(info["cost"])
                tally[1] += 1
                if info["prefix_done"] or term or trunc:
                    break
            ok += info["prefix_done"]
        return np.concatenate(X), np.concatenate(Y), ok / len(seeds)

    flips = [(1, 1), (-1, 1), (1, -1), (-1, -1)] if a.augment else [(1, 1)]
    maps = []  # each flip as a signed column permutation: X' = X[:, perm] * sign
    for sx, sy in flips:
        eye = np.eye(b.agent_observations().shape[1], dtype=np.float32)
        Mk = b.obs_builder.mirror_agents(eye, sx, sy)  # row i: the mirror of e_i
        perm = np.abs(Mk).argmax(axis=0)
        sign = Mk[perm, np.arange(Mk.shape[1])]
        assert np.count_nonzero(Mk) == Mk.shape[1] and np.all(np.abs(sign) == 1)
        maps.append((torch.as_tensor(perm), torch.as_tensor(sign),
                     torch.tensor([sx, sy], dtype=torch.float32)))

    params = (list(pol.features_extractor.parameters()) + list(pol.mlp_extractor.parameters())
              + list(pol.action_net.parameters()))

    def fit(X, Y, epochs):  # (a fresh Adam per fit)
        opt = torch.optim.Adam(params, lr=1e-3)
        Xt = torch.as_tensor(X, dtype=torch.float32)
        Yt = torch.as_tensor(np.clip(Y, -1, 1), dtype=torch.float32)
        n = len(Xt)
        for ep in range(epochs):
            perm = torch.randperm(n)
            tot = 0.0
            for i in range(0, n, 1024):
                idx = perm[i:i + 1024]
                xb, yb = Xt[idx], Yt[idx]
                if len(maps) > 1:  # a random mirror per sample
                    k = torch.randint(len(maps), (len(idx),))
                    xb, yb = xb.clone(), yb.clone()
                    for j, (cols, sign, f) in enumerate(maps[1:], start=1):
                        m = k == j
                        xb[m] = xb[m][:, cols] * sign
                        yb[m] = yb[m] * f
                feats = pol.extract_features(xb, pol.pi_features_extractor)
                mean = pol.action_net(pol.mlp_extractor.forward_actor(feats))
                loss = ((mean - yb) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                tot += float(loss.detach()) * len(idx)
            if ep % 5 == 4 or ep == epochs - 1:
                print(f"  epoch {ep + 1} mse {tot / n:.4f}", flush=True)

    t0 = time.time()
    seed = int(json.loads((base_run / "config.json").read_text()).get("seed", 0))
    torch.manual_seed(seed)
    rng = np.random.default_rng(0)
    cache = Path(a.cache) if a.cache else None
    if cache is not None and cache.exists():
        z = np.load(cache)
        X, Y, rate = z["X"], z["Y"], float(z["rate"])
        c = z["cost"] if "cost" in z else (float("nan"), 0)
        cost["expert"] = [float(c[0]), int(c[1])]
        if X.shape[1] != b.agent_observations().shape[1] or int(z["maps"]) != a.maps:
            raise SystemExit(f"{cache} holds {int(z['maps'])} maps of views of size "
                             f"{X.shape[1]}; this run needs {a.maps} of "
                             f"{b.agent_observations().shape[1]}: pass another --cache")
    else:
        X, Y, rate = collect(np.arange(a.maps), learner=False)
        if cache is not None:
            np.savez(cache, X=X, Y=Y, rate=rate, maps=a.maps, cost=cost["expert"])
    print(f"expert data: {len(X)} samples, expert prefix {rate:.2f}, {time.time() - t0:.0f} s",
          flush=True)
    fit(X, Y, 20)
    m = a.dagger_maps or max(a.maps // 3, 20)
    for it in range(a.dagger):
        seeds = rng.choice(100000, size=m, replace=False) + 2000
        Xn, Yn, rate = collect(seeds, learner=True)
        print(f"dagger {it}: learner prefix on its {m} new maps {rate:.2f}; +{len(Xn)} "
              f"samples, {time.time() - t0:.0f} s", flush=True)
        if a.count_only and it == a.dagger - 1:
            print("count only: " + cost_line(), flush=True)
            return 0
        X, Y = np.concatenate([X, Xn]), np.concatenate([Y, Yn])
        fit(X, Y, 10)
    if out_run.exists():
        shutil.rmtree(out_run)
    shutil.copytree(base_run, out_run)
    mark_mode(model, "shared")
    if a.log_std is not None:
        with torch.no_grad():
            pol.log_std.fill_(a.log_std)
    model.save(out_run / "model.zip")
    cfg = json.loads((out_run / "config.json").read_text())
    cfg["bc"] = {"expert": "geodesic", "maps": a.maps, "dagger": a.dagger, "dagger_maps": m,
                 "samples": int(len(X)), "augment": bool(a.augment), "torch_seed": seed,
                 "log_std": a.log_std, "train_cost": cost}
    (out_run / "config.json").write_text(json.dumps(cfg, indent=1))
    # metrics.json (what ``evaluate`` reports as training figures): the base run's PPO
    # steps plus every shielded rollout of this script
    mpath = out_run / "metrics.json"
    met = json.loads(mpath.read_text()) if mpath.exists() else {}
    met = {"total_cost": float(met.get("total_cost", 0.0)) + cost["expert"][0]
           + cost["dagger"][0],
           "steps": int(met.get("steps", 0)) + cost["expert"][1] + cost["dagger"][1],
           "base_ppo": {k: met[k] for k in ("total_cost", "steps") if k in met},
           "bc_rollouts": cost}
    mpath.write_text(json.dumps(met, indent=1))
    print(cost_line(), flush=True)
    print(f"saved {out_run}, {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
