"""Control-affine robot models, driven through the velocity of one labelled point.

Every robot of a team is controlled through the planar velocity ``u_i`` (m/s) of its
*labelled point* ``p_i`` (metres): the robot itself for a single integrator, the
near-identity (NID) look-ahead point for a unicycle. All barriers, labels and positions
refer to that point (DESIGN.md), so the CBF rows of ``shields.cbf`` are linear in the
stacked input ``u = (u_1, ..., u_N)`` of shape ``(2N,)``.

Models (eq. (1) of the paper, ``x_dot = f(x) + g(x) u``):

* :class:`SingleIntegrator` -- ``p_dot = u``; ``f = 0``, ``g = I``.
* :class:`Unicycle` -- state ``(x, y, theta)``, inputs ``(v, omega)``,
  ``x_dot = v cos(theta)``, ``y_dot = v sin(theta)``, ``theta_dot = omega``
  (Sec. VI). The look-ahead point ``p = (x, y) + l (cos theta, sin theta)`` obeys
  ``p_dot = R(theta) diag(1, l) (v, omega)``, which is invertible for ``l > 0``: the
  Robotarium's ``si_to_uni`` mapping ``v = cos(theta) u_x + sin(theta) u_y``,
  ``omega = (-sin(theta) u_x + cos(theta) u_y) / l`` makes ``p_dot = u`` exactly.
  The low-level loop re-evaluates that mapping continuously within a control period,
  so over one period with ``u`` held, ``p' = p + u dt`` exactly and the heading follows
  in closed form (see :meth:`Unicycle.step`). Along it ``omega = -(|u|/l) sin(psi)``
  with ``|psi|`` (heading minus the direction of ``u``) decaying, so ``|omega|`` only
  decreases while ``|psi| <= pi/2``; a robot that starts facing away from ``u`` turns
  through ``|psi| = pi/2``, where ``|omega|`` peaks at ``|u|/l`` within the period (the
  ``|omega|`` limit below holds at the sample instants).

Input limits are symmetric convex polytopes ``A_i u_i <= b_i`` per robot
(:meth:`limit_rows`): a regular octagon inscribed in the disc ``|u_i| <= max_speed`` (so
the speed never exceeds ``max_speed`` and reaches at least ``0.924 max_speed`` in every
direction) and, for the unicycle, ``|omega| <= max_angular_speed``.
:meth:`saturate` scales an input into that set along its own direction (gauge
scaling), which is how the unshielded environment applies a raw action.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from shields import jit

__all__ = ["Dynamics", "SingleIntegrator", "Unicycle", "make_dynamics", "SMALL_TEAM"]

_COS8 = math.cos(math.pi / 8.0)
_S2 = math.sqrt(0.5)
_PI, _TWO_PI = math.pi, 2.0 * math.pi
# With the kernels of shields.jit off (CBF_ENVS_JIT=0), teams of at most SMALL_TEAM
# robots take per-robot scalar paths (``math`` on Python floats): on arrays of a few
# numbers numpy's per-call overhead (0.3-1 us a call) dominates, and a scalar robot
# update is a few hundred ns. Larger teams are vectorised. The kernels, the scalar and
# the vectorised paths compute the same formulas (tests check they agree).
SMALL_TEAM = 8


def _octagon(max_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``A u <= b`` of the regular octagon inscribed in ``|u| <= max_speed``."""
    a = max_speed * _COS8  # inradius
    s = math.sqrt(0.5)
    A = np.array(
        [[1, 0], [-1, 0], [0, 1], [0, -1], [s, s], [-s, -s], [s, -s], [-s, s]], dtype=float
    )
    return A, np.full(8, a)


