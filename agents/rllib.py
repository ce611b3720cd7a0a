"""Multi-agent PPO with Ray RLlib (new API stack) on the shielded PettingZoo env.

:func:`train` is what ``cbf-envs train S --engine rllib`` runs. Each env runner builds
``ParallelPettingZooEnv(ParallelShieldWrapper(parallel_env(S, reward=...)))``
(:func:`make_env`): the CBF-QP shield runs **inside every env runner**, on the joint
action of the team, exactly as in the SB3 ``mode="shared"`` path. Two ways to map
robots to policies:

* ``mode="shared"`` (default): one RLModule ``"shared"`` for every robot (parameter
  sharing), each robot acting on its own observation;
* ``mode="independent"``: one RLModule per robot, named after the robot.

The Ray cluster is a new local one (``ray.init(address="local", num_cpus=...)``: never
one left by ``ray start`` on this machine) unless ``address`` names a
running cluster (``ray start --head`` on one machine, ``ray start --address HEAD:6379``
on the others, then ``--address HEAD:6379`` here: see docs/notes/rllib.md). ``timesteps``
counts **environment steps** (one step of the whole team), the unit of the SB3 joint
mode. The training reward is the env's own ``reward="progress"``
(:class:`cbf_envs.rewards.ProgressReward`, what this engine has trained on since it was
added; ``reward="env"``: the env's default ``lasso`` reward), the episode limit
:data:`agents.train.DEFAULT_TRAIN_EPISODE_STEPS`.

:class:`SafetyMetrics` (an ``RLlibCallback``) sums, per episode, ``info["cost"]``, the
shield's interventions and relaxed / braking steps, and records the lasso progress at
the end (final ``stage``, ``prefix_done``, ``cycles``); the env runners' means land in
each result under ``env_runners/cbf/...``. The output directory holds ``config.json``
(everything that defines the run), ``tb/`` (TensorBoard: every numeric scalar of
every iteration's result, RLlib's and ours), ``metrics.json`` (totals and the
per-iteration history), ``checkpoints/`` (periodic) and ``checkpoint/`` (the final
algorithm checkpoint, ``Algorithm.save_to_path``).

:func:`load_policy` turns a run directory (or a checkpoint inside it) into a policy
with SB3's ``predict(obs, deterministic=True)``, acting on the **Gymnasium** env's joint
observation (each robot's PettingZoo observation is rebuilt from it by
:func:`agent_observations`), which is how ``cbf-envs evaluate S --policy DIR`` runs it.

Ray is imported lazily: without it this module imports, and :func:`train` /
:func:`load_policy` raise ``ImportError`` naming ``pip install -e '.[rllib]'``.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

from agents.rllib_env import (  # noqa: F401  (re-exported: agents.rllib is the public face)
    ENV_NAME,
    INSTALL_HINT,
    agent_observations,
    make_env,
    make_parallel_env,
    require_ray,
)
from agents.rllib_metrics import (  # noqa: F401
    SafetyMetrics,
    _callback_base,
    _gcs_address,
    _get,
    _progress_line,
    _row,
    _scalars,
    _summary,
    _tb_writer,
    _team_info,
    _version,
)
from agents.rllib_policy import (  # noqa: F401
    RLlibPolicy,
    _is_checkpoint,
    _module_dir,
    find_checkpoint,
    is_rllib_run,
    load_policy,
    read_run_config,
)

__all__ = [
    "INSTALL_HINT",
    "DEFAULT_PPO",
    "ENV_NAME",
    "SafetyMetrics",
    "RLlibPolicy",
    "agent_observations",
    "find_checkpoint",
    "is_rllib_run",
    "load_policy",
    "make_env",
    "require_ray",
    "train",
]

MODES = ("shared", "independent")

#: PPO settings unless ``ppo`` overrides them (the SB3 path's where they correspond).
DEFAULT_PPO: dict[str, Any] = {
    "train_batch_size_per_learner": 2000,
    "minibatch_size": 256,
    "num_epochs": 10,
    "lr": 1e-3,
    "gamma": 0.99,
    "lambda_": 0.95,
    "clip_param": 0.2,
    "entropy_coeff": 0.0,
}
#: Two 256-unit layers, as the SB3 path's ``net_arch``.
DEFAULT_HIDDENS = [256, 256]




# -- policies ----------------------------------------------------------------------------
def _shared_mapping(agent_id, episode=None, **kwargs):
    return "shared"


def _own_mapping(agent_id, episode=None, **kwargs):
    return str(agent_id)


def _config(scenario, shield, seed, mode, num_env_runners, env_config, ppo, hiddens, robots,
            envs_per_runner: int = 1):
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    if mode == "shared":
        modules, mapping = ["shared"], _shared_mapping
    else:
        modules, mapping = list(robots), _own_mapping
    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=env_config)
        .env_runners(num_env_runners=int(num_env_runners),
                     num_envs_per_env_runner=int(envs_per_runner), num_cpus_per_env_runner=1)
        .learners(num_learners=0)
        .multi_agent(policies=set(modules), policy_mapping_fn=mapping)
        .rl_module(
            model_config=DefaultModelConfig(fcnet_hiddens=list(hiddens)),
            rl_module_spec=MultiRLModuleSpec(rl_module_specs={m: RLModuleSpec() for m in modules}),
        )
        .training(**ppo)
        .callbacks(SafetyMetrics)
        .debugging(seed=int(seed), log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=20)
    )


def default_out(scenario: str, shield: bool, seed: int, mode: str) -> Path:
    """``runs/<scenario>-rllib-ppo-<mode>-<shield|noshield>-s<seed>``."""
    name = Path(scenario).stem if str(scenario).endswith(".toml") else str(scenario)
    return Path("runs") / f"{name}-rllib-ppo-{mode}-{'shield' if shield else 'noshield'}-s{seed}"


def train(
    scenario: str,
    shield: bool = True,
    timesteps: int = 100_000,
    seed: int = 0,
    out: str | Path | None = None,
    mode: str = "shared",
    num_env_runners: int = 1,
    envs_per_runner: int = 1,
    address: str | None = None,
    num_cpus: int | None = None,
    checkpoint_freq: int = 50_000,
    include_reach: bool = False,
    correction_penalty: float = 0.0,
    ppo: dict[str, Any] | None = None,
    hiddens: list[int] | None = None,
    max_episode_steps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    reward: str = "progress",
    progress: bool = True,
) -> Path:
    """Train multi-agent PPO with RLlib on ``scenario``; return the output directory.

    Parameters
    ----------
    scenario : str
        Built-in name or TOML path (a TOML path must exist on every node of a cluster).
    shield : bool
        ``ParallelShieldWrapper`` in every env runner.
    timesteps : int
        Least number of environment steps to sample (whole iterations are run).
    seed : int
        ``config.debugging(seed=...)``: the modules' weights and every env runner's envs.
    out : path, optional
        Output directory; default :func:`default_out`.
    mode : {"shared", "independent"}
        One RLModule for all robots, or one per robot.
    num_env_runners : int
        Remote env runners (0: sample in the driver).
    envs_per_runner : int
        Envs stepped together by each env runner (``num_envs_per_env_runner``; the CLI's
        ``--n-envs``): batches the policy's forward passes.
    address : str, optional
        A running Ray cluster (``ray.init(address=...)``); default: a local one.
    num_cpus : int, optional
        CPUs of the local cluster (default ``max(2, num_env_runners + 1)``).
    checkpoint_freq : int
        Environment steps between checkpoints in ``out/checkpoints`` (0: off).
    include_reach : bool
        Shield option: also impose the current goal's FCBF rows.
    correction_penalty : float
        Shield option: subtract ``correction_penalty * ||u - u_nom||`` from the reward.
    ppo : dict, optional
        ``PPOConfig.training`` arguments; they update :data:`DEFAULT_PPO`.
    hiddens : list of int, optional
        Hidden layers of each module (default :data:`DEFAULT_HIDDENS`).
    max_episode_steps : int, optional
        Episode limit, capped at the scenario's ``max_steps``; default
        :data:`agents.train.DEFAULT_TRAIN_EPISODE_STEPS`.
    env_kwargs : dict, optional
        Env arguments (``bonus``, ``shaping``, ...).
    reward : {"progress", "env"}
        Training reward (as :func:`agents.train.train`).
    progress : bool
        Print one line per iteration.
    """
    from agents.train import DEFAULT_TRAIN_EPISODE_STEPS, _write_json, resolve_scenario

    _check_args(mode, timesteps, num_env_runners, envs_per_runner, num_cpus)
    probe = make_parallel_env(scenario, shield=False, reward="env")  # fails early on bad input
    robots = list(probe.possible_agents)
    limit = int(probe.scenario.max_steps)
    probe.close()
    steps_cap = DEFAULT_TRAIN_EPISODE_STEPS if max_episode_steps is None else max_episode_steps
    hyper = {**DEFAULT_PPO, **(ppo or {})}
    hiddens = list(DEFAULT_HIDDENS if hiddens is None else hiddens)
    # a TOML path goes to the env runners absolute (their working directory may differ)
    env_config = {
        "scenario": resolve_scenario(scenario)[1].get("scenario", str(scenario)),
        "shield": bool(shield), "max_cycles": min(int(steps_cap), limit),
        "reward": reward, "include_reach": bool(include_reach),
        "correction_penalty": float(correction_penalty), "env_kwargs": dict(env_kwargs or {}),
    }
    ray = require_ray()
    import torch
    from ray.tune.registry import register_env

    torch.set_num_threads(1)  # small MLPs on a shared CPU
    out = Path(out) if out is not None else default_out(scenario, shield, seed, mode)
    out.mkdir(parents=True, exist_ok=True)
    started_here = _start_ray(ray, address, num_cpus, num_env_runners)
    register_env(ENV_NAME, make_env)
    config = _run_config(ray, scenario, shield, timesteps, seed, mode, robots, num_env_runners,
                         envs_per_runner, address, checkpoint_freq, env_config, hyper, hiddens)
    _write_json(out / "config.json", config)
    writer = _tb_writer(out / "tb")
    algo = _config(scenario, shield, seed, mode, num_env_runners, env_config, hyper,
                   hiddens, robots, envs_per_runner).build_algo()
    history: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    steps = 0
    try:
        steps = _iterate(algo, int(timesteps), int(checkpoint_freq), out, writer, history,
                         progress)
        ckpt = (out / "checkpoint").resolve()
        algo.save_to_path(str(ckpt))
    finally:
        wall = time.perf_counter() - t0
        done = history[-1]["env_steps"] if history else steps
        _write_json(out / "metrics.json", _summary(history, wall, done))
        if writer is not None:
            writer.close()
        algo.stop()
        if started_here:
            ray.shutdown()
    config.update(status="done", wall_seconds=wall, final_timesteps=steps,
                  iterations=len(history), checkpoint=str(ckpt),
                  finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    _write_json(out / "config.json", config)
    return out


def _check_args(mode, timesteps, num_env_runners, envs_per_runner, num_cpus) -> None:
    """:func:`train`'s argument checks (a ``ValueError`` naming the bad one)."""
    if mode not in MODES:
        raise ValueError(f"mode must be 'shared' or 'independent' with RLlib, got {mode!r}")
    if int(timesteps) < 1:
        raise ValueError(f"timesteps must be >= 1, got {timesteps}")
    if int(num_env_runners) < 0:
        raise ValueError(f"num_env_runners must be >= 0, got {num_env_runners}")
    if int(envs_per_runner) < 1:
        raise ValueError(f"envs_per_runner must be >= 1, got {envs_per_runner}")
    if num_cpus is not None and int(num_cpus) < 1:
        raise ValueError(f"num_cpus must be >= 1, got {num_cpus}")


