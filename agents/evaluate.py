"""Evaluation of a policy on a scenario: task completion, safety, shield use, effort.

:func:`evaluate` runs ``episodes`` episodes with explicit seeds ``seed, seed + 1, ...``
(``reset(seed=...)``; a stochastic model policy is also seeded per episode through
``torch.manual_seed``) and returns a JSON-able dict; :func:`format_table` prints several
results side by side (Markdown). Per-episode metrics:

=====================  ==================================================================
key                    meaning
=====================  ==================================================================
``prefix_done``        the prefix of the lasso was completed (bool)
``cycles``             suffix cycles completed
``final_stage``        index of the objective in force at the end (0-based)
``steps_to_prefix``    steps until the prefix was done (None if never)
``cost``               sum of ``info["cost"]`` (violated safety literals x steps)
``collisions``         steps with two robots closer than ``collision_distance``
``intervention_rate``  fraction of steps the shield changed the action (shielded only)
``mean_correction``    mean ``||u - u_nom||`` per step, m/s (shielded only)
``effort``             mean over steps and robots of ``|u_i|^2`` of the *applied*
                       velocities, (m/s)^2
``relaxed``            steps whose shield QP relaxed a safety row (slack > 0)
``fallback``           steps on the shield's braking rung
``stalled``            ``info["stalled"]`` was ever true (no progress: deadlock)
``infeasible``         baseline only: steps where Algorithm 2's QP was not the hard QP
                       (``controller.last.rung != "hard"``: relaxed or braking)
``success``            with ``success_cycles``: prefix done and ``cycles`` >= the
                       reference's (e.g. Algorithm 2's on the same seed,
                       :func:`reference_cycles`)
=====================  ==================================================================

Summary: for every numeric metric the mean, median and a **95 % Student-t interval**
(``scipy.stats.t``) over episodes (``steps_to_prefix`` over the episodes that finished the
prefix); for every boolean metric (``prefix_done``, ``success``, ``stalled``,
``any_cost``, ``any_infeasible``) the rate and a **95 % Wilson score interval**
(``scipy.stats.binomtest``). For a model, ``training`` holds the safety totals of its
training run (:func:`training_stats`: cost per training step, interventions). Across
training seeds: :mod:`agents.campaign`. ``video=`` records the first episode
(:mod:`agents.video`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.eval_stats import (  # noqa: F401  (re-exported: agents.evaluate is the public face)
    _CONFIDENCE,
    _NUMERIC,
    _fmt,
    format_table,
    summarize,
    t_interval,
    wilson_interval,
)

__all__ = [
    "evaluate",
    "format_table",
    "load_model",
    "load_policy",
    "reference_cycles",
    "summarize",
    "training_stats",
    "t_interval",
    "wilson_interval",
]


class _AppliedVelocity(gym.Wrapper):
    """Remember the point velocities (N, 2), m/s, of the action that reaches the env."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.last_u: np.ndarray | None = None

    def step(self, action):
        self.last_u = self.env.unwrapped.velocity_from_action(action)
        return self.env.step(action)


def load_model(path: str | Path, device: str = "cpu"):
    """Load an SB3 model: the algo of the sibling ``config.json`` if present, else PPO,
    then SAC.
    """
    from stable_baselines3 import PPO, SAC

    path = Path(path)
    if not path.exists():
        raise ValueError(f"model file {str(path)!r} does not exist")
    cfg = path.parent / "config.json"
    table = {"ppo": PPO, "sac": SAC}
    if cfg.exists():
        algo = json.loads(cfg.read_text()).get("algo", "ppo")
        if algo in table:
            return table[algo].load(path, device=device)
    errors = []
    for cls in (PPO, SAC):
        try:
            return cls.load(path, device=device)
        except Exception as e:  # noqa: BLE001 - try the next algorithm
            errors.append(f"{cls.__name__}: {e}")
    raise ValueError(f"could not load {str(path)!r} as PPO or SAC ({'; '.join(errors)})")


def load_policy(path: str | Path, env: gym.Env, device: str = "cpu"):
    """A saved model as a policy on ``env``: the SB3 model itself, or, for a residual
    model (:func:`agents.residual.residual_of`), a :class:`~agents.residual.ResidualPolicy`
    that adds the same nominal controller it was trained on, or, for a parameter-sharing
    model (``--mode shared``, :func:`agents.shared.mode_of`), a
    :class:`~agents.shared.SharedPolicy` that runs it on every robot's view. Raises
    ``ValueError`` when the model's observation shape is not the env's (one robot's
    view's, for a shared model).
    """
    from agents.residual import ResidualPolicy, residual_of
    from agents.shared import SharedPolicy, mode_of

    model = load_model(path, device=device)
    if mode_of(model, path) == "shared":  # one robot's view: run per robot
        return SharedPolicy(model, env)
    want, got = model.observation_space.shape, env.observation_space.shape
    if want != got:
        raise ValueError(
            f"model {str(path)!r} expects observations of shape {want}, the env gives {got}"
        )
    nominal = residual_of(model, path)
    return model if nominal is None else ResidualPolicy(model, nominal, env)


