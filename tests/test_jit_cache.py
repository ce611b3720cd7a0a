"""numba's disk cache serves a kernel's machine code only while every kernel source is
unchanged (:func:`shields.jit.sources_stamp`): an edit of a kernel inlined from another
file recompiles the caller. numba alone keys a cached kernel on its own file, so the
second run below printed the old value.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from shields import jit

ROOT = Path(__file__).resolve().parents[1]
CALLEE = '''from shields.jit import kernel


@kernel(inline="always")
def value():
    return {v}
'''
CALLER = '''from shields import _probe_callee
from shields.jit import kernel


@kernel
def read():
    return _probe_callee.value()
'''


@pytest.mark.skipif(not jit.ENABLED, reason="the disk cache is numba's")
def test_an_edit_of_an_inlined_kernel_in_another_file_recompiles_its_caller(tmp_path):
    for pkg in ("shields", "cbf_envs"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg,
                        ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / "shields" / "_probe_caller.py").write_text(CALLER)
    callee = tmp_path / "shields" / "_probe_callee.py"
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    env.pop("NUMBA_CACHE_DIR", None)
    code = ("import shields._probe_caller as c; s = c.read.stats; print(c.read(), "
            "sum(s.cache_hits.values()), sum(s.cache_misses.values()))")

    def run():
        out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        value, hits, misses = out.stdout.split()
        return int(value), int(hits) > 0, int(misses) > 0

    callee.write_text(CALLEE.format(v=1))
    assert run() == (1, False, True)  # compiled, and cached
    assert run() == (1, True, False)  # served from the disk cache
    callee.write_text(CALLEE.format(v=2))  # the caller's own file is unchanged
    assert run() == (2, False, True)
    assert run() == (2, True, False)
