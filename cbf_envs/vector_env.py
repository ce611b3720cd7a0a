"""The batched env :class:`LassoVectorEnv` (see :mod:`cbf_envs.vector`: the compiled
``"batched"`` mode and the ``"loop"`` mode over single envs, one API).
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cbf_envs.env import LassoEnv
from cbf_envs.task_kernels import GAM
from cbf_envs.vector_kernels import BatchState, default_chunks, info_arrays, step_batch
from cbf_envs.vector_tables import compile_tables
from shields.batch_tables import TablesPickle
from shields.threads import Watch

__all__ = ["LassoVectorEnv"]


def _violation_table(sigma_names: list, width: int) -> tuple:
    """``(table, L)``: ``table[(i << L) | mask]`` the names of the literals of ``Sigma_i``
    set in the ``L``-bit mask ``mask`` (bit ``j``: literal ``j``; the codes of
    :func:`~cbf_envs.vector_kernels.info_arrays`), for :meth:`LassoVectorEnv._infos`;
    ``(None, 0)`` when ``Sigma_i`` is too long for it.
    """
    L = max((len(nm) for nm in sigma_names), default=0)
    if L > 10 or L > width:
        return None, 0
    table = np.empty(len(sigma_names) << L, dtype=object)
    for i, names in enumerate(sigma_names):
        for m in range(1 << L):
            table[(i << L) | m] = tuple(nm for j, nm in enumerate(names) if m >> j & 1)
    return table, L


class LassoVectorEnv(TablesPickle, VectorEnv):
    """``B`` :class:`LassoEnv` stepped together (see :mod:`cbf_envs.vector`).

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
            if not hasattr(self, "max_episode_steps"):  # (env_fn given: its own time limit)
                self.max_episode_steps = int(max_episode_steps) if max_episode_steps else None
        else:
            self.mode = "batched"
            self._setup()
        self.metadata["autoreset_mode"] = AutoresetMode.NEXT_STEP
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def _rebuild_tables(self):  # (TablesPickle: where a pickle loads)
        return compile_tables(self._template, self.max_episode_steps)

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
            np.zeros((B, t.obs_builder.size), np.float32), np.zeros(B), np.zeros(B, bool),
            np.zeros(B, bool), np.zeros(B), np.zeros(B), np.zeros(B, bool),
            np.zeros((B, tt.sel_idx.shape[2]), bool), np.zeros(B, bool), np.zeros((B, n, 2)),
            np.zeros((B, n, 2)),
        )
        task = t.sim.task
        # (object, as Gymnasium's vector info of str values: a take copies B references,
        # 6 us at B = 1024 with its free, against 12-18 us for a fixed-width str array)
        self._obj_names = np.array([str(o) for o in task.objectives], dtype=object)
        self._ones = np.ones(B, bool)
        self._ones.flags.writeable = False  # every "_key" mask of a step (all envs)
        self._sigma_names = task._sigma_names
        self._has_goal = tt.sel_n[:, GAM] > 0
        self._stall = tt.stall_steps
        self._rngs: list[np.random.Generator | None] = [None] * B
        self._autoreset = np.zeros(B, bool)
        self._empty_viol = np.empty(B, dtype=object)
        for b in range(B):
            self._empty_viol[b] = ()
        self._viol_names = _violation_table(self._sigma_names, tt.sel_idx.shape[2])
        self._zero_actions = np.zeros((B, 2 * n))
        self._history: list[np.ndarray] = []
        self._renderer = None
        self._start_x = t.scenario.initial_state()
        self._start_prefix = task.lasso.p == 0
        self._last_index = np.zeros(B, np.int64)
        self._chunks = default_chunks(B)
        self._watch = Watch()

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
        """``(states (B, N, d), points (B, N, 2), stages (B,), autoreset (B,))`` (live;
        ``mode == "batched"`` only: a looped env's state is its single envs').
        """
        if self.mode != "batched":
            raise RuntimeError(
                "shield_batch_state() needs the compiled batch (mode 'batched'); this "
                f"{type(self).__name__} runs a loop of single envs (mode {self.mode!r}): "
                "read each env's shield_state() through "
                "vec.unwrapped._sync.envs, or shield it with VectorShieldWrapper, which "
                "shields a looped env env by env")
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
        step_batch(*self._tables, st, self._zero_actions, mask, self._chunks, only_reset=True)
        self._local_maps(mask)

    def _local_maps(self, mask: np.ndarray | None) -> None:
        """The observation's ``local`` block (its tail, after the compiled part) of the
        envs of ``mask`` (None: all), by the single env's sampler over the batch.
        """
        ob = self._template.obs_builder
        if not ob.local_size:
            return
        st, base = self._st, ob.base_size
        if mask is None:
            st.obs[:, base:] = ob._local.encode(st.P).reshape(self.num_envs, -1)
        elif mask.any():
            st.obs[mask, base:] = ob._local.encode(st.P[mask]).reshape(int(mask.sum()), -1)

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
        n = self._watch.pieces(self._chunks)
        t0 = time.perf_counter()
        step_batch(*self._tables, st, A, reset, n)
        self._watch.record(time.perf_counter() - t0, n)
        self._local_maps(None)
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
        ``present``, default all). The arrays are fresh every call
        (:func:`~cbf_envs.vector_kernels.info_arrays`, one compiled pass).
        """
        st = self._st
        ones = self._ones if present is None else present
        table, L = self._viol_names
        f, i, m, rows, codes = info_arrays(st.cost_lit, st.cost_col, reset, st.index, st.since,
                                           self._stall, self._has_goal, st.prefix, st.cycles,
                                           st.reached, st.viol, self._last_index, L)
        viol = self._empty_viol.copy()
        if rows.size:  # the names of the literals of the Sigma in force during the step
            if table is None:
                for b in rows:
                    names = self._sigma_names[self._last_index[b]]
                    viol[b] = tuple(nm for nm, v in zip(names, st.viol[b], strict=False) if v)
            else:
                viol[rows] = table[codes]
        return {
            "cost": f[0], "_cost": ones, "cost_literals": f[1], "_cost_literals": ones,
            "cost_collision": f[2], "_cost_collision": ones, "stage": i[0], "_stage": ones,
            "objective": self._obj_names[i[0]], "_objective": ones,
            "prefix_done": m[0], "_prefix_done": ones, "cycles": i[1], "_cycles": ones,
            "reached": m[1], "_reached": ones, "violated": viol, "_violated": ones,
            "stalled": m[2], "_stalled": ones, "collision": m[3], "_collision": ones,
        }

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
