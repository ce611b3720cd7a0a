"""The ``cbf-envs`` command: list | show | check | run | train | evaluate | bench | export.

``S`` is a built-in scenario name (``cbf-envs list``) or a path to a TOML file. Bad
input exits with status 2 and one line on stderr, never a traceback (set
``CBF_ENVS_DEBUG=1`` to see the traceback of a ``ValueError``/``OSError``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["main", "run_scenario"]


class UsageError(Exception):
    """Bad input: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line, exit 2 (argparse prints usage + error)
        raise UsageError(f"{self.prog}: {message}")


def _int_at_least(low: int, what: str):
    """An argparse type: an integer >= ``low`` ("--steps must be >= 1, got -5")."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{what} must be >= {low}, got {v}")
        return v
    parse.__name__ = "int"
    return parse


_steps = _int_at_least(1, "--steps")
_seed = _int_at_least(0, "--seed")


def _scenario(s: str):
    from cbf_envs.scenario import load_scenario

    return load_scenario(s)


# -- list / show / check ----------------------------------------------------------------
def cmd_list(args) -> int:
    from cbf_envs import builtin_scenarios, env_id

    names = builtin_scenarios()
    w = max(len(n) for n in [*names, "random", "trap"])
    for name in names:
        sc = _scenario(name)
        what = f"{sc.n} x {sc.dynamics_kind}"
        print(f"{name:{w}s} {env_id(name):30s} {what:22s} {sc.description}")
    print(f"{'random':{w}s} {'cbf_envs/RandomLasso-v0':30s} a new checked map per reset(seed)")
    print(f"{'trap':{w}s} {'cbf_envs/TrapLasso-v0':30s} a new trap map per reset(seed) "
          "(local controllers deadlock; planner-proven)")
    return 0


def _toml(d: dict, prefix: str = "") -> list[str]:
    out, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            tables.append((k, v))
        else:
            out.append(f"{_key(k)} = {json.dumps(v)}")
    for k, v in tables:
        name = f"{prefix}{_key(k)}"
        if isinstance(v, list):
            for item in v:
                out += ["", f"[[{name}]]"] + _toml(item, name + ".")
        elif all(isinstance(x, dict) for x in v.values()) and v:
            for k2, v2 in v.items():
                out += ["", f"[{name}.{_key(k2)}]"] + _toml(v2, f"{name}.{k2}.")
        else:
            out += ["", f"[{name}]"] + _toml(v, name + ".")
    return out


def _key(k: str) -> str:
    return k if k.replace("_", "").isalnum() else json.dumps(k)


def cmd_show(args) -> int:
    sc = _scenario(args.scenario)
    print("\n".join(_toml(sc.to_dict())))
    print()
    print("# " + sc.lasso().describe().replace("\n", "\n# "))
    from cbf_envs.bounds import bounds_table

    print("#\n# " + bounds_table().replace("\n", "\n# "))
    return 0


def cmd_check(args) -> int:
    sc = _scenario(args.scenario)
    lasso = sc.lasso()
    print(f"ok: {sc.name}: {sc.n} robots ({sc.dynamics_kind}), {len(sc.regions)} regions, "
          f"spec parses, starts are safe")
    print(lasso.describe())
    if args.baseline:
        from cbf_envs.random_maps import baseline_solves

        ok, why = baseline_solves(sc, args.steps or sc.max_steps)
        print(f"baseline (Algorithm 2): {'solves the task' if ok else 'FAILS'}: {why}")
        return 0 if ok else 1
    return 0


# -- run ----------------------------------------------------------------------------------
def _load_model(path: str):
    try:
        from agents.evaluate import load_model
    except ImportError as e:  # pragma: no cover - stable-baselines3 is in the train extra
        raise UsageError(
            "a MODEL.zip policy needs the train extra: pip install -e '.[train]'"
        ) from e
    return load_model(path)


def run_scenario(
    scenario: str,
    policy: str = "baseline",
    shield: bool = False,
    steps: int | None = None,
    seed: int = 0,
    formulation: str | None = None,
    solver: str | None = None,
    plant: str | None = None,
) -> dict:
    """Run one episode; return the trajectory, the monitor report and run statistics."""
    from agents.policies import make_policy
    from cbf_envs.env import LassoEnv
    from cbf_envs.monitor import monitor
    from shields.wrappers import ShieldWrapper

    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise ValueError(f"steps must be an integer >= 1 or None (the scenario's max_steps), "
                         f"got {steps!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    sc = _scenario(scenario)
    if solver:
        sc = sc.with_cbf(solver=solver)
    base = _make_env(LassoEnv, sc, formulation, plant)
    base.sim.record = True
    env = ShieldWrapper(base) if shield else base
    if policy.endswith(".zip"):
        if not Path(policy).exists():
            raise UsageError(f"no model file {policy!r}")
        model = _load_model(policy)
        if model.observation_space.shape != base.observation_space.shape:
            raise UsageError(
                f"model {policy} expects observations of shape {model.observation_space.shape}, "
                f"scenario {sc.name} gives {base.observation_space.shape}"
            )
        from agents.residual import ResidualPolicy, residual_of

        nominal = residual_of(model, policy)  # a residual model adds its nominal's action
        pol = model if nominal is None else ResidualPolicy(model, nominal, env)
    elif Path(policy).is_dir():  # an RLlib run directory or checkpoint
        from agents.rllib import load_policy

        pol = load_policy(policy, env)
    else:
        pol = make_policy(policy, env, seed)
    obs, info = env.reset(seed=seed)
    n_steps = steps or sc.max_steps
    rungs: dict[str, int] = {}
    shield_rungs: dict[str, int] = {}
    qp_s: list[float] = []
    interventions = 0
    cost = 0.0
    collisions = 0
    stalled_at = None
    t0 = time.perf_counter()
    for _ in range(n_steps):
        action, _ = pol.predict(obs, deterministic=True)
        secs = 0.0
        ctl = getattr(pol, "controller", None)
        if ctl is not None and ctl.last is not None:
            rungs[ctl.last.rung] = rungs.get(ctl.last.rung, 0) + 1
            secs += ctl.last.solve_seconds
        obs, _r, terminated, truncated, info = env.step(action)
        cost += info["cost"]
        collisions += int(info["collision"])
        if info["stalled"] and stalled_at is None:
            stalled_at = base.sim.t
        if "shield" in info:
            s = info["shield"]
            shield_rungs[s["rung"]] = shield_rungs.get(s["rung"], 0) + 1
            interventions += int(s["intervened"])
            secs += env.last_timings["solve_seconds"]
        qp_s.append(secs)
        if terminated or truncated:
            break
    wall = time.perf_counter() - t0
    traj = base.sim.trajectory()
    traj["qp_seconds"] = np.array(qp_s)
    P = traj["positions"]
    values = {
        p: np.array([sc.barrier(p).value(P[k])[0] for k in range(len(P))])
        for p in sorted(sc.spec.propositions())
    }
    report = monitor(base.sim.task.lasso, values, traj["stage"])
    env.close()
    return {
        "scenario": sc, "traj": traj, "values": values, "report": report, "rungs": rungs,
        "shield_rungs": shield_rungs, "interventions": interventions, "cost": cost,
        "collisions": collisions, "stalled_at": stalled_at, "wall": wall, "policy": policy,
        "shield": shield, "lasso": base.sim.task.lasso, "formulation": base.sim.task.formulation,
        **_plant_stats(base.sim.plant),
    }


def _make_env(cls, sc, formulation, plant):
    """The run's env; a missing rps (``--plant robotarium``) is a usage error."""
    try:
        return cls(sc, formulation=formulation, plant=plant)
    except ImportError as e:
        raise UsageError(f"cbf-envs: {e}") from e