def _start_ray(ray, address, num_cpus, num_env_runners) -> bool:
    """Connect to ``address`` or start a new local cluster; whether this call started it."""
    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, include_dashboard=False, logging_level="ERROR",
                 log_to_driver=False)
    else:
        cpus = int(num_cpus) if num_cpus is not None else max(2, int(num_env_runners) + 1)
        # "local": a new cluster, even if `ray start` left one (or its address file)
        ray.init(address="local", num_cpus=cpus, include_dashboard=False,
                 logging_level="ERROR", log_to_driver=False)
    return True


def _run_config(ray, scenario, shield, timesteps, seed, mode, robots, num_env_runners,
                envs_per_runner, address, checkpoint_freq, env_config, hyper,
                hiddens) -> dict[str, Any]:
    """``config.json``: everything that defines the run (status ``running``)."""
    from agents.train import _versions, scenario_dict

    return {
        "engine": "rllib", "algo": "ppo", "scenario": str(scenario), "shield": bool(shield),
        "timesteps": int(timesteps), "seed": int(seed), "mode": mode, "robots": robots,
        "modules": ["shared"] if mode == "shared" else robots,
        "num_env_runners": int(num_env_runners), "envs_per_runner": int(envs_per_runner),
        "address": address, "gcs_address": _gcs_address(ray),
        "cluster_resources": {k: v for k, v in ray.cluster_resources().items()
                              if k in ("CPU", "GPU", "memory")},
        "checkpoint_freq": int(checkpoint_freq), "env_config": env_config,
        "ppo": hyper, "fcnet_hiddens": hiddens, "command": sys.argv,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "versions": {**_versions(), "ray": _version("ray")},
        "scenario_dict": scenario_dict(str(scenario)), "status": "running",
    }


