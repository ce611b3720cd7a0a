"""RL training with stable-baselines3, with or without the CBF-QP shield.

:func:`train` is what ``cbf-envs train S`` runs. Two ways to train a team:

* ``mode="joint"`` (default): the Gymnasium env; **one policy outputs every robot's
  action** (the joint action ``(2N,)``) from the joint observation. The shield is
  :class:`shields.ShieldWrapper` around each env. This works for every scenario,
  ``"random"`` (``cbf_envs/RandomLasso-v0``) included.
* ``mode="shared"``: parameter sharing over the PettingZoo ``ParallelEnv``
  (``cbf_envs.parallel_env``): **one policy is applied to each robot separately**, on that
  robot's own observation, producing that robot's 2-vector; SuperSuit's
  ``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1`` turn the agents into the slots of
  an SB3 vector env (``n_envs`` copies x ``N`` agents). The shield
  (:class:`shields.ParallelShieldWrapper`) filters the *joint* action of all robots
  before the env steps (coupled rows, such as connectivity and collisions, need the
  joint QP), so safety is the same as in the joint mode. It needs homogeneous agent
  spaces (true of the ``cbf_envs`` parallel envs). Every agent gets the team reward;
  ``timesteps`` counts agent slots (``N`` per environment step), while the callback's
  totals count environment steps once.

Everything that defines a run goes to ``out/config.json`` (arguments, resolved
hyperparameters, the scenario dict, package versions); ``out/tb`` holds the TensorBoard
logs (SB3's own scalars and those of :class:`agents.callbacks.SafetyCallback`),
``out/checkpoints`` the periodic checkpoints, ``out/model.zip`` the final model and
``out/metrics.json`` the callback's totals (``total_cost`` over all of training,
interventions, episodes) and its logged history.
"""

from __future__ import annotations

import functools
import json
import platform
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import gymnasium as gym

__all__ = [
    "train",
    "make_env",
    "resolve_scenario",
    "scenario_dict",
    "default_out",
    "DEFAULT_ALGO_KWARGS",
    "DEFAULT_POLICY_KWARGS",
    "DEFAULT_TRAIN_EPISODE_STEPS",
]

#: Hyperparameters used unless ``algo_kwargs`` overrides them (see docs/results.md).
DEFAULT_ALGO_KWARGS: dict[str, dict[str, Any]] = {
    "ppo": {
        "n_steps": 256,
        "batch_size": 256,
        "n_epochs": 10,
        "learning_rate": 1e-3,
        "gamma": 0.997,  # agents.curriculum.DEFAULT_GAMMA: one objective's horizon
        "gae_lambda": 0.95,
        "clip_range": 0.2,
        "ent_coef": 0.0,
    },
    "sac": {
        "learning_rate": 3e-4,
        "buffer_size": 200_000,
        "batch_size": 256,
        "gamma": 0.997,
        "learning_starts": 1000,
    },
}

#: Policy network unless ``policy_kwargs`` is given: two 256-unit layers and a small
#: initial action noise (std e^-1 = 0.37 of the unit action box; SB3's default is 1).
DEFAULT_POLICY_KWARGS: dict[str, dict[str, Any]] = {
    "ppo": {"net_arch": [256, 256], "log_std_init": -1.0},
    "sac": {"net_arch": [256, 256]},
}

#: Training episodes are cut at ``min(this, the registry's limit)`` unless
#: ``max_episode_steps`` says otherwise (evaluation uses the full registry limit): the
#: whole surveillance episode (6000 steps: greedy + shield does 7 suffix cycles in it,
#: Algorithm 2 3; 3000 steps left PPO no suffix cycle at all).
DEFAULT_TRAIN_EPISODE_STEPS = 6000

_VERSIONED = (
    "cbf-envs", "stable-baselines3", "torch", "gymnasium", "pettingzoo", "numpy",
    "supersuit", "qpsolvers", "daqp", "piqp",
)


