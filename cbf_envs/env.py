"""The Gymnasium environment: a team of robots and an LTL_robotic task as a lasso."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cbf_envs import kernels, stages
from cbf_envs.bounds import check_reward_params
from cbf_envs.observation import ObservationBuilder
from cbf_envs.rewards import make_reward
from cbf_envs.scenario import Scenario, load_scenario
from cbf_envs.sim import Simulation
from shields.shield import CBFQP, GoalSpec, InfoDict, SafetyTerm

__all__ = ["LassoEnv"]


class LassoEnv(gym.Env):
    """## Description

    A team of mobile robots (single integrators or unicycles driven through their
    near-identity look-ahead point) must satisfy an LTL_robotic task (Definition 2 of
    Srinivasan & Coogan), e.g. the case study of eq. (30). Algorithm 1 turns the task
    into a lasso ``(R_1 ... R_p)(R_{p+1} ... R_{p+l})^omega`` of constrained
    reachability objectives ``R_i(Sigma_i, Gamma_i)``: reach ``Gamma_i`` while staying
    in ``Sigma_i``. The env tracks the current objective and switches when the robots'
    labelled points are in ``Gamma_i`` (Algorithm 2); the suffix repeats forever.
    All robots act through one joint action. The paper's controller is
    ``agents.LassoQPPolicy``; ``shields.ShieldWrapper`` makes any policy safe.

    ## Action Space

    ``Box(-1, 1, (2N,), float32)``: per robot ``i``, entries ``2i, 2i+1`` are the
    normalised velocity of its labelled point. The velocity applied is
    ``u_i = max_speed * a_i`` (m/s), scaled along its direction into the input limits:
    a regular octagon inscribed in ``|u_i| <= max_speed`` and, for unicycles,
    ``|omega| <= max_angular_speed`` (``omega`` from the Robotarium ``si_to_uni``
    mapping). A non-finite entry raises ``ValueError`` naming it; the state is kept.

    | index      | meaning                               | unit       |
    |------------|---------------------------------------|------------|
    | 2i         | x-velocity of robot i / max_speed     | 1          |
    | 2i + 1     | y-velocity of robot i / max_speed     | 1          |

    ## Observation Space

    ``Box(float32)`` of the blocks documented in :mod:`cbf_envs.observation`:
    robot states, every region relative to every robot with its distance-like barrier
    value, named propositions (connectivity), the current objective by content (``goal``
    and ``safety`` flags per proposition, ``stage`` one-hot), per robot the vector to its
    current goal and to its next goal (with 0/1 flags), and progress (prefix done, lasso
    progress in [0, 1], potential). Every entry is bounded and has the same range in every
    episode (no cycle or step counter). **The entries that define the current objective**
    are ``observation[env.obs_builder.objective_slice()]`` (goal flags, safety flags,
    stage one-hot); they change exactly when ``info["stage"]`` changes.

    ## Rewards

    A named component (``reward=``, :mod:`cbf_envs.rewards`): a registered name, a class
    or a callable ``reward(env, events, P) -> float``. The default ``"lasso"``
    (:class:`cbf_envs.rewards.LassoReward`) is

    ``r = (bonus + C) * [objective reached] + discount * Phi(s') - Phi(s) - time_penalty
    - cost_weight * cost``

    with the potential of the robots' state ``x`` and the objective index ``i``
    ``Phi(x, i) = shaping * (D + phi_i(x))`` in ``[0, shaping * D]``: ``phi_i`` (m, <= 0)
    sums the clipped shortfalls ``min(d, 0)`` of the goal literals of ``Gamma_i`` and,
    weighted 0.5, those of every idle robot's literals in its next goal
    (:meth:`cbf_envs.task.Task.lasso_potential`); ``D`` is its bound and ``C = shaping * D``.
    The shaping is exactly potential-based (Ng et al. 1999) for ``discount``; with the
    default ``discount=1`` it is the lasso-level potential ``C * (objectives completed)
    + shaping * phi_i``. So reaching an objective pays at least ``bonus - time_penalty``
    (> 0 without cost), idling pays at most ``-time_penalty`` (< 0), and over a horizon one
    more completed objective outweighs any difference of potential: faster is better.
    ``cost`` is ``info["cost"]``. Defaults: ``bonus=10``, ``shaping=10`` (per m),
    ``discount=1``, ``time_penalty=0.01`` (per step), ``cost_weight=1``.
    ``reward="progress"`` is the training reward that ``agents.train.ProgressReward`` used
    to compute by wrapping the env.

    ## Starting State

    The scenario's starts (``[[robots]] start``); no noise, so every episode of a fixed
    scenario starts alike (``cbf_envs/RandomLasso-v0`` draws a new map per seed).
    ``reset(options={"stage": k})`` starts where Algorithm 2's reference rollout was when
    objective ``k`` became current (right after it reached ``Gamma_{k-1}``; computed once
    per scenario and cached, :mod:`cbf_envs.stages`); ``{"stage": "random"}`` draws ``k``
    from ``self.np_random`` among the stages that rollout reached, so vector envs seeded
    differently start in different objectives. ``start_stage`` (``0``, an index or
    ``"random"``) is the default of that option.

    ## Episode End

    The lasso never ends: episodes are truncated by the registry's
    ``max_episode_steps`` (the scenario's ``max_steps``). ``terminated`` is True only
    with ``terminate_on_violation=True`` and ``cost > 0``.

    ## Info

    ``cost`` (float: the number of literals of the current ``Sigma_i`` with ``h < 0``
    after the step plus the number of robot pairs closer than ``collision_distance``, the
    Safety-Gymnasium convention), its split ``cost_literals`` and ``cost_collision``,
    ``stage`` (int), ``objective`` (str), ``prefix_done`` (bool), ``cycles``
    (int), ``reached`` (bool: an objective was reached this step), ``violated`` (names of
    the violated literals), ``collision`` (bool: two robots closer than
    ``collision_distance``), ``stalled`` (bool: no progress for ``stall_steps``).
    ``shields.ShieldWrapper`` adds ``shield``.

    ## Arguments

    ``scenario`` (built-in name, TOML path or :class:`Scenario`), ``render_mode``
    (``"rgb_array"`` or ``"human"``), ``formulation`` (``"composite"`` or
    ``"individual"``, for the Algorithm 2 baseline and the optional reach rows of the
    shield), ``terminate_on_violation``, ``reward`` (default ``"lasso"``), ``bonus``,
    ``shaping``, ``discount``, ``cost_weight``, ``time_penalty`` (the ``"lasso"`` and
    ``"progress"`` rewards' constants), ``start_stage``, ``render_size``, ``n_stages``,
    ``plant`` (``"exact"`` or ``"robotarium"``: the Robotarium's simulator ``rps`` steps a
    unicycle team and ``info["robotarium_errors"]`` counts its ``actuator``,
    ``collision`` and ``boundary`` errors; default the scenario's ``plant``),
    ``local_map`` (odd ``L`` >= 3: append each robot's ``L x L`` local map of clearances
    to the observation, :mod:`cbf_envs.observation`; default None).

    ## Version History

    * v0: initial release.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 30}

    def __init__(
        self,
        scenario: str | Path | Scenario = "surveillance",
        render_mode: str | None = None,
        formulation: str | None = None,
        terminate_on_violation: bool = False,
        bonus: float = 10.0,
        shaping: float = 10.0,
        discount: float = 1.0,
        cost_weight: float = 1.0,
        render_size: tuple[int, int] = (640, 400),
        n_stages: int | None = None,
        reward: Any = "lasso",
        time_penalty: float = 0.01,
        start_stage: int | str = 0,
        plant: str | None = None,
        local_map: int | None = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.formulation = formulation
        self.terminate_on_violation = bool(terminate_on_violation)
        check_reward_params(bonus, shaping, discount, cost_weight, time_penalty)
        self.bonus, self.shaping = float(bonus), float(shaping)
        self.discount, self.cost_weight = float(discount), float(cost_weight)
        self.render_size = render_size
        self._n_stages = n_stages
        self.local_map = local_map
        self.plant = plant  # None: the scenario's plant (cbf_envs.robotarium)
        self._renderer = None
        self.time_penalty = float(time_penalty)
        if not (start_stage == "random" or (
                isinstance(start_stage, (int, np.integer)) and not isinstance(start_stage, bool)
                and start_stage >= 0)):
            raise ValueError(f"start_stage must be an objective index >= 0 or 'random', "
                             f"got {start_stage!r}")
        self.start_stage = start_stage
        self._set_scenario(scenario if isinstance(scenario, Scenario) else load_scenario(scenario))
        self.reward_fn = make_reward(reward, self)

    # -- construction -----------------------------------------------------------------
    def _set_scenario(self, sc: Scenario) -> None:
        self.scenario = sc
        self.sim = Simulation(sc, formulation=self.formulation, record=False,
                              plant=getattr(self, "plant", None))
        self.obs_builder = ObservationBuilder(self.sim.task, self._n_stages,
                                              getattr(self, "local_map", None))
        self._agent_lohi = None  # (this map's per-robot bounds, on first use)
        lo, hi = self.obs_builder.bounds()
        if not hasattr(self, "observation_space") or self.observation_space.shape != lo.shape:
            self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
            self.action_space = spaces.Box(-1.0, 1.0, (2 * sc.n,), dtype=np.float32)
        self._history: list[np.ndarray] = []
        self._objective_str: dict[int, str] = {}
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- the shield protocol (shields.wrappers) ---------------------------------------
    @property
    def shield_qp(self) -> CBFQP:
        return self.sim.qp

    def shield_state(self) -> np.ndarray:
        return self.sim.x

    velocity_is_saturated = True  # velocity_from_action scales into the input limits

    def shield_points(self) -> np.ndarray:
        """The labelled points of :meth:`shield_state` (optional part of the protocol)."""
        return self.sim.points()

    def shield_terms(self) -> list[SafetyTerm]:
        """ZCBF terms of the current ``Sigma_i`` plus inter-robot distances."""
        return self.sim.task.safety_terms()

    def shield_goal(self) -> GoalSpec:
        return self.sim.task.goal()

    def shield_problem(self, include_reach: bool = False):
        """The compiled QP of the current objective (optional part of the protocol):
        held by the task, one per objective (:meth:`cbf_envs.task.Task.problem`).
        """
        return self.sim.task.problem(self.sim.qp, self.sim.x, include_reach)

    def velocity_from_action(self, action: np.ndarray) -> np.ndarray:
        """The point velocities (N, 2), m/s, that the raw env applies for ``action``:
        clipped to [-1, 1], times ``max_speed``, scaled into the input limits.
        Non-finite entries stay non-finite (the shield replaces them).
        """
        a = np.asarray(action, dtype=float).reshape(-1)
        u = self.sim.dynamics.clip_saturate(self.sim.x, a, self.scenario.max_speed)
        if u is None:
            return a.reshape(self.scenario.n, 2) * self.scenario.max_speed
        return u

    def action_from_velocity(self, u: np.ndarray) -> np.ndarray:
        """The normalised action (2N,) float32 that applies velocities ``u`` (N, 2)."""
        u = np.asarray(u, dtype=float).reshape(-1, 2)
        out = np.empty(u.size, dtype=np.float32)
        kernels.to_action(u, 1.0 / self.scenario.max_speed, out)
        return out

    # -- gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        return self._start_episode(options)

    def _start_episode(self, options: dict[str, Any] | None = None):
        """Put the robots at their starts (or at a stage's reference state, see
        :meth:`stage_starts`); the first ``(observation, info)``.
        """
        stage = (options or {}).get("stage", self.start_stage)
        if stage is None or (not isinstance(stage, str) and stage == 0):
            self.sim.reset()
        else:
            starts = self.stage_starts()
            if stage == "random":
                ks = sorted(starts)
                stage = ks[int(self.np_random.integers(len(ks)))]
            elif isinstance(stage, bool) or not isinstance(stage, (int, np.integer)):
                raise ValueError(
                    f"stage must be an objective index 0..{len(self.sim.task.objectives) - 1} "
                    f"or 'random', got {stage!r}"
                )
            elif int(stage) not in starts:
                raise ValueError(
                    f"stage {stage} is not available: Algorithm 2's reference rollout of "
                    f"{self.scenario.name!r} made stages {sorted(starts)} current within "
                    f"{self.scenario.max_steps} steps (objectives 0..."
                    f"{len(self.sim.task.objectives) - 1})"
                )
            x0, snap = starts[int(stage)]
            self.sim.reset(x0)
            self.sim.task.restore(snap, self.sim.points())
        self._history = [self.sim.points()]
        if hasattr(self.reward_fn, "reset"):
            self.reward_fn.reset(self)
        return self._obs(), self._info(0.0, (), False)

    def stage_starts(self) -> dict[int, tuple[np.ndarray, dict]]:
        """``{k: (state, task snapshot)}``: where Algorithm 2's reference rollout was when
        objective ``k`` became current (:func:`cbf_envs.stages.reference_starts`, cached
        per scenario); ``reset(options={"stage": k})`` starts there.
        """
        return stages.reference_starts(self.scenario, self.formulation)

    def step(self, action):
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape}, got {np.shape(action)}"
            )
        # clipped, scaled and saturated into a new array (the caller's is not modified)
        u = self.sim.dynamics.clip_saturate(self.sim.x, a, self.scenario.max_speed)
        if u is None:
            bad = np.flatnonzero(~np.isfinite(a))
            raise ValueError(
                f"non-finite action entries at indices {bad.tolist()} (values "
                f"{a[bad].tolist()}); the state was not changed"
            )
        ev = self.sim.step(u, saturated=True)  # (it stops robots at the walls)
        P = self.sim.points()
        self._events = ev
        reward = self.reward_fn(self, ev, P)
        self._history.append(P)
        if len(self._history) > 2000:
            del self._history[:1000]
        terminated = self.terminate_on_violation and ev.cost > 0
        if self.render_mode == "human":
            self.render()
        info = self._info(ev.cost, ev.violated, ev.switched, P, ev)
        return self._obs(P), float(reward), bool(terminated), False, info

    def _obs(self, P: np.ndarray | None = None) -> np.ndarray:
        return self.obs_builder.encode(self.sim.x, self.sim.points() if P is None else P)

    def agent_observations(self, full: np.ndarray | None = None) -> np.ndarray:
        """Every robot's own view of the current state, ``(N, D)`` float32, in robot
        order: exactly the PettingZoo env's per-agent observations
        (:meth:`cbf_envs.observation.ObservationBuilder.encode_agent`, clipped to its
        ``agent_bounds``). ``full``: this state's joint observation, if at hand. A policy
        trained with parameter sharing (``cbf-envs train --mode shared``) acts on the
        joint env through it (:class:`agents.shared.SharedPolicy`).
        """
        b = self.obs_builder
        P = self.sim.points()
        if full is None:
            full = self._obs(P)
        lo, hi = self._agent_bounds()
        return np.clip(b.agent_views(full, P), lo, hi)

    def _agent_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if self._agent_lohi is None:
            self._agent_lohi = self.obs_builder.agent_bounds()
        return self._agent_lohi

    def _info(self, cost: float, violated, reached: bool, P=None, ev=None) -> dict[str, Any]:
        t = self.sim.task
        obj = self._objective_str.get(t.index)
        if obj is None:
            obj = self._objective_str[t.index] = str(t.objective)
        info = InfoDict({  # (a dict that SB3's per-step deepcopy copies cheaply)
            "cost": float(cost),
            "cost_literals": float(cost) if ev is None else ev.cost_literals,
            "cost_collision": 0.0 if ev is None else ev.cost_collision,
            "stage": int(t.index),
            "objective": obj,
            "prefix_done": bool(t.prefix_done),
            "cycles": int(t.cycles),
            "reached": bool(reached),
            "violated": tuple(violated),
            "stalled": bool(t.stalled),
        })
        if self.sim.plant is not None:  # rps's counts, cumulative over the episode
            info["robotarium_errors"] = self.sim.plant.errors
        if ev is not None:
            info["collision"] = ev.cost_collision > 0
            return info
        if P is None:
            P = self.sim.points()
        info["collision"] = t.collided(P)
        return info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        if self._renderer is None:
            from cbf_envs.render import Renderer

            self._renderer = Renderer(self.scenario, size=self.render_size)
        frame = self._renderer.frame(
            self.sim.x, self._history[-300:], self.sim.task.index, self.sim.task
        )
        if self.render_mode == "human":
            self._renderer.show(frame)
            return None
        return frame

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
