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
interventions, episodes), its logged history, the wall-clock and ``torch_threads_end``
(torch's thread count after training: it should equal the config's ``torch_threads``).
"""

import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym

from agents.run_files import (  # noqa: F401  (re-exported: agents.train is the public face)
    _VERSIONED,
    _jsonable,
    _versions,
    _write_json,
    scenario_dict,
)
from agents.schedules import LinearLR, learning_rate_of  # noqa: F401  (re-exported)
from agents.train_envs import (  # noqa: F401
    _curriculum_env,
    _make_joint_vec,
    make_env,
    resolve_scenario,
)
from agents.train_model import load_init, mark_model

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

#: Hyperparameters used unless ``algo_kwargs`` overrides them (see docs/results.md). PPO:
#: ``n_steps=1024`` per env, ``learning_rate=3e-4`` (SB3's usual rate; 4096 samples per
#: update with 4 envs) and ``gamma=0.99``, with the env's shaping discount 1. Shielded
#: PPO from scratch on surveillance, fixed start, 1 M steps: 4 of 5 seeds finished the
#: prefix with them (0 of 5 with the earlier ``n_steps=256``, ``learning_rate=1e-3``,
#: ``gamma=0.997``, random-stage starts; 0 of 1 with those two at gamma 0.99 from the
#: fixed start); residual PPO on greedy-preposition did 8 suffix cycles in each of 5
#: seeds where the earlier settings did 7 (docs/results.md, "Standard PPO settings").
DEFAULT_ALGO_KWARGS: dict[str, dict[str, Any]] = {
    "ppo": {
        "n_steps": 1024,
        "batch_size": 256,
        "n_epochs": 10,
        "learning_rate": 3e-4,
        "gamma": 0.99,  # (the 5-seed runs above; --gamma auto: one objective's horizon)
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


def default_out(
    scenario: str, algo: str, shield: bool, seed: int, residual: str | None = None
) -> Path:
    """``runs/<scenario>-<algo>[-res<nominal>]-<shield|noshield>-s<seed>``."""
    name = Path(scenario).stem if str(scenario).endswith(".toml") else str(scenario)
    res = f"-res{residual}" if residual else ""
    return Path("runs") / f"{name}-{algo}{res}-{'shield' if shield else 'noshield'}-s{seed}"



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
    init: str | Path | None = None,
    critic_warmup: int = 0,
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
    vec : {"auto", "dummy", "subproc", "batched"}
        SB3 ``DummyVecEnv`` (one process), ``SubprocVecEnv``, or ``cbf_envs.vector``'s
        compiled batch (``to_sb3``; joint mode, the env's reward, no residual);
        ``"auto"`` (default): batched where the options allow it, else dummy (the reason
        is logged; :func:`agents.batched.auto_vec`).
    seed : int
        Seeds the model and the envs (env ``k`` gets ``seed + k``).
    out : path, optional
        Output directory; default ``runs/<scenario>-<algo>-<shield|noshield>-s<seed>``.
    mode : {"joint", "shared"}
        Joint action of one policy, or parameter sharing over the PettingZoo env
        (:mod:`agents.shared`; fixed-map scenarios; ``env_kwargs={"agent_rewards":
        "own"}`` gives each robot its own part of the shaping; the mode is saved with the
        model, so ``evaluate`` runs it on the joint env).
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
    reward : {"env", "progress", "geodesic"}
        Training reward: the env's own (default: ``cbf_envs.rewards.LassoReward``, a
        completion reward per objective, potential-based shaping over the whole lasso
        with the env's own shaping ``discount`` 1, a time penalty and the cost), or
        the env's ``reward="progress"`` (what the old training wrapper computed before the
        env's reward was fixed), or ``reward="geodesic"``
        (:class:`cbf_envs.geodesic.GeodesicReward`: the env's reward with goal distances
        measured around the unsafe regions, for maps with walls; shaping ``discount`` 1
        as for ``"env"``).
    residual : str, optional
        Residual RL (:mod:`agents.residual`): ``"greedy"``, ``"greedy-preposition"``,
        ``"greedy-lookahead"`` or ``"baseline"`` (Algorithm 2). The learned action is
        added to that controller's before the shield, and the policy's action head
        starts at zero, so training starts exactly at the nominal's behaviour. The
        model and ``config.json`` record the nominal; ``evaluate``/``run`` apply it
        again. Joint mode only.
    stagger : bool
        Desynchronise the vector envs (:class:`agents.curriculum.StaggeredStart`): the
        first episode of env ``k`` of ``n_envs`` is cut after ``T (n_envs - k) / n_envs``
        steps, so the envs stay ``T / n_envs`` steps apart. Joint mode only.
    random_stage : bool
        Start every training episode in an objective drawn uniformly across the lasso
        (the env's ``start_stage="random"``: where Algorithm 2's reference rollout was
        when that objective became current, :mod:`cbf_envs.stages`).
    init : path, optional
        Start from this saved model (a ``model.zip`` or a checkpoint of the same algorithm)
        instead of a fresh one: fine-tuning, e.g. a behaviour-cloned policy. Its
        observation and action spaces, mode and residual nominal must be this run's (a
        ``ValueError`` names the difference); this run's hyperparameters apply.
    critic_warmup : int
        PPO: train only the critic for the first this many timesteps
        (:class:`agents.callbacks.CriticWarmup`; for fine-tuning from ``init``, and for
        ``residual``, where the actor stays exactly the nominal until the critic has
        learnt its values). 0: off.
    gamma : float or "auto", optional
        Discount; ``"auto"``: :func:`agents.curriculum.horizon_gamma` (``1 - 1/L``, ``L``
        the mean steps per objective of greedy + shield). Default
        ``DEFAULT_ALGO_KWARGS[algo]["gamma"]`` (PPO 0.99, SAC 0.997) unless
        ``algo_kwargs`` sets it.
        With ``reward="env"`` the env's shaping ``discount`` stays the env's own 1
        (recorded in ``config.json``; ``env_kwargs={"discount": g}`` sets it): the
        undiscounted shaping telescopes over an episode, so for the discounted learner
        it adds ``(1 - gamma) Phi`` per step, ``Phi`` counting the objectives done,
        which favours being further along the lasso. Setting it to ``gamma`` (exact
        shaping for the learner) instead charges ``(1 - gamma) Phi`` for not moving;
        measured worse from scratch (docs/results.md, "Standard PPO settings").
    """
    algo = algo.lower()
    if vec == "auto":  # batched where it supports the options, else dummy (agents/batched.py)
        vec = __import__("agents.batched").batched.auto_vec(mode, reward, residual, include_reach,
                                                            scenario=scenario)
    _check_train_args(algo, mode, vec, timesteps, n_envs, scenario, max_episode_steps, residual,
                      critic_warmup)
    import torch
    from stable_baselines3 import PPO, SAC

    if torch_threads is not None:
        torch.set_num_threads(int(torch_threads))
    out = Path(out) if out is not None else default_out(scenario, algo, shield, seed, residual)
    out.mkdir(parents=True, exist_ok=True)
    hyper, gamma_info = _hyperparameters(algo, algo_kwargs, gamma, scenario, residual)
    env_kwargs = dict(env_kwargs or {})
    if reward in ("env", "geodesic"):
        env_kwargs.setdefault("discount", 1.0)  # (the env's own: see the docstring)
    if random_stage:
        env_kwargs.setdefault("start_stage", "random")
    if policy_kwargs is None:
        policy_kwargs = dict(DEFAULT_POLICY_KWARGS[algo])
    if max_episode_steps is not None:
        max_episode_steps = min(int(max_episode_steps), _registry_limit(scenario))
    venv, agents_per_env = _vec_env(
        mode, residual, stagger, scenario=scenario, shield=shield, n_envs=int(n_envs), vec=vec,
        seed=int(seed), max_episode_steps=max_episode_steps, env_kwargs=env_kwargs,
        include_reach=include_reach, correction_penalty=float(correction_penalty),
        reward=reward,
    )
    config: dict[str, Any] = {
        "scenario": str(scenario), "env_id": resolve_scenario(scenario)[0], "algo": algo,
        "shield": bool(shield), "timesteps": int(timesteps), "n_envs": int(n_envs),
        "vec": vec, "seed": int(seed), "mode": mode, "agents_per_env": agents_per_env,
        "checkpoint_freq": int(checkpoint_freq), "include_reach": bool(include_reach),
        "correction_penalty": float(correction_penalty), "reward": reward,
        "residual": residual, "stagger": bool(stagger) and mode == "joint",
        "random_stage": bool(random_stage), "gamma_auto": gamma_info, "device": device,
        "init": None if init is None else str(init), "critic_warmup": int(critic_warmup),
        "policy": "MlpPolicy", "policy_kwargs": policy_kwargs or {}, "algo_kwargs": hyper,
        "max_episode_steps": max_episode_steps, "env_kwargs": env_kwargs or {},
        "log_every": int(log_every), "torch_threads": torch_threads, "command": sys.argv,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "versions": _versions(),
        "scenario_dict": scenario_dict(str(scenario)), "status": "running",
    }
    _write_json(out / "config.json", config)
    cls = PPO if algo == "ppo" else SAC
    hyper_lr = {**hyper, "learning_rate": learning_rate_of(hyper["learning_rate"])}
    if init is not None:
        model = load_init(cls, init, venv, mode, residual, seed, device, out, hyper_lr)
    else:
        model = cls("MlpPolicy", venv, seed=int(seed), device=device, verbose=0,
                    tensorboard_log=str(out / "tb"), policy_kwargs=policy_kwargs, **hyper_lr)
        mark_model(model, mode, residual)
    wall = _learn(model, venv, out, algo, int(timesteps), int(checkpoint_freq), log_every,
                  agents_per_env, progress, int(critic_warmup))
    model.save(out / "model.zip")
    config.update(status="done", wall_seconds=wall, finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                  final_timesteps=int(model.num_timesteps))
    _write_json(out / "config.json", config)
    return out


