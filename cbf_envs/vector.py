"""Batched envs: ``gym.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")``.

:class:`LassoVectorEnv` is a :class:`gymnasium.vector.VectorEnv` of ``B`` copies of a
:class:`cbf_envs.env.LassoEnv` whose whole step -- input limits, dynamics (the
unicycle's exact step), arena wall, propositions, the task's cost / switching / stall
counter / potential, the default ``"lasso"`` reward and the observation -- runs for the
whole batch in one compiled call (:func:`cbf_envs.vector_kernels.step_batch`). It
follows ``B`` single envs made by ``gym.make(id)`` and seeded alike exactly (same
trajectories, rewards, terminations, truncations at ``max_episode_steps`` as
``TimeLimit`` would, infos; ``tests/test_vector.py``).

Gymnasium 1.x conventions: batched spaces (``single_observation_space``,
``observation_space`` by :func:`gymnasium.vector.utils.batch_space`, same for actions);
autoreset ``AutoresetMode.NEXT_STEP`` (``metadata["autoreset_mode"]``: the step after an
episode ends resets that env, ignores its action and returns its first observation
with reward 0 and no termination); ``reset(seed=int)`` seeds env ``i`` with
``seed + i``, ``reset(seed=[...])`` one seed each; ``options={"stage": k | "random"}``
as the single env, ``options={"reset_mask": mask}`` resets only the masked envs;
``info`` as Gymnasium's vector envs build it (one array per key, ``info["_key"]`` the
mask of the envs that have it); ``render()`` (``render_mode="rgb_array"``) draws env 0.

The compiled step needs the default reward, every proposition on the compact row form
(discs, ellipses, the collision rows; connectivity's metric is computed in the
kernel) and the kernels of :mod:`shields.jit` enabled. Anything else -- another reward,
other shapes, ``NUMBA_DISABLE_JIT=1``, ``RandomLasso-v0`` and ``TrapLasso-v0`` whose maps
differ per env -- runs the same class over a loop of single envs (``mode == "loop"``,
a :class:`gymnasium.vector.SyncVectorEnv` inside), with the same API.

:func:`to_sb3` turns any of them into a ``stable_baselines3`` ``VecEnv``.
"""

from __future__ import annotations

import importlib
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cbf_envs.env import LassoEnv
from cbf_envs.rewards import LassoReward
from cbf_envs.task import VIOLATION_TOL
from cbf_envs.vector_kernels import (
    BatchState,
    DynParams,
    ObsTables,
    RewardParams,
    TaskTables,
    WorldRows,
    default_chunks,
    step_batch,
)
from shields import jit
from shields.barriers import Connectivity

__all__ = ["LassoVectorEnv", "make_vector", "looped", "to_sb3", "compile_tables"]

_INFO_KEYS = ("cost", "cost_literals", "cost_collision", "stage", "objective", "prefix_done",
              "cycles", "reached", "violated", "stalled", "collision")