# -- environments ------------------------------------------------------------------------
def resolve_scenario(scenario: str) -> tuple[str, dict[str, Any]]:
    """Gymnasium id and kwargs for ``scenario``: a built-in name, a TOML path or
    ``"random"`` (``cbf_envs/RandomLasso-v0``). Raises ``ValueError`` otherwise.
    """
    import cbf_envs  # noqa: F401  (registers the ids)
    from cbf_envs.registration import env_id
    from cbf_envs.scenario import builtin_scenarios

    s = str(scenario)
    if s == "random":
        return "cbf_envs/RandomLasso-v0", {}
    if s == "trap":  # issue 12: maps where local controllers deadlock
        return "cbf_envs/TrapLasso-v0", {}
    if s in builtin_scenarios():
        return env_id(s), {}
    p = Path(s)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise ValueError(f"scenario file {s!r} does not exist")
        return "cbf_envs/Lasso-v0", {"scenario": str(p.resolve())}
    raise ValueError(
        f"unknown scenario {s!r}: use a built-in name ({', '.join(builtin_scenarios())}), "
        "a TOML path, 'random' or 'trap'"
    )


def make_env(
    scenario: str,
    shield: bool = True,
    max_episode_steps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    include_reach: bool = False,
    correction_penalty: float = 0.0,
    render_mode: str | None = None,
    reward: str = "env",
    residual: str | None = None,
) -> gym.Env:
    """One Gymnasium env for ``scenario`` (see :func:`resolve_scenario`), shielded if asked.

    ``max_episode_steps`` overrides the registry's time limit (for a TOML path it can
    only shorten the scenario's ``max_steps``); ``env_kwargs`` go to the env (e.g.
    ``bonus``, ``shaping``, ``discount``, ``cost_weight``, ``check`` for RandomLasso);
    ``reward`` is ``"env"`` (the env's own reward, ``cbf_envs.rewards``) or ``"progress"``
    (the env's ``reward="progress"``, :class:`cbf_envs.rewards.ProgressReward`);
    ``residual`` names a nominal controller (:data:`agents.residual.NOMINALS`) whose
    action is added to the agent's before the shield (:class:`agents.residual.ResidualAction`).
    """
    if reward not in ("env", "progress"):
        raise ValueError(f"reward must be 'env' or 'progress', got {reward!r}")
    env_id, kw = resolve_scenario(scenario)
    kw = {**kw, **(env_kwargs or {})}
    if reward == "progress":  # the env computes it (cbf_envs.rewards.ProgressReward)
        kw.setdefault("reward", "progress")
    if render_mode is not None:
        kw["render_mode"] = render_mode
    if max_episode_steps is not None:
        env = gym.make(env_id, max_episode_steps=int(max_episode_steps), **kw)
    else:
        env = gym.make(env_id, **kw)
    if shield:
        from shields.wrappers import ShieldWrapper

        env = ShieldWrapper(env, include_reach=include_reach,
                            correction_penalty=correction_penalty)
    if residual is not None:
        from agents.residual import ResidualAction

        env = ResidualAction(env, residual)
    return env


def scenario_dict(scenario: str) -> dict[str, Any]:
    """The TOML-shaped dict of ``scenario`` for ``config.json`` (for ``"random"``: the
    generator and its first map, seed 0).
    """
    if scenario == "trap":
        import numpy as np

        from cbf_envs.trap_maps import trap_scenario

        return {
            "generator": "cbf_envs.trap_maps.trap_scenario (map k = default_rng(k))",
            "example_map_seed0": trap_scenario(np.random.default_rng(0)).to_dict(),
        }
    if scenario == "random":
        import numpy as np

        from cbf_envs.random_maps import random_scenario

        return {
            "generator": "cbf_envs.random_maps.random_scenario (new map per reset seed)",
            "example_map_seed0": random_scenario(np.random.default_rng(0)).to_dict(),
        }
    from cbf_envs.scenario import load_scenario

    return load_scenario(scenario).to_dict()


def default_out(
    scenario: str, algo: str, shield: bool, seed: int, residual: str | None = None
) -> Path:
    """``runs/<scenario>-<algo>[-res<nominal>]-<shield|noshield>-s<seed>``."""
    name = Path(scenario).stem if str(scenario).endswith(".toml") else str(scenario)
    res = f"-res{residual}" if residual else ""
    return Path("runs") / f"{name}-{algo}{res}-{'shield' if shield else 'noshield'}-s{seed}"


def _versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in _VERSIONED:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _curriculum_env(first_length=None, seed=None, **kwargs) -> gym.Env:
    """:func:`make_env` with :class:`agents.curriculum.StaggeredStart`, monitored."""
    from stable_baselines3.common.monitor import Monitor

    from agents.curriculum import StaggeredStart

    env = make_env(**kwargs)
    if first_length is not None:
        env = StaggeredStart(env, first_length)
    if seed is not None:
        env.action_space.seed(seed)
    return Monitor(env)


