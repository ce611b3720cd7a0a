"""The greedy nominal controller: every robot with a goal heads straight for it at full speed.

The second baseline of DESIGN.md ("Compare with the simplest strong baseline"). For the
current objective ``R_i(Sigma_i, Gamma_i)`` each goal literal of ``Gamma_i`` is read
through the distance-like metric of its barrier (:meth:`shields.barriers.Barrier.metric`,
metres, the same function the FCBF goal rows use): while the literal is not held by at
least ``margin`` metres, every robot its Jacobian touches moves along that robot's
gradient, i.e. straight towards the region for ``robot.region`` (the unit vector to a
disc's centre) and straight away from it for ``!robot.region``. A robot touched by
several unmet literals follows the sum of their gradients. Every moving robot drives at
``max_speed``; the others stay (zero velocity). The controller ignores ``Sigma_i``: it
is a *nominal* controller, meant to be passed through the CBF-QP shield
(``--policy greedy --shield``); alone it runs through obstacles.

With ``preposition=True`` a robot that has nothing to do in the current objective heads
for its goal in the next objective whose goal names it (in lasso order, the suffix
repeating), so it is already there when that objective comes.

Three options make it faster under the shield (``--policy greedy-lookahead`` turns on all
three with preposition; ``python scripts/greedy_variants.py`` measures each alone):

* ``lookahead``: a moving robot whose goal and next goal (its next positive
  ``robot.region`` literal in lasso order) are discs aims at the point ``margin`` inside
  its goal that minimises the distance to it plus the distance on to the next disc,
  rather than at the centre: it enters where it will leave. Other shapes keep the
  gradient direction. Still a local controller: an entry point level with an obstacle's
  face deadlocks under the shield as the centre does (``tests/test_greedy.py``, every
  shape and dynamics).
* ``separation`` (m): a robot sharing its goal disc with a robot already aimed (robots
  in index order) aims at least this far from that robot's aim point, so two robots
  bound for one disc do not converge until the collision rows slow both.
* ``anticipate`` (dimensionless) and ``anticipate_range`` (m): every connectivity row of
  the current ``Sigma`` whose distance-like metric is below ``anticipate_range`` adds
  ``anticipate * (1 - metric / anticipate_range)`` times its unit gradient to the
  moving robots' directions: they close up before the row binds, instead of the shield
  slowing them at the neck.

:class:`GreedyPolicy` wraps it in SB3's ``predict`` signature for a ``cbf_envs``
Gymnasium env (raw or under any wrappers: it reads ``env.unwrapped``);
:class:`GreedyParallelPolicy` does the same for the PettingZoo ``ParallelEnv`` and
returns the per-agent action dict.
"""

from __future__ import annotations

import numpy as np

from cbf_envs.sim import Simulation

__all__ = ["GreedyController", "GreedyPolicy", "GreedyParallelPolicy", "DEFAULT_MARGIN",
           "GREEDY_POLICIES"]

#: Depth (m) inside a goal literal at which a robot stops: deep enough that the next
#: step (at most ``max_speed * dt``, 6.6 mm in the case study) does not leave it.
DEFAULT_MARGIN = 0.02

#: Unit vectors at 1-degree steps: the candidate entry points of ``lookahead``.
_RING_ANGLES = np.linspace(0.0, 2 * np.pi, 360, endpoint=False)
_RING = np.stack([np.cos(_RING_ANGLES), np.sin(_RING_ANGLES)], axis=1)

#: The greedy policy names (``--policy``, ``--residual``) and their controller options.
GREEDY_POLICIES = {
    "greedy": {},
    "greedy-preposition": {"preposition": True},
    "greedy-lookahead": {"preposition": True, "lookahead": True, "separation": 0.2,
                         "anticipate": 0.5},
}


