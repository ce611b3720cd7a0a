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
  in closed form (see :meth:`Unicycle.step`).

**Adding a model** (one file and its tests): subclass :class:`Dynamics` (a dataclass),
implement :meth:`~Dynamics.point` (the labelled point, N x 2), :meth:`~Dynamics.step`
(or :meth:`~Dynamics.advance`), :meth:`~Dynamics.g`, :meth:`~Dynamics.native_inputs`,
:meth:`~Dynamics.state_from_point` and, when the input set is more than the speed
octagon, :meth:`~Dynamics.limit_rows` and :meth:`~Dynamics.gauge` (rows ``4:`` become
QP rows; heading-dependent rows go through :meth:`~Dynamics.heading_limits`, which
the kernels read); set the class attributes ``STATE_DIM``, ``point_exact``,
``has_heading``, ``scenario_keys``, ``limit_kinds`` (and ``body_collision``); then
``register_dynamics("name", Cls)`` makes ``dynamics = "name"`` loadable
(:meth:`~Dynamics.from_scenario` builds it from the scenario's keys). The shield, the
env's observation (``cos, sin`` of :meth:`~Dynamics.heading`), the renderer (heading
ticks) and the loader (``start`` length, printed keys) read only these.

*A double integrator* (``p_ddot = a``) does not fit the contract as is: the input does
not move the labelled point within a step, so a barrier ``h(p)`` has relative degree 2
and its ZCBF row ``Lg h u`` is empty. It fits as a model whose rows are second order:
state ``(p, v)``, input ``a``, and every term ``h`` enters through the high-order CBF
``psi = dh/dt + alpha1 h = grad h . v + alpha1 h``, whose row
``grad h . a + v^T Hess(h) v + alpha1 grad h . v >= -alpha2 psi`` is linear in ``a``:
the model would supply the velocity (as :meth:`~Dynamics.f`) and the terms their
Hessians (the ``curvature`` bound already there gives the discrete-time margin), and
:class:`shields.problem.Problem` would take the rows from the model instead of
``grad h`` alone -- a new row source, not a new switch.

Input limits are symmetric convex polytopes ``A_i u_i <= b_i`` per robot
(:meth:`limit_rows`): a regular octagon inscribed in the disc ``|u_i| <= max_speed`` (so
the speed never exceeds ``max_speed`` and reaches at least ``0.924 max_speed`` in every
direction) and, for the unicycle, rows in ``u`` at the sample heading.
:meth:`saturate` scales an input into that set along its own direction (gauge
scaling), which is how the unshielded environment applies a raw action.

The unicycle (:class:`Unicycle`, its limits over the whole step and the Robotarium's
rules, :func:`robotarium_unicycle`) lives in :mod:`shields.unicycle`, one file, and
is re-exported here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import numpy as np

from shields import jit

__all__ = ["Dynamics", "SingleIntegrator", "Unicycle", "make_dynamics", "ROBOTARIUM",
           "ROBOTARIUM_CLEARANCE", "robotarium_unicycle", "LIMITS", "DYNAMICS",
           "register_dynamics", "available_dynamics", "dynamics_class", "HeadingLimits"]

_COS8 = math.cos(math.pi / 8.0)
LIMITS = ("ideal", "robotarium")  # the scenario's input-limit kinds


