"""The unicycle, driven through its near-identity look-ahead point (one model file).

State ``(x, y, theta)``, inputs ``(v, omega)``; the labelled point ``p = (x, y) + l e(theta)``
moves as ``p' = p + u dt`` exactly (:mod:`shields.dynamics` module docstring).

**Limits over the whole step (unicycle).** With ``u`` held for ``dt``, write
``e = (cos theta, sin theta)``, ``n = (-sin theta, cos theta)``, ``v = e . u``,
``omega = n . u / l``. Along the exact step ``d omega/dt = -v omega / l`` and
``dv/dt = l omega^2 >= 0``, so ``omega(t) = omega(0) exp(-int_0^t v / l)`` and
``v(t) >= v(0)``: ``|omega|`` never grows while ``v(0) >= 0``, and grows at most by
``exp(-v(0) dt / l)`` while backing up. Since ``exp(z) >= 1 + z``, the rows

* ``|n . u| <= l wmax`` and ``|n . u| - wmax dt (e . u) <= l wmax``

give ``|omega(t)| <= wmax`` for every ``t`` in ``[0, dt]`` (``wmax`` =
``max_angular_speed``; ``dt`` = the model's ``dt``, 0 = at the sample instants only,
as before). The heading then turns by at most ``phi = min(wmax, max_speed / l) dt`` in
a step, and by at most ``g |q0|`` with ``g = (dt / l) exp(max_speed dt / l)`` (``q0 =
n0 . u``, ``|omega(t)| <= |omega0| exp(max_speed t / l)``).

**Wheels over the whole step** (:func:`step_wheel_rows`). A wheel's rim speed is ``W =
v +- (L / 2) omega = e . u +- k n . u`` with ``k = L / 2l``. With ``v0 = e0 . u`` and
the heading turned by ``psi``, ``W(psi) = W(0) cos psi + (q0 -+ k v0) sin psi``, so
``W(psi) <= W(0) + |q0 -+ k v0| g |q0| + |W(0)| psi^2 / 2``. On the rows'
rhombus ``|v0| + w |q0| <= b`` the factor ``|q0| + k |v0|`` is at most ``k b`` (when
``k w >= 1``; else ``sqrt(1 + k^2) max_speed``), so the four rows
``+-(e0 +- w n0) . u <= b`` with ``w = k + k b g`` and ``b = r w_wheel (1 - phi^2 / 2)``
give ``|W(psi)| <= r w_wheel`` on the whole step, at the heading of the sample instant.
On surveillance ``w = 1.207`` (``k = 1.05``) and ``b = 0.1986`` m/s: straight ahead or
back the point may move at 0.1986 m/s, sideways at 0.1645. (The rows used until
2026-12-25 sat at the two ends ``theta0 -+ phi`` of the heading's reach with ``b =
r w_wheel cos(phi)``, whatever ``u``: straight ahead 0.1777 m/s, sideways 0.171.)
The rhombus lies inside ``|u| <= b``; when ``w >= 1`` and ``b <= max_speed`` the speed
octagon circumscribes the disc ``|u| <= max_speed`` instead of being inscribed in it
(the wheel rows already keep ``|u| <= b``), so no direction loses 7.6 % to it.

**The Robotarium.** :func:`robotarium_unicycle` (scenario key ``limits = "robotarium"``)
adds the testbed's rules, each held over the whole step, with the stricter constant of
its two simulators (``robotarium-python-simulator`` 0.0.0 on PyPI, and the upstream
repository ``robotarium/robotarium_python_simulator``, files ``rps/robotarium_abc.py``
and ``rps/robotarium.py``):

=========================  =====================================  ===============================
constant                   PyPI 0.0.0 ``rps/robotarium_abc.py``   upstream ``rps/robotarium_abc.py``
=========================  =====================================  ===============================
``time_step``              0.033 s                                0.033 s
``max_linear_velocity``    0.2 m/s                                0.2 m/s
``max_angular_velocity``   ``2 (r / robot_diameter) (0.2 / r)``   same (3.636 rad/s)
                           = 3.636 rad/s
``wheel_radius`` r         0.016 m                                0.016 m
``base_length`` L          0.105 m                                0.105 m
``max_wheel_velocity``     ``0.2 / r`` = 12.5 rad/s               same
collision                  centres ``<= robot_diameter`` = 0.11   points ``collision_offset`` =
                                                                  0.025 m ahead of the centres
                                                                  ``<= collision_diameter`` = 0.135
``boundaries``             ``[-1.6, -1, 3.2, 2]`` (centres)       same
=========================  =====================================  ===============================

Both ``_validate`` methods count an actuator error when a wheel of
``_uni_to_diff(v, omega) = (v -+ omega L / 2) / r`` exceeds ``max_wheel_velocity``, a
boundary error for a centre outside ``boundaries`` and a collision as in the table;
``rps/robotarium.py`` (upstream) thresholds the wheels after validating. Neither
collision rule implies the other, so both are kept (:data:`ROBOTARIUM`, plus
:data:`ROBOTARIUM_CLEARANCE` since rps counts ``<=``); ``max_angular_speed`` stays at
``min(3.6, 3.636)``. The collision rows are on the body points ``c + off e`` (not the
labelled points: ``|c_i - c_j| >= |p_i - p_j| - 2l`` would need 0.21 m between labelled
points, against surveillance's connectivity of 0.224 m; see
``shields.problem.Problem._body_setup`` for the rows and their discrete-time margin),
and the labelled points keep ``arena_margin = l`` from the walls, so the centres stay
inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from shields import jit
from shields.dynamics import (
    _NO_HEADING_LIMITS,
    Dynamics,
    HeadingLimits,
    _float_rows,
)

__all__ = ["Unicycle", "robotarium_unicycle", "step_wheel_rows", "ROBOTARIUM",
           "ROBOTARIUM_CLEARANCE"]


@dataclass
class Unicycle(Dynamics):
    """Unicycle driven through its NID look-ahead point (Robotarium ``si_to_uni``).

    State (N, 3): base position x, y in metres and heading theta in radians. Input:
    the look-ahead point velocity (N, 2), m/s. ``projection_distance`` is ``l`` (m);
    ``max_angular_speed`` bounds ``|omega|`` (rad/s), which is the linear row pair
    ``|-sin(theta) u_x + cos(theta) u_y| <= l * max_angular_speed``.

    ``dt`` (s): the period an input is held; every limit then holds over the whole
    step (module docstring), 0 = at the sample instants only. ``wheel_radius`` (m),
    ``base_length`` (m), ``max_wheel_speed`` (rad/s): wheel-speed rows (all 0: none).
    ``body_collision``: ``((offset, distance), ...)``: for every pair, the points
    ``offset`` m ahead of the centres stay more than ``distance`` m apart (rows of
    :class:`shields.problem.Problem`). ``arena_margin`` (m): the labelled points keep
    this far from the arena walls (:meth:`point_arena`; ``l`` keeps the centres inside).
    :func:`robotarium_unicycle` sets them all to the Robotarium's values.
    """

    projection_distance: float = 0.05
    max_angular_speed: float = 3.6
    dt: float = 0.0
    wheel_radius: float = 0.0
    base_length: float = 0.0
    max_wheel_speed: float = 0.0
    body_collision: tuple = ()
    arena_margin: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.projection_distance > 0):
            raise ValueError(
                "projection_distance must be > 0 m for a unicycle, "
                f"got {self.projection_distance!r}"
            )
        if not (self.max_angular_speed > 0):
            raise ValueError(f"max_angular_speed must be > 0 rad/s, got {self.max_angular_speed!r}")
        if not (math.isfinite(self.dt) and self.dt >= 0):
            raise ValueError(f"dt (the hold period) must be >= 0 s, got {self.dt!r}")
        wheel = (self.wheel_radius, self.base_length, self.max_wheel_speed)
        if any(w != 0 for w in wheel) and not all(math.isfinite(w) and w > 0 for w in wheel):
            raise ValueError(
                "wheel limits need wheel_radius (m), base_length (m) and max_wheel_speed "
                f"(rad/s) all > 0 (or all 0: no wheel rows); got {wheel!r}"
            )
        for off, dist in self.body_collision:
            if not (0 <= off <= self.projection_distance and dist > 0):
                raise ValueError(
                    "body_collision entries are (offset ahead of the centre in "
                    f"[0, projection_distance] m, distance > 0 m); got {(off, dist)!r}"
                )
        if not (self.arena_margin >= 0):
            raise ValueError(f"arena_margin must be >= 0 m, got {self.arena_margin!r}")
        self.name = "unicycle"
        # Heading-dependent rows (module docstring, "Limits over the whole step"):
        # |omega| at the sample instant, its growth while backing up, the wheels at the
        # sample instant with the margin the step's heading change needs.
        l, wm = self.projection_distance, self.max_angular_speed
        self._om_c = wm * self.dt  # the backing-up rows: |n.u| - wm dt e.u <= l wm
        self._wheels = self.max_wheel_speed > 0
        self._delta = 0.0  # every wheel row sits at the heading itself
        self._nhead = 1 if self._wheels else 0
        self._wk, wheel_b = (step_wheel_rows(0.5 * self.base_length / l,
                                             self.wheel_radius * self.max_wheel_speed, l, wm,
                                             self.max_speed, self.dt)
                             if self._wheels else (0.0, 0.0))
        nom = 4 if self._om_c > 0 else 2
        self._head_b = np.array([l * wm] * nom + [wheel_b] * (4 * self._nhead))
        self._head_inv_ = 1.0 / self._head_b
        self._head_prm_ = np.array([self._om_c, self._wk, self._delta, float(self._nhead),
                                    1.0, 0.0])
        if self._wheels and self._wk >= 1.0 and wheel_b <= self.max_speed:
            # the wheel rows keep |u| <= wheel_b <= max_speed (their rhombus's farthest
            # vertices are +-wheel_b e): the speed octagon can circumscribe the disc
            # instead of cutting 7.6 % off it across its faces
            self._oct_b = np.full(8, self.max_speed)
            self._inv_a = 1.0 / self.max_speed
        self._bind_limits()

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        prm = state.get("_head_prm_")
        if prm is not None and len(prm) == 4:  # (pickled before cos, sin delta joined it)
            self._head_prm_ = np.append(prm, [math.cos(prm[2]), math.sin(prm[2])])
            self._bind_limits()

    STATE_DIM: ClassVar[int] = 3
    point_exact: ClassVar[bool] = True  # the look-ahead point moves as p + u dt
    has_heading: ClassVar[bool] = True
    batched: ClassVar[bool] = True  # (cbf_envs.vector_kernels: the exact step of p, theta)
    scenario_keys: ClassVar[tuple[str, ...]] = ("projection_distance", "max_angular_speed",
                                                "limits")
    limit_kinds: ClassVar[tuple[str, ...]] = ("ideal", "robotarium")

    @classmethod
    def from_scenario(cls, max_speed, projection_distance, max_angular_speed, dt, limits):
        if limits not in cls.limit_kinds:
            raise ValueError(f"unknown limits {limits!r}: expected one of "
                             f"{', '.join(cls.limit_kinds)}")
        if limits == "robotarium":
            return robotarium_unicycle(dt, projection_distance, max_speed, max_angular_speed)
        return cls(max_speed=max_speed, projection_distance=projection_distance,
                   max_angular_speed=max_angular_speed, dt=dt)

    def heading_limits(self) -> HeadingLimits:
        if not hasattr(self, "_head_prm_"):  # (the base's call, before our rows are set)
            return _NO_HEADING_LIMITS
        return HeadingLimits(True, self._head_prm_, self._head_inv_)

    def heading(self, x: np.ndarray) -> np.ndarray:
        return x[:, 2]

    def heading_limit_rows(self, th: np.ndarray) -> np.ndarray:
        """The heading-dependent rows (N, head_rows, 2) at the headings ``th`` (N,)."""
        return self._head_A(th)

    @property
    def head_rows(self) -> int:
        """Number of heading-dependent limit rows per robot (rows ``8:`` of limit_rows)."""
        return len(self._head_b)

    def _head_A(self, th: np.ndarray) -> np.ndarray:
        """The heading-dependent rows (N, head_rows, 2) at the headings ``th`` (N,)."""
        th = np.asarray(th, dtype=float)
        s, c = np.sin(th), np.cos(th)
        nv = np.stack([-s, c], axis=-1)
        ev = np.stack([c, s], axis=-1)
        rows = [nv, -nv]
        if self._om_c > 0:
            rows += [nv - self._om_c * ev, -nv - self._om_c * ev]
        if self._nhead:
            heads = (th,) if self._nhead == 1 else (th - self._delta, th + self._delta)
            for ph in heads:
                sp, cp = np.sin(ph), np.cos(ph)
                e2, n2 = np.stack([cp, sp], axis=-1), np.stack([-sp, cp], axis=-1)
                a1, a2 = e2 + self._wk * n2, e2 - self._wk * n2
                rows += [a1, -a1, a2, -a2]
        return np.stack(rows, axis=-2)

    def wheel_speeds(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Wheel speeds (N, 2) in rad/s, (left, right) = ``(v -+ omega L/2) / r`` (rps
        ``_uni_to_diff``) for point velocities ``u`` at the states ``x``.
        """
        if not self._wheels:
            raise ValueError("this unicycle has no wheel model (wheel_radius = 0)")
        vw = self.native_inputs(x, u)
        h = 0.5 * self.base_length * vw[:, 1]
        return np.stack([vw[:, 0] - h, vw[:, 0] + h], axis=1) / self.wheel_radius

    def point_arena(self, arena):
        """``arena`` inset by ``arena_margin`` on every side (``arena_margin = l`` keeps
        the centres, which are ``l`` behind the labelled points, inside ``arena``).
        """
        x0, x1, y0, y1 = (float(v) for v in arena)
        m = self.arena_margin
        if not (x0 + m < x1 - m and y0 + m < y1 - m):
            raise ValueError(
                f"arena {list(arena)} is too small for arena_margin = {m} m on every side"
            )
        return (x0 + m, x1 - m, y0 + m, y1 - m)

    def centres(self, x: np.ndarray, offset: float = 0.0) -> np.ndarray:
        """Points ``offset`` m ahead of the robots' centres (N, 2) (0: the centres)."""
        th = x[:, 2]
        return x[:, :2] + offset * np.stack([np.cos(th), np.sin(th)], axis=1)

    def point(self, x: np.ndarray) -> np.ndarray:
        x = self._states(x)
        out = np.empty((x.shape[0], 2))
        jit.nid_points(x, self.projection_distance, out)
        return out

    @staticmethod
    def _states(x) -> np.ndarray:
        """``x`` as a C-contiguous float array (N, 3) (ValueError otherwise)."""
        v = np.ascontiguousarray(x, dtype=float)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"a unicycle state is (N, 3) (x, y, theta per robot); got "
                             f"shape {v.shape}")
        return v

    def state_from_point(self, p: np.ndarray, heading: np.ndarray | None = None) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        th = np.zeros(len(p)) if heading is None else np.asarray(heading, dtype=float)
        l = self.projection_distance
        out = np.empty((len(p), 3))
        out[:, 0] = p[:, 0] - l * np.cos(th)
        out[:, 1] = p[:, 1] - l * np.sin(th)
        out[:, 2] = th
        return out

    def g(self, x: np.ndarray) -> np.ndarray:
        th = x[2]
        return np.array([[math.cos(th), 0.0], [math.sin(th), 0.0], [0.0, 1.0]])

    def limit_rows(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Octagon rows 0-7, then the heading-dependent rows (see the module docstring):
        ``+-n.u <= l wmax`` (8, 9); with ``dt > 0`` also ``+-n.u - wmax dt e.u <= l wmax``
        (10, 11); with wheels ``+-(e(ph) . u +- (L / 2l) n(ph) . u) <= r w_wheel cos(delta)``
        at ``ph = theta -+ delta``.
        """
        n = x.shape[0]
        k = self.head_rows
        A = np.empty((n, 8 + k, 2))
        A[:, :8] = self._oct_A
        A[:, 8:] = self._head_A(x[:, 2])
        b = np.empty((n, 8 + k))
        b[:, :8] = self._oct_b
        b[:, 8:] = self._head_b
        return A, b

    def native_inputs(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``(v, omega)`` per robot (N, 2): m/s and rad/s (Robotarium ``si_to_uni``)."""
        s, c = np.sin(x[:, 2]), np.cos(x[:, 2])
        v = c * u[:, 0] + s * u[:, 1]
        w = (-s * u[:, 0] + c * u[:, 1]) / self.projection_distance
        return np.stack([v, w], axis=1)

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """Exact closed-loop step: ``p' = p + u dt``; heading in closed form.

        With ``u`` held, ``psi = theta - atan2(u_y, u_x)`` obeys
        ``psi_dot = -(|u| / l) sin(psi)``, so ``tan(psi'/2) = tan(psi/2) exp(-|u| dt / l)``
        (``psi = +-pi``, driving backwards, is an equilibrium and stays; ``u = 0`` keeps
        the heading). One kernel, :func:`shields.jit.unicycle_advance`.
        """
        return self.advance(x, u, dt)[0]

    def advance(self, x: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        x = self._states(x)
        u = _float_rows(u, "u")
        if u.shape[0] != x.shape[0]:
            raise ValueError(f"u has inputs for {u.shape[0]} robots, the state {x.shape[0]}")
        x1, P1 = np.empty(x.shape), np.empty((x.shape[0], 2))
        jit.unicycle_advance(x, u, float(dt), self.projection_distance, x1, P1)
        return x1, P1


def step_wheel_rows(k: float, rw: float, l: float, wmax: float, vmax: float,
                    dt: float) -> tuple[float, float]:
    """``(w, b)`` of the wheel rows ``+-(e +- w n) . u <= b`` at the sample instant that
    keep both wheels within ``rw`` (m/s at the rim) over a whole step of ``dt`` s
    (``dt = 0``: at the sample instant only, ``(k, rw)``). ``k = L / 2l``; see the module
    docstring for the derivation.
    """
    if dt <= 0:
        return k, rw
    phi = min(wmax, vmax / l) * dt  # the most the heading turns in a step
    b = rw * (1.0 - 0.5 * phi * phi)
    grow = (dt / l) * math.exp(vmax * dt / l)  # |theta(t) - theta0| <= grow |n0 . u|
    c = k * b * grow  # |n0.u| + k |e0.u| <= k b on the rows' rhombus when k (k + c) >= 1
    if k * (k + c) < 1.0:
        c = math.hypot(1.0, k) * vmax * grow  # Cauchy-Schwarz, |u| <= vmax
    return k + c, b


#: The Robotarium's constants (the stricter of the PyPI release and the upstream
#: simulator; see the module docstring for the citations).
ROBOTARIUM = {
    "time_step": 0.033,  # s
    "max_linear_velocity": 0.2,  # m/s
    "max_angular_velocity": 2 * (0.016 / 0.11) * (0.2 / 0.016),  # rad/s, 3.636
    "wheel_radius": 0.016,  # m
    "base_length": 0.105,  # m
    "max_wheel_velocity": 0.2 / 0.016,  # rad/s, 12.5
    "robot_diameter": 0.11,  # m: PyPI 0.0.0, centres closer than this collide
    "collision_offset": 0.025,  # m: upstream, ahead of the centre
    "collision_diameter": 0.135,  # m: upstream, between the offset points
    "boundaries": (-1.6, 1.6, -1.0, 1.0),  # m: xmin, xmax, ymin, ymax of the centres
}
#: Clearance (m) added to the Robotarium's collision distances (it counts ``<=``).
ROBOTARIUM_CLEARANCE = 0.002


def robotarium_unicycle(
    dt: float = ROBOTARIUM["time_step"],
    projection_distance: float = 0.05,
    max_speed: float = 0.2,
    max_angular_speed: float = 3.6,
) -> Unicycle:
    """A :class:`Unicycle` with the Robotarium's limits, all held over the whole step of
    ``dt`` s: ``|u| <= min(max_speed, 0.2)``, ``|omega| <= min(max_angular_speed, 3.636)``,
    wheels ``|v -+ omega L/2| / r <= 12.5`` rad/s, centres more than 0.11 m apart and the
    points 0.025 m ahead of them more than 0.135 m apart, centres inside the arena
    (``arena_margin = projection_distance``).
    """
    R = ROBOTARIUM
    c = ROBOTARIUM_CLEARANCE
    return Unicycle(
        max_speed=min(max_speed, R["max_linear_velocity"]),
        projection_distance=projection_distance,
        max_angular_speed=min(max_angular_speed, R["max_angular_velocity"]),
        dt=dt,
        wheel_radius=R["wheel_radius"],
        base_length=R["base_length"],
        max_wheel_speed=R["max_wheel_velocity"],
        body_collision=((0.0, R["robot_diameter"] + c),
                        (R["collision_offset"], R["collision_diameter"] + c)),
        arena_margin=projection_distance,
    )