@dataclass
class Dynamics:
    """Base class: N robots, each driven through its labelled point's velocity.

    Attributes
    ----------
    max_speed : float
        Bound on the labelled point's speed ``|u_i|``, m/s (enforced as an inscribed
        octagon, see module docstring).
    state_dim : int
        Per-robot state dimension ``d``.
    """

    max_speed: float = 0.2
    state_dim: int = field(default=2, init=False)
    name: str = field(default="", init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_speed) and self.max_speed > 0):
            raise ValueError(f"max_speed must be a positive number of m/s, got {self.max_speed!r}")
        self._oct_A, self._oct_b = _octagon(self.max_speed)
        self._inv_a = 1.0 / (self.max_speed * _COS8)
        self._uni, self._inv_lw = False, 0.0  # the |omega| gauge (Unicycle sets them)
        self.jit = jit.ENABLED  # shields.jit kernels (read when the model is built)

    # -- geometry ---------------------------------------------------------------------
    def point(self, x: np.ndarray) -> np.ndarray:
        """Labelled points, shape (N, 2), metres, of the joint state ``x`` (N, d)."""
        return x[:, :2].copy()

    def state_from_point(self, p: np.ndarray, heading: np.ndarray | None = None) -> np.ndarray:
        """A state (N, d) whose labelled points are ``p`` (N, 2)."""
        return np.asarray(p, dtype=float).copy()

    # -- control-affine form ----------------------------------------------------------
    def f(self, x: np.ndarray) -> np.ndarray:
        """Drift of one robot's state ``x`` (d,): zeros (both models are driftless)."""
        return np.zeros(self.state_dim)

    def g(self, x: np.ndarray) -> np.ndarray:
        """Input matrix (d, 2) of one robot for its native inputs."""
        raise NotImplementedError

    def limit_rows(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-robot input polytope ``A[i] u_i <= b[i]``: A (N, k, 2), b (N, k).

        The first four rows are always ``+u_x, -u_x, +u_y, -u_y`` (axis bounds), so a QP
        may take them as variable bounds and keep only rows ``4:`` as general rows.
        """
        n = x.shape[0]
        A = np.broadcast_to(self._oct_A, (n, 8, 2))
        b = np.broadcast_to(self._oct_b, (n, 8))
        return A, b

    def gauge(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Gauge (N,) of each robot's input in its limit polytope (<= 1 inside).

        Closed form of ``max_k A[i, k] u_i / b[i, k]`` for the octagon:
        ``max(|u_x|, |u_y|, (|u_x| + |u_y|) / sqrt(2)) / inradius``.
        """
        au = np.abs(u)
        m = np.maximum(np.maximum(au[:, 0], au[:, 1]), (au[:, 0] + au[:, 1]) * _S2)
        return m * self._inv_a

    def saturate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Scale each robot's input (N, 2) into its limit polytope along its direction.

        Returns ``u`` itself when every robot is inside its limits.
        """
        if (self.jit and type(u) is np.ndarray and u.ndim == 2 and u.shape[1] == 2
                and u.dtype == np.float64 and u.flags.c_contiguous and self._headings(x, u)):
            out = np.empty(u.shape)
            r = jit.clip_saturate(u.reshape(-1), math.inf, 1.0, x if self._uni else u,
                                  self._uni, self._inv_a, self._inv_lw, out)
            if r >= 0:
                return out if r else u
            # non-finite entries: exactly what the path without kernels returns
        if u.shape[0] <= SMALL_TEAM:
            g = self._gauges(x, u.tolist())
            if max(g) <= 1.0:
                return u
            return u / np.maximum(g, 1.0)[:, None]
        return self._saturate_vec(x, u)

    def clip_saturate(self, x: np.ndarray, a: np.ndarray, scale: float) -> np.ndarray | None:
        """``saturate(x, clip(a, -1, 1) * scale)`` for a flat action ``a`` (2N,): the
        velocities (N, 2) an env applies for a normalised action (a new array), or None
        if an entry of ``a`` is not finite.
        """
        n = x.shape[0]
        if a.shape != (2 * n,):
            raise ValueError(
                f"the action must have 2 entries per robot, {2 * n} for {n} robots; "
                f"got shape {a.shape}"
            )
        if self.jit and a.dtype == np.float64 and a.flags.c_contiguous and self._headings(x, a):
            out = np.empty((n, 2))
            r = jit.clip_saturate(a, 1.0, scale, x if self._uni else out, self._uni,
                                  self._inv_a, self._inv_lw, out)
            return None if r < 0 else out
        if not np.isfinite(a).all():
            return None
        u = np.maximum(a, -1.0).reshape(-1, 2)
        np.minimum(u, 1.0, out=u)
        u *= scale
        return self.saturate(x, u)

    def _headings(self, x, u: np.ndarray) -> bool:
        """Whether the kernel can read a heading ``x[i, 2]`` for every robot of ``u`` (or
        needs none).
        """
        if not self._uni:
            return True
        return (type(x) is np.ndarray and x.ndim == 2 and x.shape[1] >= 3
                and 2 * x.shape[0] == u.size)

    def _saturate_vec(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`saturate`, vectorised over robots."""
        g = self.gauge(x, u)
        if g.max() <= 1.0:
            return u
        return u / np.maximum(g, 1.0)[:, None]

    def _gauges(self, x: np.ndarray, ul: list) -> list[float]:
        """:meth:`gauge` on Python floats (``ul`` = ``u.tolist()``; small teams)."""
        inv_a, s2 = self._inv_a, _S2
        out = []
        for ux, uy in ul:
            ax, ay = abs(ux), abs(uy)
            out.append(max(ax, ay, (ax + ay) * s2) * inv_a)
        return out

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """Advance the joint state (N, d) by ``dt`` seconds with point velocities (N, 2)."""
        raise NotImplementedError

    def advance(self, x: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(step(x, u, dt), point(step(x, u, dt)))`` (models may compute both at once)."""
        x1 = self.step(x, u, dt)
        return x1, self.point(x1)

    def native_inputs(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The model's own inputs (N, 2) for point velocities ``u`` (N, 2)."""
        return np.asarray(u, dtype=float).copy()


@dataclass
class SingleIntegrator(Dynamics):
    """``p_dot = u``: state (N, 2) = positions in metres; input = velocity in m/s."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.state_dim = 2
        self.name = "single_integrator"

    def g(self, x: np.ndarray) -> np.ndarray:
        return np.eye(2)

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        return x + u * dt


@dataclass
class Unicycle(Dynamics):
    """Unicycle driven through its NID look-ahead point (Robotarium ``si_to_uni``).

    State (N, 3): base position x, y in metres and heading theta in radians. Input:
    the look-ahead point velocity (N, 2), m/s. ``projection_distance`` is ``l`` (m);
    ``max_angular_speed`` bounds ``|omega|`` (rad/s), which is the linear row pair
    ``|-sin(theta) u_x + cos(theta) u_y| <= l * max_angular_speed``.
    """

    projection_distance: float = 0.05
    max_angular_speed: float = 3.6

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.projection_distance > 0):
            raise ValueError(
                "projection_distance must be > 0 m for a unicycle, "
                f"got {self.projection_distance!r}"
            )
        if not (self.max_angular_speed > 0):
            raise ValueError(f"max_angular_speed must be > 0 rad/s, got {self.max_angular_speed!r}")
        self.state_dim = 3
        self.name = "unicycle"
        self._inv_lw = 1.0 / (self.projection_distance * self.max_angular_speed)
        self._uni = True

    def point(self, x: np.ndarray) -> np.ndarray:
        l = self.projection_distance
        if x.shape[0] <= SMALL_TEAM:
            cos, sin = math.cos, math.sin
            return np.array([(a + l * cos(t), b + l * sin(t)) for a, b, t in x.tolist()],
                            dtype=float).reshape(-1, 2)
        out = np.empty((x.shape[0], 2))
        th = x[:, 2]
        np.multiply(np.cos(th), l, out=out[:, 0])
        np.multiply(np.sin(th), l, out=out[:, 1])
        out += x[:, :2]
        return out

    def state_from_point(self, p: np.ndarray, heading: np.ndarray | None = None) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        th = np.zeros(len(p)) if heading is None else np.asarray(heading, dtype=float)
        l = self.projection_distance
        out = np.empty((len(p), 3))
        out[:, 0] = p[:, 0] - l * np.cos(th)
        out[:, 1] = p[:, 1] - l * np.sin(th)
        out[:, 2] = th
        return out

    def gauge(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Octagon gauge, and ``|omega| / max_angular_speed`` (rows 8-9 of limit_rows)."""
        th = x[:, 2]
        perp = np.abs(np.cos(th) * u[:, 1] - np.sin(th) * u[:, 0]) * self._inv_lw
        return np.maximum(super().gauge(x, u), perp)

    def _gauges(self, x: np.ndarray, ul: list) -> list[float]:
        inv_a, inv_lw, s2 = self._inv_a, self._inv_lw, _S2
        cos, sin = math.cos, math.sin
        out = []
        for (ux, uy), th in zip(ul, x[:, 2].tolist(), strict=True):
            ax, ay = abs(ux), abs(uy)
            out.append(max(max(ax, ay, (ax + ay) * s2) * inv_a,
                           abs(cos(th) * uy - sin(th) * ux) * inv_lw))
        return out

    def g(self, x: np.ndarray) -> np.ndarray:
        th = x[2]
        return np.array([[math.cos(th), 0.0], [math.sin(th), 0.0], [0.0, 1.0]])

    def limit_rows(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = x.shape[0]
        s, c = np.sin(x[:, 2]), np.cos(x[:, 2])
        perp = np.stack([-s, c], axis=1)
        A = np.empty((n, 10, 2))
        A[:, :8] = self._oct_A
        A[:, 8] = perp
        A[:, 9] = -perp
        b = np.empty((n, 10))
        b[:, :8] = self._oct_b
        b[:, 8:] = self.projection_distance * self.max_angular_speed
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
        ``psi_dot = -(|u| / l) sin(psi)``, so ``tan(psi'/2) = tan(psi/2) exp(-|u| dt / l)``.
        """
        if self._jit_step(x, u):
            return self._step_jit(x, u, dt)[0]
        if x.shape[0] <= SMALL_TEAM:
            return self._step_small(x, u, dt)
        return self._step_vec(x, u, dt)

    def _jit_step(self, x: np.ndarray, u: np.ndarray) -> bool:
        """Whether the kernel applies: float arrays x (N, 3), u (N, 2) (anything else
        takes the numpy path, which raises on a mismatch; the kernel would read past u).
        """
        return (self.jit and x.dtype == u.dtype == np.float64 and x.ndim == 2
                and x.shape[1] == 3 and u.shape == (x.shape[0], 2))

    def _step_jit(self, x: np.ndarray, u: np.ndarray, dt: float):
        """:meth:`advance` by the kernel :func:`shields.jit.unicycle_advance`."""
        x1, P1 = np.empty(x.shape), np.empty((x.shape[0], 2))
        jit.unicycle_advance(x, u, float(dt), self.projection_distance, x1, P1)
        return x1, P1

    def _step_vec(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """:meth:`step`, vectorised over robots."""
        l = self.projection_distance
        p = self.point(x)
        p += u * dt
        ux, uy = u[:, 0], u[:, 1]
        speed = np.hypot(ux, uy)
        phi = np.arctan2(uy, ux)
        psi = np.mod(x[:, 2] - phi + np.pi, 2 * np.pi) - np.pi
        decay = np.exp(speed * (-dt / l))
        psi_new = 2.0 * np.arctan(np.tan(0.5 * psi) * decay)
        # psi = +-pi (driving backwards) is an unstable equilibrium: it stays.
        back = np.abs(np.abs(psi) - np.pi) < 1e-12
        if back.any():
            psi_new[back] = psi[back]
        theta = phi + psi_new
        still = speed == 0
        if still.any():
            theta[still] = x[still, 2]
        theta = np.mod(theta + np.pi, 2 * np.pi) - np.pi
        return self.state_from_point(p, theta)

    def advance(self, x: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self._jit_step(x, u):
            return self._step_jit(x, u, dt)
        if x.shape[0] <= SMALL_TEAM:
            return self._step_small(x, u, dt, points=True)
        x1 = self._step_vec(x, u, dt)
        return x1, self.point(x1)

    def _step_small(self, x: np.ndarray, u: np.ndarray, dt: float, points: bool = False):
        """:meth:`step` robot by robot on Python floats (small teams; same formulas).
        With ``points``: ``(state, labelled points)`` (the points are ``p + u dt``).
        """
        l = self.projection_distance
        k = -dt / l
        cos, sin, atan2 = math.cos, math.sin, math.atan2
        atan, tan, exp = math.atan, math.tan, math.exp
        pi, two_pi = _PI, _TWO_PI
        rows, pts = [], []
        for (bx, by, th), (ux, uy) in zip(x.tolist(), u.tolist(), strict=True):
            px = bx + l * cos(th) + ux * dt
            py = by + l * sin(th) + uy * dt
            speed = math.hypot(ux, uy)
            if speed == 0:
                theta = th
            else:
                phi = atan2(uy, ux)
                psi = (th - phi + pi) % two_pi - pi
                if abs(abs(psi) - pi) >= 1e-12:  # psi = +-pi (backwards) stays
                    psi = 2.0 * atan(tan(0.5 * psi) * exp(speed * k))
                theta = phi + psi
            theta = (theta + pi) % two_pi - pi
            rows.append((px - l * cos(theta), py - l * sin(theta), theta))
            pts.append((px, py))
        x1 = np.array(rows, dtype=float).reshape(-1, 3)
        if points:
            return x1, np.array(pts, dtype=float).reshape(-1, 2)
        return x1


def make_dynamics(
    kind: str,
    max_speed: float = 0.2,
    projection_distance: float = 0.05,
    max_angular_speed: float = 3.6,
) -> Dynamics:
    """Build a model by name: ``"single_integrator"`` or ``"unicycle"``."""
    if kind == "single_integrator":
        return SingleIntegrator(max_speed=max_speed)
    if kind == "unicycle":
        return Unicycle(
            max_speed=max_speed,
            projection_distance=projection_distance,
            max_angular_speed=max_angular_speed,
        )
    raise ValueError(f"unknown dynamics {kind!r}: expected 'single_integrator' or 'unicycle'")
