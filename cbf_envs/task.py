"""Task tracking: the current objective of the lasso, labels, switching, cost, progress.

:class:`Task` is Algorithm 2's bookkeeping without the QP: it holds the lasso
(Algorithm 1), the barrier of every literal, and the index ``i`` of the current
objective ``R_i(Sigma_i, Gamma_i)``. After each step, :meth:`Task.update` switches to
the next objective when the state is in ``Gamma_i`` (Algorithm 2, lines 5 and 14),
repeating the suffix forever. It also computes

* ``cost``: the number of literals of the current ``Sigma_i`` with ``h < -tol`` at the
  new state (Safety-Gymnasium convention: > 0 iff a safety literal is violated);
* ``progress``: the potential ``Phi = sum_{goal literals} min(d_lit, 0)`` in metres,
  ``d_lit`` the distance-like barrier of the literal (0 when the goal holds), whose
  difference gives potential-based reward shaping;
* a stall flag: no improvement of the best ``Phi`` of the current objective by at
  least 1 mm for ``stall_steps`` steps (a CBF-QP is a local controller: DESIGN.md,
  "Local deadlock").

It knows the state only through the labelled points ``P`` (N, 2). Everything a step
needs at the new points -- cost, goal distances, the observation's region and named
values, the collision flag -- comes from one evaluation of every proposition
(:meth:`Task.world`: ``h`` and the distance-like metric of each proposition, plus the
inter-robot distance rows), cached for the points of the last :meth:`Task.update`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbf_envs import kernels
from cbf_envs.lasso import Lasso, Objective
from cbf_envs.scenario import Scenario
from cbf_envs.spec import Literal
from shields import jit
from shields.barriers import Barrier
from shields.fast import RowSet
from shields.shield import GoalSpec, SafetyTerm

__all__ = ["Task", "StepEvents", "VIOLATION_TOL"]

VIOLATION_TOL = 1e-9  # h below -VIOLATION_TOL counts as a violation (float rounding only)


@dataclass
class StepEvents:
    """What :meth:`Task.update` saw at the new state."""

    cost: float
    switched: bool
    reached_index: int | None
    cycle_completed: bool
    prefix_completed: bool
    progress: float
    violated: tuple[str, ...]


class Task:
    """Stage tracking for one scenario (see module docstring)."""

    def __init__(
        self, scenario: Scenario, lasso: Lasso | None = None, formulation: str | None = None
    ):
        self.scenario = scenario
        self.lasso = lasso or scenario.lasso()
        self.objectives: tuple[Objective, ...] = self.lasso.objectives
        self.formulation = formulation or ("composite" if scenario.cbf.composite else "individual")
        lits = set(self.lasso.spec.literals())
        for o in self.objectives:
            lits |= o.sigma | o.gamma
        self._bar: dict[Literal, Barrier] = {
            lit: scenario.literal_barrier(lit) for lit in sorted(lits)
        }
        self.literals = tuple(sorted(lits))
        self.props = tuple(scenario.propositions())
        self._prop_bar = {p: scenario.barrier(p) for p in self.props}
        col = scenario.collision_barrier()
        w = scenario.cbf.wall_weight
        self._collision = [SafetyTerm(col, w)] if col is not None else []
        self._safety = [
            [SafetyTerm(self._bar[lit], scenario.weight(lit)) for lit in sorted(o.sigma)]
            + self._collision
            for o in self.objectives
        ]
        c = scenario.cbf
        self._goals = [
            GoalSpec([self._bar[lit] for lit in sorted(o.gamma)], c.gamma, c.rho, self.formulation)
            for o in self.objectives
        ]
        # One vectorised evaluation of every proposition per step (shields.fast.RowSet):
        # a literal is +-1 times its proposition, in h and in the metric alike.
        self._sigma_names = [tuple(str(lit) for lit in sorted(o.sigma)) for o in self.objectives]
        pbars = [self._prop_bar[p] for p in self.props]
        self._jit = jit.ENABLED
        self._world_h = RowSet(pbars + ([col] if col is not None else []), kernels=self._jit)
        pidx = {p: k for k, p in enumerate(self.props)}

        def select(lits):
            lits = sorted(lits)
            return (np.array([pidx[lit.prop] for lit in lits], dtype=np.intp),
                    np.array([1.0 if lit.positive else -1.0 for lit in lits]))

        self._sigma_sel = [select(o.sigma) for o in self.objectives]
        self._gamma_sel = [select(o.gamma) for o in self.objectives]
        self._n_props = len(self.props)
        self._no_idx, self._no_sign = np.zeros(0, dtype=np.intp), np.zeros(0)
        self._stall_steps = scenario.cbf.stall_steps
        self._wP: np.ndarray | None = None
        self._w: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))
        self.reset()

    # -- state ------------------------------------------------------------------------
    def reset(self, P: np.ndarray | None = None) -> None:
        """Back to the first objective; ``P`` (N, 2), if given, sets :attr:`phi`."""
        self.index = 0
        self.cycles = 0
        self.prefix_done = self.lasso.p == 0
        self.switches: list[tuple[int, int]] = []  # (objective index reached, step)
        self.steps = 0
        self._best = -np.inf
        self._since_best = 0
        self._armed = True  # l = 1 suffix: count a new visit only after leaving the goal
        self.phi = 0.0 if P is None else self.potential(P)  # potential at the last update

    @property
    def objective(self) -> Objective:
        return self.objectives[self.index]

    @property
    def stalled(self) -> bool:
        return self._since_best >= self._stall_steps and bool(self.objectives[self.index].gamma)

    # -- rows for the QP --------------------------------------------------------------
    def safety_terms(self, index: int | None = None) -> list[SafetyTerm]:
        """ZCBF terms of ``Sigma_i`` plus inter-robot distances (walls are the QP's bounds)."""
        return self._safety[self.index if index is None else index]

    def goal(self, index: int | None = None) -> GoalSpec:
        return self._goals[self.index if index is None else index]

    def literal_barrier(self, lit: Literal) -> Barrier:
        return self._bar[lit]

    # -- evaluation ---------------------------------------------------------------------
    def world(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(metric, h)`` at the points ``P``: the distance-like value (m) of every
        proposition (:meth:`Scenario.propositions` order), and ``h`` of every
        proposition followed by the inter-robot distance rows
        (``|p_i - p_j|^2 - d^2``, pairs in ``PairDistance.all_pairs`` order).

        Cached for the last read-only ``P`` evaluated (:meth:`Simulation.points`
        returns read-only arrays, so a cached array cannot change under the cache).
        """
        if P is self._wP:
            return self._w
        w = self._world_h.values_metric(P, self._n_props)
        if not P.flags.writeable:
            w[0].flags.writeable = w[1].flags.writeable = False  # shared: read-only
            self._w, self._wP = w, P
        return w

    def collision_values(self, P: np.ndarray) -> np.ndarray:
        """``|p_i - p_j|^2 - d^2`` of every robot pair (empty without collision rows)."""
        return self.world(P)[1][self._n_props :]

    def collided(self, P: np.ndarray) -> bool:
        """Whether two robots are closer than the collision distance (by over 1e-9)."""
        h = self.world(P)[1]
        if self._jit:
            return bool(kernels.signed_min(h, self._no_idx, self._no_sign, self._n_props) < -1e-9)
        col = h[self._n_props :]
        return bool(len(col)) and float(col[col.argmin()]) < -1e-9

    def literal_values(self, P: np.ndarray) -> dict[Literal, float]:
        return {lit: float(b.value(P)[0]) for lit, b in self._bar.items()}

    def prop_values(self, P: np.ndarray) -> dict[str, float]:
        return {p: float(b.value(P)[0]) for p, b in self._prop_bar.items()}

    def labels(self, P: np.ndarray) -> frozenset[str]:
        """``L(x)``: the propositions true at the points ``P``."""
        return frozenset(p for p, v in self.prop_values(P).items() if v >= 0)

    def holds(self, lits, P: np.ndarray) -> bool:
        return all(self._bar[lit].value(P)[0] >= 0 for lit in lits)

    def goal_distances(self, P: np.ndarray, index: int | None = None) -> np.ndarray:
        """Distance-like value (m) of each goal literal of objective ``index`` (sorted)."""
        idx, sign = self._gamma_sel[self.index if index is None else index]
        return self.world(P)[0][idx] * sign

    def potential(self, P: np.ndarray, index: int | None = None) -> float:
        return float(sum(v for v in self.goal_distances(P, index).tolist() if v < 0.0))

    def cost(self, P: np.ndarray, index: int | None = None) -> tuple[float, tuple[str, ...]]:
        i = self.index if index is None else index
        idx, sign = self._sigma_sel[i]
        if not len(idx):
            return 0.0, ()
        h = self.world(P)[1]
        if self._jit:
            if kernels.signed_min(h, idx, sign, 0) >= -VIOLATION_TOL:
                return 0.0, ()
        v = h[idx] * sign
        if v[v.argmin()] >= -VIOLATION_TOL:  # (argmin: cheaper than a reduction)
            return 0.0, ()
        low = np.flatnonzero(v < -VIOLATION_TOL)
        names = self._sigma_names[i]
        bad = tuple(names[j] for j in low)
        return float(len(bad)), bad

    def update(self, P: np.ndarray) -> StepEvents:
        """Account for the new points ``P``: cost under the objective in force, then the
        switch of Algorithm 2 if ``P`` is in ``Gamma_i`` (at most one switch per step).
        """
        self.steps += 1
        cost, bad = self.cost(P)
        o = self.objective
        switched = cycle = prefix = False
        reached = None
        # goal distances: same sign as h (see shields.barriers: metric); a few numbers
        if self._jit:
            idx, sign = self._gamma_sel[self.index]
            phi, low = kernels.neg_sum_min(self.world(P)[0], idx, sign)
            holds = len(idx) > 0 and low >= 0
        else:
            d = self.goal_distances(P).tolist()
            phi = float(sum(v for v in d if v < 0.0))
            holds = bool(d) and min(d) >= 0
        if not holds:
            self._armed = True
        if holds and self._armed:
            reached = self.index
            self.switches.append((self.index, self.steps))
            nxt = self.lasso.next_index(self.index)
            if self.index == len(self.objectives) - 1 and o.in_suffix:
                self.cycles += 1
                cycle = True
            if self.index == self.lasso.p - 1:
                self.prefix_done = True
                prefix = True
            self._armed = nxt != self.index
            self.index = nxt
            switched = True
            self._best = -np.inf
            self._since_best = 0
            phi = self.potential(P)
        if phi > self._best + 1e-3:
            self._best = phi
            self._since_best = 0
        else:
            self._since_best += 1
        self.phi = phi
        return StepEvents(cost, switched, reached, cycle, prefix, phi, bad)
