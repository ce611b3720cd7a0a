"""What every ``cbf-envs`` sub-command shares: the usage error (exit 2, one line), the
parser that raises it, the argparse integer types and the scenario loader.
"""

from __future__ import annotations

import argparse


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


#: The map families ``show``/``check``/``run`` take by name: map ``--seed`` of their env.
MAP_FAMILIES = {"random": ("cbf_envs.random_maps", "RandomLassoEnv"),
                "trap": ("cbf_envs.trap_maps", "TrapLassoEnv")}


def _scenario(s: str, seed: int = 0, map_kwargs: dict | None = None):
    """The scenario named ``s`` (built-in or TOML path), or for ``random``/``trap`` map
    ``seed`` of ``cbf_envs/RandomLasso-v0`` / ``TrapLasso-v0`` (what ``reset(seed=seed)``
    draws there, with the env options ``map_kwargs``: ``check``, ``difficulty``, ...).
    """
    if s in MAP_FAMILIES:
        import importlib

        mod, cls = MAP_FAMILIES[s]
        env = getattr(importlib.import_module(mod), cls)(**(map_kwargs or {}))
        env.reset(seed=int(seed))
        sc = env.scenario
        env.close()
        return sc
    if map_kwargs:
        raise ValueError(f"map options {sorted(map_kwargs)} are for the map families "
                         f"{sorted(MAP_FAMILIES)}, not scenario {s!r}")
    from cbf_envs.scenario import load_scenario

    return load_scenario(s)
