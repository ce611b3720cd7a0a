"""Batched figures of ``cbf-envs bench`` (issue 13), and a PPO wall-clock comparison.

:func:`batched_figures` adds, side by side in the same run, for surveillance and swarm20
at ``B = 1, 64, 1024``: raw and shielded env-steps/s of the batched env
(:class:`cbf_envs.vector.LassoVectorEnv`, :class:`shields.VectorShieldWrapper`) and of
``gymnasium.vector.SyncVectorEnv`` of ``ShieldWrapper`` envs at the same ``B`` (fewer
steps at large ``B``), and their ratio (``quick``: ``B = 1, 64`` only). Random actions
(uniform in the action box), so the shield's rows bind on part of the batch as they do.
Each figure is ``B`` over the median step time (the lowest median of 5 consecutive
chunks, as ``agents.bench._stats``). The batched figures use the default number of
threads (``batched.<s>.B<B>.threads``: ``CBF_ENVS_THREADS``, else the cores the load
leaves free, :func:`shields.threads.auto_threads`); at ``B >= 64`` the 1- and 2-thread
figures are reported too (``raw_1thread_*``, ``raw_2threads_*``, ``shielded_*``). The
default figures are measured in three windows spread over that (:func:`_thread_figures`:
``B`` over the median window; ``..._low``: the slowest window), so a slow phase of the
machine on one window does not decide them. The default mode steps serially for a while
when its threads lose to a serial probe (:class:`shields.threads.Watch`);
``raw_serial_share`` is the share of the default
figure's calls it ran serially and ``raw_serial_spells`` its spells so far, which tell a
default figure near the one-thread one apart from a slow kernel.

**The ratio compares the same steps.** A batched env and ``B`` single envs seeded alike go
through the same states for the same actions (to 1e-9, the equality tests), but in the
same budget the batched env runs ten times as many steps, later into the episodes, where
swarm20's QPs take more work (more robots close together: 5.7 active rows at step 50,
10 at step 1400). So ``shielded_speedup_vs_sync`` is measured on identical work, in
interleaved rounds (:func:`_same_steps`): each round runs ``SyncVectorEnv`` from
``reset(seed=0)`` (the first round fixes the number of steps, ``sync_steps_measured``),
then the batched shield over the same ``k`` steps from the same reset, repeated
(``reset`` between) for as long as that ``SyncVectorEnv`` round took. The ratio is the
median of the rounds' ratios (their range: ``..._rounds_min``, ``..._rounds_max``): a
round's two sides run seconds apart, so a slow phase of a shared machine slows both (run
one after the other, a phase that fell on one side only moved the ratio by up to 2x).
Each side's figure in a round is ``B`` over its median step time (the batched one: the
median over the repeats of each repeat's median; ``SyncVectorEnv``'s: the lowest of 5
chunk medians, which favours it); the figures reported are ``B`` over the median across
the rounds. The batched figure over its own budget (``shielded_env_steps_per_s``, the
throughput targets) and its ratio to ``SyncVectorEnv``
(``shielded_speedup_vs_sync_unmatched``) are reported as before.

:func:`parallel_figures` adds the batched PettingZoo-style API against a loop of
``ParallelShieldWrapper`` parallel envs (surveillance, ``B = 64``, shielded).

``python -m agents.bench_vector --ppo [--n-envs 16] [--steps 20000] [--repeat 3]`` times
shielded PPO on surveillance with ``--vec dummy`` and ``--vec batched`` (each in a fresh
process, so both pay their imports alike; alternated ``--repeat`` times, the lowest
wall-clock kept with its CPU seconds). Every figure that has a target in issue 13 is
repeated under ``targets.*`` with the target and whether it is met.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import warnings

import numpy as np

__all__ = ["batched_figures", "parallel_figures", "ppo_wall_clock", "targets", "TARGETS"]

SIZES = (1, 64, 1024)
#: Interleaved rounds of the same-steps ratio (:func:`_same_steps`; ``quick``: 3).
ROUNDS = 5
SCENARIOS = ("surveillance", "swarm20")

#: Issue 13's targets: (name, key of the measured figure, lower bound).
TARGETS = (
    ("surveillance_B1024_raw", "batched.surveillance.B1024.raw_env_steps_per_s", 1_000_000.0),
    ("surveillance_B1024_shielded", "batched.surveillance.B1024.shielded_env_steps_per_s",
     250_000.0),
    *((f"{s}_B{B}_shielded_vs_sync", f"batched.{s}.B{B}.shielded_speedup_vs_sync", 20.0)
      for s in SCENARIOS for B in (64, 1024)),
    ("swarm20_B64_shielded", "batched.swarm20.B64.shielded_env_steps_per_s", 20_000.0),
)


def targets(out: dict) -> dict:
    """``targets.<name>.{measured, target, met}`` for every target of :data:`TARGETS`
    whose figure is in ``out`` (and the PPO one when ``ppo.*`` figures are there: the
    batched run no slower than DummyVecEnv).
    """
    res = {}
    for name, key, bound in TARGETS:
        if key in out:
            v = float(out[key])
            res[f"targets.{name}.measured"] = v
            res[f"targets.{name}.target"] = bound
            res[f"targets.{name}.met"] = bool(v >= bound)
    for key in [k for k in out if k.startswith("ppo.") and k.endswith(".batched_seconds")]:
        dummy = key.replace(".batched_seconds", ".dummy_seconds")
        if dummy in out:
            name = key[len("ppo."): -len(".batched_seconds")]
            res[f"targets.ppo_{name}.measured"] = float(out[key])
            res[f"targets.ppo_{name}.target"] = float(out[dummy])
            res[f"targets.ppo_{name}.met"] = bool(out[key] <= out[dummy])
    return res


def _median_step(step, actions, budget_s: float, min_steps: int) -> tuple[float, int]:
    """Median seconds of ``step(a)`` (lowest of 5 chunk medians) over at least
    ``min_steps`` steps or ``budget_s`` seconds.
    """
    ts = []
    t_end = time.perf_counter() + budget_s
    k = 0
    while k < min_steps or (time.perf_counter() < t_end and k < 100_000):
        a = actions[k % len(actions)]
        t0 = time.perf_counter()
        step(a)
        ts.append(time.perf_counter() - t0)
        k += 1
    a = np.asarray(ts)
    chunks = [c for c in np.array_split(a, min(5, len(a))) if len(c)]
    return float(min(np.median(c) for c in chunks)), k


def _window_median(step, reset, actions, k: int, budget_s: float,
                   min_repeats: int = 3) -> tuple[float, int]:
    """The median seconds of ``step`` over the first ``k`` steps after ``reset()``,
    repeated at least ``min_repeats`` times or for ``budget_s``: the median over the
    repeats of each repeat's median, and the number of repeats.
    """
    meds = []
    t_end = time.perf_counter() + budget_s
    while len(meds) < min_repeats or (time.perf_counter() < t_end and len(meds) < 1000):
        reset()
        ts = []
        for j in range(k):
            a = actions[j % len(actions)]
            t0 = time.perf_counter()
            step(a)
            ts.append(time.perf_counter() - t0)
        meds.append(float(np.median(ts)))
    return float(np.median(meds)), len(meds)


def batched_figures(out: dict, quick: bool = False, progress=None) -> dict:
    """Add the ``batched.*`` keys to ``out`` (see the module docstring)."""
    import os

    import cbf_envs
    from cbf_envs.vector import LassoVectorEnv
    from shields import VectorShieldWrapper
    from shields.threads import default_chunks

    say = progress or (lambda s: None)
    budget = 0.5 if quick else 2.0
    out["batched.load_average_1min_start"] = os.getloadavg()[0]
    out["batched.threads_default_B1024"] = default_chunks(1024)
    for name in SCENARIOS:
        eid = cbf_envs.env_id(name)
        for B in SIZES if not quick else SIZES[:2]:  # (quick: no 1024 single envs to build)
            say(f"batched {name} B={B}")
            rng = np.random.default_rng(0)
            raw = LassoVectorEnv(B, name)
            acts = rng.uniform(-1, 1, (20,) + raw.action_space.shape).astype(np.float32)
            raw.reset(seed=0)
            raw.step(acts[0])  # (compiles / loads the kernels)
            sh = VectorShieldWrapper(LassoVectorEnv(B, name))
            sh.reset(seed=0)
            sh.step(acts[0])
            pre = f"batched.{name}.B{B}"
            _thread_figures(out, pre, raw, sh, acts, B, budget)
            paths = sh._sb.path
            out[f"batched.{name}.B{B}.solver_share"] = float(np.mean(paths == 2))
            r = _same_steps(eid, B, sh, acts, budget if B < 1024 else 0.0,
                            3 if B >= 1024 else 5, 3 if quick else ROUNDS)
            out[f"{pre}.sync_shielded_env_steps_per_s"] = B / r["sync"]
            out[f"{pre}.sync_steps_measured"] = r["k"]
            out[f"{pre}.shielded_speedup_vs_sync_unmatched"] = (
                out[f"{pre}.shielded_env_steps_per_s"]
                / out[f"{pre}.sync_shielded_env_steps_per_s"])
            out[f"{pre}.shielded_same_steps_env_steps_per_s"] = B / r["batched"]
            out[f"{pre}.same_steps_repeats"] = r["repeats"]
            out[f"{pre}.same_steps_rounds"] = len(r["ratios"])
            out[f"{pre}.shielded_speedup_vs_sync_rounds_min"] = min(r["ratios"])
            out[f"{pre}.shielded_speedup_vs_sync_rounds_max"] = max(r["ratios"])
            out[f"{pre}.shielded_speedup_vs_sync"] = float(np.median(r["ratios"]))
    parallel_figures(out, budget)
    out["batched.load_average_1min_end"] = os.getloadavg()[0]
    out.update(targets(out))
    return out


def _thread_figures(out: dict, pre: str, raw, sh, acts, B: int, budget: float) -> None:
    """Raw and shielded env-steps/s of ``raw`` and ``sh`` on their default threads
    (``shields.threads.default_chunks``: the cores the other processes leave free) in
    three windows of ``budget / 2`` s spread over the measurement, at ``B >= 64``
    between the 1- and 2-thread figures (``raw_1thread_*``, ``raw_2threads_*``,
    ``shielded_*``; ``budget`` each): the default figure is ``B`` over the median of the
    windows' step times, and ``..._low`` the slowest window's, so a slow phase of the
    machine that falls on one window shows there without deciding the figure.
    """
    out[f"{pre}.threads"] = raw._chunks
    chunks0 = raw._chunks, sh._chunks, sh.env.unwrapped._chunks
    plan = ([None, 1, None, 2, None] if B >= 64 else [None, None, None])
    times: dict = {"raw": [], "shielded": []}
    serial = calls = 0
    for ch in plan:
        raw._chunks, sh._chunks, sh.env.unwrapped._chunks = (chunks0 if ch is None
                                                            else (ch, ch, ch))
        tag = "" if ch is None else ("_1thread" if ch == 1 else "_2threads")
        s0 = raw._watch.serial
        t, k = _median_step(raw.step, acts, budget / 2 if ch is None else budget, 5)
        if ch is None:
            times["raw"].append(t)
            serial, calls = serial + raw._watch.serial - s0, calls + k
        else:
            out[f"{pre}.raw{tag}_env_steps_per_s"] = B / t
        t, k = _median_step(sh.step, acts, budget / 2 if ch is None else budget, 5)
        if ch is None:
            times["shielded"].append(t)
        else:
            out[f"{pre}.shielded{tag}_env_steps_per_s"] = B / t
    raw._chunks, sh._chunks, sh.env.unwrapped._chunks = chunks0
    for kind, ts in times.items():
        out[f"{pre}.{kind}_env_steps_per_s"] = B / float(np.median(ts))
        out[f"{pre}.{kind}_env_steps_per_s_low"] = B / max(ts)
    if raw._chunks > 1:  # (threads.Watch: serial spells, probes)
        out[f"{pre}.raw_serial_share"] = serial / max(calls, 1)
        out[f"{pre}.raw_serial_spells"] = raw._watch.trips


def parallel_figures(out: dict, budget: float, scenario: str = "surveillance",
                     B: int = 64) -> dict:
    """Add ``parallel.<s>.B<B>.*``: shielded env-steps/s of the batched PettingZoo-style
    API (:class:`cbf_envs.parallel_vector.LassoParallelVectorEnv` round
    ``VectorShieldWrapper``) and of a loop over ``B`` ``ParallelShieldWrapper`` parallel
    envs (what a multi-agent user would write without it), the same random actions.
    """
    import cbf_envs
    from cbf_envs.parallel_vector import LassoParallelVectorEnv
    from cbf_envs.vector import LassoVectorEnv
    from shields import ParallelShieldWrapper, VectorShieldWrapper

    pv = LassoParallelVectorEnv(VectorShieldWrapper(LassoVectorEnv(B, scenario)))
    loop = [ParallelShieldWrapper(cbf_envs.parallel_env(scenario)) for _ in range(B)]
    pv.reset(seed=0)
    for b, e in enumerate(loop):
        e.reset(seed=b)
    rng = np.random.default_rng(0)
    agents = pv.possible_agents
    acts = [{a: rng.uniform(-1, 1, (B, 2)).astype(np.float32) for a in agents}
            for _ in range(20)]

    def step_loop(a):
        for b, e in enumerate(loop):
            if not e.agents:  # (an episode ended: a parallel env needs a reset)
                e.reset()
            e.step({k: a[k][b] for k in agents})

    pv.step(acts[0])
    step_loop(acts[0])
    pre = f"parallel.{scenario}.B{B}"
    t, _ = _median_step(pv.step, acts, budget, 5)
    out[f"{pre}.shielded_env_steps_per_s"] = B / t
    t, _ = _median_step(step_loop, acts, budget, 5)
    out[f"{pre}.loop_shielded_env_steps_per_s"] = B / t
    out[f"{pre}.speedup_vs_loop"] = (out[f"{pre}.shielded_env_steps_per_s"]
                                     / out[f"{pre}.loop_shielded_env_steps_per_s"])
    return out


def _same_steps(eid: str, B: int, sh, actions, budget_s: float, min_steps: int,
                rounds: int) -> dict:
    """The batched shield ``sh`` against ``SyncVectorEnv`` of ``B``
    ``ShieldWrapper(gym.make(eid))`` on the same steps, in ``rounds`` interleaved rounds.

    Each round runs ``SyncVectorEnv`` from ``reset(seed=0)`` with ``actions[j]`` at step
    ``j`` (the first round for ``budget_s / 2`` seconds, at least ``min_steps`` steps: that
    fixes ``k``; the others for exactly ``k`` steps), its figure the lowest of 5 chunk
    medians (:func:`_median_step`, which favours it); then the batched shield replays the
    same ``k`` steps from the same reset for as long as that round of ``SyncVectorEnv``
    took (:func:`_window_median`, at least 3 repeats). A round's ratio compares two
    figures taken seconds apart, so a slow phase of the machine (its speed swings by
    1.4-2x within a minute) slows both sides of it alike. Returns the median step times
    over the rounds (``sync``, ``batched``), ``k``, the batched repeats in all, and the
    rounds' ratios (``ratios``, ``SyncVectorEnv``'s step time over the batched one's).
    """
    import gymnasium as gym

    from shields import ShieldWrapper

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sync = gym.vector.SyncVectorEnv(
            [lambda e=eid: ShieldWrapper(gym.make(e)) for _ in range(B)])
        sync.reset(seed=0)
        sync.step(actions[0])  # (a first reset and step load everything)
        res = {"k": None, "repeats": 0, "ratios": []}
        ts, tb = [], []
        try:
            for _ in range(max(1, int(rounds))):
                sync.reset(seed=0)
                w0 = time.perf_counter()
                if res["k"] is None:
                    t, res["k"] = _median_step(sync.step, actions, budget_s / 2, min_steps)
                else:
                    t, _ = _median_step(sync.step, actions, 0.0, res["k"])
                wall = time.perf_counter() - w0
                b, reps = _window_median(sh.step, lambda: sh.reset(seed=0), actions,
                                         res["k"], wall)
                ts.append(t)
                tb.append(b)
                res["repeats"] += reps
                res["ratios"].append(t / b)
        finally:
            sync.close()
    res["sync"], res["batched"] = float(np.median(ts)), float(np.median(tb))
    return res


def ppo_wall_clock(n_envs: int = 16, steps: int = 20_000, scenario: str = "surveillance",
                   vecs=("dummy", "batched"), repeat: int = 1) -> dict:
    """Seconds of ``agents.train.train(... shield=True, vec=v)`` per ``v``, each in a
    fresh process (imports included alike), alternated ``repeat`` times: the lowest
    wall-clock (``ppo.<scenario>.n<N>.<v>_seconds``) and the child's CPU seconds of that
    run (``..._cpu_seconds``: user + system, less sensitive to other processes), and
    torch's thread count at the end of each run (``..._torch_threads``: ``train`` sets 1;
    numba's OpenMP layer once turned it into 2 behind its back, which made the batched
    runs 11x slower: ``shields.threads.start_pool``).
    """
    import resource

    res: dict = {}
    for _ in range(max(1, int(repeat))):
        for v in vecs:
            code = (
                "import time, tempfile; t0 = time.perf_counter(); from agents.train import train; "
                f"train({scenario!r}, algo='ppo', shield=True, timesteps={int(steps)}, "
                f"n_envs={int(n_envs)}, vec={v!r}, seed=0, out=tempfile.mkdtemp(), "
                "checkpoint_freq=10**9); print('WALL', time.perf_counter() - t0); "
                "import torch; print('THREADS', torch.get_num_threads())"
            )
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               check=True)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            said = dict(ln.split()[:2] for ln in p.stdout.splitlines()
                        if ln.startswith(("WALL ", "THREADS ")))
            wall = float(said["WALL"])
            cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
            key = f"ppo.{scenario}.n{n_envs}.{v}"
            res.setdefault(key + "_runs_seconds", []).append(round(wall, 2))
            res.setdefault(key + "_torch_threads", []).append(int(said["THREADS"]))
            if wall < res.get(key + "_seconds", float("inf")):
                res[key + "_seconds"] = wall
                res[key + "_cpu_seconds"] = cpu
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agents.bench_vector")
    ap.add_argument("--ppo", action="store_true", help="time shielded PPO, dummy vs batched")
    ap.add_argument("--n-envs", type=int, default=16)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeat", type=int, default=1, help="--ppo: alternate the runs N times")
    args = ap.parse_args(argv)
    if args.ppo:
        res = ppo_wall_clock(args.n_envs, args.steps, repeat=args.repeat)
        res.update(targets(res))
    else:
        res = batched_figures({}, quick=args.quick,
                              progress=lambda s: print(f"bench: {s}", file=sys.stderr))
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
