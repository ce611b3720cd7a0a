"""The PettingZoo ``ParallelEnv``: one agent per robot of a scenario.

:class:`LassoParallelEnv` holds one :class:`~cbf_envs.env.LassoEnv` and maps the
per-agent action dict to its joint action (and its outcome back to per-agent dicts), so
dynamics, rewards, costs and stage switches are exactly those of the Gymnasium env.
:func:`parallel_env` builds it for any scenario, :func:`env` wraps it as an AEC env
(``pettingzoo.utils.conversions.parallel_to_aec``, which adds the ``OrderEnforcingWrapper``)
and :func:`raw_env` is that AEC env without the order enforcing wrapper.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec, parallel_to_aec_wrapper

from cbf_envs.env import LassoEnv
from cbf_envs.scenario import Scenario
from shields.shield import CBFQP, GoalSpec, InfoDict, SafetyTerm

__all__ = ["LassoParallelEnv", "parallel_env", "env", "raw_env"]


class LassoParallelEnv(ParallelEnv):
    """A multi-robot LTL_robotic task as a PettingZoo ``ParallelEnv``, one agent per robot.

    ## Description

    The multi-agent form of :class:`cbf_envs.env.LassoEnv`: a team of mobile robots must
    satisfy an LTL_robotic task (Definition 2 of Srinivasan & Coogan), turned by
    Algorithm 1 into a lasso of constrained reachability objectives
    ``R_i(Sigma_i, Gamma_i)`` (reach ``Gamma_i`` while staying in ``Sigma_i``). Each
    robot is an agent named after the robot (``possible_agents == scenario.robots``).
    All agents act at once; their actions are stacked into the joint action of one
    internal ``LassoEnv``, so the behaviour is identical to the Gymnasium env. The team
    shares one reward. ``shields.ParallelShieldWrapper`` filters the joint action through
    one CBF-QP (coupled rows such as connectivity need the joint problem).

    ## Action Space

    Per agent ``Box(-1, 1, (2,), float32)``: the normalised velocity of the robot's
    labelled point (the look-ahead point for unicycles). The velocity applied is
    ``u = max_speed * a`` (m/s), scaled along its direction into the input limits (a
    regular octagon inscribed in ``|u| <= max_speed`` and, for unicycles,
    ``|omega| <= max_angular_speed``), exactly as in ``LassoEnv``. An agent missing from
    the action dict applies ``u = 0``. A non-finite entry raises ``ValueError`` naming
    the agent and the index; the state is kept.

    | index | meaning                             | unit |
    |-------|-------------------------------------|------|
    | 0     | x-velocity of the robot / max_speed | 1    |
    | 1     | y-velocity of the robot / max_speed | 1    |

    ## Observation Space

    Per agent a ``Box(float32)`` of size ``s + 3R + 2(N-1) + Q + 3M + K + 6 + 3``
    (:meth:`cbf_envs.observation.ObservationBuilder.encode_agent`), with ``N`` robots,
    ``R`` regions, ``Q`` named propositions, ``M = N R + Q`` propositions (in
    ``Scenario.propositions()`` order), ``K`` objectives of the lasso, ``s = 2``
    (single integrator) or ``4`` (unicycle). Every agent's space has the same bounds.

    | block    | size   | entries                                                | unit    |
    |----------|--------|--------------------------------------------------------|---------|
    | own      | s      | x, y of its labelled point (cos, sin heading: unicycle) | m, 1    |
    | regions  | 3R     | per region: c_x - p_x, c_y - p_y, barrier distance d   | m       |
    | others   | 2(N-1) | p_j - p_i of every other robot j, in robot order       | m       |
    | named    | Q      | distance-like value of each named proposition          | m       |
    | goal     | M      | +1 / -1 / 0: literal p / !p of Gamma_i / absent        | 1       |
    | safety   | M      | +1 / -1 / 0: literal p / !p of Sigma_i / absent        | 1       |
    | mine     | M      | 1 where the proposition is about this agent            | 1       |
    | stage    | K      | one-hot index of the current objective                 | 1       |
    | targets  | 6      | has current goal, its c - p; has next goal, its c - p  | 1, m    |
    | progress | 3      | prefix done (0/1), lasso progress in [0, 1], Phi       | 1, 1, m |

    ``d`` is the distance-like barrier of ``robot.region`` (m, > 0 inside the region).
    The goal, safety and stage blocks (the shared objective) change exactly when
    ``info["stage"]`` changes. :meth:`state` returns the joint ``LassoEnv`` observation
    (``state_space``) for centralised critics.

    ## Rewards

    The reward is the ``LassoEnv`` reward component (``reward=``, default ``"lasso"``,
    :class:`cbf_envs.rewards.LassoReward`):
    ``r = (bonus + C) * [objective reached] + discount * Phi(s') - Phi(s) - time_penalty
    - cost_weight * cost``, ``Phi(x, i) = shaping * (D + phi_i(x))`` a potential over the
    whole lasso (current goals plus idle robots' next goals; ``C = shaping * D``).

    * ``agent_rewards="team"`` (default): every agent receives that team reward, exactly
      the ``LassoEnv`` reward of the joint step.
    * ``agent_rewards="own"``: agent ``j`` receives the shared terms in full (completion,
      time penalty, cost) plus the shaping of its own part of the potential,
      ``discount * Phi_j(s') - Phi_j(s)`` with ``Phi_j = shaping * (D_j + phi_i^j)``,
      ``phi_i^j`` the robot's shortfalls (a literal about two robots split equally) and
      ``D_j`` their bound (:meth:`cbf_envs.rewards.LassoReward.per_agent`). Each agent's
      reward is still positive at every switch and negative when idle.

    ## Starting State

    The scenario's starts (``[[robots]] start``), without noise, or a stage's reference
    state: ``reset(options={"stage": k})`` / ``{"stage": "random"}`` and the
    ``start_stage`` argument, as in ``LassoEnv``. With ``scenario="random"`` or
    ``"trap"`` (a map family: the PettingZoo form of ``cbf_envs/RandomLasso-v0`` /
    ``TrapLasso-v0``) every ``reset`` draws a new map exactly as the Gymnasium env does
    (``reset(seed=k)`` is map ``k``; the family's options such as ``difficulty``); the
    robots (``r1``, ``r2``) and the spaces are the same for every map.

    ## Episode End

    Truncation of every agent after ``max_cycles`` steps (default the scenario's
    ``max_steps``); termination of every agent with ``terminate_on_violation=True`` and
    ``cost > 0``. Agents leave ``agents`` when they are done, so ``agents`` is empty
    after the last step of an episode; call :meth:`reset` to start a new one.

    ## Info

    Per agent a copy of the ``LassoEnv`` info: ``cost`` (float, > 0 iff a literal of
    the current ``Sigma_i`` is violated or two robots collide), ``cost_literals`` and
    ``cost_collision`` (its split), ``stage`` (int), ``objective`` (str),
    ``prefix_done`` (bool), ``cycles`` (int), ``reached`` (bool), ``violated`` (names),
    ``stalled`` (bool), ``collision`` (bool). ``shields.ParallelShieldWrapper`` adds
    ``shield``.

    ## Arguments

    | argument               | default            | meaning                                |
    |------------------------|--------------------|----------------------------------------|
    | scenario               | ``"surveillance"`` | built-in name, TOML path, Scenario, or |
    |                        |                    | a map family ``"random"`` / ``"trap"`` |
    | max_cycles             | ``None``           | steps before truncation (None: the     |
    |                        |                    | scenario's ``max_steps``)              |
    | render_mode            | ``None``           | ``"rgb_array"`` or ``"human"``         |
    | terminate_on_violation | ``False``          | end the episode when ``cost > 0``      |
    | agent_rewards          | ``"team"``         | ``"team"`` or ``"own"`` (see Rewards)  |
    | ``**kwargs``           |                    | to ``LassoEnv``: ``formulation``,      |
    |                        |                    | ``reward``, ``bonus``, ``shaping``,    |
    |                        |                    | ``discount``, ``cost_weight``,         |
    |                        |                    | ``time_penalty``, ``start_stage``,     |
    |                        |                    | ``render_size``, ``n_stages``; the     |
    |                        |                    | family's (``check``, ``difficulty``,   |
    |                        |                    | ``template``, ``shapes``, ...)         |

    ## Version History

    * v0: initial release.
    """

    metadata = {
        "render_modes": ["rgb_array", "human"],
        "render_fps": 30,
        "name": "lasso_v0",
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | Path | Scenario = "surveillance",
        max_cycles: int | None = None,
        render_mode: str | None = None,
        terminate_on_violation: bool = False,
        agent_rewards: str = "team",
        **kwargs: Any,
    ):
        if max_cycles is not None and (
            isinstance(max_cycles, bool) or not isinstance(max_cycles, int) or max_cycles <= 0
        ):
            raise ValueError(f"max_cycles must be a positive integer or None, got {max_cycles!r}")
        if agent_rewards not in ("team", "own"):
            raise ValueError(f"agent_rewards must be 'team' or 'own', got {agent_rewards!r}")
        self._env = _lasso_env(scenario, render_mode=render_mode,
                               terminate_on_violation=terminate_on_violation, **kwargs)
        if agent_rewards == "own" and not hasattr(self._env.reward_fn, "per_agent"):
            raise ValueError(
                "agent_rewards='own' needs a reward with per_agent(env, events, P) (the "
                f"built-in 'lasso' has one); {self._env.reward_fn!r} has not"
            )
        self.agent_rewards = agent_rewards
        sc = self._env.scenario
        self.render_mode = render_mode
        self.terminate_on_violation = bool(terminate_on_violation)
        self.max_cycles = int(max_cycles) if max_cycles is not None else int(sc.max_steps)
        name = "".join(c if c.isalnum() else "_" for c in sc.name.lower()) or "lasso"
        self.metadata = {**type(self).metadata, "name": f"{name}_v0"}
        self.possible_agents: list[str] = list(sc.robots)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        lo, hi = self._env._agent_bounds()
        self.observation_spaces = {
            a: spaces.Box(lo, hi, dtype=np.float32) for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, (2,), dtype=np.float32) for a in self.possible_agents
        }
        self.state_space = self._env.observation_space
        self.np_random, self.np_random_seed = seeding.np_random()
        self._steps = 0

    @property
    def scenario(self) -> Scenario:
        """The current map's :class:`~cbf_envs.scenario.Scenario` (a map family draws a
        new one at every ``reset``).
        """
        return self._env.scenario

    # -- spaces ---------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        """The agent's observation space (the same object on every call)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        """The agent's action space (the same object on every call)."""
        return self.action_spaces[agent]

    @property
    def lasso_env(self) -> LassoEnv:
        """The internal Gymnasium env that does the work."""
        return self._env

    @property
    def obs_builder(self):
        return self._env.obs_builder

    @property
    def sim(self):
        return self._env.sim

    # -- dict <-> joint -------------------------------------------------------------------
    def joint_action(self, actions: dict[str, Any], check_finite: bool = False) -> np.ndarray:
        """Stack per-agent actions into the joint action (2N,) float64 of ``LassoEnv``.

        Agents missing from ``actions`` (or mapped to ``None``) get zeros. A name that
        is not a robot, or an action that does not have 2 entries, raises ``ValueError``.
        Non-finite entries raise ``ValueError`` naming the agent and the index when
        ``check_finite`` is true (as :meth:`step` does); otherwise they are kept, so
        that ``shields.ParallelShieldWrapper`` can replace them.
        """
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> (2,) array, got {type(actions)}")
        joint = np.zeros(2 * len(self.possible_agents))
        for agent, a in actions.items():
            if agent not in self._index:
                raise ValueError(
                    f"unknown agent {agent!r} in actions; agents are {self.possible_agents}"
                )
            if a is None:
                continue
            v = np.asarray(a, dtype=float).reshape(-1)
            if v.shape != (2,):
                raise ValueError(
                    f"action of agent {agent!r} must have shape (2,), got {np.shape(a)}"
                )
            if check_finite:
                bad = np.flatnonzero(~np.isfinite(v))
                if len(bad):
                    raise ValueError(
                        f"non-finite action of agent {agent!r} at index {bad.tolist()} "
                        f"(values {v[bad].tolist()}); the state was not changed"
                    )
            i = self._index[agent]
            joint[2 * i: 2 * i + 2] = v
        return joint

    def split_action(self, a: np.ndarray) -> dict[str, np.ndarray]:
        """The per-agent actions (2,) float32 of a joint action (2N,)."""
        v = np.asarray(a, dtype=np.float32).reshape(-1)
        if v.shape != (2 * len(self.possible_agents),):
            raise ValueError(
                f"joint action must have shape ({2 * len(self.possible_agents)},), "
                f"got {np.shape(a)}"
            )
        return {ag: v[2 * i: 2 * i + 2].copy() for ag, i in self._index.items()}

    # -- the shield protocol (shields.wrappers), delegated --------------------------------
    @property
    def shield_qp(self) -> CBFQP:
        return self._env.shield_qp

    def shield_state(self) -> np.ndarray:
        return self._env.shield_state()

    def shield_terms(self) -> list[SafetyTerm]:
        return self._env.shield_terms()

    def shield_goal(self) -> GoalSpec:
        return self._env.shield_goal()

    def shield_points(self) -> np.ndarray:
        return self._env.shield_points()

    velocity_is_saturated = True  # LassoEnv.velocity_from_action scales into the limits

    def velocity_from_action(self, action: np.ndarray) -> np.ndarray:
        """Point velocities (N, 2), m/s, for a joint action (2N,) (see ``LassoEnv``)."""
        return self._env.velocity_from_action(action)

    def action_from_velocity(self, u: np.ndarray) -> np.ndarray:
        """The joint normalised action (2N,) float32 for velocities ``u`` (N, 2), m/s."""
        return self._env.action_from_velocity(u)

    # -- PettingZoo API -------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        known = getattr(self._env, "RESET_OPTIONS", None)  # a family strict about options
        if options and known is not None and set(options) - set(known):
            warnings.warn(
                f"{type(self._env).__name__} ignores the reset options "
                f"{sorted(set(options) - set(known))}; it takes {list(known)}", stacklevel=2,
            )  # (PettingZoo's API test passes an unknown option; the Gymnasium env raises)
            options = {k: v for k, v in options.items() if k in known}
        full, info = self._env.reset(seed=seed, options=options)
        self._steps = 0
        self.agents = list(self.possible_agents)
        return self._observations(None, full), self._infos(info)

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        joint = self.joint_action(actions, check_finite=True)
        full, reward, terminated, _, info = self._env.step(joint)
        self._steps += 1
        truncated = self._steps >= self.max_cycles
        live = list(self.agents)
        obs = self._observations(live, full)
        if self.agent_rewards == "own":
            e = self._env
            per = e.reward_fn.per_agent(e, e._events, e.sim.points())
            rewards = {a: float(per[self._index[a]]) for a in live}
        else:
            rewards = {a: float(reward) for a in live}
        terms = {a: bool(terminated) for a in live}
        truncs = {a: bool(truncated) for a in live}
        infos = self._infos(info, live)
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def _observations(
        self, agents: list[str] | None = None, full: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        views = self._env.agent_observations(full)  # (the joint env's, one definition)
        return {a: views[self._index[a]] for a in (self.agents if agents is None else agents)}

    def _infos(self, info: dict[str, Any], agents: list[str] | None = None) -> dict[str, dict]:
        return {a: InfoDict(info) for a in (self.agents if agents is None else agents)}

    def state(self) -> np.ndarray:
        """The joint observation of ``LassoEnv`` (``state_space``), float32."""
        b = self._env.obs_builder
        o = b.encode(self._env.sim.x, self._env.sim.points())
        return np.clip(o, self.state_space.low, self.state_space.high)

    def render(self):
        """A frame (H, W, 3) uint8 in ``rgb_array`` mode; shows it in ``human`` mode."""
        return self._env.render()

    def close(self):
        self._env.close()


MAP_FAMILIES = ("random", "trap")


def _lasso_env(scenario, **kwargs) -> LassoEnv:
    """The joint env behind the ``ParallelEnv``: ``LassoEnv`` of one scenario, or the
    map family's env (a new map per ``reset``) for ``"random"`` / ``"trap"``.
    """
    if isinstance(scenario, str) and scenario in MAP_FAMILIES:
        if scenario == "random":
            from cbf_envs.random_maps import RandomLassoEnv as family
        else:
            from cbf_envs.trap_maps import TrapLassoEnv as family
        return family(**kwargs)
    return LassoEnv(scenario=scenario, **kwargs)


def parallel_env(scenario: str | Path | Scenario = "surveillance", **kwargs) -> LassoParallelEnv:
    """The ``ParallelEnv`` of a scenario (built-in name, TOML path or ``Scenario``)."""
    return LassoParallelEnv(scenario=scenario, **kwargs)


def raw_env(scenario: str | Path | Scenario = "surveillance", **kwargs):
    """The AEC form without ``OrderEnforcingWrapper`` (``parallel_to_aec_wrapper``)."""
    return parallel_to_aec_wrapper(LassoParallelEnv(scenario=scenario, **kwargs))


def env(scenario: str | Path | Scenario = "surveillance", **kwargs):
    """The AEC form: ``parallel_to_aec(parallel_env(...))`` (with ``OrderEnforcingWrapper``)."""
    return parallel_to_aec(LassoParallelEnv(scenario=scenario, **kwargs))


def module_api(scenario: str):
    """``(parallel_env, env, raw_env)`` bound to one built-in scenario, for the
    MPE-style modules ``cbf_envs.<scenario>_v0``.
    """

    def _parallel_env(**kwargs) -> LassoParallelEnv:
        return parallel_env(scenario, **kwargs)

    def _env(**kwargs):
        return env(scenario, **kwargs)

    def _raw_env(**kwargs):
        return raw_env(scenario, **kwargs)

    _parallel_env.__doc__ = f"The ``ParallelEnv`` of ``{scenario}``."
    _env.__doc__ = f"The AEC env of ``{scenario}`` (with ``OrderEnforcingWrapper``)."
    _raw_env.__doc__ = f"The AEC env of ``{scenario}`` without ``OrderEnforcingWrapper``."
    for f, name in ((_parallel_env, "parallel_env"), (_env, "env"), (_raw_env, "raw_env")):
        f.__name__ = f.__qualname__ = name
    return _parallel_env, _env, _raw_env
