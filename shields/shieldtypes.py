"""The data types of the shield (re-exported by :mod:`shields.shield`): the terms a
:class:`shields.shield.CBFQP` takes (:class:`SafetyTerm`, :class:`GoalSpec`), what one
projection returns (:class:`ShieldResult`, its :class:`StepContext`, its
``info["shield"]`` dict as an :class:`InfoDict`), and the discrete-time check of
``(alpha, dt)`` (:func:`alpha_dt_error`).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from shields.barriers import Barrier
from shields.problem import Problem
from shields.qp import QPResult

__all__ = ["SafetyTerm", "GoalSpec", "ShieldResult", "InfoDict", "TIMING_KEYS",
           "alpha_dt_error", "StepContext"]

#: Wall-clock keys of :meth:`ShieldResult.timings`; not in the step info by default, so
#: that two runs with one seed give identical infos.
TIMING_KEYS = ("solve_seconds", "build_seconds")

_ATOMIC = (float, int, bool, str, type(None))


class InfoDict(dict):
    """A ``dict`` whose :func:`copy.deepcopy` copies immutable scalar values by reference.

    Step infos are mostly floats, bools and strings, and SB3's ``DummyVecEnv``
    deep-copies every env's info on every step; the generic deepcopy visits each value
    through its dispatch table. This one copies scalars (and tuples of strings) as they
    are and deep-copies anything else (nested dicts, arrays), so the result is a deep
    copy all the same. It pickles and JSON-encodes as a ``dict``.
    """

    __slots__ = ()

    def __deepcopy__(self, memo):
        out = InfoDict()
        for k, v in self.items():
            t = type(v)
            if t in _ATOMIC or (t is tuple and all(type(e) is str for e in v)):
                out[k] = v
            else:
                out[k] = copy.deepcopy(v, memo)
        return out

    def __reduce__(self):  # unpickles as a plain dict (no import of shields needed)
        return dict, (dict(self),)


@dataclass
class SafetyTerm:
    """A ZCBF term and the slack weight of each of its rows (eq. (14)'s ``W``)."""

    barrier: Barrier
    weight: float | np.ndarray = 1.0

    def weights(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.weight, dtype=float), (self.barrier.k,))


@dataclass
class GoalSpec:
    """Goal rows of the current objective: ``Gamma = cap_i {h_i >= 0}``.

    ``terms`` are single-row barriers (one per goal literal); ``formulation`` is
    ``"composite"`` (Theorem 1) or ``"individual"`` (eq. (9), eq. (12) with ``rho = 0``).
    Rates use each term's distance-like :meth:`Barrier.metric`, so ``gamma`` is m/s.
    """

    terms: Sequence[Barrier]
    gamma: float = 0.1
    rho: float = 0.5
    formulation: str = "composite"
    weights: np.ndarray | None = None


class StepContext(NamedTuple):
    """What a projection computed at the state ``x`` (:attr:`ShieldResult.context`): the
    labelled points (N, 2), the compiled :class:`~shields.problem.Problem` and the
    values ``h`` of its ZCBF rows there. :meth:`CBFQP.would_violate` takes it to check
    the same step without recomputing them (nothing is keyed on object identity).
    """

    x: np.ndarray
    points: np.ndarray
    problem: Problem
    h: np.ndarray


_new_context = tuple.__new__  # (StepContext without its keyword-handling __new__)


@dataclass
class ShieldResult:
    """What one :meth:`CBFQP.project` call did (the ``info["shield"]`` payload).

    ``u`` (N, 2) m/s; ``correction`` = ``||u - u_nom||`` (m/s); ``slack`` per relaxed
    row (``dh/dt`` units, nonzero only on the relaxed rung); ``fallback`` True when the
    braking rung was used or a non-finite ``u_nom`` was replaced. ``info()`` adds to the
    documented keys ``fault`` (the solver fault that made the step brake, ``""`` when
    none, see :class:`shields.qp.QPSolver`) and ``goal_slack`` (m/s the goal rate fell
    short on the ``"goal_relaxed"`` rung, else 0).
    """

    u: np.ndarray
    u_nom: np.ndarray
    qp: QPResult
    correction: float
    intervened: bool
    fallback: bool
    build_seconds: float
    message: str = ""
    extra: dict = field(default_factory=dict)
    context: StepContext | None = None  # (set by CBFQP.project)

    @property
    def rung(self) -> str:
        return self.qp.rung

    @property
    def solve_seconds(self) -> float:
        return self.qp.seconds

    def _slacks(self) -> dict:
        if self.qp.rung != "relaxed":  # slacks are zero on the other rungs
            return {}
        return {
            n: float(s) for n, s in zip(self.qp.slack_names, self.qp.slack, strict=False) if s > 0
        }

    def timings(self) -> dict:
        """Wall-clock seconds of this call: ``solve_seconds`` and ``build_seconds``."""
        return {"solve_seconds": float(self.qp.seconds),
                "build_seconds": float(self.build_seconds)}

    def info(self, timings: bool = False) -> dict:
        """The ``info["shield"]`` dict (floats and bools only; JSON-able).

        Deterministic: a function of the state and the action only. ``timings=True``
        adds the wall-clock keys of :meth:`timings` (for benchmarks).
        """
        relaxed = self.qp.rung == "relaxed"  # slacks are zero on the other rungs
        out = InfoDict({
            "intervened": bool(self.intervened),
            "correction_norm": float(self.correction),
            "slack": float(self.qp.max_slack) if relaxed else 0.0,
            "slacks": self._slacks() if relaxed else {},
            "fallback": bool(self.fallback),
            "rung": self.qp.rung,
            "hard_infeasible": bool(self.qp.hard_infeasible),
            "message": self.message or self.qp.message,
            "fault": self.qp.fault,  # the solver fault that made it brake ("" if none)
            "goal_slack": self.qp.goal_slack,  # goal-rate shortfall on "goal_relaxed"
        })
        if timings:
            out.update(self.timings())
        return out


def alpha_dt_error(alpha: float, dt: float, kind: str = "linear") -> str:
    """Why ``(alpha, dt)`` breaks the discrete-time ZCBF guarantee, or ``""`` if it does not.

    The linear rows give ``h(x') >= (1 - alpha dt) h(x)``, safe only if ``alpha * dt < 1``
    (``alpha`` in 1/s, ``dt`` in s). The cubic kind has no such bound (see the module
    docstring). Used by :class:`CBFQP` (raises ValueError with it) and by the scenario
    loader (``[cbf] alpha`` and ``dt``).
    """
    if kind != "linear":
        return ""
    try:
        a, t = float(alpha), float(dt)
    except (TypeError, ValueError):
        return ""  # (the callers check the types themselves)
    if not a * t >= 1.0:  # (NaN: left to the callers' own checks)
        return ""
    return (
        f"alpha * dt = {a:g} * {t:g} = {a * t:g} must be < 1: the discrete-time ZCBF "
        f"guarantee h(x') >= (1 - alpha dt) h(x) needs it; lower alpha below 1/dt = "
        f"{1.0 / t:g} 1/s or dt below 1/alpha = {1.0 / a:g} s"
    )