def _check_train_args(algo, mode, vec, timesteps, n_envs, scenario, max_episode_steps,
                      residual, critic_warmup=0) -> None:
    """:func:`train`'s argument checks (a ``ValueError`` naming the bad one)."""
    if critic_warmup and (algo != "ppo" or int(critic_warmup) < 0):
        raise ValueError(f"critic_warmup needs algo='ppo' and steps >= 0, got "
                         f"{critic_warmup!r} with {algo!r}")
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


def _hyperparameters(algo, algo_kwargs, gamma, scenario, residual) -> tuple[dict, Any]:
    """The algorithm's arguments (defaults, ``algo_kwargs``, ``gamma``) and, for
    ``gamma="auto"``, what :func:`agents.curriculum.horizon_gamma` measured.
    """
    hyper = {**DEFAULT_ALGO_KWARGS[algo], **(algo_kwargs or {})}
    learning_rate_of(hyper["learning_rate"])  # (a bad one fails before any env is built)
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
    if residual is not None and algo == "sac" and "learning_starts" not in (algo_kwargs or {}):
        hyper["learning_starts"] = 0  # SAC's warm-up acts uniformly at random: skip it
    return hyper, gamma_info


def _vec_env(mode: str, residual, stagger, **env_args):
    """The training vector env of ``mode`` (joint: :func:`_make_joint_vec`; shared:
    :func:`agents.shared.make_shared_vec`) and its agent slots per env.
    """
    if residual is not None:
        env_args["residual"] = residual
    if mode == "joint":
        env_args.update(stagger=bool(stagger))
    if mode == "shared":
        from agents.shared import make_shared_vec as builder
    else:
        builder = _make_joint_vec
    return builder(**env_args)


