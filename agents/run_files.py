"""What a run directory records: ``config.json``'s scenario dict and package versions,
and the JSON writer that turns numpy values and paths into JSON.
"""

from __future__ import annotations

import json
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

_VERSIONED = (
    "cbf-envs", "stable-baselines3", "torch", "gymnasium", "pettingzoo", "numpy",
    "supersuit", "qpsolvers", "daqp", "piqp",
)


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


def run_config_value(path: str | Path | None, key: str) -> Any:
    """``key`` of the ``config.json`` of the run that holds the model file ``path``
    (beside it, or one level up for ``checkpoints/``); None without a readable one.
    """
    if path is None:
        return None
    p = Path(path)
    for cfg in (p.parent / "config.json", p.parent.parent / "config.json"):
        if cfg.exists():
            try:
                return json.loads(cfg.read_text()).get(key)
            except (OSError, json.JSONDecodeError):
                return None
    return None


#: env arguments that change the observation: a model trained with them needs them again
OBSERVATION_KEYS = ("local_map",)


def observation_kwargs(policy: str | Path | None) -> dict[str, Any]:
    """The env arguments of :data:`OBSERVATION_KEYS` that the run of the model file
    ``policy`` trained with (its ``config.json``'s ``env_kwargs``); {} for a named policy
    or a model without a run directory.
    """
    if policy is None or not str(policy).endswith(".zip"):
        return {}
    kw = run_config_value(policy, "env_kwargs") or {}
    return {k: kw[k] for k in OBSERVATION_KEYS if kw.get(k) is not None}


def _versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in _VERSIONED:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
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
