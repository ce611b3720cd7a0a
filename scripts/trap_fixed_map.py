"""Diagnostic: whether shielded PPO learns the detour of one hard TrapLasso map, per reward.

Trains PPO + shield (the defaults of ``cbf-envs train``: 4 envs, ``n_steps=1024``,
[256, 256], ``log_std_init=-1``, gamma 0.99, the env's shaping discount 1) on map ``K``
only (every reset is ``reset(seed=K)``, 1500-step episodes) and, every 20 480 steps,
prints the geodesic distance of each goal robot to its goal at the start and at the end of
one deterministic episode (``cbf_envs.geodesic.GeodesicFields``, m), and whether the
prefix was done::

    python scripts/trap_fixed_map.py --map 4 --reward geodesic --steps 160000
    python scripts/trap_fixed_map.py --map 4 --reward lasso --steps 160000
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cbf_envs  # noqa: E402,F401
from cbf_envs.geodesic import GeodesicFields  # noqa: E402
from shields import ShieldWrapper  # noqa: E402


def main(argv=None) -> int:
    """Train and report (module docstring); 0 on success."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--map", type=int, default=4)
    p.add_argument("--reward", choices=["lasso", "geodesic"], default="geodesic")
    p.add_argument("--steps", type=int, default=160000)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    class Fixed(gym.Wrapper):
        def reset(self, *, seed=None, options=None):
            return self.env.reset(seed=a.map)

    def make():
        return Monitor(Fixed(ShieldWrapper(gym.make(
            "cbf_envs/TrapLasso-v0", reward=a.reward, discount=1.0, max_episode_steps=1500))))

    model = PPO("MlpPolicy", DummyVecEnv([make] * 4), n_steps=1024, batch_size=256,
                learning_rate=3e-4, gamma=0.99, seed=a.seed, verbose=0,
                policy_kwargs={"net_arch": [256, 256], "log_std_init": -1.0})
    t0, done, chunk = time.time(), 0, 20480
    while done < a.steps:
        model.learn(chunk, reset_num_timesteps=False)
        done += chunk
        env = make()
        obs, _ = env.reset()
        b = env.unwrapped
        F = GeodesicFields(b.sim.task)
        v0 = F.values(b.sim.task.index, b.sim.points())
        n = 0
        while n < 1500:
            obs, _, term, trunc, info = env.step(model.predict(obs, deterministic=True)[0])
            n += 1
            if info["prefix_done"] or term or trunc:
                break
        v1 = F.values(b.sim.task.index, b.sim.points())
        print(f"{done} steps, {time.time() - t0:.0f} s: geodesic to goal (m) start "
              f"{np.round(-v0, 2).tolist()} end {np.round(-v1, 2).tolist()}; prefix done "
              f"{info['prefix_done']} at step {n}; cost {info['cost']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
