"""The batched CBF-QP shield: :class:`VectorShieldWrapper`, every env's QP in one
compiled call.

The pieces, one module each:

* :mod:`shields.batch_qp` -- the QP solver: Goldfarb-Idnani's dual active-set method
  on compressed rows (:func:`dual_qp`, warm-started from the previous step's active
  set, scanning only the rows that can bind), the first tries (:func:`csr_prefilter`),
  :func:`solve_dense`; its compressed-row helpers in :mod:`shields.batch_csr`;
* :mod:`shields.batch_tables` -- the tables of a :class:`~shields.shield.CBFQP`'s
  compiled problems (:func:`compile_shield`) and the per-env buffers;
* :mod:`shields.batch_kernel` -- the compiled step over a batch (:func:`shield_range`,
  :func:`run_shield`);
* this module -- the wrapper: the single shield's ladder (``CBFQP.project``: the
  configured solver, relaxed, goal-relaxed and braking rungs) for an env whose
  compiled solve fails, that env only, and ``info["shield"]`` in the vector form.

Every name is importable from ``shields.batch``.

**Batched shield protocol** (what :class:`VectorShieldWrapper` needs of a vector env,
``cbf_envs.vector.LassoVectorEnv`` provides it): ``shield_qp`` (the
:class:`~shields.shield.CBFQP`), ``shield_objectives()`` (per objective index, its
list of :class:`~shields.shield.SafetyTerm`), ``shield_batch_state()`` ->
``(x (B, N, d), P (B, N, 2), stage (B,), autoreset (B,))``, ``action_scale`` (m/s of
a unit action) and the single envs' ``velocity_from_action`` mapping (clip to
``[-1, 1]``, times ``action_scale``, into the input limits). A vector env without it
(one that loops over single envs) is shielded env by env through ``ShieldWrapper``'s
logic.
"""

from __future__ import annotations

import time
from types import MappingProxyType

import gymnasium as gym
import numpy as np

from shields.batch_kernel import (
    ShieldBatch,
    ShieldTables,
    compile_shield,
    dense_rows,
    new_batch,
    run_shield,
    shield_range,
)
from shields.batch_qp import csr_prefilter, csr_residual, dual_qp, solve_dense, to_csr
from shields.batch_tables import TablesPickle
from shields.shield import InfoDict
from shields.threads import Watch, default_chunks
from shields.wrappers import _Core

__all__ = ["dual_qp", "to_csr", "solve_dense", "csr_prefilter", "csr_residual",
           "ShieldTables", "ShieldBatch", "compile_shield", "new_batch", "dense_rows",
           "shield_range", "run_shield", "VectorShieldWrapper"]


# -- the wrapper ---------------------------------------------------------------------------
_PATH_NAMES = np.array(["single", "skip", "closed_form", "solver"], dtype=object)  # path + 1
_RUNG = np.array(["", "hard"], dtype=object)
_EMPTY = np.array([""], dtype=object)
_SLACKS = np.array([None, MappingProxyType({})], dtype=object)


