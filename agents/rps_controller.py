"""The project's controller on Robotarium poses: what an exported submission runs.

:class:`RpsController` takes the poses rps reports (``Robotarium.get_poses()``, 3 x N)
and returns the unicycle velocities (2 x N) for ``Robotarium.set_velocities``. Inside
it is the project's own code path, not a rewrite: a :class:`~cbf_envs.sim.Simulation`
whose plant is the stream of poses (so :meth:`Simulation.step` does the task's stage
switching exactly as in the env), the policy of ``cbf-envs run`` (Algorithm 2's QP,
:class:`agents.greedy.GreedyController`, or a trained MLP's deterministic action), the
env's action <-> velocity maps and, with ``shield``, the :class:`shields.wrappers`
filter step (``CBFQP.project`` of the nominal velocity). The velocities are the point
velocities through the Robotarium ``si_to_uni`` map with the scenario's projection
distance (:meth:`shields.dynamics.Unicycle.native_inputs`), as the rps plant of
:mod:`cbf_envs.robotarium` sends them.

This module imports only numpy and the project's ``cbf_envs`` / ``shields`` /
``agents.lasso_qp`` / ``agents.greedy`` modules that need no gymnasium, so
``cbf-envs export --robotarium`` can vendor it into a bundle that runs with rps alone
(the kernels as Python: no numba; QPs by :class:`CvxoptSolver`: no DAQP).
"""

from __future__ import annotations

import numpy as np

from agents.greedy import GREEDY_POLICIES
from cbf_envs.sim import Simulation
from shields.qp import QPSolver

__all__ = ["RpsController", "CvxoptSolver", "MLP"]


class CvxoptSolver(QPSolver):
    """The QP backend of a bundle: cvxopt (a dependency of rps), tolerances 1e-10.

    Same contract as :class:`shields.qp.QPSolver` (``None`` on failure, residual check
    by the caller); bounds become rows.
    """

    def __init__(self, tol: float = 1e-8):  # noqa: D107 - QPSolver's, with cvxopt
        self.name = "cvxopt"
        self.tol = float(tol)
        self.last_error, self.last_residual = "", 0.0
        from cvxopt import matrix, solvers

        self._matrix, self._solvers = matrix, solvers
        self._opts = {"show_progress": False, "abstol": 1e-10, "reltol": 1e-10,
                      "feastol": 1e-10, "maxiters": 50}
        self._impl = self._solve_cvxopt

    def _solve_cvxopt(self, P, q, G, h, lb, ub):
        n = len(q)
        rows = [np.asarray(G, dtype=float).reshape(-1, n)] if len(h) else []
        rhs = [np.asarray(h, dtype=float).reshape(-1)] if len(h) else []
        eye = np.eye(n)
        if ub is not None:
            ub = np.broadcast_to(np.asarray(ub, dtype=float), (n,))
            k = np.isfinite(ub)
            rows.append(eye[k])
            rhs.append(ub[k])
        if lb is not None:
            lb = np.broadcast_to(np.asarray(lb, dtype=float), (n,))
            k = np.isfinite(lb)
            rows.append(-eye[k])
            rhs.append(-lb[k])
        m = self._matrix
        args = [m(np.asarray(P, dtype=float)), m(np.asarray(q, dtype=float).reshape(-1, 1))]
        if rows:
            args += [m(np.vstack(rows)), m(np.concatenate(rhs).reshape(-1, 1))]
        sol = self._solvers.qp(*args, options=self._opts)
        if sol["status"] != "optimal":
            self.last_error = f"cvxopt status {sol['status']}"
            return None
        u = np.array(sol["x"], dtype=float).reshape(-1)
        if not rows:
            return u
        return self._polish(np.asarray(P, dtype=float), np.asarray(q, dtype=float).reshape(-1),
                            np.vstack(rows), np.concatenate(rhs), u,
                            np.array(sol["z"], dtype=float).reshape(-1))

    @staticmethod
    def _polish(P, q, G, h, u, z):
        """The exact minimiser on the active rows of the interior-point point ``u``
        (an active-set solver's answer, like DAQP's); ``u`` if that is not optimal.

        An interior point stops at its tolerance (about 1e-6 off on nearly degenerate
        problems); the KKT system of the rows with a positive multiplier gives the
        vertex itself.
        """
        n = len(q)
        scale = max(1.0, float(np.abs(h).max(initial=1.0)))
        slack = G @ u - h
        best = None
        for act in (slack >= -1e-9 * scale,  # the rows the point sits on
                    z > 1e-8 * max(1.0, float(z.max(initial=0.0)))):  # positive multipliers
            A = G[act]
            m = int(act.sum())
            K = np.zeros((n + m, n + m))
            K[:n, :n], K[:n, n:], K[n:, :n] = P, A.T, A
            try:
                sol = np.linalg.lstsq(K, np.concatenate([-q, h[act]]), rcond=None)[0]
            except np.linalg.LinAlgError:
                continue
            v, lam = sol[:n], sol[n:]
            if (np.isfinite(sol).all() and float(np.max(G @ v - h, initial=0.0)) <= 1e-12 * scale
                    and (lam >= -1e-9).all()):
                f = 0.5 * v @ P @ v + q @ v
                if best is None or f < best[0]:
                    best = (f, v)
        return u if best is None else best[1]
        v, lam = sol[:n], sol[n:]
        scale = max(1.0, float(np.abs(h).max(initial=1.0)))
        if (np.isfinite(v).all() and float(np.max(G @ v - h, initial=0.0)) <= 1e-12 * scale
                and (lam >= -1e-9).all()):
            return v
        return u


