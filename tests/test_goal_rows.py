"""The goal rows production fills (:meth:`shields.problem.Problem._goal`) are the paper's
rows (:func:`shields.cbf.composite_fcbf_rows`, Theorem 1; :func:`shields.cbf.fcbf_rows`,
eq. (9)) on unit-gradient metrics, with the approach rate capped at what the input limits
deliver: where the cap does not bind they are equal, where it binds the demanded rate is
the cap.
"""

from __future__ import annotations

import numpy as np
import pytest

from cbf_envs.scenario import load_scenario
from cbf_envs.sim import Simulation
from shields.cbf import composite_fcbf_rows, fcbf_rows


def _paper_rows(goal, P, formulation):
    ms, Js, bnd = [], [], []
    for t in goal.terms:
        m, J = t.metric(P)
        for k in range(len(m)):
            g = J[k].reshape(-1)
            n = np.linalg.norm(g)
            ms.append(m[k] / n)
            Js.append(g / n)
        bnd.extend(np.asarray(t.bounded, dtype=bool))
    ms, Js = np.array(ms), np.array(Js)
    if formulation == "composite":
        w = None if goal.weights is None else np.asarray(goal.weights, dtype=float)
        return composite_fcbf_rows(ms, Js, goal.gamma, goal.rho, weights=w,
                                   bounded=np.array(bnd))
    return fcbf_rows(ms, Js, goal.gamma, goal.rho)


@pytest.mark.parametrize("formulation", ["composite", "individual"])
@pytest.mark.parametrize("gamma", [0.02, 0.15, 5.0])
def test_production_goal_rows_are_the_papers_on_unit_gradients_up_to_the_rate_cap(
        formulation, gamma):
    sc = load_scenario("surveillance")
    sim = Simulation(sc, record=False)
    task = sim.task
    rng = np.random.default_rng(int(gamma * 100))
    for i in range(len(task.objectives)):
        goal = task.goal(i)
        if not len(goal.terms):
            continue
        goal = type(goal)(goal.terms, gamma, goal.rho, formulation, goal.weights)
        for _ in range(5):
            dx = np.c_[rng.normal(0, 0.3, (sc.n, 2)), rng.uniform(-3, 3, (sc.n, 1))]
            x = sc.initial_state() + dx
            P = sim.dynamics.point(x)
            prob = sim.qp.compile(x, task.safety_terms(i), goal)
            prob.fill(x, P)
            G, h = prob.G[: prob.kg], prob.h[: prob.kg]
            Gp, hp = _paper_rows(goal, P, formulation)
            np.testing.assert_allclose(G, Gp, atol=1e-9)
            cap = prob._deliverable(x, -G)  # the rate the limits deliver along each row
            want = np.where(hp < 0, -np.minimum(-hp, cap), hp)
            np.testing.assert_allclose(h, want, atol=1e-9)
            if gamma == 5.0:  # far beyond what 0.2 m/s delivers: the cap binds
                assert np.any((hp < 0) & (cap < -hp))
