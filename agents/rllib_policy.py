"""Loading a trained RLlib policy: checkpoints of a run directory and :class:`RLlibPolicy`,
SB3's ``predict(obs, deterministic=True)`` on the Gymnasium env's joint observation
(each robot's PettingZoo observation rebuilt by :func:`agents.rllib.agent_observations`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from agents.rllib_env import agent_observations, require_ray


# -- loading a trained policy -------------------------------------------------------------
def is_rllib_run(path: str | Path) -> bool:
    """True if ``path`` is an RLlib run directory or an algorithm checkpoint."""
    p = Path(path)
    return p.is_dir() and (
        _is_checkpoint(p) or _is_checkpoint(p / "checkpoint") or (p / "checkpoints").is_dir()
    )


def _is_checkpoint(p: Path) -> bool:
    return (p / "learner_group").is_dir() or (p / "rllib_checkpoint.json").exists()


def find_checkpoint(path: str | Path) -> Path:
    """The algorithm checkpoint of a run directory (``checkpoint/``, else the latest of
    ``checkpoints/``) or ``path`` itself if it is one; ``ValueError`` otherwise.
    """
    p = Path(path)
    if not p.exists():
        raise ValueError(f"no RLlib run or checkpoint at {str(p)!r}")
    if _is_checkpoint(p):
        return p
    if _is_checkpoint(p / "checkpoint"):
        return p / "checkpoint"
    found = sorted(c for c in (p / "checkpoints").glob("*") if _is_checkpoint(c))
    if found:
        return found[-1]
    raise ValueError(
        f"{str(p)!r} is not an RLlib run directory (no checkpoint/ inside) nor an RLlib "
        "checkpoint (no learner_group/); pass the --out directory of "
        "'cbf-envs train S --engine rllib'"
    )


def _module_dir(ckpt: Path) -> Path:
    d = ckpt / "learner_group" / "learner" / "rl_module"
    if not d.is_dir():
        raise ValueError(f"checkpoint {str(ckpt)!r} has no learner_group/learner/rl_module/")
    return d


class RLlibPolicy:
    """A trained RLlib multi-agent policy with SB3's ``predict`` on the joint observation.

    ``modules`` maps module id to RLModule; ``mapping`` robot name to module id.
    ``predict(obs)`` needs the ``LassoEnv`` (``env.unwrapped``) the observation came from,
    to rebuild each robot's own observation (:func:`agent_observations`).
    """

    def __init__(self, modules: dict, mapping: dict[str, str], lasso_env, checkpoint: Path):
        self.modules = modules
        self.mapping = mapping
        self.lasso_env = lasso_env
        self.checkpoint = Path(checkpoint)
        self.robots = list(lasso_env.scenario.robots)
        missing = sorted(set(mapping.values()) - set(modules))
        if missing:
            raise ValueError(f"checkpoint {str(checkpoint)!r} lacks the modules {missing}")

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        import torch

        per_agent = agent_observations(self.lasso_env, observation)
        joint = np.zeros(2 * len(self.robots), dtype=np.float32)
        groups: dict[str, list[int]] = {}
        for i, r in enumerate(self.robots):
            groups.setdefault(self.mapping[r], []).append(i)
        with torch.no_grad():
            for mid, idx in groups.items():
                module = self.modules[mid]
                batch = torch.from_numpy(np.stack([per_agent[self.robots[i]] for i in idx]))
                out = module.forward_inference({"obs": batch})
                dist = module.get_inference_action_dist_cls().from_logits(
                    out["action_dist_inputs"]
                )
                if deterministic:
                    dist = dist.to_deterministic()
                act = np.asarray(dist.sample().cpu().numpy(), dtype=np.float32)
                for row, i in enumerate(idx):
                    joint[2 * i: 2 * i + 2] = np.clip(act[row].reshape(-1)[:2], -1.0, 1.0)
        return joint, state


def load_policy(path: str | Path, env) -> RLlibPolicy:
    """An :class:`RLlibPolicy` from an RLlib run directory or checkpoint, for ``env``
    (a Gymnasium ``cbf_envs`` env, wrapped or not) of the same scenario.
    """
    ckpt = find_checkpoint(path).resolve()  # RLlib (pyarrow) wants absolute paths
    require_ray()
    import torch
    from ray.rllib.core.rl_module.rl_module import RLModule

    torch.set_num_threads(1)  # small MLPs: more threads only contend on a shared CPU

    base = env.unwrapped
    robots = list(base.scenario.robots)
    mdir = _module_dir(ckpt)
    ids = sorted(d.name for d in mdir.iterdir() if d.is_dir())
    if "shared" in ids:
        mapping = {r: "shared" for r in robots}
    else:
        missing = [r for r in robots if r not in ids]
        if missing:
            raise ValueError(
                f"checkpoint {str(ckpt)!r} has modules {ids}, not one per robot of "
                f"{base.scenario.name} ({robots}): was it trained on another scenario?"
            )
        mapping = {r: r for r in robots}
    modules = {m: RLModule.from_checkpoint(str(mdir / m)) for m in set(mapping.values())}
    want = base.obs_builder.agent_bounds()[0].shape
    for m, mod in modules.items():
        got = getattr(mod, "observation_space", None)
        if got is not None and tuple(got.shape) != tuple(want):
            raise ValueError(
                f"module {m!r} of {str(ckpt)!r} expects observations of shape {got.shape}, "
                f"scenario {base.scenario.name} gives {want}"
            )
        mod.eval()
    return RLlibPolicy(modules, mapping, base, ckpt)


def read_run_config(path: str | Path) -> dict[str, Any]:
    """``config.json`` of the run a checkpoint belongs to (``{}`` if none)."""
    p = Path(path)
    for d in (p, p.parent, p.parent.parent):
        cfg = d / "config.json"
        if cfg.exists():
            return json.loads(cfg.read_text())
    return {}