def _make_joint_vec(scenario, shield, n_envs, vec, seed, max_episode_steps, env_kwargs,
                    include_reach, correction_penalty, reward, residual=None, stagger=False):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from agents.curriculum import stagger_lengths

    if vec == "batched":  # one compiled step for all envs (agents/batched.py)
        from agents.batched import make_batched_vec

        return make_batched_vec(scenario, shield, n_envs, seed, max_episode_steps, env_kwargs,
                                include_reach, correction_penalty, reward, residual, stagger)

    first: list[int | None] = [None] * n_envs
    if stagger and n_envs > 1:
        env_id, kw = resolve_scenario(scenario)
        T = max_episode_steps or gym.spec(env_id).max_episode_steps
        if T is None:  # Lasso-v0 (a TOML path): the scenario's own max_steps
            from cbf_envs.scenario import load_scenario

            T = load_scenario(kw["scenario"]).max_steps
        first = list(stagger_lengths(int(T), n_envs))
    fns = [
        functools.partial(
            _curriculum_env, first_length=first[k], seed=seed + k, scenario=scenario, shield=shield,
            max_episode_steps=max_episode_steps, env_kwargs=env_kwargs,
            include_reach=include_reach, correction_penalty=correction_penalty, reward=reward,
            residual=residual,
        )
        for k in range(n_envs)
    ]
    cls = SubprocVecEnv if vec == "subproc" else DummyVecEnv
    venv = cls(fns)
    venv.seed(seed)  # env k: reset(seed=seed + k) on the first reset
    return venv, 1


