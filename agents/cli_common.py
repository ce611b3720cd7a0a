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


def _scenario(s: str):
    from cbf_envs.scenario import load_scenario

    return load_scenario(s)