def _pad(rows: list, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Rows of different lengths as one padded (K, L) array and the lengths (K,)."""
    L = max((len(r) for r in rows), default=0)
    out = np.zeros((len(rows), max(L, 1)), dtype=dtype)
    for k, r in enumerate(rows):
        out[k, : len(r)] = r
    return out, np.array([len(r) for r in rows], dtype=np.int64)


def compile_tables(env: LassoEnv, max_steps: int) -> tuple | None:
    """``(WorldRows, DynParams, TaskTables, RewardParams, ObsTables)`` of a
    :class:`LassoEnv`, or None when its step is not on the compiled form (see the
    module docstring).
    """
    if not jit.ENABLED or type(env.reward_fn) is not LassoReward:
        return None
    sim, task, ob = env.sim, env.sim.task, env.obs_builder
    dyn = sim.dynamics
    if not dyn.batched or not ob.jit:  # (a model the batch kernel covers)
        return None
    w = task._world_h
    n = sim.n
    if not (w.pure and w.kq == w.k and w.k > 0):
        return None
    dense = w._dense_form(2 * n + 2)
    if dense is None:
        return None
    midx, inv, sc, gen, _ = w._metric_plan(task._n_props)
    conn = []
    for b, r0, kk in gen:
        if type(b) is not Connectivity or kk != 1:
            return None
        conn.append((r0, b.i, b.j, b.delta1, b.delta2))
    C, bz, sidx, kc, _, ns = dense
    wr = WorldRows(C, bz, sidx, kc, int(ns), midx, inv, sc,
                   np.array(conn, dtype=float).reshape(-1, 5), int(task._n_props), int(w.k))
    uni = dyn.has_heading  # the unicycle's exact step (else p' = p + u dt)
    dp = DynParams(uni, float(dyn._inv_a), np.asarray(dyn._head_prm, dtype=float),
                   np.asarray(dyn._head_inv, dtype=float),
                   float(dyn.projection_distance) if uni else 0.0, float(env.scenario.dt),
                   float(env.scenario.max_speed), np.array(env.scenario.arena, dtype=float))
    task.next_weight = env.reward_fn.next_weight
    K = len(task.objectives)
    si, ss = _pad([s[0] for s in task._sigma_sel], np.intp)[0], None
    ss, sn = _pad([s[1] for s in task._sigma_sel], float)
    gi = _pad([s[0] for s in task._gamma_sel], np.intp)[0]
    gs, gn = _pad([s[1] for s in task._gamma_sel], float)
    li = _pad([[p[0] for p in pl] for pl in task._plans_lp], np.intp)[0]
    ls = _pad([[p[1] for p in pl] for pl in task._plans_lp], float)[0]
    lw, ln = _pad([[p[2] for p in pl] for pl in task._plans_lp], float)
    lasso = task.lasso
    tt = TaskTables(
        si, ss, sn, gi, gs, gn, li, ls, lw, ln,
        np.array([lasso.next_index(i) for i in range(K)], dtype=np.int64),
        np.array([i == K - 1 and task.objectives[i].in_suffix for i in range(K)]),
        np.array([i == lasso.p - 1 for i in range(K)]),
        int(task._stall_steps), float(task.diag), float(VIOLATION_TOL),
    )
    rf = env.reward_fn
    rp = RewardParams(rf.bonus, rf.shaping, rf.discount, rf.cost_weight, rf.time_penalty,
                      float(task.lasso_bound), bool(env.terminate_on_violation), int(max_steps))
    plans = ob._plans
    ac, an = _pad([p[0] for p in plans], np.intp)
    av = _pad([p[1] for p in plans], float)[0]
    ak = _pad([p[2] for p in plans], float)[0]
    ai = _pad([p[3] for p in plans], np.intp)[0]
    ot = ObsTables(np.stack(ob._templates), ac, av, ak, ai, an, ob._met_idx, ob._cs_idx,
                   ob._lo, ob._hi)
    return wr, dp, tt, rp, ot


class LassoVectorEnv(VectorEnv):
    """``B`` :class:`LassoEnv` stepped together (see the module docstring).

    Parameters
    ----------
    num_envs : int
    scenario : str, Path or Scenario
        As :class:`LassoEnv`; the other keywords (``render_mode``, ``reward``, ...) too.
    max_episode_steps : int, optional
        Truncation, as ``TimeLimit`` (default: the scenario's ``max_steps``).
    env_fn : callable, optional
        ``env_fn()`` -> a single (TimeLimit-wrapped) env: forces the loop mode over
        such envs (maps that differ per env).
    """

    def __init__(self, num_envs: int = 1, scenario: Any = "surveillance",
                 max_episode_steps: int | None = None, env_fn=None, **kwargs):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) \
                or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.render_mode = kwargs.get("render_mode")
        self._tables = None
        if env_fn is None:
            self._template = LassoEnv(scenario=scenario, **kwargs)
            steps = int(max_episode_steps or self._template.scenario.max_steps)
            self.max_episode_steps = steps
            self._tables = compile_tables(self._template, steps)
            if self._tables is None:
                def env_fn(sc=scenario, kw=kwargs):
                    return gym.wrappers.TimeLimit(LassoEnv(scenario=sc, **kw), steps)
        if self._tables is None:
            self.mode = "loop"
            self._sync = gym.vector.SyncVectorEnv([env_fn] * self.num_envs,
                                                  autoreset_mode=AutoresetMode.NEXT_STEP)
            self.single_observation_space = self._sync.single_observation_space
            self.single_action_space = self._sync.single_action_space
            self.metadata = dict(self._sync.metadata)
            self.max_episode_steps = getattr(self, "max_episode_steps", None)
        else:
            self.mode = "batched"
            self._setup()
        self.metadata["autoreset_mode"] = AutoresetMode.NEXT_STEP
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    # -- construction ------------------------------------------------------------------
    def _setup(self) -> None:
        t = self._template
        self.metadata = dict(LassoEnv.metadata)
        self.single_observation_space = t.observation_space
        self.single_action_space = t.action_space
        self.scenario = t.scenario
        B, n = self.num_envs, t.scenario.n
        x0 = t.sim.x
        d = x0.shape[1]
        wr, _, tt, _, ot = self._tables
        self._st = BatchState(
            np.broadcast_to(x0, (B, n, d)).copy(), np.zeros((B, n, 2)),
            np.zeros(B, np.int64), np.zeros(B, np.int64), np.zeros(B, bool), np.ones(B, bool),
            np.full(B, -np.inf), np.zeros(B, np.int64), np.zeros(B), np.zeros(B),
            np.zeros(B, np.int64), np.zeros((B, wr.n_props)), np.zeros((B, wr.k)),
            np.zeros((B, ot.tmpl.shape[1]), np.float32), np.zeros(B), np.zeros(B, bool),
            np.zeros(B, bool), np.zeros(B), np.zeros(B), np.zeros(B, bool),
            np.zeros((B, tt.sig_idx.shape[1]), bool), np.zeros(B, bool), np.zeros((B, n, 2)),
        )
        task = t.sim.task
        # (fixed-width str: a take is a copy of bytes, not B references)
        self._obj_names = np.array([str(o) for o in task.objectives])
        self._ones = np.ones(B, bool)
        self._ones.flags.writeable = False  # every "_key" mask of a step (all envs)
        self._sigma_names = task._sigma_names
        self._has_goal = tt.gam_n > 0
        self._stall = tt.stall_steps
        self._rngs: list[np.random.Generator | None] = [None] * B
        self._autoreset = np.zeros(B, bool)
        self._empty_viol = np.empty(B, dtype=object)
        for b in range(B):
            self._empty_viol[b] = ()
        self._zero_actions = np.zeros((B, 2 * n))
        self._history: list[np.ndarray] = []
        self._renderer = None
        self._start_x = t.scenario.initial_state()
        self._start_prefix = task.lasso.p == 0
        self._last_index = np.zeros(B, np.int64)
        self._chunks = default_chunks(B)

    # -- the batch's state (read-only views; the shield reads them) --------------------
    @property
    def states(self) -> np.ndarray:
        """Joint states (B, N, d)."""
        return self._st.x

    @property
    def points(self) -> np.ndarray:
        """Labelled points (B, N, 2)."""
        return self._st.P

    @property
    def stages(self) -> np.ndarray:
        """Current objective index of every env (B,)."""
        return self._st.index

    @property
    def autoreset_envs(self) -> np.ndarray:
        """Envs whose next ``step`` resets them (their action is ignored)."""
        return self._autoreset if self.mode == "batched" else self._sync._autoreset_envs

    @property
    def envs(self) -> list:
        """The single envs of the loop mode (empty list in the batched mode)."""
        return self._sync.envs if self.mode == "loop" else []

    @property
    def template(self) -> LassoEnv | None:
        """The :class:`LassoEnv` the batched tables were compiled from (None: loop mode)."""
        return self._template if self.mode == "batched" else None

    # -- the batched shield protocol (shields.batch) -----------------------------------
    @property
    def shield_qp(self):
        """The :class:`~shields.shield.CBFQP` every env's shield solves."""
        return self._template.shield_qp

    def shield_objectives(self) -> list:
        """Per objective index, its ZCBF terms (``Sigma_i`` and the pair distances)."""
        task = self._template.sim.task
        return [task.safety_terms(i) for i in range(len(task.objectives))]

    def shield_batch_state(self):
        """``(states (B, N, d), points (B, N, 2), stages (B,), autoreset (B,))`` (live)."""
        st = self._st
        return st.x, st.P, st.index, self._autoreset

    @property
    def action_scale(self) -> float:
        """m/s of a unit action entry (the scenario's ``max_speed``)."""
        return float(self.scenario.max_speed)

    def single_velocity(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``LassoEnv.velocity_from_action`` at the state ``x`` (N, d)."""
        a = np.asarray(a, dtype=float).reshape(-1)
        u = self._template.sim.dynamics.clip_saturate(x, a, self.scenario.max_speed)
        return a.reshape(-1, 2) * self.scenario.max_speed if u is None else u

    def _rng(self, b: int) -> np.random.Generator:
        if self._rngs[b] is None:
            self._rngs[b], _ = seeding.np_random()
        return self._rngs[b]

    # -- gymnasium API -----------------------------------------------------------------
    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        if self.mode == "loop":
            return self._sync.reset(seed=seed, options=options)
        B = self.num_envs
        if seed is None:
            seeds = [None] * B
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(B)]
        else:
            seeds = list(seed)
            if len(seeds) != B:
                raise ValueError(f"reset(seed=list) needs {B} seeds (one per env), got "
                                 f"{len(seeds)}")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        mask = np.ones(B, bool) if mask is None else np.asarray(mask, dtype=bool)
        if mask.shape != (B,):
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({B},), "
                             f"got shape {mask.shape}")
        for b in np.flatnonzero(mask):
            if seeds[b] is not None:
                self._rngs[b], _ = seeding.np_random(seeds[b])
        self._reset_envs(mask, options)
        self._autoreset[mask] = False
        if mask[0]:
            self._history = [self._st.P[0].copy()]
        return self._st.obs.copy(), self._infos(reset=mask, present=mask)

    def _reset_envs(self, mask: np.ndarray, options: dict) -> None:
        """Place the masked envs at their starts and let the kernel finish the reset."""
        st, t = self._st, self._template
        stage = options.get("stage", t.start_stage)
        starts = None
        for b in np.flatnonzero(mask):
            k = stage
            if k is None or (not isinstance(k, str) and k == 0):
                st.x[b] = self._start_x
                st.index[b], st.cycles[b] = 0, 0
                st.prefix[b], st.armed[b] = self._start_prefix, True
                continue
            if starts is None:
                starts = t.stage_starts()
            if k == "random":
                ks = sorted(starts)
                k = ks[int(self._rng(b).integers(len(ks)))]
            elif isinstance(k, bool) or not isinstance(k, (int, np.integer)) \
                    or int(k) not in starts:
                t._start_episode({"stage": k})  # raises the single env's ValueError
                raise ValueError(f"stage {k!r} is not available")
            x0, snap = starts[int(k)]
            st.x[b] = x0
            st.index[b], st.cycles[b] = snap["index"], snap["cycles"]
            st.prefix[b], st.armed[b] = snap["prefix_done"], snap["armed"]
        step_batch(*self._tables, st, self._zero_actions, mask, self._chunks)

    def step(self, actions):
        if self.mode == "loop":
            return self._sync.step(actions)
        B = self.num_envs
        A = np.asarray(actions, dtype=float)
        if A.shape != (B,) + self.single_action_space.shape:
            A = A.reshape(B, -1) if A.size == self._zero_actions.size else A
            if A.shape != self._zero_actions.shape:
                raise ValueError(f"actions must have shape {self.action_space.shape}, got "
                                 f"{np.shape(actions)}")
        A = np.ascontiguousarray(A)
        reset = self._autoreset
        if reset.any():
            A = A.copy()
            A[reset] = 0.0  # (ignored: those envs reset)
        if not np.isfinite(A).all():
            self._raise_bad(A)
        if reset.any():
            self._prepare_reset(reset)
        st = self._st
        self._last_index = st.index.copy()
        step_batch(*self._tables, st, A, reset, self._chunks)
        if self.render_mode is not None:
            if reset[0]:
                self._history = []
            self._history.append(st.P[0].copy())
            if len(self._history) > 2000:
                del self._history[:1000]
        infos = self._infos(reset=reset)
        done = st.term | st.trunc
        self._autoreset = done.copy()
        return st.obs.copy(), st.reward.copy(), st.term.copy(), st.trunc.copy(), infos

    def _prepare_reset(self, mask: np.ndarray) -> None:
        """The start of every autoreset env (``env.reset()`` without options)."""
        st, t = self._st, self._template
        stage = t.start_stage
        starts = None if stage == 0 else t.stage_starts()
        for b in np.flatnonzero(mask):
            if stage == 0:
                st.x[b] = self._start_x
                st.index[b], st.cycles[b] = 0, 0
                st.prefix[b], st.armed[b] = self._start_prefix, True
                continue
            k = stage
            if k == "random":
                ks = sorted(starts)
                k = ks[int(self._rng(b).integers(len(ks)))]
            x0, snap = starts[int(k)]
            st.x[b] = x0
            st.index[b], st.cycles[b] = snap["index"], snap["cycles"]
            st.prefix[b], st.armed[b] = snap["prefix_done"], snap["armed"]

    def _raise_bad(self, A: np.ndarray) -> None:
        rows = np.flatnonzero(~np.isfinite(A).all(axis=1))
        b = int(rows[0])
        bad = np.flatnonzero(~np.isfinite(A[b]))
        raise ValueError(
            f"non-finite action entries in env {b} at indices {bad.tolist()} (values "
            f"{A[b, bad].tolist()}); no env was stepped"
        )

    def _infos(self, reset: np.ndarray, present: np.ndarray | None = None) -> dict:
        """The vector info of the last kernel call (Gymnasium's ``_key`` masks: the envs
        ``present``, default all).
        """
        st = self._st
        ones = self._ones if present is None else present
        cost = st.cost_lit + st.cost_col
        viol = self._empty_viol.copy()
        anyr = reset.any()
        if anyr:
            cost = np.where(reset, 0.0, cost)
        for b in np.flatnonzero(st.cost_lit > 0):
            if anyr and reset[b]:
                continue
            names = self._sigma_names[self._last_index[b]]  # Sigma in force during the step
            viol[b] = tuple(nm for nm, v in zip(names, st.viol[b], strict=False) if v)
        index = st.index.copy()
        col = st.cost_col > 0
        info = {
            "cost": cost, "cost_literals": np.where(reset, 0.0, st.cost_lit) if anyr
            else st.cost_lit.copy(),
            "cost_collision": np.where(reset, 0.0, st.cost_col) if anyr else st.cost_col.copy(),
            "stage": index, "objective": self._obj_names[index],
            "prefix_done": st.prefix.copy(), "cycles": st.cycles.copy(),
            "reached": st.reached.copy(), "violated": viol,
            "stalled": (st.since >= self._stall) & self._has_goal[index], "collision": col,
        }
        out: dict[str, Any] = {}
        for k in _INFO_KEYS:
            out[k] = info[k]
            out["_" + k] = ones
        return out

    def render(self):
        if self.mode == "loop":
            return self._sync.envs[0].render()
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        t = self._template
        if self._renderer is None:
            from cbf_envs.render import Renderer

            self._renderer = Renderer(t.scenario, size=t.render_size)
        t.sim.task.index = int(self._st.index[0])
        return self._renderer.frame(self._st.x[0].copy(), self._history[-300:],
                                    int(self._st.index[0]), t.sim.task)

    def close_extras(self, **kwargs):
        if self.mode == "loop":
            self._sync.close()
        elif self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def make_vector(num_envs: int = 1, scenario: Any = "surveillance", **kwargs) -> LassoVectorEnv:
    """Vector entry point of ``cbf_envs/<Name>-v0`` and ``cbf_envs/Lasso-v0``."""
    return LassoVectorEnv(num_envs, scenario=scenario, **kwargs)


def _load(entry: str):
    mod, _, attr = entry.partition(":")
    return getattr(importlib.import_module(mod), attr)


def _looped(entry: str, num_envs: int = 1, max_episode_steps: int | None = None,
            **kwargs) -> LassoVectorEnv:
    def env_fn():
        env = _load(entry)(**kwargs)
        return gym.wrappers.TimeLimit(env, max_episode_steps) if max_episode_steps else env

    return LassoVectorEnv(num_envs, env_fn=env_fn, max_episode_steps=max_episode_steps,
                          render_mode=kwargs.get("render_mode"))


def looped(entry: str):
    """A vector entry point that loops over single envs of ``entry`` (``"module:attr"``):
    for envs whose maps differ per env (``RandomLasso-v0``, ``TrapLasso-v0``).
    """
    return partial(_looped, entry)


def to_sb3(vec: VectorEnv, first_lengths=None):
    """``stable_baselines3`` ``VecEnv`` over a Gymnasium vector env (see
    :class:`cbf_envs.sb3_vec.SB3VecAdapter`; SB3 is imported here, lazily).
    """
    from cbf_envs.sb3_vec import SB3VecAdapter

    return SB3VecAdapter(vec, first_lengths)
