"""The bench's QP figures: shield QPs where the rows bind (:func:`_instances`), every
backend on them (:func:`_solvers`), and the Robotarium-style reference
(:func:`robotarium_reference`: the same QP built row by row in Python and solved by
cvxopt with the barrier-certificate settings; :func:`_reference` times it against the
shield). See :mod:`agents.bench` for the keys.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from agents.bench_stats import CHUNKS, _stats


# -- QP instances, backends and the Robotarium-style reference -------------------------
def _instances(name: str, count: int, seed: int = 0) -> tuple:
    """Shield QPs ``(x, u_nom, safety)`` at states of a random rollout where ``u_nom``
    violates some row (so that every backend has work to do).
    """
    from cbf_envs.env import LassoEnv

    env = LassoEnv(name)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    qp = env.shield_qp
    inst = []
    steps = 0
    while len(inst) < count and steps < 50 * count:
        steps += 1
        a = rng.uniform(-1, 1, env.action_space.shape)
        if steps % 25 < 12:  # persistent pushes reach the boundaries
            a = np.sign(a)
        x, terms = env.shield_state().copy(), env.shield_terms()
        u_nom = env.velocity_from_action(a)
        res = qp.project(x, u_nom, terms)
        if res.rung == "hard" and res.qp.extra.get("path") != "skip":
            inst.append((x, u_nom.copy(), terms))
        env.step(env.action_from_velocity(res.u))
    return env, inst


def _qp_arrays(qp, x, u_nom, terms) -> tuple:
    lb, ub, Gh, hh, Gs, hs, _w, _n = qp._build(x, terms, None)
    G = np.vstack([Gh, Gs])
    h = np.concatenate([hh, hs])
    m = len(lb)
    return 2.0 * np.eye(m), -2.0 * u_nom.reshape(-1), G, h, lb, ub


def _solvers(inst_env, inst, out: dict, budget_s: float) -> None:
    from shields.qp import QPSolver, available_solvers, residual

    qp = inst_env.shield_qp
    probs = [_qp_arrays(qp, *i) for i in inst]
    sols: dict[str, list] = {}
    for name in available_solvers():
        s = QPSolver(name)
        ts, us = [], []
        t_start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for P, q, G, h, lb, ub in probs:
                t0 = time.perf_counter()
                u = s._impl(P, q, G, h, lb, ub)  # raw backend: its own point, unchecked
                ts.append(time.perf_counter() - t0)
                us.append(None if u is None else np.asarray(u, dtype=float))
                if time.perf_counter() - t_start > budget_s:
                    break
        sols[name] = us
        _stats(f"solver.{name}.solve_us", ts, out)
        out[f"solver.{name}.instances"] = len(us)
    # the shield's own path on the same instances
    ts, us = [], []
    for x, u_nom, terms in inst[: len(probs)]:
        prob = qp._problem(x, terms, None)
        lb, ub = prob.fill(x, qp.dynamics.point(x))
        t0 = time.perf_counter()
        r = prob.solve(qp.solver, u_nom.reshape(-1), lb.copy(), ub.copy(), qp.relax)
        ts.append(time.perf_counter() - t0)
        us.append(r.u)
    sols["fast_path"] = us
    _stats("solver.fast_path.solve_us", ts, out)
    out["solver.fast_path.instances"] = len(us)
    # violations and distance to the best point
    best = []
    for k, (P, q, G, h, lb, ub) in enumerate(probs):
        cands = []
        for us in sols.values():
            if k < len(us) and us[k] is not None and residual(G, h, lb, ub, us[k]) <= 1e-9:
                u = us[k]
                cands.append((0.5 * u @ P @ u + q @ u, u))
        best.append(min(cands, key=lambda c: c[0])[1] if cands else None)
    for name, us in sols.items():
        viol, dist, fails = 0.0, 0.0, 0
        for k, u in enumerate(us):
            P, q, G, h, lb, ub = probs[k]
            if u is None or not np.all(np.isfinite(u)):
                fails += 1
                continue
            viol = max(viol, residual(G, h, lb, ub, u))
            if best[k] is not None:
                dist = max(dist, float(np.linalg.norm(u - best[k])))
        out[f"solver.{name}.max_violation"] = viol
        out[f"solver.{name}.dist_to_best"] = dist
        out[f"solver.{name}.failures"] = fails


def robotarium_reference(qp, x, u_nom, terms) -> tuple[np.ndarray, float]:
    """The shield QP built row by row in Python and solved by cvxopt with the Robotarium
    barrier-certificate settings; returns ``(u, seconds)`` (build + solve).

    Same rows as :class:`shields.shield.CBFQP` (ZCBF rows with the discrete margin,
    input-limit rows, speed and wall bounds written as rows, as the Robotarium does).
    """
    t0 = time.perf_counter()
    P = qp.dynamics.point(x)
    rows: list[list[float]] = []
    rhs: list[float] = []
    _barrier_rows(qp, P, terms, rows, rhs)
    _input_rows(qp, x, rows, rhs)
    _wall_rows(qp, P, rows, rhs)
    u = _cvxopt_qp(rows, rhs, u_nom, 2 * x.shape[0])
    return u, time.perf_counter() - t0


def _barrier_rows(qp, P, terms, rows: list, rhs: list) -> None:
    """ZCBF rows with the discrete margin; pair distances by the Robotarium's double loop."""
    from shields.barriers import PairDistance
    from shields.cbf import class_k, discrete_margin

    dyn = qp.dynamics
    m = 2 * P.shape[0]
    for t in terms:
        b = t.barrier
        marg = (discrete_margin(b.curvature, b.robots_per_row, dyn.max_speed, qp.dt)
                if qp.discrete else np.zeros(b.k)) + qp.tighten
        if isinstance(b, PairDistance):  # the Robotarium's double loop over robot pairs
            for r, (i, j) in enumerate(b.pairs):
                e = P[i] - P[j]
                hr = float(e[0] * e[0] + e[1] * e[1]) - b.distance**2
                row = [0.0] * m
                row[2 * i], row[2 * i + 1] = -2.0 * e[0], -2.0 * e[1]
                row[2 * j], row[2 * j + 1] = 2.0 * e[0], 2.0 * e[1]
                rows.append(row)
                rhs.append(float(class_k(hr, qp.alpha, qp.alpha_kind)) - float(marg[r]))
            continue
        hv, J = b.evaluate(P)
        for r in range(b.k):
            rows.append([-float(v) for v in J[r].reshape(-1)])
            rhs.append(float(class_k(hv[r], qp.alpha, qp.alpha_kind)) - float(marg[r]))