def _policy(policy: str, env: gym.Env, seed: int):
    if Path(str(policy)).is_dir() and (Path(str(policy)) / "model.zip").is_file():
        policy = str(Path(str(policy)) / "model.zip")  # an SB3 run directory
    elif Path(str(policy)).is_dir():  # an RLlib run directory or checkpoint
        from agents.rllib import load_policy as load_rllib_policy

        return load_rllib_policy(policy, env), True
    if str(policy).endswith(".zip"):
        import torch

        torch.set_num_threads(1)  # small MLPs: more threads only contend on a shared CPU
        return load_policy(policy, env), True
    from agents.policies import make_policy

    return make_policy(str(policy), env, seed), False


def evaluate(
    scenario: str,
    policy: str,
    shield: bool,
    episodes: int = 10,
    seed: int = 0,
    max_steps: int | None = None,
    deterministic: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    include_reach: bool = False,
    success_cycles: int | Sequence[int] | None = None,
    video: str | Path | None = None,
    video_every: int = 5,
) -> dict[str, Any]:
    """Evaluate ``policy`` on ``scenario`` (module docstring).

    Parameters
    ----------
    scenario : str
        Built-in name, TOML path or ``"random"`` (``cbf_envs/RandomLasso-v0``).
    policy : str
        ``baseline`` (Algorithm 2), ``random``, ``zero``, ``adversarial``, a path to an
        SB3 ``MODEL.zip``, or an RLlib run directory / checkpoint
        (:func:`agents.rllib.load_policy`).
    shield : bool
        Pass every action through the CBF-QP shield.
    episodes : int
        Number of episodes.
    seed : int
        Reset seed of the first episode; episode ``k`` uses ``seed + k``.
    max_steps : int, optional
        Time limit per episode (default: the registry's).
    deterministic : bool
        Deterministic actions of a model policy.
    env_kwargs : dict, optional
        Env arguments, e.g. ``{"check": False}`` for raw RandomLasso maps.
    include_reach : bool
        Shield option: also impose the current goal's FCBF rows.
    success_cycles : int or sequence of int, optional
        An episode is a success when it finished the prefix and completed at least this
        many suffix cycles (one number, or one per episode, e.g. the cycles of the
        baseline on the same seeds: :func:`reference_cycles`); adds ``success`` and
        ``reference_cycles`` to every episode and ``success_rate`` to the summary.
    video : path, optional
        Record the first episode to this ``.mp4`` or ``.gif`` (:mod:`agents.video`).
    video_every : int
        Keep every ``video_every``-th frame (30 frames per second of video).
    """
    from agents.train import make_env

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    refs = _per_episode(success_cycles, episodes)
    if video is not None:
        from agents.video import check_video_path

        check_video_path(video)
    from agents.run_files import observation_kwargs

    # a model trained with an observation option (local_map) gets it again
    env_kwargs = {**observation_kwargs(policy), **(env_kwargs or {})} or None
    env, rec, recorder = _eval_env(make_env(
        scenario, shield=False, max_episode_steps=max_steps, env_kwargs=env_kwargs,
        render_mode="rgb_array" if video is not None else None,
    ), shield, include_reach, video, video_every)
    pol, is_model = _policy(policy, env, seed)
    rows = []
    try:
        for k in range(episodes):
            rows.append(_episode(env, rec, pol, is_model, seed + k, deterministic, shield,
                                 policy == "baseline"))
            if refs is not None:
                rows[-1]["reference_cycles"] = refs[k]
                rows[-1]["success"] = bool(rows[-1]["prefix_done"]
                                           and rows[-1]["cycles"] >= refs[k])
        if recorder is not None:
            recorder.save(video)
    finally:
        env.close()
    out = {
        "scenario": str(scenario),
        "policy": str(policy),
        "shield": bool(shield),
        "seed": int(seed),
        "deterministic": bool(deterministic),
        "max_steps": max_steps,
        "env_kwargs": env_kwargs or {},
        "episodes": rows,
        "summary": summarize(rows),
    }
    if video is not None:
        out["video"] = str(video)
    if str(policy).endswith(".zip"):
        out["training"] = training_stats(policy)
    return out


def _eval_env(base_env: gym.Env, shield: bool, include_reach: bool, video, video_every: int):
    """``(env, rec, recorder)``: the env the policy acts on (shielded and recorded if
    asked), the wrapper that remembers the applied velocities, the video recorder or None.
    """
    rec = _AppliedVelocity(base_env)
    env: gym.Env = rec
    if shield:
        from shields.wrappers import ShieldWrapper

        env = ShieldWrapper(rec, include_reach=include_reach)
    recorder = None
    if video is not None:
        from agents.video import VideoRecorder

        env = recorder = VideoRecorder(env, every=video_every)
    return env, rec, recorder


def _per_episode(values, episodes: int) -> list[int] | None:
    if values is None:
        return None
    if isinstance(values, (int, np.integer)):
        return [int(values)] * episodes
    vals = [int(v) for v in values]
    if len(vals) != episodes:
        raise ValueError(
            f"success_cycles has {len(vals)} entries, expected one per episode ({episodes})"
        )
    return vals


