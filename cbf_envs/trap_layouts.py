"""The geometry of a trap map (:mod:`cbf_envs.trap_maps`): goal discs, starts and the two
walls of discs -- a U (``cup-start``, ``cup-goal``), an L (``ell-start``), a wall with a
narrow gap (``gap``) or a straight bar -- for templates 1-5 (:func:`_trap_layout`), and
the bar a connected pair must go round for template 6 (:func:`_conn_layout`).
"""

from __future__ import annotations

import math

import numpy as np

from cbf_envs.random_maps import ARENA

WALL = 10  # discs per wall
TRAP_KINDS = ("cup-start", "cup-goal", "ell-start", "gap")


def _rot(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


def _along(poly: list[np.ndarray], k: int) -> list[np.ndarray]:
    """``k`` points equally spaced by arc length along the polyline ``poly``."""
    seg = [float(np.linalg.norm(b - a)) for a, b in zip(poly[:-1], poly[1:], strict=True)]
    L = sum(seg)
    out = []
    for j in range(k):
        s = L * j / (k - 1)
        for a, b, ls in zip(poly[:-1], poly[1:], seg, strict=True):
            if s <= ls + 1e-12:
                out.append(a + (b - a) * (s / ls))
                break
            s -= ls
    return out


def _cup(p0, u, rng, hard) -> tuple[list[np.ndarray], float]:
    """A U of ``WALL`` discs around ``p0``, bottom towards ``u``; (centres, radius)."""
    v = _rot(u)
    hw = rng.uniform(0.2, 0.26)
    b = rng.uniform(0.24, 0.32)
    D = b + (rng.uniform(0.16, 0.26) if hard else rng.uniform(0.04, 0.1))
    poly = [p0 + u * (b - D) - v * hw, p0 + u * b - v * hw, p0 + u * b + v * hw,
            p0 + u * (b - D) + v * hw]
    pts = _along(poly, WALL)
    spacing = (2 * D + 2 * hw) / (WALL - 1)
    return pts, max(0.06, 0.62 * spacing)


def _ell(p0, u, rng, hard) -> tuple[list[np.ndarray], float]:
    """An L of ``WALL`` discs around ``p0``, its corner towards ``u``."""
    ang = rng.choice([-1.0, 1.0]) * math.pi / 4
    c, s = math.cos(ang), math.sin(ang)
    w1 = np.array([c * u[0] - s * u[1], s * u[0] + c * u[1]])  # one arm's normal
    w2 = _rot(w1) * (1 if ang < 0 else -1)
    w2 = w2 if np.dot(w2, u) > 0 else -w2
    d = rng.uniform(0.2, 0.26)
    arm = rng.uniform(0.55, 0.7) if hard else rng.uniform(0.4, 0.5)
    corner = p0 + w1 * d + w2 * d
    poly = [corner - w2 * arm, corner, corner - w1 * arm]
    pts = _along(poly, WALL)
    return pts, max(0.06, 0.62 * (2 * arm) / (WALL - 1))


def _gap(s, g, rng, hard) -> tuple[list[np.ndarray], float]:
    """A wall across ``s -> g`` with one gap off the straight line."""
    u = (g - s) / np.linalg.norm(g - s)
    v = _rot(u)
    m = s + (g - s) * rng.uniform(0.4, 0.6)
    rw, sp = 0.075, 0.12
    gap = rng.uniform(0.16, 0.22) if hard else rng.uniform(0.24, 0.32)
    n1 = int(rng.integers(4, WALL))  # part 1 crosses the straight line (v = 0)
    n2 = WALL - n1
    side = float(rng.choice([-1.0, 1.0]))
    off = rng.uniform(0.08, 0.18)  # part 1 ends at v = side * off, then the gap
    c1 = [m + v * side * (off - sp * j) for j in range(n1)]
    start2 = off + 2 * rw + gap
    c2 = [m + v * side * (start2 + sp * j) for j in range(n2)]
    return c1 + c2, rw


def _bar(rng) -> tuple[list[np.ndarray], float]:
    c = np.array([rng.uniform(-1.2, 1.2), rng.uniform(-0.7, 0.7)])
    a = rng.uniform(0, math.pi)
    u = np.array([math.cos(a), math.sin(a)])
    return [c + u * 0.1 * (j - (WALL - 1) / 2) for j in range(WALL)], 0.06


def _first_goals(k: int, X: str, Y: str, Z: str, ra: str, rb: str) -> dict[str, str]:
    """The first goal region of each robot under template ``k`` (0-based)."""
    if k == 0:
        return {ra: X, rb: Y}
    if k == 1:
        return {ra: X, rb: Z}
    if k in (2, 3):
        return {"r1": X, "r2": Y}
    return {"r1": X, "r2": X}


def _inside(c, r, margin=0.0) -> bool:
    x0, x1, y0, y1 = ARENA
    return x0 + r + margin <= c[0] <= x1 - r - margin and y0 + r + margin <= c[1] <= y1 - r - margin

def _trap_layout(rng, hard, first):
    """Goals, starts and the two walls of templates 1-5 (module docstring), or the
    reason of a rejected draw.
    """
    x0, x1, y0, y1 = ARENA
    goals: dict[str, tuple[np.ndarray, float]] = {}
    for g in "ABC":
        for _ in range(100):
            r = float(rng.uniform(0.15, 0.22))
            c = np.array([rng.uniform(x0 + 0.25 + r, x1 - 0.25 - r),
                          rng.uniform(y0 + 0.25 + r, y1 - 0.25 - r)])
            if all(np.linalg.norm(c - c2) >= r + r2 + 0.3 for c2, r2 in goals.values()):
                goals[g] = (c, r)
                break
        else:
            return "goals"
    starts: dict[str, np.ndarray] = {}
    for name in ("r1", "r2"):
        for _ in range(200):
            s = np.array([rng.uniform(x0 + 0.35, x1 - 0.35), rng.uniform(y0 + 0.35, y1 - 0.35)])
            gc, gr = goals[first[name]]
            if (np.linalg.norm(s - gc) >= gr + 0.85
                    and all(np.linalg.norm(s - c) >= r + 0.15 for c, r in goals.values())
                    and all(np.linalg.norm(s - t) >= 0.5 for t in starts.values())):
                starts[name] = s
                break
        else:
            return "starts"
    trapped = ["r1", "r2"] if hard else [str(rng.choice(["r1", "r2"]))]
    walls: list[tuple[list[np.ndarray], float]] = []
    kinds = []
    used_goal_cup = set()
    for name in trapped:
        s, (gc, _gr) = starts[name], goals[first[name]]
        u = (gc - s) / np.linalg.norm(gc - s)
        if not hard:  # easy: the trap is turned by a uniform angle (it may open to the goal)
            phi = float(rng.uniform(-math.pi, math.pi))
            u = np.array([math.cos(phi) * u[0] - math.sin(phi) * u[1],
                          math.sin(phi) * u[0] + math.cos(phi) * u[1]])
        choices = [kd for kd in TRAP_KINDS
                   if not (kd == "cup-goal" and first[name] in used_goal_cup)]
        kind = str(rng.choice(choices))
        if kind == "cup-start":
            walls.append(_cup(s, u, rng, hard))
        elif kind == "cup-goal":
            walls.append(_cup(gc, -u, rng, hard))
            used_goal_cup.add(first[name])
        elif kind == "ell-start":
            walls.append(_ell(s, u, rng, hard))
        else:
            pts, rw = _gap(s, gc, rng, hard)
            if not hard:  # easy: the wall slides along itself by up to 0.6 m
                v = _rot((gc - s) / np.linalg.norm(gc - s)) * rng.uniform(-0.6, 0.6)
                pts = [c + v for c in pts]
            walls.append((pts, rw))
        kinds.append(f"{name}:{kind}")
    if len(walls) < 2:
        walls.append(_bar(rng))
        kinds.append("bar")
    return goals, starts, walls, kinds, used_goal_cup


def _conn_layout(rng, hard, X, Y, Z):
    """Template 6 ``F (r1.X & r2.Y) & G conn``: the pair starts side by side, its goals
    side by side across a bar of wall discs (``WALL`` discs) that the straight lines
    meet; the allowed distance ``sqrt((x_2 + delta1)^2 + delta2)`` is about 0.5 m at
    the start and shrinks towards -x (the left way round is a low-connectivity
    corridor, the right one is open). The other wall is a bar out of the way.
    """
    x0, x1, y0, y1 = ARENA
    L = rng.uniform(0.3, 0.4) if hard else rng.uniform(0.18, 0.24)
    cx = rng.uniform(-1.0, x1 - 0.45 - L - 0.35)
    sy = float(rng.choice([-1.0, 1.0]))
    sep = rng.uniform(0.26, 0.34)
    ys = sy * rng.uniform(-0.78, -0.62)
    starts = {"r1": np.array([cx - sep / 2, ys]), "r2": np.array([cx + sep / 2, ys])}
    yg = sy * rng.uniform(0.55, 0.65)
    r = float(rng.uniform(0.14, 0.17))
    gx = rng.uniform(0.19, 0.22)
    goals = {X: (np.array([cx - gx, yg]), r), Y: (np.array([cx + gx, yg]), r)}
    for _ in range(200):
        rz = float(rng.uniform(0.15, 0.22))
        c = np.array([rng.uniform(x0 + 0.25 + rz, x1 - 0.25 - rz),
                      rng.uniform(y0 + 0.25 + rz, y1 - 0.25 - rz)])
        if (all(np.linalg.norm(c - c2) >= rz + r2 + 0.3 for c2, r2 in goals.values())
                and all(np.linalg.norm(c - t) >= rz + 0.2 for t in starts.values())
                and abs(c[0] - cx) > L + rz + 0.5):
            goals[Z] = (c, rz)
            break
    else:
        return "goal Z"
    yb = sy * rng.uniform(-0.08, 0.08)
    bc = cx - rng.uniform(0.05, 0.12)  # the bar's centre: its right end is the nearer
    bar = [np.array([bc - L + 2 * L * j / (WALL - 1), yb]) for j in range(WALL)]
    walls = [(bar, max(0.06, 0.75 * 2 * L / (WALL - 1)))]
    for _ in range(50):
        other = _bar(rng)
        if all(abs(c[0] - cx) > L + 0.55 for c in other[0]):
            walls.append(other)
            break
    else:
        return "second bar"
    delta2 = 0.02
    delta1 = float(rng.uniform(0.48, 0.55)) - float(starts["r2"][0])
    return goals, starts, walls, ["pair:bar", "bar"], set(), (delta1, delta2)