class GreedyController:
    """The greedy input (N, 2), m/s, of a :class:`~cbf_envs.sim.Simulation` (docstring).

    Parameters
    ----------
    sim : Simulation
    preposition : bool
        Move robots idle in the current objective towards their next goal.
    margin : float
        A goal literal counts as met (its robots stop) once its metric is >= ``margin`` m.
    lookahead : bool
        Aim at each goal disc's entry point towards the next goal (module docstring).
    separation : float
        Metres between the aim points of robots bound for one disc (with ``lookahead``).
    anticipate, anticipate_range : float
        Gain and range (m) of the push away from nearly binding connectivity rows.
    """

    def __init__(self, sim: Simulation, preposition: bool = False,
                 margin: float = DEFAULT_MARGIN, lookahead: bool = False,
                 separation: float = 0.0, anticipate: float = 0.0,
                 anticipate_range: float = 0.1):
        for name, v, ok, bound in (("margin", margin, margin >= 0, ">= 0"),
                                   ("separation", separation, separation >= 0, ">= 0"),
                                   ("anticipate", anticipate, anticipate >= 0, ">= 0"),
                                   ("anticipate_range", anticipate_range,
                                    anticipate_range > 0, "> 0")):
            if not (np.isfinite(v) and ok):
                raise ValueError(f"{name} must be a finite number {bound}, got {v!r}")
        self.sim = sim
        self.preposition = bool(preposition)
        self.margin = float(margin)
        self.lookahead = bool(lookahead)
        self.separation = float(separation)
        self.anticipate = float(anticipate)
        self.anticipate_range = float(anticipate_range)
        self.aims: dict[int, np.ndarray] = {}  # robot -> aim point of the last control()

    def directions(self, index: int, P: np.ndarray) -> np.ndarray:
        """Summed unit gradients (N, 2) of the goal literals of objective ``index`` that
        are not met by ``margin`` at the points ``P`` (N, 2), m; zero rows for robots
        with nothing to do.
        """
        d = np.zeros_like(P, dtype=float)
        for term in self.sim.task.goal(index).terms:
            m, J = term.metric(P)
            for k in range(len(m)):
                if m[k] >= self.margin:
                    continue
                g = J[k]  # (N, 2): the direction in which each robot raises the metric
                norm = np.linalg.norm(g, axis=1, keepdims=True)
                d += np.where(norm > 1e-12, g / np.maximum(norm, 1e-12), 0.0)
        return d

    def control(self) -> np.ndarray:
        """Point velocities (N, 2), m/s: ``max_speed`` along each robot's direction."""
        sim, task = self.sim, self.sim.task
        P = sim.points()
        d = self.directions(task.index, P)
        if self.preposition:
            idle = ~np.any(np.abs(d) > 1e-12, axis=1)
            i = task.index
            for _ in range(len(task.objectives) - 1):
                if not idle.any():
                    break
                i = task.lasso.next_index(i)
                di = self.directions(i, P)
                named = self._named(i) & idle
                d[named] = di[named]
                idle &= ~named
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        unit = np.where(norm > 1e-12, d / np.maximum(norm, 1e-12), 0.0)
        if self.lookahead:
            unit = self._aim_ahead(unit, P)
        if self.anticipate > 0:
            unit = self._close_up(unit, P)
        return unit * sim.scenario.max_speed

    def _goal_discs(self, i: int) -> list:
        """The regions of robot ``i``'s next two positive ``robot.region`` goal literals,
        from the current objective on in lasso order (fewer if the lasso has fewer).
        """
        sc, task = self.sim.scenario, self.sim.task
        name, k, out = sc.robots[i], task.index, []
        for _ in range(2 * len(task.objectives)):
            out += [sc.regions[lit.region] for lit in sorted(task.objectives[k].gamma, key=str)
                    if lit.positive and lit.robot == name and lit.region in sc.regions]
            if len(out) >= 2:
                return out[:2]
            k = task.lasso.next_index(k)
        return out

    def _aim_ahead(self, unit: np.ndarray, P: np.ndarray) -> np.ndarray:
        """``lookahead`` and ``separation`` (module docstring) on the unit directions."""
        aims: list[tuple[np.ndarray, str]] = []
        self.aims = {}
        for i in np.flatnonzero(np.abs(unit).sum(axis=1) > 0):
            goals = self._goal_discs(i)
            if len(goals) < 2 or not all(g.shape == "disc" for g in goals):
                continue
            (c, r), (cn, rn) = ((np.asarray(g.center, dtype=float), float(g.radius))
                                for g in goals)
            if np.linalg.norm(P[i] - c) <= r - self.margin:
                continue  # already inside (a literal met by less than margin elsewhere)
            Q = c + max(r - self.margin - 0.003, 0.0) * _RING
            cost = np.linalg.norm(Q - P[i], axis=1) + np.maximum(
                np.linalg.norm(Q - cn, axis=1) - rn, 0.0)
            for q, name in aims:
                if name == goals[0].name:
                    cost += 10.0 * (np.linalg.norm(Q - q, axis=1) < self.separation)
            q = Q[int(np.argmin(cost))]
            aims.append((q, goals[0].name))
            self.aims[int(i)] = q
            d = q - P[i]
            unit[i] = d / max(float(np.linalg.norm(d)), 1e-12)
        return unit

    def _close_up(self, unit: np.ndarray, P: np.ndarray) -> np.ndarray:
        """``anticipate`` (module docstring): moving robots' directions plus the push."""
        from shields.barriers import Connectivity

        push = np.zeros_like(unit)
        for term in self.sim.task.safety_terms():
            if not isinstance(term.barrier, Connectivity):
                continue
            m, J = term.barrier.metric(P)
            for k in np.flatnonzero(m < self.anticipate_range):
                push += (1.0 - m[k] / self.anticipate_range) * J[k]
        d = unit + self.anticipate * push
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        moving = (np.abs(unit).sum(axis=1, keepdims=True) > 0) & (norm > 1e-12)
        return np.where(moving, d / np.maximum(norm, 1e-12), unit)

    def _named(self, index: int) -> np.ndarray:
        """Robots (N,) bool that some goal literal of objective ``index`` names."""
        sc = self.sim.scenario
        out = np.zeros(sc.n, dtype=bool)
        for lit in self.sim.task.objectives[index].gamma:
            if lit.robot is not None:
                out[sc.robot_index(lit.robot)] = True
            else:  # a named proposition (e.g. connectivity): the robots its rows touch
                _, J = self.sim.task.literal_barrier(lit).metric(self.sim.points())
                out |= np.any(np.abs(J) > 0, axis=(0, 2))
        return out


