"""Task tracking: the current objective of the lasso, labels, switching, cost, progress.

:class:`Task` is Algorithm 2's bookkeeping without the QP: it holds the lasso
(Algorithm 1), the barrier of every literal, and the index ``i`` of the current
objective ``R_i(Sigma_i, Gamma_i)``. After each step, :meth:`Task.update` switches to
the next objective when the state is in ``Gamma_i`` (Algorithm 2, lines 5 and 14),
repeating the suffix forever. It also computes

* ``cost``: the number of literals of the current ``Sigma_i`` with ``h < -tol`` at the
  new state plus the number of robot pairs closer than ``collision_distance``
  (Safety-Gymnasium convention: > 0 iff a safety constraint is violated; the split is
  ``cost_literals`` and ``cost_collision`` of :class:`StepEvents`);
* ``progress``: the potential ``Phi = sum_{goal literals} min(d_lit, 0)`` in metres,
  ``d_lit`` the distance-like barrier of the literal (0 when the goal holds), whose
  difference gives potential-based reward shaping;
* the **lasso potential** (:meth:`Task.lasso_potential`): the goal literals of
  ``Gamma_i`` plus, for every robot with no literal in ``Gamma_i`` (idle in the current
  objective), ``next_weight`` times the literals about it in the next ``Gamma_j`` that
  has one, each literal's shortfall ``min(d_lit, 0)`` clipped at ``-diag`` (the arena
  diagonal), so it lies in ``[-lasso_bound, 0]``; :mod:`cbf_envs.rewards` shapes with it;
* per robot, its current and next goal region (:meth:`Task.targets`), for the
  observation;
* a stall flag: no improvement of the best ``Phi`` of the current objective by at
  least 1 mm for ``stall_steps`` steps (a CBF-QP is a local controller: DESIGN.md,
  "Local deadlock").

It knows the state only through the labelled points ``P`` (N, 2). Everything a step
needs at the new points -- cost, goal distances, the observation's region and named
values, the collision flag -- comes from one evaluation of every proposition
(:meth:`Task.world`: ``h`` and the distance-like metric of each proposition, plus the
inter-robot distance rows), kept as the :class:`World` of the last points evaluated. The
cache is keyed on the points' values (shape, dtype and bytes), not on the array object:
an equal copy is served the same values, and an array changed in place is evaluated
afresh (so a caller never gets values of points it no longer holds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbf_envs import kernels, task_kernels
from cbf_envs.lasso import Lasso, Objective
from cbf_envs.scenario import Scenario
from cbf_envs.spec import Literal
from cbf_envs.task_lasso import LassoTerms
from shields import jit
from shields.barriers import Barrier
from shields.fast import RowSet
from shields.shield import GoalSpec, SafetyTerm

__all__ = ["Task", "StepEvents", "World", "VIOLATION_TOL"]

VIOLATION_TOL = 1e-9  # h below -VIOLATION_TOL counts as a violation (float rounding only)


class World:
    """Every proposition evaluated once at one set of labelled points (see :meth:`Task.world`).

    ``metric`` (n_props,) m and ``h`` (n_props + n_pairs,) are read-only (shared by every
    caller at these points); ``shape``, ``dtype`` and ``data`` (the bytes) identify the
    points, and ``lasso`` memoises :meth:`Task.lasso_potential` per objective index (the task
    clears it when ``next_weight`` changes).
    """

    __slots__ = ("shape", "dtype", "data", "metric", "h", "pair", "lasso")

    def __init__(self, P: np.ndarray, metric: np.ndarray, h: np.ndarray):
        metric.flags.writeable = h.flags.writeable = False
        self.shape, self.dtype, self.data = P.shape, P.dtype, P.tobytes()
        self.metric, self.h = metric, h
        self.pair = (metric, h)  # what Task.world returns
        self.lasso: dict[int, float] = {}

    def holds(self, P: np.ndarray) -> bool:
        """Whether ``P`` has these points' values: same bytes, shape and dtype (so the
        same evaluation, bit for bit), whichever array holds them.
        """
        return P.tobytes() == self.data and P.shape == self.shape and P.dtype is self.dtype


_NO_WORLD = World(np.zeros((0, 0)), np.zeros(0), np.zeros(0))  # (matches no points)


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
    #: the objective in force during the step (``reached_index`` when it switched)
    previous_index: int = 0
    #: literals of ``Sigma_i`` violated (``len(violated)``) and robot pairs in collision;
    #: ``cost == cost_literals + cost_collision``
    cost_literals: float = 0.0
    cost_collision: float = 0.0


class Task(LassoTerms):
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
        xmin, xmax, ymin, ymax = scenario.arena
        self.diag = float(np.hypot(xmax - xmin, ymax - ymin))
        self._plan_lasso(pidx)
        self.next_weight = 0.5  # (builds self.tables)
        self._problem_qp, self._problems = None, {}  # Task.problem
        self._world: World = _NO_WORLD  # the last points evaluated (Task.at)
        self.reset()

    def __getstate__(self):  # the compiled problems are rebuilt on first use
        d = dict(self.__dict__)
        d["_problem_qp"], d["_problems"] = None, {}
        return d

    def _set_tables(self) -> None:
        """:attr:`tables`: the :class:`cbf_envs.task_kernels.TaskTables` of every objective
        (``Sigma_i``, ``Gamma_i`` and the lasso potential's literals under the current
        ``next_weight``), which :meth:`update` and the batched env's kernel step on.
        """
        K = len(self.objectives)
        rows = [(self._sigma_sel[i], self._gamma_sel[i], self._lasso_terms[i][:2])
                for i in range(K)]
        L = max([1] + [len(r[0]) for rr in rows for r in rr])
        sel_idx, sel_sign = np.zeros((K, 3, L), np.intp), np.zeros((K, 3, L))
        sel_n, lp_w = np.zeros((K, 3), np.int64), np.zeros((K, L))
        for i, rr in enumerate(rows):
            for k, (idx, sign) in enumerate(rr):
                sel_idx[i, k, : len(idx)], sel_sign[i, k, : len(idx)] = idx, sign
                sel_n[i, k] = len(idx)
            lp_w[i, : sel_n[i, 2]] = self._lasso_weights(i)
        nx = self.lasso.next_index
        succ = np.array([[nx(i), i == K - 1 and o.in_suffix, i == self.lasso.p - 1]
                         for i, o in enumerate(self.objectives)], dtype=np.int64).reshape(K, 3)
        self.tables = t = task_kernels.TaskTables(
            sel_idx, sel_sign, lp_w, sel_n, succ, int(self._stall_steps), float(self.diag),
            float(VIOLATION_TOL), int(self._n_props))
        self._step_args = t[:5] + (t.diag, t.tol, t.n_props)  # (task_step's first eight)
        self._viol = np.zeros(L, bool)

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

    def snapshot(self) -> dict:
        """The bookkeeping that defines where the task is (for :meth:`restore`)."""
        return {"index": self.index, "cycles": self.cycles, "prefix_done": self.prefix_done,
                "armed": self._armed}

    def restore(self, snap: dict, P: np.ndarray) -> None:
        """Back to a :meth:`snapshot` at the points ``P`` (a reset into that objective:
        steps, switches and the stall counter start afresh).
        """
        self.reset()
        self.index = int(snap["index"])
        self.cycles = int(snap["cycles"])
        self.prefix_done = bool(snap["prefix_done"])
        self._armed = bool(snap["armed"])
        self.phi = self.potential(P)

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

    def problem(self, qp, x: np.ndarray, with_goal: bool, index: int | None = None):
        """The compiled QP (:meth:`shields.CBFQP.compile`) of objective ``index``: its
        ZCBF terms, and its goal rows if ``with_goal`` (Algorithm 2; the shield has
        none). One per objective and kind, built on first use for the shield ``qp``
        the task serves (another ``qp`` starts a new set).
        """
        i = self.index if index is None else index
        if self._problem_qp is not qp:
            self._problem_qp, self._problems = qp, {}
        key = (i, bool(with_goal), x.shape[0])
        prob = self._problems.get(key)
        if prob is None:
            prob = self._problems[key] = qp.compile(
                x, self._safety[i], self._goals[i] if with_goal else None)
        return prob

    def literal_barrier(self, lit: Literal) -> Barrier:
        return self._bar[lit]

    # -- evaluation ---------------------------------------------------------------------
    def at(self, P: np.ndarray) -> World:
        """The :class:`World` at the points ``P`` (N, 2), m: one evaluation of every
        proposition, reused while the points keep the same values (shape, dtype and
        bytes: :meth:`World.holds`), whichever array holds them.
        """
        w = self._world
        if P.tobytes() == w.data and P.shape == w.shape and P.dtype is w.dtype:  # (holds)
            return w
        m, h = self._world_h.values_metric(P, self._n_props)
        w = self._world = World(P, m, h)
        return w

    def world(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(metric, h)`` at the points ``P``: the distance-like value (m) of every
        proposition (:meth:`Scenario.propositions` order), and ``h`` of every
        proposition followed by the inter-robot distance rows
        (``|p_i - p_j|^2 - d^2``, pairs in ``PairDistance.all_pairs`` order).

        Read-only arrays, evaluated once per set of point values (:meth:`at`).
        """
        return self.at(P).pair

    def collision_values(self, P: np.ndarray) -> np.ndarray:
        """``|p_i - p_j|^2 - d^2`` of every robot pair (empty without collision rows)."""
        return self.world(P)[1][self._n_props :]

    def collided(self, P: np.ndarray) -> bool:
        """Whether two robots are closer than the collision distance (by over 1e-9)."""
        h = self.world(P)[1]
        return bool(kernels.signed_min(h, self._no_idx, self._no_sign, self._n_props) < -1e-9)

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
        """``Phi = sum_{goal literals of Gamma_i} min(d_lit, 0)`` (m) at the points ``P``."""
        t = self.tables
        i = self.index if index is None else index
        return task_kernels.goal_potential(t.sel_idx, t.sel_sign, t.sel_n, i,
                                           self.world(P)[0])[0]

    def cost(self, P: np.ndarray, index: int | None = None) -> tuple[float, tuple[str, ...]]:
        """``(number, names)`` of the literals of ``Sigma_i`` violated (``h < -tol``) at ``P``."""
        i = self.index if index is None else index
        t, viol = self.tables, self._viol
        n = task_kernels.literal_cost(t.sel_idx, t.sel_sign, t.sel_n, i, t.tol,
                                      self.world(P)[1], viol)
        return n, self._violated(i, n)

    def _violated(self, i: int, n: float) -> tuple[str, ...]:
        if not n:
            return ()
        names = self._sigma_names[i]
        return tuple(names[j] for j in np.flatnonzero(self._viol[: len(names)]))

    def update(self, P: np.ndarray) -> StepEvents:
        """Account for the new points ``P``: cost under the objective in force, then the
        switch of Algorithm 2 if ``P`` is in ``Gamma_i`` (at most one switch per step).
        The arithmetic is one call of :func:`cbf_envs.task_kernels.task_step` (the
        batched env's, for a batch of one); the names and the switch list stay here.
        """
        self.steps += 1
        previous = self.index
        w = self.at(P)  # the step's world: every proposition, evaluated once
        (i, self._armed, self._best, self._since_best, phi, lp, cl, cc, switched, cycle,
         prefix) = task_kernels.task_step(*self._step_args, w.h, w.metric, previous,
                                          self._armed, self._best, self._since_best, False,
                                          self._viol)
        w.lasso[i] = lp  # (the lasso potential of the objective now in force)
        self.phi = phi
        if switched:
            self.switches.append((previous, self.steps))
            self.index = i
            self.cycles += cycle
            self.prefix_done = self.prefix_done or prefix
        return StepEvents(cl + cc, switched, previous if switched else None, cycle, prefix,
                          phi, self._violated(previous, cl), previous, cl, cc)