def _input_rows(qp, x, rows: list, rhs: list) -> None:
    """The dynamics' input-limit rows, one robot at a time."""
    n, m = x.shape[0], 2 * x.shape[0]
    A, bl = qp.dynamics.limit_rows(x)
    for i in range(n):
        for r in range(A.shape[1]):
            row = [0.0] * m
            row[2 * i], row[2 * i + 1] = float(A[i, r, 0]), float(A[i, r, 1])
            rows.append(row)
            rhs.append(float(bl[i, r]))


def _wall_rows(qp, P, rows: list, rhs: list) -> None:
    """The arena walls as ZCBF rows (the shield holds them as bounds)."""
    from shields.cbf import class_k

    if qp.arena is None:
        return
    n, m = P.shape[0], 2 * P.shape[0]
    xmin, xmax, ymin, ymax = qp.arena
    for i in range(n):
        for c, lo, hi in ((0, xmin, xmax), (1, ymin, ymax)):
            for sgn, v in ((1.0, hi - P[i, c]), (-1.0, P[i, c] - lo)):
                row = [0.0] * m
                row[2 * i + c] = sgn
                rows.append(row)
                rhs.append(float(class_k(v, qp.alpha, qp.alpha_kind)))


def _cvxopt_qp(rows: list, rhs: list, u_nom, m: int) -> np.ndarray:
    """``min |u - u_nom|^2`` s.t. the rows, by cvxopt with reltol = feastol = 1e-2 and
    50 iterations (the Robotarium's barrier-certificate settings).
    """
    from cvxopt import matrix, solvers

    H = matrix(2.0 * np.eye(m))
    f = matrix(-2.0 * np.asarray(u_nom, dtype=float).reshape(-1))
    G = matrix(np.array(rows, dtype=float))
    h = matrix(np.array(rhs, dtype=float))
    solvers.options["show_progress"] = False
    solvers.options["reltol"] = 1e-2
    solvers.options["feastol"] = 1e-2
    solvers.options["maxiters"] = 50
    sol = solvers.qp(H, f, G, h)
    return np.array(sol["x"]).reshape(-1)


def _reference(name: str, inst_env, inst, out: dict) -> None:
    from shields.qp import residual

    qp = inst_env.shield_qp
    # In CHUNKS groups of instances, each method in its own loop over the group
    # (interleaved per instance, each would be timed with caches flushed by the other);
    # the ratio is the median of the per-group ratios, so slow drifts of other load
    # on the machine hit both sides of each ratio alike.
    tr, ts, ref_u, our_u, ratios = [], [], [], [], []
    for group in np.array_split(np.arange(len(inst)), min(CHUNKS, len(inst))):
        gr, gs = [], []
        for k in group:
            x, u_nom, terms = inst[k]
            u, sec = robotarium_reference(qp, x, u_nom, terms)
            gr.append(sec)
            ref_u.append(u)
        for k in group:
            x, u_nom, terms = inst[k]
            t0 = time.perf_counter()
            res = qp.project(x, u_nom, terms)
            gs.append(time.perf_counter() - t0)
            our_u.append(res.u.reshape(-1))
        if len(group):
            ratios.append(float(np.median(gr) / np.median(gs)))
        tr += gr
        ts += gs
    viol, dist = 0.0, 0.0
    for (x, _u_nom, terms), u, v in zip(inst, ref_u, our_u, strict=True):
        lb, ub, Gh, hh, Gs, hs, _w, _n = qp._build(x, terms, None)
        viol = max(viol, residual(np.vstack([Gh, Gs]), np.concatenate([hh, hs]), lb, ub, u))
        dist = max(dist, float(np.linalg.norm(u - v)))
    _stats(f"reference.{name}.robotarium_cvxopt_us", tr, out)
    _stats(f"reference.{name}.shield_us", ts, out)
    out[f"reference.{name}.max_violation"] = viol
    out[f"reference.{name}.dist_to_shield"] = dist
    out[f"ratio.{name}.shield_vs_reference"] = float(np.median(ratios))

