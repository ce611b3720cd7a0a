"""numba's thread pool and the process's OpenMP thread count (shields.threads.start_pool)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_CHILD = r"""
import torch
torch.set_num_threads(1)
assert torch.get_num_threads() == 1  # (torch reads the OpenMP count from here on)
import numba, numpy as np, gymnasium as gym
import cbf_envs, shields
for B in (4, 32):  # one piece, then two on numba's threads
    vec = shields.VectorShieldWrapper(gym.make_vec(
        "cbf_envs/Surveillance-v0", num_envs=B, vectorization_mode="vector_entry_point"))
    vec.reset(seed=0)
    for _ in range(3):
        vec.step(np.zeros(vec.action_space.shape, np.float32))
print("RESULT", torch.get_num_threads(), numba.get_num_threads(), numba.threading_layer())
"""


def test_a_batched_env_leaves_torchs_thread_count_alone():
    """numba's ``omp`` layer set the OpenMP thread count to its own when its pool started
    (the first batched ``reset``), so ``torch.set_num_threads(1)`` became 2 and every
    PPO update ran on two threads (11x slower training here). The batched env and
    shield, stepped on one and on two of numba's threads, leave it at 1."""
    pytest.importorskip("torch")
    env = dict(os.environ, NUMBA_NUM_THREADS="2", CBF_ENVS_THREADS="2")
    env.pop("NUMBA_DISABLE_JIT", None)
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True,
                         env=env, timeout=600, check=True).stdout
    torch_threads, numba_threads, layer = out.split("RESULT")[-1].split()
    assert int(numba_threads) == 2, out
    assert int(torch_threads) == 1, f"torch's thread count became {torch_threads} ({layer})"
