"""The lasso potential and the robots' targets of a :class:`cbf_envs.task.Task`.

:class:`LassoTerms` (a mixin of ``Task``) plans, per objective, the literals of the
lasso potential -- the goal literals of ``Gamma_i`` plus, for every robot idle in the
current objective, ``next_weight`` times the literals about it in the next ``Gamma_j``
that has one -- and every robot's current and next goal region; it evaluates the
potential (:meth:`LassoTerms.lasso_potential`, memoised on the step's
:class:`~cbf_envs.task.World`; its arithmetic is the kernel
:func:`cbf_envs.task_kernels.lasso_potential`, on the task's tables) and its per-robot
parts. It reads the task's
``objectives``, ``lasso``, ``scenario``, ``diag`` and :meth:`Task.at` / :meth:`Task.world`.
"""

from __future__ import annotations

import numpy as np

from cbf_envs import task_kernels
from cbf_envs.spec import Literal


class LassoTerms:
    """The lasso potential and targets of a task (module docstring)."""

    def _robots_of(self, lit: Literal) -> tuple[int, ...]:
        sc = self.scenario
        if lit.prop in sc.named:
            return tuple(sc.robot_index(r) for r in sc.named[lit.prop]["robots"])
        return (sc.robot_index(lit.robot),) if lit.robot in sc.robots else ()

    def _plan_lasso(self, pidx: dict[str, int]) -> None:
        """Per objective: the literals of the lasso potential (proposition index, sign,
        weight kind, robots) and every robot's current / next goal region.
        """
        K, n = len(self.objectives), self.scenario.n
        self._lasso_terms = []
        self._targets: list[tuple[list[str | None], list[str | None]]] = []

        def about(i: int, r: int) -> list[Literal]:
            return [lit for lit in sorted(self.objectives[i].gamma) if r in self._robots_of(lit)]

        def later(i: int, r: int) -> int | None:
            j = i
            for _ in range(K):
                j = self.lasso.next_index(j)
                if about(j, r):
                    return j
            return None

        def region(lits: list[Literal]) -> str | None:
            for lit in lits:
                if lit.positive and lit.region in self.scenario.regions:
                    return lit.region
            return None

        for i, o in enumerate(self.objectives):
            terms = [(lit, 0) for lit in sorted(o.gamma)]
            seen = set(o.gamma)
            cur, nxt = [], []
            for r in range(n):
                j = later(i, r)
                cur.append(region(about(i, r)))
                nxt.append(region(about(j, r)) if j is not None else None)
                if about(i, r) or j is None:
                    continue
                for lit in about(j, r):
                    if lit not in seen:
                        seen.add(lit)
                        terms.append((lit, 1))
            idx = np.array([pidx[lit.prop] for lit, _ in terms], dtype=np.intp)
            sign = np.array([1.0 if lit.positive else -1.0 for lit, _ in terms])
            kind = np.array([k for _, k in terms], dtype=float)
            share = np.zeros((len(terms), n))  # each literal split among its robots
            for t, (lit, _) in enumerate(terms):
                rs = self._robots_of(lit)
                for r in rs:
                    share[t, r] = 1.0 / len(rs)
            self._lasso_terms.append((idx, sign, kind, share))
            self._targets.append((cur, nxt))

    @property
    def next_weight(self) -> float:
        """Weight of an idle robot's next-goal literals in :meth:`lasso_potential`."""
        return self._next_weight

    @next_weight.setter
    def next_weight(self, w: float) -> None:
        w = float(w)
        if w == getattr(self, "_next_weight", None):
            return
        if not (np.isfinite(w) and w >= 0):
            raise ValueError(f"next_weight must be finite and >= 0, got {w!r}")
        self._next_weight = w
        self._weights = [1.0 + (w - 1.0) * t[2] for t in self._lasso_terms]
        self._bound = max((self.diag * float(wt.sum()) for wt in self._weights), default=0.0)
        self._set_tables()  # (the kernels' weights)
        if hasattr(self, "_world"):
            self._world.lasso.clear()  # (memoised under the old weight)

    def _lasso_weights(self, i: int) -> np.ndarray:
        return self._weights[i]

    @property
    def lasso_bound(self) -> float:
        """``D``: the largest ``-``:meth:`lasso_potential` of any objective (m)."""
        return self._bound

    def lasso_shortfalls(self, P: np.ndarray, index: int | None = None) -> np.ndarray:
        """Per robot, its part (m, <= 0) of :meth:`lasso_potential` (a literal about several
        robots is split equally among them); the parts sum to the potential.
        """
        i = self.index if index is None else index
        idx, sign, _, share = self._lasso_terms[i]
        if not len(idx):
            return np.zeros(self.scenario.n)
        v = np.clip(self.world(P)[0][idx] * sign, -self.diag, 0.0) * self._lasso_weights(i)
        return v @ share

    def lasso_potential(self, P: np.ndarray, index: int | None = None) -> float:
        """``phi_i(P) = sum_lit w_lit * clip(d_lit, -diag, 0)`` (m, in ``[-lasso_bound, 0]``)
        over the goal literals of ``Gamma_i`` (``w = 1``) and, for each robot with no
        literal in ``Gamma_i``, the literals about it in the next objective that has one
        (``w = next_weight``). 0 iff ``Gamma_i`` holds and every idle robot is at its next
        goal.
        """
        i = self.index if index is None else index
        world = self.at(P)
        out = world.lasso.get(i)
        if out is not None:
            return out
        t = self.tables
        out = task_kernels.lasso_potential(t.sel_idx, t.sel_sign, t.lp_w, t.sel_n, i, t.diag,
                                           world.metric)
        world.lasso[i] = out
        return out

    def targets(self, index: int | None = None) -> tuple[list[str | None], list[str | None]]:
        """Per robot, the region of its positive goal literal in ``Gamma_i`` (or None) and
        in the next ``Gamma_j`` (after ``i`` along the lasso) that has a literal about it.
        """
        return self._targets[self.index if index is None else index]