class MLP:
    """A deterministic SB3 MLP policy as numpy arrays (``cbf-envs export`` writes them).

    ``layers``: ``[(W, b, activation), ...]`` with ``activation`` ``"tanh"``,
    ``"relu"`` or ``""``; ``squash``: apply ``tanh`` to the output (SAC). The action is
    clipped to ``[-1, 1]`` like SB3's ``predict`` does for a Box action space.
    """

    def __init__(self, layers, squash: bool = False):
        self.layers = [(np.asarray(W, dtype=np.float32), np.asarray(b, dtype=np.float32), act)
                       for W, b, act in layers]
        self.squash = bool(squash)

    @classmethod
    def load(cls, path) -> MLP:
        """Read an ``.npz`` of ``W0, b0, act0, ...`` and ``squash``."""
        d = np.load(path, allow_pickle=False)
        k, layers = 0, []
        while f"W{k}" in d:
            layers.append((d[f"W{k}"], d[f"b{k}"], str(d[f"act{k}"])))
            k += 1
        return cls(layers, bool(d["squash"]))

    def save(self, path) -> None:
        arrays = {"squash": np.array(self.squash)}
        for k, (W, b, act) in enumerate(self.layers):
            arrays[f"W{k}"], arrays[f"b{k}"], arrays[f"act{k}"] = W, b, np.array(act)
        np.savez(path, **arrays)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        y = np.asarray(obs, dtype=np.float32).reshape(-1)
        for W, b, act in self.layers:
            y = W @ y + b
            if act == "tanh":
                y = np.tanh(y)
            elif act == "relu":
                y = np.maximum(y, 0.0)
        if self.squash:
            y = np.tanh(y)
        return np.clip(y, -1.0, 1.0)


class _Poses:
    """A plant for :class:`Simulation` that returns the next poses rps reported."""

    name = "poses"

    def __init__(self, dynamics):
        self.dynamics = dynamics
        self.next: np.ndarray | None = None

    def reset(self, x0):
        return np.array(x0, dtype=float)

    def advance(self, x, u, dt):
        x1 = np.array(self.next, dtype=float)
        return x1, self.dynamics.point(x1)


