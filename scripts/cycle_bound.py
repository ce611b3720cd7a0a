"""A lower bound on the steps surveillance's lasso needs, from the geometry and the input limits.

Every objective of ``cbf_envs/Surveillance-v0`` asks robots to reach disc regions. A
labelled point moves at most ``v`` per second, with ``v`` the largest point speed the
dynamics' limits allow in any direction (``Dynamics.saturate`` of a long vector, over
headings); so reaching a disc from a point takes at least (distance to its edge) / (v dt)
steps, and reaching it from inside another disc at least (centre distance - both radii) /
(v dt). Objectives are sequential, so a bound on the step at which cycle ``k`` completes is
the sum of each objective's slowest robot. The bound ignores every constraint but the
input limits (obstacle, connectivity, collisions, turning), so it is optimistic: no
controller can beat it. Usage: ``python scripts/cycle_bound.py [horizon]``.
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


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 6000)