def _plant_stats(plant) -> dict:
    """The rps plant's error counts and drift (cbf_envs.robotarium), if it ran."""
    if plant is None:
        return {"plant": "exact"}
    return {"plant": plant.name, "robotarium_errors": plant.errors, "drift": plant.drift}


def _summary(res: dict) -> list[str]:
    sc, rep, lasso = res["scenario"], res["report"], res["lasso"]
    traj = res["traj"]
    dt = sc.dt
    lines = [
        f"scenario {sc.name}: policy {res['policy']}{' + shield' if res['shield'] else ''}, "
        f"{rep.steps} steps ({rep.steps * dt:.1f} s simulated, {res['wall']:.1f} s wall), "
        f"goal rows: {res['formulation']}",
        f"lasso {lasso}:",
    ]
    firsts: dict[int, list[int]] = {}
    for idx, row in rep.objectives_reached:
        firsts.setdefault(idx, []).append(row)
    for o in lasso.objectives:
        when = firsts.get(o.index, [])
        at = ", ".join(f"{r} ({r * dt:.1f} s)" for r in when[:4])
        at += " ..." if len(when) > 4 else ""
        lines.append(f"  {o}  reached at step {at}" if when else f"  {o}  not reached")
    lines.append(
        "prefix: " + (f"done at step {rep.prefix_done_step}" if rep.prefix_done_step is not None
                      else "NOT done")
        + f"; suffix cycles completed: {rep.cycles}"
    )
    if lasso.spec.persist:
        lines.append(f"persistence: {'held' if rep.persistence_held else 'NOT held'} since reached")
    lines.append("min h of each safety literal (>= 0 is safe):")
    for lit, r in sorted(rep.safety.items()):
        mh = "n/a" if not np.isfinite(r.min_h) else f"{r.min_h:+.4g}"
        viol = f"  VIOLATED for {r.violated_steps} steps" if r.violated_steps else ""
        lines.append(f"  {lit:12s} {mh}{viol}")
    lines.append(f"total cost {res['cost']:g}; collisions {res['collisions']} steps")
    if res["rungs"]:
        rungs = ", ".join(f"{k} {v}" for k, v in res["rungs"].items())
        lines.append(f"Algorithm 2 QP rungs: {rungs}")
    if res["shield_rungs"]:
        n = sum(res["shield_rungs"].values())
        lines.append(
            "shield rungs: " + ", ".join(f"{k} {v}" for k, v in res["shield_rungs"].items())
            + f"; intervened in {res['interventions']} of {n} steps"
        )
    q = traj["qp_seconds"][traj["qp_seconds"] > 0] * 1e6
    if len(q):
        lines.append(
            f"QP solve time: median {np.median(q):.1f} us, p99 {np.percentile(q, 99):.1f} us"
        )
    if "robotarium_errors" in res:
        e, d = res["robotarium_errors"], res["drift"]
        lines.append(
            "plant robotarium (rps): errors " + ", ".join(f"{k} {v}" for k, v in e.items())
            + f"; drift from the exact unicycle per step: mean {d['mean'] * 1e3:.4f} mm, "
            f"max {d['max'] * 1e3:.4f} mm"
        )
        if getattr(sc, "limits", "robotarium") != "robotarium":
            lines.append(f"  (limits = {sc.limits!r}: the controller does not keep rps's wheel "
                         "and centre limits; set limits = \"robotarium\" in the scenario)")
    if res["stalled_at"] is not None:
        lines.append(f"STALL: no progress on the current objective from step {res['stalled_at']} "
                     "(local deadlock of the CBF-QP)")
    return lines


