"""Learning-rate schedules for :func:`agents.train.train` (``algo_kwargs["learning_rate"]``,
``cbf-envs train --learning-rate``).
"""

from __future__ import annotations

from typing import Any

__all__ = ["LinearLR", "learning_rate_of"]


class LinearLR:
    """A learning rate falling linearly from ``initial`` to 0 over training (SB3 calls it
    with the progress remaining, 1 -> 0; rl-zoo's ``"lin_<rate>"``). A class, so a saved
    model unpickles it anywhere.
    """

    def __init__(self, initial: float):
        self.initial = float(initial)

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.initial

    def __repr__(self) -> str:
        return f"lin_{self.initial:g}"


def learning_rate_of(value: Any) -> Any:
    """``value`` as SB3 takes it: a number stays, ``"lin_<rate>"`` (rl-zoo's spelling, e.g.
    ``"lin_3e-4"``) is a :class:`LinearLR`; anything else is a ``ValueError`` naming it.
    """
    if isinstance(value, str):
        rate = value[4:] if value.startswith("lin_") else None
        try:
            r = float(rate) if rate is not None else None
        except ValueError:
            r = None
        if r is None or not r > 0.0:
            raise ValueError(f"learning_rate must be a number > 0 or 'lin_<rate>' (e.g. "
                             f"'lin_3e-4'), got {value!r}")
        return LinearLR(r)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        if callable(value):
            return value
        raise ValueError(f"learning_rate must be a number > 0 or 'lin_<rate>', got {value!r}")
    return float(value)