def _float_rows(u, name: str) -> np.ndarray:
    """``u`` as a C-contiguous float array (N, 2) (ValueError naming ``name`` otherwise)."""
    v = np.ascontiguousarray(u, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2:
        raise ValueError(f"{name} must be (N, 2) (m/s per robot); got shape {v.shape}")
    return v


def _octagon(max_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``A u <= b`` of the regular octagon inscribed in ``|u| <= max_speed``."""
    a = max_speed * _COS8  # inradius
    s = math.sqrt(0.5)
    A = np.array(
        [[1, 0], [-1, 0], [0, 1], [0, -1], [s, s], [-s, -s], [s, -s], [-s, s]], dtype=float
    )
    return A, np.full(8, a)


class HeadingLimits(NamedTuple):
    """What the kernels of :mod:`shields.jit` need of a model's heading-dependent limit
    rows (:meth:`Dynamics.heading_limits`): whether it has any, and their parameters
    ``prm = (wmax dt, L / 2l, delta, heads)`` and inverse bounds ``inv`` (see
    :func:`shields.jit.head_write`).
    """

    on: bool
    prm: np.ndarray
    inv: np.ndarray


_NO_HEADING_LIMITS = HeadingLimits(False, np.zeros(4), np.zeros(0))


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

    What a model advertises (class attributes; the shield, the env, the loader and
    the renderer read these and never test the model's type):

    * ``name`` -- the scenario's ``dynamics = name`` (:func:`register_dynamics`);
    * ``STATE_DIM`` -- ``d``; a TOML ``start`` holds ``x, y`` (and the rest: a heading);
    * ``point_exact`` -- ``p' = p + u dt`` holds exactly over a step (so the pre-filter
      of :meth:`shields.shield.CBFQP.would_violate` needs no model step);
    * ``has_heading`` -- the state's third column is a heading (rad): the observation
      adds ``cos, sin`` of it, the renderer a heading tick (:meth:`heading`);
    * ``scenario_keys`` / ``limit_kinds`` -- the TOML keys the model reads (what
      ``cbf-envs show`` prints) and the ``limits`` values it accepts
      (:meth:`from_scenario` builds it from them);
    * ``body_collision`` -- extra pairwise rows on body points (empty: none);
    * ``batched`` -- the compiled batch step of :mod:`cbf_envs.vector_kernels` covers the
      model (the point step ``p' = p + u dt`` without a heading, the unicycle's exact
      step with one); otherwise a batched env loops over single envs;
    * :meth:`limit_rows` / :meth:`gauge` / :meth:`heading_limits` -- the input polytope.
    """

    max_speed: float = 0.2
    state_dim: int = field(default=2, init=False)
    name: str = field(default="", init=False)

    STATE_DIM: ClassVar[int] = 2
    point_exact: ClassVar[bool] = False
    has_heading: ClassVar[bool] = False
    scenario_keys: ClassVar[tuple[str, ...]] = ()
    limit_kinds: ClassVar[tuple[str, ...]] = ("ideal",)
    body_collision: ClassVar[tuple] = ()  # (Unicycle: a dataclass field)
    batched: ClassVar[bool] = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_speed) and self.max_speed > 0):
            raise ValueError(f"max_speed must be a positive number of m/s, got {self.max_speed!r}")
        self._oct_A, self._oct_b = _octagon(self.max_speed)
        self._inv_a = 1.0 / (self.max_speed * _COS8)
        self.state_dim = self.STATE_DIM
        self._bind_limits()

    @classmethod
    def from_scenario(cls, max_speed: float, projection_distance: float,
                      max_angular_speed: float, dt: float, limits: str) -> Dynamics:
        """The model of a scenario's keys (those it does not use are ignored)."""
        if limits not in cls.limit_kinds:
            raise ValueError(f"limits = {limits!r} is not available for dynamics "
                             f"{cls.name!r}: use one of {', '.join(cls.limit_kinds)}")
        return cls(max_speed=max_speed)

    def heading_limits(self) -> HeadingLimits:
        """The heading-dependent limit rows, for the kernels (none by default)."""
        return _NO_HEADING_LIMITS

    def heading(self, x: np.ndarray) -> np.ndarray | None:
        """Per-robot heading (N,) in rad, or None for a model without one."""
        return None

    def constant_limits(self) -> bool:
        """Whether :meth:`limit_rows` does not depend on the state (the octagon only;
        heading-dependent rows are advertised by :meth:`heading_limits`).
        """
        return type(self).limit_rows is Dynamics.limit_rows

    def _bind_limits(self) -> None:
        """The kernels' arguments, read on the hot path: what :meth:`heading_limits`
        advertises (a model calls it again once its own parameters are set).
        """
        self._uni, self._head_prm, self._head_inv = self.heading_limits()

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
        """Gauge (N,) of each robot's input in its limit polytope (<= 1 inside):
        ``max_k A[i, k] u_i / b[i, k]`` over :meth:`limit_rows`, in closed form
        (:func:`shields.jit.gauges`: the octagon's
        ``max(|u_x|, |u_y|, (|u_x| + |u_y|) / sqrt(2)) / inradius`` and the rows of
        :meth:`heading_limits`).
        """
        u = _float_rows(u, "u")
        out = np.empty(u.shape[0])
        jit.gauges(self._heading_state(x, u), u, self._uni, self._inv_a, self._head_prm,
                   self._head_inv, out)
        return out

    def saturate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Scale each robot's input (N, 2) into its limit polytope along its direction:
        ``u_i / max(gauge_i, 1)`` (:func:`shields.jit.clip_saturate`; a model that
        overrides :meth:`gauge` is scaled by its own).

        Returns ``u`` itself when every robot is inside its limits.
        """
        if type(self).gauge is not Dynamics.gauge:  # a model's own polytope
            g = self.gauge(x, u)
            return u if g.max() <= 1.0 else u / np.maximum(g, 1.0)[:, None]
        v = _float_rows(u, "u")
        out = np.empty(v.shape)
        r = jit.clip_saturate(v.reshape(-1), math.inf, 1.0, self._heading_state(x, v),
                              self._uni, self._inv_a, self._head_prm, self._head_inv, out)
        return u if r == 0 else out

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
        a = np.ascontiguousarray(a, dtype=float)
        out = np.empty((n, 2))
        if type(self).gauge is not Dynamics.gauge:  # a model's own polytope
            if not np.isfinite(a).all():
                return None
            return self.saturate(x, np.clip(a, -1.0, 1.0).reshape(n, 2) * scale)
        r = jit.clip_saturate(a, 1.0, float(scale), self._heading_state(x, out), self._uni,
                              self._inv_a, self._head_prm, self._head_inv, out)
        return None if r < 0 else out

    def _heading_state(self, x, u: np.ndarray) -> np.ndarray:
        """``x`` as the kernels read it: float (N, >= 3) for a model with heading limits
        (ValueError for another team size); ``u`` itself otherwise (no heading read).
        """
        if not self._uni:
            return u
        x = np.asarray(x, dtype=float)
        if not (x.ndim == 2 and x.shape[1] >= 3 and 2 * x.shape[0] == u.size):
            raise ValueError(f"the state must be (N, 3) for the inputs of {u.size // 2} "
                             f"robots; got shape {x.shape}")
        return x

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

    def point_arena(self, arena):
        """The box ``(xmin, xmax, ymin, ymax)`` the labelled points must stay in for the
        robots to stay in ``arena`` (the arena itself; a unicycle with an
        ``arena_margin`` insets it).
        """
        return tuple(float(v) for v in arena)


@dataclass
class SingleIntegrator(Dynamics):
    """``p_dot = u``: state (N, 2) = positions in metres; input = velocity in m/s."""

    point_exact: ClassVar[bool] = True
    batched: ClassVar[bool] = True

    def __post_init__(self) -> None:
        super().__post_init__()
        self.name = "single_integrator"

    def g(self, x: np.ndarray) -> np.ndarray:
        return np.eye(2)

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        return x + u * dt


#: dynamics name -> class (:func:`register_dynamics`)
DYNAMICS: dict[str, type[Dynamics]] = {}


def register_dynamics(name: str, cls: type[Dynamics]) -> type[Dynamics]:
    """Make ``dynamics = name`` loadable (a :class:`Dynamics` subclass; see its docstring
    for what a model advertises). Raises ValueError for a taken name or a non-model.
    """
    if not (isinstance(cls, type) and issubclass(cls, Dynamics)) or not name:
        raise ValueError(f"register_dynamics needs a name and a Dynamics subclass, got "
                         f"{name!r}, {cls!r}")
    if DYNAMICS.get(name, cls) is not cls:
        raise ValueError(f"dynamics {name!r} is already registered ({DYNAMICS[name]!r})")
    DYNAMICS[name] = cls
    return cls


def available_dynamics() -> list[str]:
    """The registered dynamics names."""
    return sorted(DYNAMICS)


def dynamics_class(kind: str) -> type[Dynamics]:
    """The class registered as ``kind`` (ValueError naming the registered ones)."""
    try:
        return DYNAMICS[kind]
    except (KeyError, TypeError):
        raise ValueError(f"unknown dynamics {kind!r}: expected one of "
                         f"{', '.join(repr(k) for k in available_dynamics())}") from None


from shields.unicycle import (  # noqa: E402  (it builds on Dynamics, above)
    ROBOTARIUM,
    ROBOTARIUM_CLEARANCE,
    Unicycle,
    robotarium_unicycle,
)

register_dynamics("single_integrator", SingleIntegrator)
register_dynamics("unicycle", Unicycle)


def make_dynamics(
    kind: str,
    max_speed: float = 0.2,
    projection_distance: float = 0.05,
    max_angular_speed: float = 3.6,
    dt: float = 0.0,
    limits: str = "ideal",
) -> Dynamics:
    """Build a registered model by name (``"single_integrator"``, ``"unicycle"``, ...).

    ``dt`` (s): the control period; a unicycle's limits then hold over the whole step.
    ``limits``: ``"ideal"`` (speed and ``|omega|``) or ``"robotarium"`` (unicycle only:
    :func:`robotarium_unicycle`).
    """
    if limits not in LIMITS:
        raise ValueError(f"unknown limits {limits!r}: expected one of {', '.join(LIMITS)}")
    cls = dynamics_class(kind)
    if limits not in cls.limit_kinds:
        raise ValueError(f"limits = {limits!r} needs dynamics = 'unicycle'")
    return cls.from_scenario(max_speed, projection_distance, max_angular_speed, dt, limits)