def cmd_run(args) -> int:
    res = run_scenario(args.scenario, args.policy, args.shield, args.steps, args.seed,
                       args.formulation, args.solver, plant=args.plant)
    print("\n".join(_summary(res)))
    if args.save:
        np.savez(args.save, **res["traj"])
        print(f"saved trajectory to {args.save}")
    if args.plot:
        from cbf_envs.plot import plot_run

        plot_run(res["scenario"], res["traj"], None, args.plot, res["lasso"])
        print(f"saved plot to {args.plot}")
    if args.json:
        out = {"report": res["report"].to_dict(), "rungs": res["rungs"],
               "shield_rungs": res["shield_rungs"], "cost": res["cost"]}
        out.update({k: res[k] for k in ("plant", "robotarium_errors", "drift") if k in res})
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


# -- train / evaluate / bench -------------------------------------------------------------
def cmd_train_rllib(args) -> int:
    """``train --engine rllib``: multi-agent PPO with Ray RLlib (agents/rllib.py)."""
    if getattr(args, "residual", None) not in (None, False, "", "none"):
        raise UsageError("cbf-envs train: --residual is not supported with --engine rllib "
                         "(use --engine sb3)")
    if args.algo != "ppo":
        raise UsageError(f"cbf-envs train: --engine rllib trains PPO only, not {args.algo!r}")
    mode = args.mode or "shared"
    if mode not in ("shared", "independent"):
        raise UsageError(f"cbf-envs train: --mode {mode} is the SB3 engine's; with --engine "
                         "rllib use --mode shared or --mode independent")
    from agents import rllib

    try:
        rllib.require_ray()
    except ImportError as e:
        raise UsageError(f"cbf-envs train: {e}") from e
    out = rllib.train(
        args.scenario, shield=args.shield, timesteps=args.timesteps, seed=args.seed,
        out=args.out, mode=mode, num_env_runners=args.num_env_runners,
        envs_per_runner=args.n_envs, address=args.address, num_cpus=args.num_cpus,
        progress=not args.no_progress,
    )
    print(f"trained RLlib policy in {out} (checkpoint {out / 'checkpoint'})")
    return 0