def _iterate(algo, timesteps: int, checkpoint_freq: int, out: Path, writer, history: list,
             progress: bool) -> int:
    """Train iterations until ``timesteps`` env steps are sampled (rows into ``history``,
    scalars to ``writer``, periodic checkpoints); the env steps sampled.
    """
    steps = 0
    next_ckpt = checkpoint_freq if checkpoint_freq else math.inf
    while steps < timesteps:
        t_it = time.perf_counter()
        res = algo.train()
        dt = time.perf_counter() - t_it
        steps = int(_get(res, "env_runners", "num_env_steps_sampled_lifetime",
                         default=_get(res, "num_env_steps_sampled_lifetime", default=0)))
        row = _row(res, steps, dt)
        history.append(row)
        if writer is not None:
            _log_row(writer, res, row, steps)
        if progress:
            print(_progress_line(row), flush=True)
        if steps >= next_ckpt:
            algo.save_to_path(str((out / "checkpoints" / f"step_{steps:09d}").resolve()))
            next_ckpt = (steps // checkpoint_freq + 1) * checkpoint_freq
    return steps


def _log_row(writer, res: dict, row: dict, steps: int) -> None:
    """One iteration's scalars to TensorBoard: RLlib's result and our rates."""
    for k, v in _scalars(res):
        writer.add_scalar(k, v, steps)
    writer.add_scalar("perf/env_steps_per_s", row["env_steps_per_s"], steps)
    for k in ("intervention_rate", "stage", "prefix_rate"):
        if row[k] is not None:
            writer.add_scalar(f"cbf/{k}", row[k], steps)
    writer.flush()
