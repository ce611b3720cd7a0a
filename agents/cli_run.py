"""``cbf-envs run``: one episode of a scenario under a policy (optionally shielded), its
monitor report and run statistics (:func:`run_scenario`), and the printed summary.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from agents.cli_common import UsageError, _scenario


def _load_model(path: str):
    try:
        from agents.evaluate import load_model
    except ImportError as e:  # pragma: no cover - stable-baselines3 is in the train extra
        raise UsageError(
            "a MODEL.zip policy needs the train extra: pip install -e '.[train]'"
        ) from e
    return load_model(path)


def run_scenario(
    scenario: str,
    policy: str = "baseline",
    shield: bool = False,
    steps: int | None = None,
    seed: int = 0,
    formulation: str | None = None,
    solver: str | None = None,
    plant: str | None = None,
    map_kwargs: dict | None = None,
) -> dict:
    """Run one episode; return the trajectory, the monitor report and run statistics.

    ``scenario`` ``"random"`` / ``"trap"`` runs map ``seed`` of that family (its env
    options ``map_kwargs``: ``check``, ``difficulty``, ``shapes``).
    """
    from cbf_envs.env import LassoEnv
    from cbf_envs.monitor import monitor
    from shields.wrappers import ShieldWrapper

    _check_run_args(steps, seed)
    sc = _scenario(scenario, seed, map_kwargs)
    if solver:
        sc = sc.with_cbf(solver=solver)
    from agents.run_files import observation_kwargs

    base = _make_env(LassoEnv, sc, formulation, plant, **observation_kwargs(policy))
    base.sim.record = True
    env = ShieldWrapper(base) if shield else base
    pol = _policy(policy, env, base, sc, seed)
    stats = _rollout(env, base, pol, steps or sc.max_steps, seed)
    traj = base.sim.trajectory()
    traj["qp_seconds"] = np.array(stats.pop("qp_seconds"))
    P = traj["positions"]
    values = {
        p: np.array([sc.barrier(p).value(P[k])[0] for k in range(len(P))])
        for p in sorted(sc.spec.propositions())
    }
    report = monitor(base.sim.task.lasso, values, traj["stage"])
    env.close()
    return {
        "scenario": sc, "traj": traj, "values": values, "report": report, **stats,
        "policy": policy, "shield": shield, "lasso": base.sim.task.lasso,
        "formulation": base.sim.task.formulation, **_plant_stats(base.sim.plant),
    }


def _check_run_args(steps, seed) -> None:
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise ValueError(f"steps must be an integer >= 1 or None (the scenario's max_steps), "
                         f"got {steps!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")


def _policy(policy: str, env, base, sc, seed: int):
    """The policy named by ``policy``: a MODEL.zip (residual, shared-mode or plain), an RLlib run
    directory, or a built-in controller (:func:`agents.policies.make_policy`).
    """
    if policy.endswith(".zip"):
        if not Path(policy).exists():
            raise UsageError(f"no model file {policy!r}")
        try:
            from agents.evaluate import load_policy
        except ImportError as e:  # pragma: no cover - stable-baselines3 is in the train extra
            raise UsageError("a MODEL.zip policy needs the train extra: pip install -e "
                             "'.[train]'") from e
        try:  # residual and shared-mode models are wrapped (evaluate's one definition)
            return load_policy(policy, env)
        except ValueError as e:
            raise UsageError(f"{e} (scenario {sc.name})") from e
    if Path(policy).is_dir():  # an RLlib run directory or checkpoint
        from agents.rllib import load_policy

        return load_policy(policy, env)
    from agents.policies import make_policy

    return make_policy(policy, env, seed)


def _rollout(env, base, pol, n_steps: int, seed: int) -> dict:
    """Step one episode from ``env.reset(seed=seed)``: the QP rungs used (Algorithm 2's and
    the shield's), interventions, cost, collisions, the first stalled step, wall time and
    the QP seconds of every step.
    """
    obs, info = env.reset(seed=seed)
    rungs: dict[str, int] = {}
    shield_rungs: dict[str, int] = {}
    qp_s: list[float] = []
    interventions = 0
    cost = 0.0
    collisions = 0
    stalled_at = None
    t0 = time.perf_counter()
    for _ in range(n_steps):
        action, _ = pol.predict(obs, deterministic=True)
        secs = 0.0
        ctl = getattr(pol, "controller", None)
        if ctl is not None and ctl.last is not None:
            rungs[ctl.last.rung] = rungs.get(ctl.last.rung, 0) + 1
            secs += ctl.last.solve_seconds
        obs, _r, terminated, truncated, info = env.step(action)
        cost += info["cost"]
        collisions += int(info["collision"])
        if info["stalled"] and stalled_at is None:
            stalled_at = base.sim.t
        if "shield" in info:
            s = info["shield"]
            shield_rungs[s["rung"]] = shield_rungs.get(s["rung"], 0) + 1
            interventions += int(s["intervened"])
            secs += env.last_timings["solve_seconds"]
        qp_s.append(secs)
        if terminated or truncated:
            break
    return {"rungs": rungs, "shield_rungs": shield_rungs, "interventions": interventions,
            "cost": cost, "collisions": collisions, "stalled_at": stalled_at,
            "wall": time.perf_counter() - t0, "qp_seconds": qp_s}


def _make_env(cls, sc, formulation, plant, **kw):
    """The run's env; a missing rps (``--plant robotarium``) is a usage error. ``kw``:
    the observation options of the policy's run (``local_map``).
    """
    try:
        return cls(sc, formulation=formulation, plant=plant, **kw)
    except ImportError as e:
        raise UsageError(f"cbf-envs: {e}") from e


def _plant_stats(plant) -> dict:
    """The rps plant's error counts and drift (cbf_envs.robotarium), if it ran."""
    if plant is None:
        return {"plant": "exact"}
    return {"plant": plant.name, "robotarium_errors": plant.errors, "drift": plant.drift}


def _summary(res: dict) -> list[str]:
    sc, rep, lasso = res["scenario"], res["report"], res["lasso"]
    traj = res["traj"]
    dt = sc.dt
    lines = [
        f"scenario {sc.name}: policy {res['policy']}{' + shield' if res['shield'] else ''}, "
        f"{rep.steps} steps ({rep.steps * dt:.1f} s simulated, {res['wall']:.1f} s wall), "
        f"goal rows: {res['formulation']}",
        f"lasso {lasso}:",
    ]
    firsts: dict[int, list[int]] = {}
    for idx, row in rep.objectives_reached:
        firsts.setdefault(idx, []).append(row)
    for o in lasso.objectives:
        when = firsts.get(o.index, [])
        at = ", ".join(f"{r} ({r * dt:.1f} s)" for r in when[:4])
        at += " ..." if len(when) > 4 else ""
        lines.append(f"  {o}  reached at step {at}" if when else f"  {o}  not reached")
    lines.append(
        "prefix: " + (f"done at step {rep.prefix_done_step}" if rep.prefix_done_step is not None
                      else "NOT done")
        + f"; suffix cycles completed: {rep.cycles}"
    )
    if lasso.spec.persist:
        lines.append(f"persistence: {'held' if rep.persistence_held else 'NOT held'} since reached")
    lines.append("min h of each safety literal (>= 0 is safe):")
    for lit, r in sorted(rep.safety.items()):
        mh = "n/a" if not np.isfinite(r.min_h) else f"{r.min_h:+.4g}"
        viol = f"  VIOLATED for {r.violated_steps} steps" if r.violated_steps else ""
        lines.append(f"  {lit:12s} {mh}{viol}")
    lines.append(f"total cost {res['cost']:g}; collisions {res['collisions']} steps")
    if res["rungs"]:
        rungs = ", ".join(f"{k} {v}" for k, v in res["rungs"].items())
        lines.append(f"Algorithm 2 QP rungs: {rungs}")
    if res["shield_rungs"]:
        n = sum(res["shield_rungs"].values())
        lines.append(
            "shield rungs: " + ", ".join(f"{k} {v}" for k, v in res["shield_rungs"].items())
            + f"; intervened in {res['interventions']} of {n} steps"
        )
    q = traj["qp_seconds"][traj["qp_seconds"] > 0] * 1e6
    if len(q):
        lines.append(
            f"QP solve time: median {np.median(q):.1f} us, p99 {np.percentile(q, 99):.1f} us"
        )
    if "robotarium_errors" in res:
        e, d = res["robotarium_errors"], res["drift"]
        lines.append(
            "plant robotarium (rps): errors " + ", ".join(f"{k} {v}" for k, v in e.items())
            + f"; drift from the exact unicycle per step: mean {d['mean'] * 1e3:.4f} mm, "
            f"max {d['max'] * 1e3:.4f} mm"
        )
        if getattr(sc, "limits", "robotarium") != "robotarium":
            lines.append(f"  (limits = {sc.limits!r}: the controller does not keep rps's wheel "
                         "and centre limits; set limits = \"robotarium\" in the scenario)")
    if res["stalled_at"] is not None:
        lines.append(f"STALL: no progress on the current objective from step {res['stalled_at']} "
                     "(local deadlock of the CBF-QP)")
    return lines
