"""A lower bound on the steps surveillance's lasso needs, from the geometry and the input limits.

Every objective of ``cbf_envs/Surveillance-v0`` asks robots to reach disc regions. A
labelled point moves at most ``v`` per second, with ``v`` the largest point speed the
dynamics' limits allow in any direction (``Dynamics.saturate`` of a long vector, over
headings); so reaching a disc from a point takes at least (distance to its edge) / (v dt)
steps, and reaching it from inside another disc at least (centre distance - both radii) /
(v dt). Objectives are sequential, so a bound on the step at which cycle ``k`` completes is
the sum of each objective's slowest robot. The bound ignores every constraint but the
input limits (obstacle, connectivity, collisions, turning), so it is optimistic: no
controller can beat it. Usage: ``python scripts/cycle_bound.py [horizon] [--greedy] [--funnel]``;
``--greedy`` also rolls greedy-preposition through the shield over the horizon and prints
where its legs lose steps against the bound (each suffix leg's steps, and the attack
robots' mean point speed over the leg's first and last 90 steps); ``--funnel`` also
prints the shortest shuttle path of r1 between C and A when r2 mirrors it about y = 0
(so the connectivity row reads ``(2y)^2 <= (x + delta1)^2 + delta2``, the collision row
``2y >= collision_distance``) and the point stays out of O, each end ``margin`` inside its
disc: what the connectivity neck costs in path length. The mirror is the natural
symmetric plan, not a proof that no other plan is shorter, so the bound above stays the
one that holds for every controller.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from cbf_envs.scenario import load_scenario


def max_point_speed(dyn, x) -> float:
    """The largest ||saturate(x, u)|| over directions of a long ``u`` (m/s)."""
    best = 0.0
    for a in np.linspace(0.0, 2 * math.pi, 721):
        u = 10.0 * np.array([[math.cos(a), math.sin(a)]] * len(x))
        best = max(best, float(np.linalg.norm(dyn.saturate(x, u), axis=1).max()))
    return best


def main(horizon: int = 6000) -> None:
    """Print the bound for a horizon of ``horizon`` steps."""
    sc = load_scenario("surveillance")
    dyn = sc.make_dynamics()
    x0 = np.asarray(sc.initial_state(), dtype=float)
    v = max_point_speed(dyn, x0)
    step = v * sc.dt
    disc = {k: (np.asarray(r.center, float), float(r.radius)) for k, r in sc.regions.items()
            if hasattr(r, "radius")}

    def legs(frm, to):  # steps from inside disc frm (or a point) to inside disc to
        c2, r2 = disc[to]
        if isinstance(frm, str):
            c1, r1 = disc[frm]
            d = np.linalg.norm(c2 - c1) - r1 - r2
        else:
            d = np.linalg.norm(c2 - frm) - r2
        return max(0, math.ceil(d / step))

    p3 = np.asarray(dyn.point(x0))[2]
    prefix = legs(p3, "A") + legs("A", "B") + legs("B", "C")  # r3: F A, F B, F C
    leg = max(legs("A", "C"), legs("B", "C"))  # r1 A<->C, r2 B<->C, both at once
    first = prefix + leg  # r1, r2 wait at A and B during the prefix (best case)
    print(f"max point speed {v:.4f} m/s ({step * 1000:.3f} mm per step of {sc.dt} s)")
    print(f"prefix >= {prefix} steps; one leg A/B <-> C >= {leg} steps; a cycle >= {2 * leg}")
    k, t = 1, first
    while t + 2 * leg <= horizon:
        k, t = k + 1, t + 2 * leg
    print(f"cycle 1 completes at step >= {first}; in {horizon} steps at most {k} cycles "
          f"(cycle {k} at step >= {t}, cycle {k + 1} at >= {t + 2 * leg})")
    for c in (8, 9):
        need = first + (c - 1) * 2 * leg
        print(f"{c} cycles need the bound's pace at >= {need / horizon:.1%} efficiency "
              f"(bound {need} steps of {horizon})")


def greedy_legs(horizon: int = 6000) -> None:
    """Roll greedy-preposition + shield on surveillance; print its legs' steps and speeds."""
    import gymnasium as gym

    import cbf_envs  # noqa: F401  (registers the ids)
    from agents.greedy import GreedyPolicy
    from shields import ShieldWrapper

    env = ShieldWrapper(gym.make("cbf_envs/Surveillance-v0", max_episode_steps=horizon))
    pol = GreedyPolicy(env, preposition=True)
    obs, info = env.reset(seed=0)
    P, switches, stage = [env.unwrapped.sim.points().copy()], [], info["stage"]
    for t in range(1, horizon + 1):
        obs, _, term, trunc, info = env.step(pol.predict(obs)[0])
        P.append(env.unwrapped.sim.points().copy())
        if info["stage"] != stage:
            switches.append((t, info["stage"], info["cycles"]))
            stage = info["stage"]
        if term or trunc:
            break
    P = np.asarray(P)
    speed = np.linalg.norm(np.diff(P, axis=0), axis=2) / env.unwrapped.scenario.dt
    print(f"greedy-preposition + shield: {info['cycles']} cycles in {horizon} steps; "
          f"switches (step, new stage, cycles): {switches}")
    stages = [s for _, s, _ in switches]
    k0 = next(k for k, s in enumerate(stages) if stages.count(s) > 1)  # the first suffix one
    for (t0, s0, _), (t1, _, _) in zip(switches[k0:-1], switches[k0 + 1:], strict=True):
        head, tail = speed[t0:t0 + 90, :2].mean(), speed[t1 - 90:t1, :2].mean()
        print(f"  leg to stage {s0}'s goal: {t1 - t0} steps; r1, r2 mean point speed "
              f"{head:.3f} m/s in its first 90 steps, {tail:.3f} in its last 90")