def cmd_train(args) -> int:
    if getattr(args, "engine", "sb3") == "rllib":
        return cmd_train_rllib(args)
    if args.mode == "independent":
        raise UsageError("cbf-envs train: --mode independent needs --engine rllib")
    args.mode = args.mode or "joint"
    try:
        from agents.train import train
    except ImportError as e:
        raise UsageError(f"training needs the train extra (pip install -e '.[train]'): {e}") from e
    out = train(
        args.scenario, algo=args.algo, shield=args.shield, timesteps=args.timesteps,
        n_envs=args.n_envs, vec=args.vec, seed=args.seed, out=args.out, mode=args.mode,
        progress=not args.no_progress, **_train_extra(args),
    )
    print(f"trained model in {out}")
    return 0


def _train_extra(args) -> dict:
    """Keyword arguments of :func:`agents.train.train` from the newer train flags."""
    kw = {}
    if getattr(args, "residual", None):
        kw["residual"] = args.residual
    if getattr(args, "random_stage", False):
        kw["random_stage"] = True
    if getattr(args, "no_stagger", False):
        kw["stagger"] = False
    if getattr(args, "gamma", None) is not None:
        g = args.gamma
        if g != "auto":
            try:
                g = float(g)
            except ValueError:
                raise UsageError(f"cbf-envs train: --gamma must be a number or 'auto', "
                                 f"got {args.gamma!r}") from None
        kw["gamma"] = g
    if getattr(args, "reward", None) is not None:
        kw["reward"] = args.reward
    if getattr(args, "max_episode_steps", None) is not None:
        kw["max_episode_steps"] = args.max_episode_steps
    if _map_kwargs(args):
        kw["env_kwargs"] = _map_kwargs(args)
    return kw


def _map_kwargs(args) -> dict | None:
    """Env kwargs of the map flags (``--raw-maps``, ``--checked-maps``, ``--difficulty``)
    for the random-map ids; None when none is given.
    """
    kw: dict = {}
    if getattr(args, "raw_maps", False):
        kw["check"] = False
    if getattr(args, "checked_maps", False):
        kw["check"] = True
    if getattr(args, "difficulty", None):
        if args.scenario != "trap":
            raise UsageError("cbf-envs: --difficulty is for the 'trap' scenario only")
        kw["difficulty"] = args.difficulty
    if kw and args.scenario not in ("random", "trap"):
        raise UsageError("cbf-envs: --raw-maps/--checked-maps are for 'random' and 'trap' only")
    return kw or None


def _map_flags(s) -> None:
    """The map flags of ``train`` and ``evaluate`` (see :func:`_map_kwargs`)."""
    g = s.add_mutually_exclusive_group()
    g.add_argument("--raw-maps", action="store_true",
                   help="random/trap: unchecked maps (check=False; the default for trap)")
    g.add_argument("--checked-maps", action="store_true",
                   help="random/trap: filtered maps (check=True; the default for random)")
    s.add_argument("--difficulty", choices=["easy", "hard"], default=None,
                   help="trap only: the map family (default hard)")


def cmd_evaluate(args) -> int:
    from agents.campaign import evaluate_runs, expand_policies, format_across_table
    from agents.evaluate import evaluate, format_table, reference_cycles

    policies = args.policy if isinstance(args.policy, list) else [args.policy]
    env_kwargs = _map_kwargs(args)
    extra = {"video": args.video, "video_every": args.video_every}
    if args.success_vs is not None and args.success_cycles is not None:
        raise UsageError("cbf-envs evaluate: give --success-vs or --success-cycles, not both")
    expanded = expand_policies(policies)
    if len(expanded) > 1:
        res = evaluate_runs(args.scenario, expanded, args.shield, episodes=args.episodes,
                            seed=args.seed, max_steps=args.steps,
                            deterministic=not args.stochastic, env_kwargs=env_kwargs,
                            success_vs=args.success_vs, success_cycles=args.success_cycles,
                            **extra)
        table = format_across_table
    else:
        ref = args.success_cycles
        if args.success_vs is not None:
            ref = reference_cycles(args.scenario, args.success_vs, args.episodes, args.seed,
                                   args.steps, env_kwargs)
        res = evaluate(args.scenario, expanded[0], args.shield, episodes=args.episodes,
                       seed=args.seed, max_steps=args.steps, deterministic=not args.stochastic,
                       env_kwargs=env_kwargs, success_cycles=ref, **extra)
        table = format_table
    if args.json:
        text = json.dumps(res, indent=2, default=float)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text)
            print(table([res]))
            print(f"wrote {args.json}")
    else:
        print(table([res]))
    if res.get("video") or res.get("runs", [{}])[0].get("video"):
        print(f"wrote video {args.video}")
    return 0


