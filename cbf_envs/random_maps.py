"""Random maps: a new scenario per ``reset(seed=...)``, checked solvable by Algorithm 2.

Distribution (all uniform unless said; the arena is the Robotarium's 3.2 m x 2 m):

* 2 single-integrator robots ``r1, r2``, ``max_speed`` 0.2 m/s, ``dt`` 0.033 s,
  ``collision_distance`` 0.15 m.
* Goal discs ``A, B, C`` with radius in [0.15, 0.25] m; an obstacle ellipse ``O`` with
  semi-axes in [0.15, 0.3] x [0.08, 0.18] m and angle in [0, pi); centres drawn in the
  arena (0.3 m from the walls, ``O`` within 0.8 m x 0.5 m of the centre), every pair
  of regions at least 0.2 m apart (border to border, bounding circles).
* Starts outside every region, 0.2 m from the walls, at least 0.3 m apart.
* A task drawn from four templates (``X, Y, Z`` a random permutation of ``A, B, C``,
  ``a, b`` a random permutation of the robots), always with
  ``G (!r1.O & !r2.O)``:

  1. ``F ra.X & F rb.Y`` -- two visits, then hold;
  2. ``GF ra.X & GF ra.Y & F rb.Z`` -- a patrol and a visit;
  3. ``GF (r1.X & r2.Y) & GF (r1.Y & r2.X)`` -- a joint patrol (the robots swap);
  4. ``F (r1.X & r2.Y) & FG (r1.Z & r2.Z)`` -- a joint visit, then persistence in Z.

With ``shapes="mixed"`` (default ``"classic"``, the distribution above) every region's
shape is drawn too: each goal a disc or a rounded rectangle (half diagonal ``r``, aspect
angle in [pi/6, pi/3], a random angle), the obstacle an ellipse or a rounded rectangle of
half sizes ``a x b`` (corner radius 0.02 m), each with probability 1/2; placement and
gaps use the same bounding circles. ``"classic"`` maps are the same draws as before the
option existed.

With ``check=True`` a map is kept only if the Algorithm 2 baseline, run for
``check_steps`` steps, finishes the prefix and (when the suffix has goals) one suffix
cycle, using only the hard QP and with zero cost; otherwise the next map is drawn from
the same generator (at most ``max_attempts``). With ``check=False`` maps are raw draws,
which is how the baseline's deadlock and infeasibility rate is measured.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cbf_envs.env import LassoEnv
from cbf_envs.scenario import Scenario, scenario_from_dict
from cbf_envs.sim import Simulation

__all__ = ["random_scenario", "RandomLassoEnv", "baseline_solves", "N_STAGES", "SHAPE_MIXES"]

ARENA = (-1.6, 1.6, -1.0, 1.0)
N_STAGES = 4
TEMPLATES = (
    "F {a}.{X} & F {b}.{Y}",
    "GF {a}.{X} & GF {a}.{Y} & F {b}.{Z}",
    "GF (r1.{X} & r2.{Y}) & GF (r1.{Y} & r2.{X})",
    "F (r1.{X} & r2.{Y}) & FG (r1.{Z} & r2.{Z})",
)


SHAPE_MIXES = ("classic", "mixed")
CORNER = 0.02  # m: the corner radius of the rectangles of "mixed" maps


def _check_shapes(shapes: str) -> str:
    if shapes not in SHAPE_MIXES:
        raise ValueError(f"shapes must be one of {', '.join(map(repr, SHAPE_MIXES))}, "
                         f"got {shapes!r}")
    return shapes


def _obstacle(rng, oc, a, b, angle, mixed: bool) -> dict:
    if mixed and rng.random() < 0.5:
        return {"shape": "rectangle", "center": list(oc), "size": [2 * a, 2 * b],
                "angle": angle, "corner_radius": CORNER}
    return {"shape": "ellipse", "center": list(oc), "axes": [a, b], "angle": angle}


def _goal(rng, c, r, mixed: bool) -> dict:
    if mixed and rng.random() < 0.5:
        phi = float(rng.uniform(math.pi / 6, math.pi / 3))
        return {"shape": "rectangle", "center": list(c),
                "size": [2 * r * math.cos(phi), 2 * r * math.sin(phi)],
                "angle": float(rng.uniform(0, math.pi)), "corner_radius": CORNER}
    return {"shape": "disc", "center": list(c), "radius": r}


def _far(c, r, placed, gap) -> bool:
    return all(math.dist(c, c2) >= r + r2 + gap for c2, r2 in placed)


def random_scenario(rng: np.random.Generator, template: int | None = None,
                    shapes: str = "classic") -> Scenario:
    """Draw one map from the distribution of the module docstring (unchecked)."""
    mixed = _check_shapes(shapes) == "mixed"
    xmin, xmax, ymin, ymax = ARENA
    for _ in range(1000):
        placed: list[tuple[tuple[float, float], float]] = []
        regions: dict[str, Any] = {}
        a, b = rng.uniform(0.15, 0.3), rng.uniform(0.08, 0.18)
        oc = (float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-0.5, 0.5)))
        regions["O"] = _obstacle(rng, oc, a, b, float(rng.uniform(0, math.pi)), mixed)
        placed.append((oc, a))
        ok = True
        for g in "ABC":
            for _ in range(200):
                r = float(rng.uniform(0.15, 0.25))
                c = (float(rng.uniform(xmin + 0.3 + r, xmax - 0.3 - r)),
                     float(rng.uniform(ymin + 0.3 + r, ymax - 0.3 - r)))
                if _far(c, r, placed, 0.2):
                    break
            else:
                ok = False
                break
            regions[g] = _goal(rng, c, r, mixed)
            placed.append((c, r))
        if not ok:
            continue
        starts: list[tuple[float, float]] = []
        for _ in range(400):
            s = (float(rng.uniform(xmin + 0.2, xmax - 0.2)),
                 float(rng.uniform(ymin + 0.2, ymax - 0.2)))
            if _far(s, 0.0, placed, 0.05) and all(math.dist(s, t) >= 0.3 for t in starts):
                starts.append(s)
                if len(starts) == 2:
                    break
        if len(starts) < 2:
            continue
        k = int(rng.integers(len(TEMPLATES))) if template is None else int(template)
        X, Y, Z = (str(v) for v in rng.permutation(["A", "B", "C"]))
        ra, rb = (str(v) for v in rng.permutation(["r1", "r2"]))
        spec = TEMPLATES[k].format(a=ra, b=rb, X=X, Y=Y, Z=Z) + " & G (!r1.O & !r2.O)"
        d = {
            "name": f"random-t{k + 1}",
            "dynamics": "single_integrator",
            "dt": 0.033,
            "max_steps": 3000,
            "arena": list(ARENA),
            "max_speed": 0.2,
            "collision_distance": 0.15,
            "spec": spec,
            "cbf": {"gamma": 0.15, "rho": 0.5, "alpha": 1.0, "composite": True},
            "robots": [{"name": "r1", "start": list(starts[0])},
                       {"name": "r2", "start": list(starts[1])}],
            "regions": {g: regions[g] for g in "ABCO"},
        }
        return scenario_from_dict(d, source="random")
    raise RuntimeError("could not place a random map in 1000 tries")  # pragma: no cover


def baseline_solves(sc: Scenario, steps: int) -> tuple[bool, str]:
    """Run Algorithm 2 for ``steps``; (solved, reason) as defined in the module docstring."""
    sim = Simulation(sc, record=False)
    need_cycle = any(o.gamma for o in sim.task.lasso.suffix)
    for _ in range(steps):
        res = sim.qp_control()
        if res.rung != "hard":
            return False, f"QP {res.rung} at step {sim.t}"
        ev = sim.step(res.u)
        if ev.cost > 0:
            return False, f"cost at step {sim.t}"
        if sim.task.prefix_done and (sim.task.cycles >= 1 or not need_cycle):
            return True, f"solved in {sim.t} steps"
        if sim.task.stalled:
            return False, f"stalled (deadlock) at step {sim.t}"
    return False, f"not solved in {steps} steps"


class RandomLassoEnv(LassoEnv):
    """``cbf_envs/RandomLasso-v0``: :class:`LassoEnv` on a new random map per reset.

    The map is drawn from ``self.np_random`` (so ``reset(seed=s)`` fixes it); see the
    module docstring for the distribution and the solvability check. Extra arguments:
    ``check`` (default True), ``check_steps`` (2500), ``max_attempts`` (50),
    ``template`` (fix one task template, 0-3), ``shapes`` (``"classic"`` or ``"mixed"``:
    rectangles among the regions). ``info["map_attempts"]`` and
    ``info["map_check"]`` say how the map was accepted.
    """

    def __init__(self, render_mode: str | None = None, check: bool = True,
                 check_steps: int = 2500, max_attempts: int = 50, template: int | None = None,
                 shapes: str = "classic", **kwargs):
        self.shapes = _check_shapes(shapes)
        self.check, self.check_steps = bool(check), int(check_steps)
        self.max_attempts, self.template = int(max_attempts), template
        kwargs.setdefault("n_stages", N_STAGES)
        sc = random_scenario(np.random.default_rng(0), template, self.shapes)
        super().__init__(sc, render_mode=render_mode, **kwargs)
        self._map_info: dict[str, Any] = {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super(LassoEnv, self).reset(seed=seed)  # seeds self.np_random only
        why, attempts = "unchecked", 0
        for _ in range(self.max_attempts):
            attempts += 1
            sc = random_scenario(self.np_random, self.template, self.shapes)
            if not self.check:
                break
            ok, why = baseline_solves(sc, self.check_steps)
            if ok:
                break
        else:
            raise RuntimeError(
                f"no solvable random map in {self.max_attempts} draws (last: {why}); "
                "raise max_attempts or pass check=False"
            )
        self._set_scenario(sc)
        self._map_info = {"map_attempts": attempts, "map_check": why, "spec": sc.spec_text}
        obs, info = self._start_episode(options)
        info.update(self._map_info)
        return obs, info