class RpsController:
    """The project's policy (and shield) from rps poses to rps velocities.

    Parameters
    ----------
    scenario : Scenario
        A unicycle scenario.
    policy : str
        ``"baseline"`` (Algorithm 2), ``"greedy"``, ``"greedy-preposition"``,
        ``"greedy-lookahead"`` (:class:`agents.greedy.GreedyController`) or ``"mlp"``
        (then ``mlp``).
    shield : bool
        Filter the policy's action through the CBF-QP, as ``shields.ShieldWrapper``.
    solver : str or QPSolver, optional
        QP backend; default the scenario's (a bundle passes :class:`CvxoptSolver`).
    mlp : MLP, optional
        The network of ``policy="mlp"``.
    residual : str, optional
        For ``policy="mlp"``: the nominal the network is residual to (``"baseline"``,
        ``"greedy"``, ``"greedy-preposition"``, ``"greedy-lookahead"``;
        :mod:`agents.residual`): the action is
        ``clip(nominal + mlp(obs), -1, 1)``.
    """

    _NOMINAL = ("baseline", *GREEDY_POLICIES)

    def __init__(self, scenario, policy: str = "baseline", shield: bool = False,
                 solver=None, mlp: MLP | None = None, residual: str | None = None):
        if policy not in self._NOMINAL + ("mlp",):
            raise ValueError(f"policy must be one of {', '.join(self._NOMINAL)} or 'mlp', "
                             f"got {policy!r}")
        if policy == "mlp" and mlp is None:
            raise ValueError("policy 'mlp' needs the network (mlp=MLP.load('policy.npz'))")
        if residual is not None and (policy != "mlp" or residual not in self._NOMINAL):
            raise ValueError(f"residual must be one of {self._NOMINAL} with policy 'mlp', "
                             f"got {residual!r} with {policy!r}")
        self.scenario, self.policy, self.shield, self.mlp = scenario, policy, bool(shield), mlp
        self.residual = residual
        self.nominal = residual if policy == "mlp" else policy
        self.sim = Simulation(scenario, record=False, solver=solver, plant="exact")
        self.sim.plant = _Poses(self.sim.dynamics)
        self.vmax = scenario.max_speed
        self.obs_builder = None
        if policy == "mlp":
            from cbf_envs.observation import ObservationBuilder

            self.obs_builder = ObservationBuilder(self.sim.task, None)
        self.greedy = None
        if self.nominal is not None and self.nominal.startswith("greedy"):
            from agents.greedy import GreedyController

            self.greedy = GreedyController(self.sim, **GREEDY_POLICIES[self.nominal])
        self._u: np.ndarray | None = None
        self.last = None  # the QPResult-bearing ShieldResult of the last QP (if any)

    # -- the env's maps (cbf_envs.env.LassoEnv) ----------------------------------------
    def action_from_velocity(self, u: np.ndarray) -> np.ndarray:
        """``LassoEnv.action_from_velocity``: u / max_speed clipped to [-1, 1], float32."""
        a = np.asarray(u, dtype=float).reshape(-1) * (1.0 / self.vmax)
        np.maximum(a, -1.0, out=a)
        np.minimum(a, 1.0, out=a)
        return a.astype(np.float32)

    def velocity_from_action(self, a: np.ndarray) -> np.ndarray:
        """``LassoEnv.step``'s velocities for action ``a``: clipped, scaled, saturated."""
        a = np.asarray(a, dtype=float).reshape(-1)
        u = self.sim.dynamics.clip_saturate(self.sim.x, a, self.vmax)
        if u is None:
            return a.reshape(self.scenario.n, 2) * self.vmax
        return u

    # -- one control period ----------------------------------------------------------
    def reset(self, poses: np.ndarray) -> None:
        """Start an episode at the poses (3, N) rps reports first."""
        self.sim.reset(np.asarray(poses, dtype=float).T)
        self._u = None

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        """Velocities ``(v, omega)`` (2, N) for the poses (3, N) rps reports now."""
        x = np.array(poses, dtype=float).T
        if self._u is None:
            if not np.array_equal(x, self.sim.x):
                self.sim.reset(x)
        else:  # the step the previous velocities made, with the task's switching
            self.sim.plant.next = x
            self.sim.step(self._u, saturated=True)
        a = self.action()
        u = self.velocity_from_action(a)
        self._u = u
        return np.ascontiguousarray(self.sim.dynamics.native_inputs(self.sim.x, u).T)

    def _controller_action(self) -> np.ndarray:
        """The action (2N,) float32 of Algorithm 2 or the greedy controller."""
        if self.greedy is not None:
            return self.action_from_velocity(self.greedy.control())
        self.last = self.sim.qp_control()
        return self.action_from_velocity(self.last.u)

    def nominal_action(self) -> np.ndarray:
        """The policy's action (2N,) float32 at the current state (before the shield)."""
        sim = self.sim
        if self.policy != "mlp":
            return self._controller_action()
        a = self.mlp(self.obs_builder.encode(sim.x, sim.points()))
        if self.residual is None:
            return a
        # agents.residual: clip(nominal + learned, -1, 1) in float32
        nom = self._controller_action()
        return np.clip(nom.astype(np.float32) + a.astype(np.float32), -1.0, 1.0).astype(
            np.float32)

    def action(self) -> np.ndarray:
        """The action the env applies: the policy's, through the shield if on."""
        a = self.nominal_action()
        if not self.shield:
            return a
        sim = self.sim
        u_nom = self.velocity_from_action(np.asarray(a, dtype=float))
        res = sim.qp.project(sim.x, u_nom, sim.task.safety_terms(), None, points=sim.points(),
                             problem=sim.task.problem(sim.qp, sim.x, False))
        self.last = res
        return self.action_from_velocity(res.u)
