"""The split of the batched env and the batched shield's modules (issue 16 point 5):
files end where a concept ends, every name stays where callers import it from.
"""

import importlib
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# new module -> (old module, names moved there from the old module)
MOVED = {
    "cbf_envs.vector_env": ("cbf_envs.vector", ["LassoVectorEnv"]),
    "cbf_envs.vector_tables": ("cbf_envs.vector", ["compile_tables"]),
    "shields.batch_csr": ("shields.batch_qp", [
        "to_csr", "_row_dot", "row_l1", "cand_residual", "csr_residual", "csr_prefilter"]),
    "shields.batch_tables": ("shields.batch_kernel", [
        "ShieldTables", "ShieldBatch", "compile_shield", "new_batch", "dense_rows"]),
}


@pytest.mark.parametrize("new", sorted(MOVED))
def test_moved_names_are_the_same_objects_at_the_old_path(new):
    old, names = MOVED[new]
    mnew, mold = importlib.import_module(new), importlib.import_module(old)
    for name in names:
        assert getattr(mnew, name) is getattr(mold, name), (new, name)


@pytest.mark.parametrize("mod", ["cbf_envs.vector", "shields.batch", "shields.batch_qp",
                                 "shields.batch_kernel", *sorted(MOVED)])
def test_every_public_name_is_importable(mod):
    m = importlib.import_module(mod)
    missing = [n for n in m.__all__ if not hasattr(m, n)]
    assert not missing


def test_old_public_names_are_still_listed():
    """The ``__all__`` of the split modules as before the split."""
    expect = {
        "cbf_envs.vector": {"LassoVectorEnv", "make_vector", "looped", "to_sb3",
                            "compile_tables"},
        "shields.batch_qp": {"to_csr", "dual_qp", "csr_residual", "cand_residual",
                             "csr_prefilter", "row_l1", "solve_dense", "QPScratch"},
        "shields.batch_kernel": {"ShieldTables", "ShieldBatch", "compile_shield", "new_batch",
                                 "shield_range", "run_shield", "dense_rows"},
    }
    for mod, names in expect.items():
        assert set(importlib.import_module(mod).__all__) == names, mod


def test_batched_shield_modules_import_neither_cbf_envs_nor_agents():
    mods = "shields.batch, shields.batch_qp, shields.batch_csr, shields.batch_kernel, " \
           "shields.batch_tables"
    code = (f"import sys, importlib\nfor m in '{mods}'.split(', '): importlib.import_module(m)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('cbf_envs', 'agents')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "[]"