def _registry_limit(scenario) -> int:
    """The time limit of ``scenario``'s registered id (a TOML path: its ``max_steps``)."""
    spec = gym.spec(resolve_scenario(scenario)[0])
    limit = spec.max_episode_steps
    if limit is None:  # Lasso-v0 (a TOML path): the scenario's own max_steps
        from cbf_envs.scenario import load_scenario

        limit = load_scenario(resolve_scenario(scenario)[1]["scenario"]).max_steps
    return int(limit)


def _learn(model, venv, out: Path, algo: str, timesteps: int, checkpoint_freq: int,
           log_every: int, agents_per_env: int, progress: bool, warmup: int = 0) -> float:
    """``model.learn`` with the safety callback (and checkpoints); ``metrics.json`` is
    written and the vector env closed even if training stops early. The wall seconds.
    """
    import torch
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    from agents.callbacks import SafetyCallback

    safety = SafetyCallback(log_every=log_every, agents_per_env=agents_per_env)
    callbacks = [safety]
    if warmup:
        from agents.callbacks import CriticWarmup

        callbacks.append(CriticWarmup(warmup))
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
        metrics["torch_threads_end"] = torch.get_num_threads()  # (= train's torch_threads)
        _write_json(out / "metrics.json", metrics)
        venv.close()
    return wall