class VectorShieldWrapper(TablesPickle, gym.vector.VectorWrapper):
    """Batched ``ShieldWrapper``: ``step(actions)`` applies to every env the CBF-QP
    projection of its action, all envs in one compiled call (:func:`shield_batch`), the
    envs whose compiled solve fails through the single shield's ladder.

    ``info["shield"]`` is the vector form of ``ShieldWrapper``'s (each key an array over
    the envs, with its ``_key`` mask; an env that autoresets this step has none, as in
    ``SyncVectorEnv``), plus ``path`` (``"skip"``, ``"closed_form"``, ``"solver"``,
    ``"single"``: how the QP was solved). Same options as ``ShieldWrapper``.

    ``mode``: ``"batched"`` (every env's QP in the compiled call); ``"per_env"`` (a batched
    env whose shield rows are not all on the compiled tables, a cubic class-K say: the
    env steps batched, each env's action goes through the single shield, path
    ``"single"``); ``"loop"`` (a vector env over single envs).
    """

    def __init__(self, env: gym.vector.VectorEnv, include_reach: bool = False,
                 correction_penalty: float = 0.0):
        super().__init__(env)
        if include_reach:
            raise ValueError("VectorShieldWrapper: include_reach=True is not batched; wrap "
                             "the single envs in ShieldWrapper(include_reach=True) instead")
        if not 0 <= float(correction_penalty) < float("inf"):
            raise ValueError(f"correction_penalty must be >= 0 and finite, got "
                             f"{correction_penalty!r}")
        self.correction_penalty = float(correction_penalty)
        base = env.unwrapped
        self._base = base
        self._tables = None
        batched = hasattr(base, "shield_batch_state") and getattr(base, "mode", "") == "batched"
        if batched:
            x, P, _, _ = base.shield_batch_state()
            self._objectives = base.shield_objectives()
            self._qp = base.shield_qp
            self._scale = float(base.action_scale)
            self._tables = compile_shield(self._qp, x[0], self._objectives, self._scale)
            self._single_fn = base.single_velocity
            # the keys of info["shield"] are the single shield's (ShieldResult.info)
            xb = x[0].copy()
            xb.flags.writeable = False
            r0 = self._qp.project(xb, np.zeros((x.shape[1], 2)), self._objectives[0], None,
                                  points=P[0].copy())
            self._keys = [*r0.info().keys(), "pre_filter_cost", "path"]
        if self._tables is not None:
            B, m = env.num_envs, 2 * x.shape[1]
            self._sb = new_batch(self._tables, B, m)
            self._chunks = default_chunks(B, rows=int(self._tables.rows.max()))
            self._watch = Watch()
            self.mode = "batched"
        elif batched:  # rows off the compiled shield (a cubic class-K, ...): env by env
            self.mode = "per_env"
        else:
            envs = getattr(base, "envs", None)
            if not envs:
                raise TypeError("VectorShieldWrapper needs a vector env with the batched "
                                "shield protocol (cbf_envs.vector.LassoVectorEnv) or one "
                                "that holds its single envs in .envs")
            self._cores = [_Core(e.unwrapped, False, self.correction_penalty) for e in envs]
            self.mode = "loop"

    def _rebuild_tables(self):  # (TablesPickle: where a pickle loads)
        x = self._base.shield_batch_state()[0]
        return compile_shield(self._qp, x[0], self._objectives, self._scale)

    def step(self, actions):
        A = np.asarray(actions, dtype=float).reshape(self.num_envs, -1)
        if self.mode == "loop":
            return self._step_loop(A)
        if self.mode == "per_env":
            return self._step_per_env(A)
        base = self._base
        x, P, stage, skip = base.shield_batch_state()
        A = np.ascontiguousarray(A)
        sb = self._sb
        n = self._watch.pieces(self._chunks)
        t0 = time.perf_counter()
        run_shield(self._tables, sb, x, P, stage, A, skip, n)
        self._watch.record(time.perf_counter() - t0, n)
        single = np.flatnonzero(sb.path < 0)
        extra = {}
        for b in single:  # the single shield's ladder, for this env only
            xb = x[b].copy()
            xb.flags.writeable = False
            Pb = P[b].copy()
            Pb.flags.writeable = False
            sb.action[b], extra[int(b)] = self._single(xb, Pb, A[b], int(stage[b]))
        obs, rew, term, trunc, info = self.env.step(sb.action.copy())
        info["shield"] = self._info(skip, extra)
        info["_shield"] = ~skip
        if self.correction_penalty:
            rew = rew - self.correction_penalty * np.where(skip, 0.0, info["shield"][
                "correction_norm"])
        return obs, rew, term, trunc, info

    def _single(self, x, P, a, stage: int) -> tuple[np.ndarray, dict]:
        """``ShieldWrapper``'s step of one env (``_Core.filter``) by the single shield: the
        shielded action and ``info["shield"]``.
        """
        qp, terms = self._qp, self._objectives[stage]
        u_nom = self._single_fn(x, a)
        res = qp.project(x, u_nom, terms, None, points=P)
        if res.qp.extra.get("path") == "skip" and not res.fallback:
            pre = False
        else:
            pre = qp.would_violate(x, u_nom, terms, saturated=True)
        info = res.info()
        info["pre_filter_cost"] = bool(pre)
        info["path"] = "single"
        u = res.u.reshape(-1)
        return np.clip(u / self._scale, -1.0, 1.0).astype(np.float32), info

    def _info(self, skip: np.ndarray, extra: dict) -> dict:
        """``info["shield"]``: one array per key (object arrays share their constant
        entries -- strings, the empty read-only ``slacks`` mapping of the hard rung: a
        take of references, not ``B`` new objects).
        """
        sb, B = self._sb, self.num_envs
        have = ~skip
        hv = have.view(np.int8)
        slacks = _SLACKS.take(hv)  # the hard rung's (empty) slacks, a read-only mapping
        zeros = np.zeros(B)
        out = {
            "intervened": (sb.corr > self._tables.itol) & have,
            "correction_norm": np.where(have, sb.corr, 0.0),
            "slacks": slacks,
            "fallback": np.zeros(B, bool),
            "rung": _RUNG.take(hv),
            "hard_infeasible": np.zeros(B, bool),
            "message": _EMPTY.take(np.zeros(B, np.int8)),
            "pre_filter_cost": sb.pre & have,
            "path": _PATH_NAMES.take(sb.path + 1),
        }
        out["fault"] = out["message"].copy()
        for b, inf in extra.items():
            for k, v in inf.items():
                if k in out:
                    out[k][b] = v
                elif k in self._keys and v != 0:
                    out[k] = zeros.copy() if k not in out else out[k]
                    out[k][b] = v
        res = {k: out[k] if k in out else zeros.copy() for k in self._keys}
        for k in self._keys:
            res["_" + k] = have
        return res

    def _step_per_env(self, A):
        """The batched env stepped once, each env's action through the single shield
        (the env's shield rows are not all on the compiled tables: :func:`compile_shield`).
        """
        base = self._base
        x, P, stage, skip = base.shield_batch_state()
        safe = np.zeros(A.shape, np.float32)
        sinfos = {}
        for b in np.flatnonzero(~skip):
            xb, Pb = x[b].copy(), P[b].copy()
            xb.flags.writeable = Pb.flags.writeable = False
            safe[b], sinfos[int(b)] = self._single(xb, Pb, A[b], int(stage[b]))
        return self._finish(safe, sinfos)

    def _finish(self, safe, sinfos: dict):
        """Step the env with the shielded actions; ``info["shield"]`` from the single
        shield's info of each env (``sinfos``) in the vector form.
        """
        obs, rew, term, trunc, info = self.env.step(safe)
        vec: dict = {}
        for b, s in sinfos.items():
            # (slacks as a read-only mapping per env, an object array as in the batched
            # mode, not split by Gymnasium's _add_info into one array per slack name)
            s["slacks"] = MappingProxyType(dict(s["slacks"]))
            vec = self._base._add_info(vec, {"shield": InfoDict(s)}, b)
            if self.correction_penalty:
                rew[b] -= self.correction_penalty * s["correction_norm"]
        if not sinfos:  # (every env autoresets: the keys are there, as in the batched mode)
            vec = {"shield": {}, "_shield": np.zeros(self.num_envs, bool)}
        info.update(vec)
        return obs, rew, term, trunc, info

    def _step_loop(self, A):
        env = self.env
        auto = env.unwrapped.autoreset_envs.copy()
        safe = np.zeros(A.shape, np.float32)
        sinfos = {}
        for b, core in enumerate(self._cores):
            if auto[b]:
                continue
            safe[b], sinfos[b] = core.filter(A[b])
            sinfos[b]["path"] = "single"  # (every env here takes the single shield)
        return self._finish(safe, sinfos)