def cmd_bench(args) -> int:
    from agents import bench

    argv = (["--json"] if args.json else []) + (["--quick"] if args.quick else [])
    return int(bench.main(argv) or 0)


def cmd_export(args) -> int:
    from agents.export import export_robotarium

    try:
        main = export_robotarium(args.scenario, args.robotarium, args.policy, args.shield,
                                 args.steps, force=args.force)
    except ImportError as e:  # a MODEL.zip needs the train extra to be read
        raise UsageError(f"cbf-envs export: {e}") from e
    print(f"wrote the Robotarium submission {main} (upload this file; see "
          f"{main.parent / 'README.md'}); check it with: python {main}")
    return 0


# -- entry point --------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cbf-envs", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("list", help="built-in scenarios and their Gymnasium ids")
    s = sub.add_parser("show", help="print a scenario with every default and its lasso")
    s.add_argument("scenario")
    s = sub.add_parser("check", help="validate a scenario (and optionally run the baseline)")
    s.add_argument("scenario")
    s.add_argument("--baseline", action="store_true", help="also run Algorithm 2 on it")
    s.add_argument("--steps", type=_steps, default=None)
    s = sub.add_parser("run", help="run one episode and print its summary")
    s.add_argument("scenario")
    s.add_argument("--policy", default="baseline",
                   help="baseline | greedy | greedy-preposition | random | zero | adversarial "
                        "| MODEL.zip")
    s.add_argument("--shield", action="store_true", help="pass every action through the CBF-QP")
    s.add_argument("--steps", type=_steps, default=None, help="default: the scenario's max_steps")
    s.add_argument("--seed", type=_seed, default=0)
    s.add_argument("--formulation", choices=["composite", "individual"], default=None)
    s.add_argument("--solver", default=None, help="QP backend (default: the scenario's)")
    s.add_argument("--save", metavar="RUN.npz", default=None)
    s.add_argument("--plot", metavar="RUN.png", default=None)
    s.add_argument("--json", metavar="FILE", default=None, help="write the report as JSON")
    s.add_argument("--plant", choices=["exact", "robotarium"], default=None,
                   help="exact: the model's own step; robotarium: rps steps the robots and "
                        "counts its errors (default: the scenario's plant)")
    s = sub.add_parser("train", help="train an SB3 agent (PPO or SAC)")
    s.add_argument("scenario", help="a scenario, or 'random' for RandomLasso")
    s.add_argument("--algo", choices=["ppo", "sac"], default="ppo")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--shield", dest="shield", action="store_true", default=True)
    g.add_argument("--no-shield", dest="shield", action="store_false")
    s.add_argument("--timesteps", type=_int_at_least(1, "--timesteps"), default=200_000)
    s.add_argument("--n-envs", type=_int_at_least(1, "--n-envs"), default=4,
                   help="parallel envs (rllib: envs per env runner)")
    s.add_argument("--vec", choices=["auto", "dummy", "subproc", "batched"], default="auto",
                   help="batched: cbf_envs.vector's compiled batch (joint mode, env reward); "
                        "auto (default): batched where it supports the options, else dummy")
    s.add_argument("--seed", type=_seed, default=0)
    s.add_argument("--out", default=None)
    s.add_argument("--mode", choices=["joint", "shared", "independent"], default=None,
                   help="joint: one policy for the joint action; shared: parameter sharing; "
                        "independent: one policy per robot (rllib). Default: joint (sb3), "
                        "shared (rllib)")
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--residual", choices=["greedy", "greedy-preposition", "baseline"],
                   default=None, help="residual RL: add the learned action to this "
                   "controller's before the shield (the policy starts at the nominal)")
    s.add_argument("--random-stage", action="store_true",
                   help="reset training episodes into an objective drawn across the lasso")
    s.add_argument("--no-stagger", action="store_true",
                   help="do not desynchronise the vector envs' episodes")
    s.add_argument("--gamma", default=None,
                   help="discount, or 'auto' (1 - 1/steps per objective of greedy + shield)")
    s.add_argument("--reward", choices=["env", "progress"], default=None,
                   help="training reward: the env's own (default) or the env's 'progress' reward")
    s.add_argument("--max-episode-steps", type=_int_at_least(1, "--max-episode-steps"),
                   default=None,
                   help="training episode length (default 6000, capped at the scenario's)")
    _map_flags(s)
    s.add_argument("--engine", choices=["sb3", "rllib"], default="sb3",
                   help="sb3: stable-baselines3; rllib: multi-agent PPO with Ray RLlib "
                        "(pip install -e '.[rllib]')")
    s.add_argument("--num-env-runners", type=_int_at_least(0, "--num-env-runners"), default=1,
                   help="rllib: remote env runners, each with its own shielded env")
    s.add_argument("--address", default=None,
                   help="rllib: a running Ray cluster (HEAD:6379); default: a local one")
    s.add_argument("--num-cpus", type=_int_at_least(1, "--num-cpus"), default=None,
                   help="rllib: CPUs of the local Ray cluster (default: env runners + 1)")
    s = sub.add_parser("evaluate", help="evaluate a policy over seeded episodes")
    s.add_argument("scenario")
    s.add_argument("--policy", nargs="+", default=["baseline"],
                   help="baseline | greedy | greedy-preposition | random | zero | adversarial "
                        "| MODEL.zip | RUN_DIR; several models, run directories or a quoted "
                        "glob: one row across training seeds (mean, median, 95%% t-interval)")
    s.add_argument("--shield", action="store_true")
    s.add_argument("--episodes", type=_int_at_least(1, "--episodes"), default=10)
    s.add_argument("--seed", type=_seed, default=0)
    s.add_argument("--steps", type=_steps, default=None)
    s.add_argument("--stochastic", action="store_true",
                   help="sample a trained model's actions (default: deterministic)")
    _map_flags(s)
    s.add_argument("--json", metavar="FILE", nargs="?", const="-", default=None)
    s.add_argument("--video", metavar="OUT.mp4|OUT.gif", default=None,
                   help="record the first episode (imageio; mp4 needs imageio-ffmpeg)")
    s.add_argument("--video-every", type=_int_at_least(1, "--video-every"), default=5,
                   metavar="K",
                   help="keep every K-th frame of the video (default 5)")
    s.add_argument("--success-vs", metavar="POLICY", default=None,
                   help="success = prefix done and cycles >= this policy's on the same "
                        "seeds (e.g. baseline, greedy+shield, or its evaluate --json file)")
    s.add_argument("--success-cycles", type=_int_at_least(0, "--success-cycles"), default=None,
                   metavar="N",
                   help="success = prefix done and at least N suffix cycles")
    s = sub.add_parser("export", help="write a Robotarium submission (DIR/main.py)")
    s.add_argument("scenario", help="a unicycle scenario")
    s.add_argument("--robotarium", metavar="DIR", required=True,
                   help="directory of the submission (main.py, README.md)")
    s.add_argument("--policy", default="baseline",
                   help="baseline | greedy | greedy-preposition | MODEL.zip")
    s.add_argument("--shield", action="store_true", help="pass every action through the CBF-QP")
    s.add_argument("--steps", type=_steps, default=None, help="default: the scenario's max_steps")
    s.add_argument("--force", action="store_true", help="overwrite the files of a non-empty DIR")
    s = sub.add_parser("bench", help="measure the shield, the controller and the solvers")
    s.add_argument("--json", action="store_true")
    s.add_argument("--quick", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status (2 for bad input)."""
    from cbf_envs.scenario import ScenarioError
    from cbf_envs.spec import SpecError

    cmds = {"list": cmd_list, "show": cmd_show, "check": cmd_check, "run": cmd_run,
            "train": cmd_train, "evaluate": cmd_evaluate, "bench": cmd_bench,
            "export": cmd_export}
    try:
        args = build_parser().parse_args(argv)
        return cmds[args.command](args)
    except UsageError as e:
        print(str(e), file=sys.stderr)
        return 2
    except (ScenarioError, SpecError) as e:
        print(f"cbf-envs: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, OSError) as e:
        if os.environ.get("CBF_ENVS_DEBUG"):
            raise
        print(f"cbf-envs: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else e}",
              file=sys.stderr)
        return 2
    except ImportError as e:
        print(f"cbf-envs: missing dependency ({e}); training and models need the train "
              "extra: pip install -e '.[train]'", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cbf-envs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
