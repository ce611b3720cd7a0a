"""Algorithm 2: the QP-based controller that solves the lasso objectives in turn.

For the current objective ``R_i(Sigma_i, Gamma_i)`` it solves the min-norm QP of
eq. (7): ``min ||u||^2`` subject to the ZCBF rows of ``Sigma_i`` (eq. (4)), the FCBF
rows of ``Gamma_i`` (composite, Theorem 1, or individual, eq. (9)), inter-robot
distances, arena walls and input limits, with the ladder hard -> relaxed (eq. (14)) ->
braking. Switching (``x in Gamma_i`` -> ``i+1``, suffix forever) is done by
:class:`cbf_envs.task.Task` after every step.
"""

from __future__ import annotations

import numpy as np

from cbf_envs.sim import Simulation
from shields.shield import ShieldResult

__all__ = ["LassoQPController", "LassoQPPolicy"]


class LassoQPController:
    """Algorithm 2 on a :class:`~cbf_envs.sim.Simulation` (point velocities in m/s)."""

    def __init__(self, sim: Simulation):
        self.sim = sim
        self.last: ShieldResult | None = None

    def control(self) -> np.ndarray:
        """The QP input (N, 2), m/s, for the simulation's current state and objective."""
        self.last = self.sim.qp_control()
        return self.last.u


class LassoQPPolicy:
    """Algorithm 2 as an SB3-style policy for a ``cbf_envs`` Gymnasium env.

    ``predict`` reads the env's simulation state (the paper's controller is model
    based; it does not learn from the observation) and returns the normalised action
    that the env maps back to the QP's velocities.

    Parameters
    ----------
    env : gymnasium.Env
        A ``cbf_envs`` env (any wrappers around it).
    """

    def __init__(self, env):
        self.env = env
        self.controller: LassoQPController | None = None

    def _sim(self) -> Simulation:
        return self.env.unwrapped.sim

    def predict(self, observation=None, state=None, episode_start=None, deterministic=True):
        """Return ``(action, state)`` like SB3's ``BasePolicy.predict``."""
        sim = self._sim()
        if self.controller is None or self.controller.sim is not sim:
            self.controller = LassoQPController(sim)
        u = self.controller.control()
        action = self.env.unwrapped.action_from_velocity(u)
        return action, state