# -- training ----------------------------------------------------------------------------
def train(
    scenario: str,
    algo: str = "ppo",
    shield: bool = True,
    timesteps: int = 100_000,
    n_envs: int = 4,
    vec: str = "auto",
    seed: int = 0,
    out: str | Path | None = None,
    mode: str = "joint",
    checkpoint_freq: int = 50_000,
    progress: bool = True,
    include_reach: bool = False,
    correction_penalty: float = 0.0,
    device: str = "cpu",
    policy_kwargs: dict[str, Any] | None = None,
    algo_kwargs: dict[str, Any] | None = None,
    max_episode_steps: int | None = DEFAULT_TRAIN_EPISODE_STEPS,
    env_kwargs: dict[str, Any] | None = None,
    log_every: int = 2048,
    torch_threads: int | None = 1,
    reward: str = "env",
    residual: str | None = None,
    stagger: bool = True,
    random_stage: bool = False,
    gamma: float | str | None = None,
) -> Path:
    """Train ``algo`` on ``scenario``; return the output directory (module docstring).

    Parameters
    ----------
    scenario : str
        Built-in name, TOML path, or ``"random"`` (``cbf_envs/RandomLasso-v0``).
    algo : {"ppo", "sac"}
        The SB3 algorithm.
    shield : bool
        Wrap every env in the CBF-QP shield.
    timesteps : int
        Total environment steps (summed over the vectorised envs / agent slots).
    n_envs : int
        Parallel environments.
    vec : {"dummy", "subproc"}
        SB3 ``DummyVecEnv`` (one process) or ``SubprocVecEnv``.
    seed : int
        Seeds the model and the envs (env ``k`` gets ``seed + k``).
    out : path, optional
        Output directory; default ``runs/<scenario>-<algo>-<shield|noshield>-s<seed>``.
    mode : {"joint", "shared"}
        Joint action of one policy, or parameter sharing over the PettingZoo env.
    checkpoint_freq : int
        Environment steps between checkpoints (``out/checkpoints``); 0 turns them off.
    progress : bool
        Show SB3's progress bar (tqdm + rich).
    include_reach : bool
        Shield option: also impose the current goal's FCBF rows.
    correction_penalty : float
        Shield option: subtract ``correction_penalty * ||u - u_nom||`` from the reward.
    device : str
        Torch device (``"cpu"``).
    policy_kwargs : dict, optional
        SB3 policy arguments (default :data:`DEFAULT_POLICY_KWARGS`).
    algo_kwargs : dict, optional
        SB3 algorithm arguments; they update :data:`DEFAULT_ALGO_KWARGS`.
    max_episode_steps : int, optional
        Training time limit, capped at the registry's (the scenario's ``max_steps``);
        default :data:`DEFAULT_TRAIN_EPISODE_STEPS`; None: the registry's.
    env_kwargs : dict, optional
        Env arguments (``bonus``, ``shaping``, ``discount``, ``cost_weight``, ...).
    log_every : int
        Environment steps between the callback's TensorBoard logs.
    torch_threads : int, optional
        ``torch.set_num_threads`` (1 suits small MLPs on a shared CPU; None leaves it).
    reward : {"env", "progress"}
        Training reward: the env's own (default: ``cbf_envs.rewards.LassoReward``, a
        completion reward per objective, potential-based shaping over the whole lasso
        with ``discount`` = the learner's ``gamma``, a time penalty and the cost), or
        the env's ``reward="progress"`` (what the old training wrapper computed before the
        env's reward was fixed).
    residual : str, optional
        Residual RL (:mod:`agents.residual`): ``"greedy"``, ``"greedy-preposition"`` or
        ``"baseline"`` (Algorithm 2). The learned action is added to that controller's
        before the shield, and the policy's action head starts at zero, so training
        starts exactly at the nominal's behaviour. The model and ``config.json`` record
        the nominal; ``evaluate``/``run`` apply it again. Joint mode only.
    stagger : bool
        Desynchronise the vector envs (:class:`agents.curriculum.StaggeredStart`): the
        first episode of env ``k`` of ``n_envs`` is cut after ``T (n_envs - k) / n_envs``
        steps, so the envs stay ``T / n_envs`` steps apart. Joint mode only.
    random_stage : bool
        Start every training episode in an objective drawn uniformly across the lasso
        (the env's ``start_stage="random"``: where Algorithm 2's reference rollout was
        when that objective became current, :mod:`cbf_envs.stages`).
    gamma : float or "auto", optional
        Discount; ``"auto"``: :func:`agents.curriculum.horizon_gamma` (``1 - 1/L``, ``L``
        the mean steps per objective of greedy + shield). Default
        ``DEFAULT_ALGO_KWARGS[algo]["gamma"]`` (0.997) unless ``algo_kwargs`` sets it.
        With ``reward="env"`` the env's shaping ``discount`` is set to the same value
        (unless ``env_kwargs`` sets it), as potential-based shaping requires.
    """
    algo = algo.lower()
    if vec == "auto":  # batched where it supports the options, else dummy (agents/batched.py)
        vec = __import__("agents.batched").batched.auto_vec(mode, reward, residual, include_reach)
    if algo not in DEFAULT_ALGO_KWARGS:
        raise ValueError(f"algo must be 'ppo' or 'sac', got {algo!r}")
    if mode not in ("joint", "shared"):
        raise ValueError(f"mode must be 'joint' or 'shared', got {mode!r}")
    if vec not in ("dummy", "subproc", "batched"):
        raise ValueError(f"vec must be 'dummy', 'subproc' or 'batched', got {vec!r}")
    if int(timesteps) < 1 or int(n_envs) < 1:
        raise ValueError(f"timesteps and n_envs must be >= 1, got {timesteps}, {n_envs}")
    resolve_scenario(scenario)  # fail early on a bad name
    if max_episode_steps is not None and int(max_episode_steps) < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
    if residual is not None:
        from agents.residual import NOMINALS

        if residual not in NOMINALS:
            raise ValueError(
                f"unknown residual nominal {residual!r}: use one of {', '.join(NOMINALS)}"
            )
        if mode != "joint":
            raise ValueError("residual training needs mode='joint' (the joint action)")

    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    from agents.callbacks import SafetyCallback

    if torch_threads is not None:
        torch.set_num_threads(int(torch_threads))
    out = Path(out) if out is not None else default_out(scenario, algo, shield, seed, residual)
    out.mkdir(parents=True, exist_ok=True)
    hyper = {**DEFAULT_ALGO_KWARGS[algo], **(algo_kwargs or {})}
    gamma_info = None
    if gamma == "auto":
        from agents.curriculum import horizon_gamma

        gamma_info = horizon_gamma(scenario)
        hyper["gamma"] = gamma_info["gamma"]
    elif gamma is not None:
        g = float(gamma)
        if not 0.0 < g <= 1.0:
            raise ValueError(f"gamma must be in (0, 1] or 'auto', got {gamma!r}")
        hyper["gamma"] = g
    env_kwargs = dict(env_kwargs or {})
    if reward == "env":
        env_kwargs.setdefault("discount", float(hyper["gamma"]))
    if random_stage:
        env_kwargs.setdefault("start_stage", "random")
    if residual is not None and algo == "sac" and "learning_starts" not in (algo_kwargs or {}):
        hyper["learning_starts"] = 0  # SAC's warm-up acts uniformly at random: skip it
    if policy_kwargs is None:
        policy_kwargs = dict(DEFAULT_POLICY_KWARGS[algo])
    if max_episode_steps is not None:
        spec = gym.spec(resolve_scenario(scenario)[0])
        limit = spec.max_episode_steps
        if limit is None:  # Lasso-v0 (a TOML path): the scenario's own max_steps
            from cbf_envs.scenario import load_scenario

            limit = load_scenario(resolve_scenario(scenario)[1]["scenario"]).max_steps
        max_episode_steps = min(int(max_episode_steps), int(limit))
    env_args = dict(
        scenario=scenario, shield=shield, n_envs=int(n_envs), vec=vec, seed=int(seed),
        max_episode_steps=max_episode_steps, env_kwargs=env_kwargs,
        include_reach=include_reach, correction_penalty=float(correction_penalty),
        reward=reward,
    )
    if residual is not None:
        env_args["residual"] = residual
    if mode == "joint":
        env_args.update(stagger=bool(stagger))
    if mode == "shared":
        from agents.shared import make_shared_vec as builder
    else:
        builder = _make_joint_vec
    venv, agents_per_env = builder(**env_args)

    config: dict[str, Any] = {
        "scenario": str(scenario),
        "env_id": resolve_scenario(scenario)[0],
        "algo": algo,
        "shield": bool(shield),
        "timesteps": int(timesteps),
        "n_envs": int(n_envs),
        "vec": vec,
        "seed": int(seed),
        "mode": mode,
        "agents_per_env": agents_per_env,
        "checkpoint_freq": int(checkpoint_freq),
        "include_reach": bool(include_reach),
        "correction_penalty": float(correction_penalty),
        "reward": reward,
        "residual": residual,
        "stagger": bool(stagger) and mode == "joint",
        "random_stage": bool(random_stage),
        "gamma_auto": gamma_info,
        "device": device,
        "policy": "MlpPolicy",
        "policy_kwargs": policy_kwargs or {},
        "algo_kwargs": hyper,
        "max_episode_steps": max_episode_steps,
        "env_kwargs": env_kwargs or {},
        "log_every": int(log_every),
        "torch_threads": torch_threads,
        "command": sys.argv,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "versions": _versions(),
        "scenario_dict": scenario_dict(str(scenario)),
        "status": "running",
    }
    _write_json(out / "config.json", config)

    cls = PPO if algo == "ppo" else SAC
    model = cls(
        "MlpPolicy", venv, seed=int(seed), device=device, verbose=0,
        tensorboard_log=str(out / "tb"), policy_kwargs=policy_kwargs, **hyper,
    )
    if residual is not None:
        from agents.residual import mark_residual, zero_action_head

        zero_action_head(model)  # start exactly at the nominal's behaviour
        mark_residual(model, residual)  # saved in model.zip (and every checkpoint)
    safety = SafetyCallback(log_every=log_every, agents_per_env=agents_per_env)
    callbacks = [safety]
    if checkpoint_freq and checkpoint_freq > 0:
        slots = venv.num_envs
        callbacks.append(CheckpointCallback(
            save_freq=max(int(checkpoint_freq) // slots, 1),
            save_path=str(out / "checkpoints"), name_prefix="model",
        ))
    t0 = time.perf_counter()
    try:
        model.learn(
            total_timesteps=int(timesteps), callback=CallbackList(callbacks),
            progress_bar=progress, tb_log_name=f"{algo}",
        )
    finally:
        wall = time.perf_counter() - t0
        metrics = safety.summary()
        metrics["wall_seconds"] = wall
        metrics["timesteps"] = int(model.num_timesteps)
        _write_json(out / "metrics.json", metrics)
        venv.close()
    model.save(out / "model.zip")
    config.update(status="done", wall_seconds=wall, finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                  final_timesteps=int(model.num_timesteps))
    _write_json(out / "config.json", config)
    return out


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2, default=_jsonable) + "\n")


def _jsonable(o: Any):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(o, Path):
        return str(o)
    return repr(o)