def reference_cycles(
    scenario: str, reference: str, episodes: int, seed: int = 0,
    max_steps: int | None = None, env_kwargs: dict[str, Any] | None = None,
) -> list[int]:
    """Suffix cycles of the ``reference`` policy on the episodes ``seed, seed + 1, ...``:
    ``"baseline"``, ``"greedy"``, ... with ``"+shield"`` appended to shield it
    (``"greedy+shield"``), or a ``.json`` file written by ``cbf-envs evaluate --json``
    whose episodes have those seeds (the reference is then not run again).
    """
    if str(reference).endswith(".json"):
        p = Path(reference)
        if not p.exists():
            raise ValueError(f"reference file {reference!r} does not exist")
        data = json.loads(p.read_text())
        rows = data["runs"][0]["episodes"] if "runs" in data else data["episodes"]
        by_seed = {int(r["seed"]): int(r["cycles"]) for r in rows}
        seeds = range(seed, seed + episodes)
        missing = [s for s in seeds if s not in by_seed]
        if missing:
            raise ValueError(
                f"reference file {reference!r} has no episode with seed(s) {missing[:5]}: "
                f"evaluate the reference on seeds {seed}..{seed + episodes - 1} first"
            )
        return [by_seed[s] for s in seeds]
    name, shield = (reference[: -len("+shield")], True) if reference.endswith("+shield") \
        else (reference, False)
    res = evaluate(scenario, name, shield, episodes=episodes, seed=seed, max_steps=max_steps,
                   env_kwargs=env_kwargs)
    return [int(r["cycles"]) for r in res["episodes"]]


def training_stats(model_path: str | Path) -> dict[str, Any] | None:
    """The safety totals of the training run that produced ``model_path``: its
    ``metrics.json`` (beside the model, or one level up for a checkpoint), as
    ``cost_rate`` (cost per training step), ``total_cost``, ``steps``,
    ``intervention_rate``, ``episodes``, ``prefix_done_episodes``, ``mean_cycles``;
    None when there is no such file.
    """
    p = Path(model_path)
    for m in (p.parent / "metrics.json", p.parent.parent / "metrics.json"):
        if m.exists():
            d = json.loads(m.read_text())
            steps = int(d.get("steps", 0))
            keys = ("total_cost", "intervention_rate", "episodes", "prefix_done_episodes",
                    "mean_cycles", "fallbacks", "relaxed")
            out = {k: d[k] for k in keys if k in d}
            out["steps"] = steps
            out["cost_rate"] = float(d.get("total_cost", 0.0)) / max(steps, 1)
            out["file"] = str(m)
            return out
    return None


def _episode(env, rec, pol, is_model, seed, deterministic, shield, baseline) -> dict[str, Any]:
    obs, info = env.reset(seed=seed)
    if is_model:
        import torch

        torch.manual_seed(seed)
    elif hasattr(pol, "rng"):
        pol.rng = np.random.default_rng(seed)
    steps = cost = collisions = interventions = relaxed = fallback = infeasible = 0
    correction = effort = ret = 0.0
    steps_to_prefix = 0 if info.get("prefix_done", False) else None  # empty prefix
    stalled = False
    done = False
    while not done:
        action, _ = pol.predict(obs, deterministic=deterministic)
        if baseline and pol.controller is not None and pol.controller.last is not None:
            infeasible += int(pol.controller.last.rung != "hard")
        obs, r, term, trunc, info = env.step(action)
        done = term or trunc
        steps += 1
        ret += float(r)
        cost += float(info["cost"])
        collisions += int(bool(info.get("collision", False)))
        stalled = stalled or bool(info.get("stalled", False))
        if steps_to_prefix is None and info["prefix_done"]:
            steps_to_prefix = steps
        u = rec.last_u
        effort += float(np.mean(np.sum(np.asarray(u) ** 2, axis=1)))
        sh = info.get("shield")
        if sh is not None:
            interventions += int(bool(sh["intervened"]))
            correction += float(sh["correction_norm"])
            relaxed += int(float(sh["slack"]) > 0)
            fallback += int(bool(sh["fallback"]))
    n = max(steps, 1)
    row: dict[str, Any] = {
        "seed": int(seed),
        "steps": steps,
        "return": ret,
        "prefix_done": bool(info["prefix_done"]),
        "cycles": int(info["cycles"]),
        "final_stage": int(info["stage"]),
        "steps_to_prefix": steps_to_prefix,
        "cost": float(cost),
        "collisions": collisions,
        "effort": effort / n,
        "stalled": bool(stalled),
        "relaxed": relaxed,
        "fallback": fallback,
    }
    if shield:
        row["intervention_rate"] = interventions / n
        row["mean_correction"] = correction / n
    if baseline:
        row["infeasible"] = infeasible
    base = env.unwrapped
    if hasattr(base, "_map_info"):
        row["map"] = {k: v for k, v in base._map_info.items()}
    return row
