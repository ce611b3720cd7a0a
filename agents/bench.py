"""``cbf-envs bench``: the shield, Algorithm 2 and the QP backends, measured side by side.

One run, on this machine, reports (flat dict, one key per figure; times in microseconds;
each timing as ``.median`` -- the best of the medians of 5 consecutive chunks of the
samples, robust to bursts of other load on a shared machine -- ``.median_all`` and
``.p99`` over all samples, see :func:`_stats`):

* ``<scenario>.raw_env_steps_per_s`` / ``.shielded_env_steps_per_s`` and the step times
  ``.raw_env_step_us.*`` / ``.shielded_env_step_us.*`` (``gym.make(id)`` with random
  actions; shielded = ``shields.ShieldWrapper``), for ``surveillance`` (3 unicycles),
  ``swarm10`` and ``swarm20`` (10 and 20 single integrators, N(N-1)/2 collision rows);
* ``<scenario>.shield_build_us.*``, ``.shield_solve_us.*`` (from ``info["shield"]``),
  ``.shield_us.*`` (one ``CBFQP.project`` call) and ``.shield_filter_us.*`` (the whole
  wrapper filter: pre-filter check, projection, action mapping);
* ``<scenario>.alg2_control_us.*``: one Algorithm 2 control step
  (``LassoQPController.control``) along the baseline's own trajectory, and
  ``.alg2_path.<path>`` the share of steps served by each path of the fast QP
  (``skip``: ``u_ref`` feasible; ``closed_form``: one active row; ``solver``; ``relaxed``;
  ``fallback``);
* ``solver.<name>.solve_us.*``, ``.max_violation`` and ``.dist_to_best`` (largest
  ``|u - u_best|`` over the instances, ``u_best`` the lowest-cost point that keeps every
  row to 1e-9) for every backend of :func:`shields.available_solvers` and for
  ``fast_path`` (the shield's own skip / closed form / DAQP), on the same shield QPs
  (surveillance states where the rows bind);
* ``reference.<scenario>.robotarium_cvxopt_us.*``: the same QP built with per-row Python
  loops and solved by cvxopt with the Robotarium's barrier-certificate settings
  (``reltol = feastol = 1e-2``, 50 iterations), ``reference.robotarium_cvxopt_us.*`` the
  surveillance figure, and ``ratio.shield_vs_reference`` (reference time / shield
  time, surveillance; ``ratio.<scenario>.shield_vs_reference`` per scenario). In
  each of 5 groups of instances the reference and the shield are timed in their own
  loop (interleaved, each would be timed with caches flushed by the other); the ratio
  is the median of the 5 per-group ratios of medians;
* ``vector8.shielded_robot_steps_per_s`` / ``vector64...``: ``gymnasium.vector.
  SyncVectorEnv`` of ``ShieldWrapper(gym.make("cbf_envs/Surveillance-v0"))`` copies;
* ``machine.*`` (cpu, cores, python, numpy, numba, backends; ``machine.jit``: whether the
  compiled kernels of ``shields.jit`` ran) and ``commit``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import warnings
from collections.abc import Callable

import numpy as np

__all__ = ["run_bench", "format_bench", "main"]

SCENARIOS = ("surveillance", "surveillance_rect", "swarm10", "swarm20")  # (_rect: rectangles)


# -- helpers ---------------------------------------------------------------------------
CHUNKS = 5  # a timing series is cut into this many consecutive chunks (see _stats)


def _stats(key: str, seconds, out: dict) -> None:
    """``key.median``: the lowest of the medians of :data:`CHUNKS` consecutive chunks of
    the series (like ``timeit``'s best of repeats: on a shared machine a burst of other
    load inflates a chunk, never deflates one); ``key.median_all``: the median of every
    sample; ``key.p99``: the 99th percentile of every sample. Microseconds.
    """
    a = np.asarray(seconds, dtype=float) * 1e6
    if not len(a):
        out[f"{key}.median"] = out[f"{key}.median_all"] = out[f"{key}.p99"] = float("nan")
        return
    chunks = [c for c in np.array_split(a, min(CHUNKS, len(a))) if len(c)]
    out[f"{key}.median"] = float(min(np.median(c) for c in chunks))
    out[f"{key}.median_all"] = float(np.median(a))
    out[f"{key}.p99"] = float(np.percentile(a, 99))


def _machine() -> dict:
    out = {}
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    out["machine.cpu"] = cpu
    out["machine.cores"] = os.cpu_count() or 0
    out["machine.python"] = platform.python_version()
    out["machine.numpy"] = np.__version__
    from shields import jit

    out["machine.jit"] = bool(jit.ENABLED)  # the shields.jit kernels (NUMBA_DISABLE_JIT=1: off)
    for mod in ("numba", "daqp", "piqp", "qpsolvers", "quadprog", "cvxopt", "gymnasium"):
        try:
            from importlib.metadata import version

            out[f"machine.{mod}"] = version(mod)
        except Exception:  # not installed
            out[f"machine.{mod}"] = ""
    try:
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        out["commit"] = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5,
        ).stdout.strip()
        dirty = subprocess.run(  # the measured code only (not e.g. docs/bench.json)
            ["git", "status", "--porcelain", "--untracked-files=no", "--",
             "shields", "cbf_envs", "agents", "pyproject.toml"], cwd=root,
            capture_output=True, text=True, timeout=5,
        ).stdout.strip()
        out["commit_dirty"] = bool(dirty)  # uncommitted changes to the measured code
    except Exception:
        out["commit"] = ""
    return out


def _env_id(name: str) -> str:
    from cbf_envs.registration import env_id

    return env_id(name)


# -- environments ----------------------------------------------------------------------
def _env_steps(name: str, steps: int, shielded: bool, out: dict) -> None:
    import gymnasium as gym

    import cbf_envs  # noqa: F401  (registers the ids)
    from shields import ShieldWrapper

    env = gym.make(_env_id(name))
    if shielded:
        env = ShieldWrapper(env, timings=True)  # info["shield"] carries the timings
    env.reset(seed=0)
    env.action_space.seed(0)
    acts = [env.action_space.sample() for _ in range(steps)]
    ts, build, solve = [], [], []
    for a in acts:
        t0 = time.perf_counter()
        _, _, term, trunc, info = env.step(a)
        ts.append(time.perf_counter() - t0)
        if shielded:
            build.append(info["shield"]["build_seconds"])
            solve.append(info["shield"]["solve_seconds"])
        if term or trunc:
            env.reset()
    kind = "shielded" if shielded else "raw"
    _stats(f"{name}.{kind}_env_step_us", ts, out)
    out[f"{name}.{kind}_env_steps_per_s"] = 1e6 / out[f"{name}.{kind}_env_step_us.median"]
    if shielded:
        _stats(f"{name}.shield_build_us", build, out)
        _stats(f"{name}.shield_solve_us", solve, out)
        # The wrapper's filter alone, on the same kind of states.
        core = env._core
        env.reset(seed=1)
        tf, tp = [], []
        base = env.unwrapped
        for a in acts[: max(50, steps // 2)]:
            t0 = time.perf_counter()
            safe, _ = core.filter(np.asarray(a, dtype=float))
            tf.append(time.perf_counter() - t0)
            x, terms = base.shield_state(), base.shield_terms()
            u_nom = base.velocity_from_action(a)
            t0 = time.perf_counter()
            base.shield_qp.project(x, u_nom, terms)
            tp.append(time.perf_counter() - t0)
            env.env.step(safe)
        _stats(f"{name}.shield_filter_us", tf, out)
        _stats(f"{name}.shield_us", tp, out)
    env.close()


def _alg2(name: str, steps: int, out: dict) -> list:
    """Algorithm 2 along its own trajectory; returns the visited (x, index) pairs."""
    from agents.lasso_qp import LassoQPController
    from cbf_envs.scenario import load_scenario
    from cbf_envs.sim import Simulation

    sim = Simulation(load_scenario(name), record=False)
    ctl = LassoQPController(sim)
    ts, paths, visited = [], {}, []
    for _ in range(steps):
        visited.append((sim.x.copy(), sim.task.index))
        t0 = time.perf_counter()
        u = ctl.control()
        ts.append(time.perf_counter() - t0)
        r = ctl.last.qp
        p = r.extra.get("path", r.rung) if r.rung == "hard" else r.rung
        paths[p] = paths.get(p, 0) + 1
        sim.step(u)
    _stats(f"{name}.alg2_control_us", ts, out)
    for p, c in sorted(paths.items()):
        out[f"{name}.alg2_path.{p}"] = c / steps
    return visited


def _vector(copies: int, steps: int, out: dict) -> None:
    import gymnasium as gym

    import cbf_envs  # noqa: F401
    from shields import ShieldWrapper

    eid = _env_id("surveillance")

    def make():
        return ShieldWrapper(gym.make(eid))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        venv = gym.vector.SyncVectorEnv([make for _ in range(copies)])
        venv.reset(seed=0)
        venv.action_space.seed(0)
        n = venv.single_action_space.shape[0] // 2
        acts = [venv.action_space.sample() for _ in range(steps)]
        t0 = time.perf_counter()
        for a in acts:
            venv.step(a)
        dt = time.perf_counter() - t0
        venv.close()
    out[f"vector{copies}.shielded_env_steps_per_s"] = copies * steps / dt
    out[f"vector{copies}.shielded_robot_steps_per_s"] = copies * n * steps / dt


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
    from cvxopt import matrix, solvers

    from shields.barriers import PairDistance
    from shields.cbf import class_k, discrete_margin

    t0 = time.perf_counter()
    dyn = qp.dynamics
    n = x.shape[0]
    m = 2 * n
    P = dyn.point(x)
    rows, rhs = [], []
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
    A, bl = dyn.limit_rows(x)
    for i in range(n):
        for r in range(A.shape[1]):
            row = [0.0] * m
            row[2 * i], row[2 * i + 1] = float(A[i, r, 0]), float(A[i, r, 1])
            rows.append(row)
            rhs.append(float(bl[i, r]))
    if qp.arena is not None:
        xmin, xmax, ymin, ymax = qp.arena
        for i in range(n):
            for c, lo, hi in ((0, xmin, xmax), (1, ymin, ymax)):
                for sgn, v in ((1.0, hi - P[i, c]), (-1.0, P[i, c] - lo)):
                    row = [0.0] * m
                    row[2 * i + c] = sgn
                    rows.append(row)
                    rhs.append(float(class_k(v, qp.alpha, qp.alpha_kind)))
    H = matrix(2.0 * np.eye(m))
    f = matrix(-2.0 * np.asarray(u_nom, dtype=float).reshape(-1))
    G = matrix(np.array(rows, dtype=float))
    h = matrix(np.array(rhs, dtype=float))
    solvers.options["show_progress"] = False
    solvers.options["reltol"] = 1e-2
    solvers.options["feastol"] = 1e-2
    solvers.options["maxiters"] = 50
    sol = solvers.qp(H, f, G, h)
    u = np.array(sol["x"]).reshape(-1)
    return u, time.perf_counter() - t0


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


# -- public ----------------------------------------------------------------------------
def run_bench(quick: bool = False, progress: Callable[[str], None] | None = None) -> dict:
    """Run every measurement (``quick``: fewer repetitions, < 60 s) -> flat dict."""
    say = progress or (lambda s: None)
    out: dict = {"quick": bool(quick)}
    out.update(_machine())
    steps = {"surveillance": 600, "swarm10": 300, "swarm20": 200} if quick else {
        "surveillance": 4000, "swarm10": 2000, "swarm20": 1500}
    steps["surveillance_rect"] = steps["surveillance"]
    for name in SCENARIOS:
        say(f"{name}: env steps")
        _env_steps(name, steps[name], False, out)
        _env_steps(name, steps[name], True, out)
        say(f"{name}: Algorithm 2")
        _alg2(name, steps[name] if quick else 2 * steps[name], out)
    say("solvers")
    n_inst = 60 if quick else 400
    env, inst = _instances("surveillance", n_inst)
    _solvers(env, inst, out, budget_s=2.0 if quick else 20.0)
    say("reference")
    _reference("surveillance", env, inst[: 40 if quick else 300], out)
    for name in ("swarm10", "swarm20"):
        env_n, inst_n = _instances(name, 20 if quick else 150)
        _reference(name, env_n, inst_n, out)
    for key in ("median", "p99"):
        out[f"reference.robotarium_cvxopt_us.{key}"] = out[
            f"reference.surveillance.robotarium_cvxopt_us.{key}"]
    out["ratio.shield_vs_reference"] = out["ratio.surveillance.shield_vs_reference"]
    say("vector envs")
    for copies in (8, 64):
        _vector(copies, (40 if copies == 8 else 10) if quick else (400 if copies == 8 else 80),
                out)
    say("batched vector envs")  # issue 13: the batched env and shield (agents/bench_vector.py)
    from agents.bench_vector import batched_figures

    batched_figures(out, quick=quick, progress=say)
    return out


def _fmt(v) -> str:
    if isinstance(v, bool) or isinstance(v, str):
        return str(v)
    if isinstance(v, int):
        return str(v)
    if v != v:
        return "nan"
    if v == 0:
        return "0"
    a = abs(v)
    if a >= 1e4:
        return f"{v:,.0f}"
    if a >= 100:
        return f"{v:.0f}"
    if a >= 1:
        return f"{v:.2f}"
    if a >= 1e-3:
        return f"{v:.4f}"
    return f"{v:.1e}"


def format_bench(results: dict) -> str:
    """A readable table of :func:`run_bench` results, grouped by prefix."""
    width = max((len(k) for k in results), default=10)
    groups: dict[str, list[str]] = {}
    for k in results:  # grouped by prefix, in order of first appearance
        groups.setdefault(k.split(".", 1)[0], []).append(k)
    lines = []
    for g, keys in groups.items():
        if lines:
            lines.append("")
        lines.append(f"[{g}]")
        lines.extend(f"  {k:<{width}}  {_fmt(results[k])}" for k in keys)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``cbf-envs bench [--json] [--quick]``: print the table (or JSON) to stdout."""
    ap = argparse.ArgumentParser(prog="cbf-envs bench", description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (< 60 s)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = run_bench(quick=args.quick, progress=lambda s: print(f"bench: {s}", file=sys.stderr))
    res["bench_seconds"] = time.perf_counter() - t0
    print(json.dumps(res, indent=1) if args.json else format_bench(res))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
