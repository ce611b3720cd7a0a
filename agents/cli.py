"""The ``cbf-envs`` command: list | show | check | run | train | evaluate | bench | export.

``S`` is a built-in scenario name (``cbf-envs list``) or a path to a TOML file. Bad
input exits with status 2 and one line on stderr, never a traceback (set
``CBF_ENVS_DEBUG=1`` to see the traceback of a ``ValueError``/``OSError``).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from agents.cli_common import (  # noqa: F401  (re-exported: agents.cli is the public face)
    UsageError,
    _int_at_least,
    _Parser,
    _scenario,
    _seed,
    _steps,
)
from agents.cli_parser import _map_flags, build_parser  # noqa: F401
from agents.cli_run import (  # noqa: F401
    _load_model,
    _make_env,
    _plant_stats,
    _summary,
    run_scenario,
)

__all__ = ["main", "run_scenario"]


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


def _map_scenario(args):
    """``show``/``check``'s scenario: ``--seed`` picks the map of ``random``/``trap``."""
    from agents.cli_common import MAP_FAMILIES

    if args.seed is not None and args.scenario not in MAP_FAMILIES:
        raise UsageError(f"cbf-envs {args.command}: --seed is for 'random' and 'trap' only "
                         f"(a {args.scenario!r} scenario has one map)")
    return _scenario(args.scenario, args.seed or 0, _map_kwargs(args))


def cmd_show(args) -> int:
    sc = _map_scenario(args)
    print("\n".join(_toml(sc.to_dict())))
    print()
    print("# " + sc.lasso().describe().replace("\n", "\n# "))
    from cbf_envs.bounds import bounds_table

    print("#\n# " + bounds_table().replace("\n", "\n# "))
    return 0


def cmd_check(args) -> int:
    sc = _map_scenario(args)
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


def cmd_run(args) -> int:
    res = run_scenario(args.scenario, args.policy, args.shield, args.steps, args.seed,
                       args.formulation, args.solver, plant=args.plant,
                       map_kwargs=_map_kwargs(args))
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
    for flag in ("agent_rewards", "learning_rate"):
        if getattr(args, flag, None) is not None:
            raise UsageError(f"cbf-envs train: --{flag.replace('_', '-')} is for the SB3 "
                             "engine (use --engine sb3)")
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
    if getattr(args, "init", None) is not None:
        kw["init"] = args.init
    if getattr(args, "critic_warmup", 0):
        kw["critic_warmup"] = args.critic_warmup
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
    if getattr(args, "learning_rate", None) is not None:
        from agents.train import learning_rate_of

        lr = args.learning_rate
        try:
            lr = float(lr)
        except ValueError:
            pass  # (lin_RATE)
        try:
            learning_rate_of(lr)
        except ValueError as e:
            raise UsageError(f"cbf-envs train: --learning-rate: {e}") from None
        kw["algo_kwargs"] = {"learning_rate": lr}
    if getattr(args, "reward", None) is not None:
        kw["reward"] = args.reward
    if getattr(args, "max_episode_steps", None) is not None:
        kw["max_episode_steps"] = args.max_episode_steps
    env_kwargs = dict(_map_kwargs(args) or {})
    if getattr(args, "agent_rewards", None) is not None:
        if args.mode != "shared":
            raise UsageError("cbf-envs train: --agent-rewards is for --mode shared (the "
                             "PettingZoo env's per-robot rewards)")
        env_kwargs["agent_rewards"] = args.agent_rewards
    if getattr(args, "local_map", None) is not None:
        env_kwargs["local_map"] = args.local_map  # (evaluate/run read it back: run_files)
    if env_kwargs:
        kw["env_kwargs"] = env_kwargs
    return kw


def _map_kwargs(args) -> dict | None:
    """Env kwargs of the map flags (``--raw-maps``, ``--checked-maps``, ``--difficulty``,
    ``--shapes``) for the random-map ids; None when none is given.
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
    if getattr(args, "shapes", None):
        if args.scenario != "random":
            raise UsageError("cbf-envs: --shapes is for the 'random' scenario only")
        kw["shapes"] = args.shapes
    if kw and args.scenario not in ("random", "trap"):
        raise UsageError("cbf-envs: --raw-maps/--checked-maps are for 'random' and 'trap' only")
    return kw or None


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
    if args.against:
        argv += ["--against", args.against, "--tolerance", str(args.tolerance)]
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