def funnel_leg(margin: float = 0.02, n: int = 60) -> None:
    """Print the mirrored shuttle path's length with and without the connectivity row."""
    from scipy.optimize import minimize

    sc = load_scenario("surveillance")
    v = max_point_speed(sc.make_dynamics(), np.asarray(sc.initial_state(), dtype=float))
    conn = sc.named["conn"]
    (cA, rA), (cC, rC) = ((np.asarray(sc.regions[k].geometry.center, float),
                           sc.regions[k].geometry.radius) for k in ("A", "C"))
    O = sc.regions["O"].geometry
    if O.angle != 0.0:
        raise ValueError("the funnel path assumes an axis-aligned O")

    def path(z):  # z = (x_C, x_A, y_C, y_A, interior y...): y over n equally spaced x
        return np.linspace(z[0], z[1], n), np.concatenate([[z[2]], z[4:], [z[3]]])

    def length(z):
        xs, ys = path(z)
        return float(np.sum(np.hypot(np.diff(xs), np.diff(ys))))

    rows = [
        lambda z: (rC - margin) - math.hypot(z[0] - cC[0], z[2] - cC[1]),
        lambda z: (rA - margin) - math.hypot(z[1] - cA[0], z[3] - cA[1]),
        lambda z: path(z)[1] - sc.collision_distance / 2,
        lambda z: ((path(z)[0] - O.center[0]) / O.axes[0]) ** 2
        + ((path(z)[1] - O.center[1]) / O.axes[1]) ** 2 - 1.0,
    ]
    funnel = lambda z: 0.5 * np.sqrt((path(z)[0] + conn["delta1"]) ** 2  # noqa: E731
                                     + conn["delta2"]) - path(z)[1]
    ends = [cC[0] + rC - margin, cA[0] - rA + margin, 0.08, cA[1] - 0.05]
    z0 = np.concatenate([ends, np.linspace(ends[2], ends[3], n)[1:-1]])
    for name, cons in (("without the connectivity row", rows), ("with it", rows + [funnel])):
        r = minimize(length, z0, method="SLSQP", options={"maxiter": 500, "ftol": 1e-10},
                     constraints=[{"type": "ineq", "fun": f} for f in cons])
        print(f"mirrored C-A shuttle path {name}, ends {margin} m inside: {r.fun:.4f} m = "
              f"{r.fun / (v * sc.dt):.1f} steps at {v:.4f} m/s ({r.message})")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(int(args[0]) if args else 6000)
    if "--funnel" in sys.argv[1:]:
        for m in (0.0, 0.02):  # 0.02: greedy's stopping depth (agents.greedy.DEFAULT_MARGIN)
            funnel_leg(m)
    if "--greedy" in sys.argv[1:]:
        greedy_legs(int(args[0]) if args else 6000)
