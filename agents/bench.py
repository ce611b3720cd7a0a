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
import sys
import time
import warnings
from collections.abc import Callable

import numpy as np

from agents.bench_qp import (  # noqa: F401  (re-exported: agents.bench is the public face)
    _instances,
    _qp_arrays,
    _reference,
    _solvers,
    robotarium_reference,
)
from agents.bench_stats import CHUNKS, _machine, _stats  # noqa: F401

__all__ = ["run_bench", "format_bench", "main"]

SCENARIOS = ("surveillance", "surveillance_rect", "swarm10", "swarm20")  # (_rect: rectangles)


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
    """``cbf-envs bench [--json] [--quick] [--against OLD.json [--tolerance 0.1]]``: print
    the table (or JSON) to stdout; with ``--against``, 1 when a single-env figure
    regressed (:mod:`agents.bench_against`), 2 when ``OLD.json`` is not a bench run.
    """
    ap = argparse.ArgumentParser(prog="cbf-envs bench", description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (< 60 s)")
    ap.add_argument("--against", metavar="OLD.json",
                    help="compare the single-env figures with an earlier --json run")
    ap.add_argument("--tolerance", type=float, default=0.10,
                    help="--against: the slowdown allowed, machine-normalised (0.10)")
    args = ap.parse_args(argv)
    from agents.bench_against import compare, load_reference

    if not 0.0 <= args.tolerance < float("inf"):
        print(f"cbf-envs bench: --tolerance must be >= 0, got {args.tolerance}",
              file=sys.stderr)
        return 2
    try:
        old = load_reference(args.against) if args.against else None
    except ValueError as e:  # (before the run: a bad file costs nothing)
        print(f"cbf-envs bench: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    res = run_bench(quick=args.quick, progress=lambda s: print(f"bench: {s}", file=sys.stderr))
    res["bench_seconds"] = time.perf_counter() - t0
    if old is not None:
        res.update(compare(res, old, args.tolerance))
    print(json.dumps(res, indent=1) if args.json else format_bench(res))
    return 1 if old is not None and res["against.regressions"] else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