class GreedyPolicy:
    """The greedy controller as an SB3-style policy for a ``cbf_envs`` Gymnasium env.

    ``predict`` reads the env's simulation (``env.unwrapped.sim``), like
    :class:`agents.LassoQPPolicy`, and returns the normalised action (2N,) float32 of
    the env's action space (unit length per moving robot, before the env's input limits).

    Parameters
    ----------
    env : gymnasium.Env
        A ``cbf_envs`` env (any wrappers around it).
    seed : int, optional
        Unused (the controller is deterministic); accepted like the other policies.
    preposition : bool
        See :class:`GreedyController`.
    margin : float
        See :class:`GreedyController`.
    **options
        ``lookahead``, ``separation``, ``anticipate``, ``anticipate_range`` of
        :class:`GreedyController`.
    """

    def __init__(self, env, seed: int | None = None, preposition: bool = False,
                 margin: float = DEFAULT_MARGIN, **options):
        self.env = env
        self.preposition = bool(preposition)
        self.margin = float(margin)
        self.options = dict(options)
        self.greedy: GreedyController | None = None  # (not `controller`: no QP result)
        self._controller(self._lasso().sim)  # validate now

    def _controller(self, sim) -> GreedyController:
        return GreedyController(sim, self.preposition, self.margin, **self.options)

    def _lasso(self):
        return self.env.unwrapped

    def predict(self, observation=None, state=None, episode_start=None, deterministic=True):
        """Return ``(action, state)`` like SB3's ``BasePolicy.predict``."""
        base = self._lasso()
        if self.greedy is None or self.greedy.sim is not base.sim:
            self.greedy = self._controller(base.sim)
        return base.action_from_velocity(self.greedy.control()), state


class GreedyParallelPolicy(GreedyPolicy):
    """:class:`GreedyPolicy` for the PettingZoo ``ParallelEnv`` (raw or shielded):
    ``predict`` returns ``({agent: action (2,)}, state)``.
    """

    def _lasso(self):
        base = getattr(self.env, "unwrapped", self.env)
        return getattr(base, "lasso_env", base)

    def predict(self, observation=None, state=None, episode_start=None, deterministic=True):
        action, state = super().predict(observation, state, episode_start, deterministic)
        return self._lasso_parallel().split_action(action), state

    def _lasso_parallel(self):
        return getattr(self.env, "unwrapped", self.env)
