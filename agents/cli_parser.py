"""The ``cbf-envs`` argument parser, one function per sub-command (:func:`build_parser`)."""

from __future__ import annotations

import argparse

from agents.cli_common import _int_at_least, _Parser, _seed, _steps

#: the first paragraph of :mod:`agents.cli`'s docstring, the top-level ``--help`` line
DESCRIPTION = (
    "The ``cbf-envs`` command: list | show | check | run | train | evaluate | bench | export."
)


def build_parser() -> argparse.ArgumentParser:
    """The ``cbf-envs`` parser: one sub-parser per command."""
    p = _Parser(prog="cbf-envs", description=DESCRIPTION)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_inspect(sub)
    _add_run(sub)
    _add_train(sub)
    _add_evaluate(sub)
    _add_export(sub)
    _add_bench(sub)
    return p


def _add_inspect(sub) -> None:
    """``list``, ``show`` and ``check``."""
    sub.add_parser("list", help="built-in scenarios and their Gymnasium ids")
    s = sub.add_parser("show", help="print a scenario with every default and its lasso")
    s.add_argument("scenario")
    _map_seed(s)
    s = sub.add_parser("check", help="validate a scenario (and optionally run the baseline)")
    s.add_argument("scenario")
    s.add_argument("--baseline", action="store_true", help="also run Algorithm 2 on it")
    s.add_argument("--steps", type=_steps, default=None)
    _map_seed(s)


def _map_seed(s) -> None:
    """``--seed`` (the map of ``random``/``trap``) and the map flags, for show/check."""
    s.add_argument("--seed", type=_seed, default=None,
                   help="random/trap only: the map (what reset(seed=SEED) draws; default 0)")
    _map_flags(s)


def _add_run(sub) -> None:
    s = sub.add_parser("run", help="run one episode and print its summary")
    s.add_argument("scenario")
    s.add_argument("--policy", default="baseline",
                   help="baseline | greedy | greedy-preposition | greedy-lookahead | planner "
                        "| geodesic | random "
                        "| zero | adversarial "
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
    _map_flags(s)


def _add_train(sub) -> None:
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
    s.add_argument("--agent-rewards", choices=["team", "own"], default=None,
                   help="--mode shared: every robot gets the team reward (team, the "
                        "PettingZoo env's default) or the team terms plus the shaping of its "
                        "own part of the potential (own)")
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--residual", choices=["greedy", "greedy-preposition", "greedy-lookahead",
                                          "baseline"],
                   default=None, help="residual RL: add the learned action to this "
                   "controller's before the shield (the policy starts at the nominal)")
    s.add_argument("--init", default=None, metavar="MODEL.zip",
                   help="start from this saved model (fine-tuning; same scenario, mode, "
                        "residual and observation options)")
    s.add_argument("--critic-warmup", type=int, default=0, metavar="N",
                   help="PPO: train only the value function for the first N timesteps "
                        "(fine-tuning from --init; with --residual the policy stays the "
                        "nominal meanwhile)")
    s.add_argument("--random-stage", action="store_true",
                   help="reset training episodes into an objective drawn across the lasso")
    s.add_argument("--no-stagger", action="store_true",
                   help="do not desynchronise the vector envs' episodes")
    s.add_argument("--gamma", default=None,
                   help="discount, or 'auto' (1 - 1/steps per objective of greedy + shield)")
    s.add_argument("--learning-rate", default=None, metavar="RATE|lin_RATE",
                   help="the algorithm's learning rate (default 3e-4), or lin_RATE: "
                        "falling linearly from RATE to 0 over --timesteps")
    s.add_argument("--local-map", type=_odd_at_least_3, default=None, metavar="L",
                   help="append each robot's L x L local map of clearances (0.1 m apart) to "
                        "the observation (cbf_envs.observation); evaluate/run reapply it")
    s.add_argument("--reward", choices=["env", "progress", "geodesic"], default=None,
                   help="training reward: the env's own (default), its 'progress' reward, or "
                        "'geodesic' (the env's reward with goal distances measured around "
                        "the unsafe regions: cbf_envs.geodesic)")
    s.add_argument("--max-episode-steps", type=_int_at_least(1, "--max-episode-steps"),
                   default=None,
                   help="training episode length (default 6000, capped at the scenario's)")
    _map_flags(s)
    _rllib_flags(s)


def _rllib_flags(s) -> None:
    """``train``'s engine choice and the RLlib cluster flags."""
    s.add_argument("--engine", choices=["sb3", "rllib"], default="sb3",
                   help="sb3: stable-baselines3; rllib: multi-agent PPO with Ray RLlib "
                        "(pip install -e '.[rllib]')")
    s.add_argument("--num-env-runners", type=_int_at_least(0, "--num-env-runners"), default=1,
                   help="rllib: remote env runners, each with its own shielded env")
    s.add_argument("--address", default=None,
                   help="rllib: a running Ray cluster (HEAD:6379); default: a local one")
    s.add_argument("--num-cpus", type=_int_at_least(1, "--num-cpus"), default=None,
                   help="rllib: CPUs of the local Ray cluster (default: env runners + 1)")


def _add_evaluate(sub) -> None:
    s = sub.add_parser("evaluate", help="evaluate a policy over seeded episodes")
    s.add_argument("scenario")
    s.add_argument("--policy", nargs="+", default=["baseline"],
                   help="baseline | greedy | greedy-preposition | greedy-lookahead | planner "
                        "| geodesic | random "
                        "| zero | adversarial "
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


def _add_export(sub) -> None:
    s = sub.add_parser("export", help="write a Robotarium submission (DIR/main.py)")
    s.add_argument("scenario", help="a unicycle scenario")
    s.add_argument("--robotarium", metavar="DIR", required=True,
                   help="directory of the submission (main.py, README.md)")
    s.add_argument("--policy", default="baseline",
                   help="baseline | greedy | greedy-preposition | greedy-lookahead | MODEL.zip")
    s.add_argument("--shield", action="store_true", help="pass every action through the CBF-QP")
    s.add_argument("--steps", type=_steps, default=None, help="default: the scenario's max_steps")
    s.add_argument("--force", action="store_true", help="overwrite the files of a non-empty DIR")


def _add_bench(sub) -> None:
    s = sub.add_parser("bench", help="measure the shield, the controller and the solvers")
    s.add_argument("--json", action="store_true")
    s.add_argument("--quick", action="store_true")
    s.add_argument("--against", metavar="OLD.json",
                   help="compare the single-env figures with an earlier --json run "
                        "(exit 1 when one regressed beyond --tolerance)")
    s.add_argument("--tolerance", type=float, default=0.10,
                   help="--against: the slowdown allowed, machine-normalised (0.10)")


def _odd_at_least_3(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = None
    if v is None or v < 3 or v % 2 == 0:
        raise argparse.ArgumentTypeError(f"must be an odd integer >= 3, got {text!r}")
    return v


def _map_flags(s) -> None:
    """The map flags of ``train``, ``evaluate``, ``run``, ``show`` and ``check`` (see
    :func:`agents.cli._map_kwargs`).
    """
    g = s.add_mutually_exclusive_group()
    g.add_argument("--raw-maps", action="store_true",
                   help="random/trap: unchecked maps (check=False; the default for trap)")
    g.add_argument("--checked-maps", action="store_true",
                   help="random/trap: filtered maps (check=True; the default for random)")
    s.add_argument("--difficulty", choices=["easy", "hard"], default=None,
                   help="trap only: the map family (default hard)")
    s.add_argument("--shapes", choices=["classic", "mixed"], default=None,
                   help="random only: mixed draws rectangles among the regions (default classic)")
