"""The simulation engine every front end shares (Gymnasium env, PettingZoo env, CLI).

:class:`Simulation` holds the joint state of a scenario's robots, applies point
velocities through the dynamics (saturated to the input limits), lets the
:class:`~cbf_envs.task.Task` switch objectives, and records the trajectory in the
format of DESIGN.md ("Trajectory file").
"""

from __future__ import annotations

import numpy as np

from cbf_envs import kernels, task_kernels
from cbf_envs.scenario import Scenario
from cbf_envs.task import StepEvents, Task
from shields.shield import CBFQP, ShieldResult

__all__ = ["Simulation"]


class Simulation:
    """One scenario's world: state, dynamics, task, and the CBF-QP for it.

    Parameters
    ----------
    scenario : Scenario
    formulation : str, optional
        Goal rows: ``"composite"`` (Theorem 1) or ``"individual"`` (eq. (9)); default
        from the scenario's ``[cbf] composite``.
    solver : str, optional
        QP backend name (default from ``[cbf] solver``).
    record : bool
        Keep the trajectory (states, actions, stages, QP times) for :meth:`trajectory`.
    plant : str, optional
        ``"exact"`` (the model's own step) or ``"robotarium"`` (rps steps the robots,
        :mod:`cbf_envs.robotarium`); default the scenario's ``plant``.
    """

    def __init__(
        self,
        scenario: Scenario,
        formulation: str | None = None,
        solver: str | None = None,
        record: bool = True,
        plant: str | None = None,
    ):
        self.scenario = scenario
        from cbf_envs.robotarium import make_plant

        self.plant = make_plant(plant or getattr(scenario, "plant", "exact"), scenario)
        self.dynamics = scenario.make_dynamics()
        self.task = Task(scenario, formulation=formulation)
        c = scenario.cbf
        self.qp = CBFQP(
            self.dynamics, scenario.dt, c.alpha, c.alpha_kind, scenario.arena,
            solver or c.solver, relax=c.relax,
        )
        self.record = record
        a = scenario.arena
        self._lo, self._hi = np.array([a[0], a[2]]), np.array([a[1], a[3]])
        self._arena = np.array(a, dtype=float)  # (xmin, xmax, ymin, ymax)
        dyn = self.dynamics  # the wall kernel's models (as the batched env's), else numpy
        self._wall = (bool(dyn.has_heading), float(getattr(dyn, "projection_distance", 0.0))) \
            if dyn.batched else None
        self.reset()

    @property
    def n(self) -> int:
        return self.scenario.n

    @property
    def x(self) -> np.ndarray:
        """Joint state (N, d), read-only; assigning it refreshes the cached labelled points."""
        return self._x

    @x.setter
    def x(self, value: np.ndarray) -> None:
        value = np.array(value, dtype=float)  # our own copy, read-only like the points
        value.flags.writeable = False
        self._x = value
        self._P = self.dynamics.point(value)
        self._P.flags.writeable = False

    def reset(self, x0: np.ndarray | None = None) -> None:
        self.x = self.scenario.initial_state() if x0 is None else x0  # the setter copies
        if self.plant is not None:
            self.x = self.plant.reset(self._x)  # a new rps episode; its poses
        self.t = 0
        self.task.reset(self._P)
        self._states = [self.x.copy()]
        self._actions: list[np.ndarray] = []
        self._stage = [self.task.index]
        self._qp_seconds: list[float] = []

    def qp_control(self) -> ShieldResult:
        """Algorithm 2's QP at the current state: the min-norm input of eq. (7) under the
        ZCBF rows of ``Sigma_i`` and the goal rows of ``Gamma_i`` (composite, Theorem 1,
        or individual, eq. (9)), with the ladder hard -> relaxed (eq. (14)) -> braking.
        ``agents.LassoQPController`` is the policy around it.
        """
        task = self.task
        return self.qp.project(self._x, None, task.safety_terms(), task.goal(), points=self._P,
                               problem=task.problem(self.qp, self._x, True))

    def points(self) -> np.ndarray:
        """Labelled points (N, 2), m (cached and read-only)."""
        return self._P

    def step(
        self, u: np.ndarray, qp_seconds: float = 0.0, saturated: bool = False
    ) -> StepEvents:
        """Apply point velocities ``u`` (N, 2), m/s, saturated to the limits, for ``dt``
        (``saturated``: ``u`` is a float array already within them, e.g. from
        :meth:`Dynamics.clip_saturate`).

        The arena is a physical wall: a labelled point that would leave it is stopped
        at the wall (the shield and Algorithm 2 never get there: their walls are ZCBFs).
        """
        if not saturated:
            u = self.dynamics.saturate(self._x, np.array(u, dtype=float).reshape(self.n, 2))
        if self.plant is not None:  # rps steps the robots; no wall: rps counts boundary errors
            x, P = self.plant.advance(self._x, u, self.scenario.dt)
        else:
            x, P = self.dynamics.advance(self._x, u, self.scenario.dt)
        if self.plant is None and self._outside(P):
            if self._wall is not None:  # (the batched env's wall, for a batch of one)
                x, P = np.array(x, dtype=float), np.array(P, dtype=float)
                task_kernels.wall_stop(*self._wall, self._arena, x, P)
            else:
                P = np.clip(P, self._lo, self._hi)
                x = self.dynamics.state_from_point(P, self.dynamics.heading(x))
        # Handed out by x / points(); Task.world and CBFQP.would_violate cache on them.
        x.flags.writeable = P.flags.writeable = False
        self._x, self._P = x, P
        self.t += 1
        ev = self.task.update(P)
        if self.record:
            self._states.append(self.x.copy())
            self._actions.append(u)
            self._stage.append(self.task.index)
            self._qp_seconds.append(qp_seconds)
        return ev

    def _outside(self, P: np.ndarray) -> bool:
        """Whether a labelled point is outside the arena (NaN: outside)."""
        return kernels.outside(np.asarray(P, dtype=float), self._arena)

    def trajectory(self) -> dict[str, np.ndarray]:
        """The DESIGN.md trajectory arrays (row 0 is the initial state)."""
        states = np.array(self._states)
        pts = np.array([self.dynamics.point(s) for s in states])
        return {
            "t": np.arange(len(states)) * self.scenario.dt,
            "positions": pts,
            "states": states,
            "actions": np.array(self._actions).reshape(-1, self.n, 2),
            "stage": np.array(self._stage, dtype=int),
            "qp_seconds": np.array(self._qp_seconds, dtype=float),
            "robots": np.array(self.scenario.robots),
            "spec": np.array(self.scenario.spec_text),
        }
