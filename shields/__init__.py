"""shields: control barrier functions, the CBF-QP and a minimally invasive safety shield.

Knows nothing of LTL or of ``cbf_envs``: environments hand it barrier terms and a
dynamics model (the shield protocol is in the :mod:`shields.wrappers` docstring).

Extension points: each is a table from a name to an implementation, with
``register_*`` and ``available_*``; nothing outside an implementation switches on its
type or name.

* **A region shape** (``shape = "name"`` in a scenario): one file
  ``cbf_envs/shapes/<name>.py`` with a :class:`cbf_envs.shapes.Shape` subclass decorated
  ``@register_shape`` -- TOML keys and bounds (``parse``, ``bounds``), ``barrier`` (a
  :class:`Barrier`: value, Jacobian, ``curvature`` / ``neg_curvature`` bounds for the
  discrete-time margin, the distance-like ``metric`` of the goal rows), extent
  (``half_extent``, ``reach``, ``label_offset``), the grid planner's ``distance`` and
  ``inradius``, and drawing (``patch``) -- plus its
  module on the import line of ``cbf_envs/shapes/__init__.py``. For the compiled path
  the barrier offers :meth:`Barrier.quadratic_rows` (a quadratic form) or
  :meth:`Barrier.kernel_rows`: a point kernel ``@kernel(inline="always") def
  f(prm, px, py, metric) -> (v, dv/dx, dv/dy)`` with the rows' parameters
  (:class:`shields.barriers.KernelRows`); its rows then run in the same compiled call
  as every other row (:mod:`shields.rowkernels`), at a quadratic shape's speed.
  ``cbf_envs/shapes/rectangle.py`` is the worked example.
  ``cbf_envs.shapes.available_shapes()``.
* **A dynamics model** (``dynamics = "name"``): a :class:`Dynamics` subclass with the
  class attributes and methods listed in :mod:`shields.dynamics` ("Adding a model"),
  then ``register_dynamics("name", Cls)``; ``available_dynamics()``.
* **A QP solver**: ``register_solver("name", solve)`` with
  ``solve(P, q, G, h, lb, ub) -> u | None`` (None: proved infeasible; raise
  :class:`SolverFault` for a failure without proof); ``available_solvers()``,
  ``unregister_solver``; scenario ``[cbf] solver = "name"``.
* **A reward** (``cbf_envs``): ``cbf_envs.register_reward("name", factory)`` with
  ``factory(env) -> reward`` (``reward(env, events, P) -> float``, see
  :mod:`cbf_envs.rewards`); ``gym.make(id, reward="name")``; ``available_rewards()``.
"""

from shields.barriers import (
    Arena,
    Barrier,
    Connectivity,
    Disc,
    Ellipse,
    Halfplane,
    Negated,
    PairDistance,
)
from shields.dynamics import (
    Dynamics,
    SingleIntegrator,
    Unicycle,
    available_dynamics,
    make_dynamics,
    register_dynamics,
)
from shields.qp import (
    QPResult,
    QPSolver,
    ShieldError,
    SolverFault,
    available_solvers,
    register_solver,
    solve_ladder,
    unregister_solver,
)
from shields.shield import CBFQP, GoalSpec, SafetyTerm, ShieldResult, alpha_dt_error

__all__ = [
    "Arena",
    "Barrier",
    "CBFQP",
    "Connectivity",
    "Disc",
    "Dynamics",
    "Ellipse",
    "GoalSpec",
    "Halfplane",
    "Negated",
    "PairDistance",
    "ParallelShieldWrapper",
    "QPResult",
    "QPSolver",
    "SafetyTerm",
    "ShieldError",
    "ShieldResult",
    "ShieldWrapper",
    "SingleIntegrator",
    "SolverFault",
    "Unicycle",
    "VectorShieldWrapper",
    "alpha_dt_error",
    "available_dynamics",
    "available_solvers",
    "make_dynamics",
    "register_dynamics",
    "register_solver",
    "solve_ladder",
    "unregister_solver",
]


def __getattr__(name):
    # The wrappers import gymnasium/pettingzoo; load them on first use.
    if name in ("ShieldWrapper", "ParallelShieldWrapper"):
        from shields import wrappers

        return getattr(wrappers, name)
    if name == "VectorShieldWrapper":  # the batched shield (shields.batch)
        from shields import batch

        return batch.VectorShieldWrapper
    raise AttributeError(f"module 'shields' has no attribute {name!r}")
