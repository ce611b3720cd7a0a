"""The split of the long modules (issue 16 point 5) of ``shields`` and of the batched env
and shield: files end where a concept ends, every name stays where callers import it
from, old pickles still load, ``shields`` imports neither ``cbf_envs`` nor ``agents``.
"""

import importlib
import pathlib
import pickle
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# new module -> (old module, names moved there from the old module)
MOVED = {
    "shields.dynkernels": ("shields.jit", [
        "head_write", "head_gauge", "_gauge", "gauges", "clip_saturate", "nid_points",
        "unicycle_advance", "goal_reach"]),
    "shields.fillkernels": ("shields.jit", [
        "FillTables", "_fill_shield", "shield_fill_table", "zcbf_rhs", "BodyRows",
        "fill_body", "body_fill", "head_fill", "_class_k"]),
    "shields.qpkernels": ("shields.jit", ["residual", "prefilter", "all_finite"]),
    "shields.regionbarriers": ("shields.barriers", ["Disc", "Ellipse", "Halfplane", "Arena"]),
    "shields.pairbarriers": ("shields.barriers", ["Connectivity", "PairDistance"]),
    "shields.problemsetup": ("shields.problem", ["BODY_WEIGHT"]),
    "shields.backends": ("shields.solvers", [
        "_Daqp", "_Piqp", "_QPSolvers", "_QPSOLVERS_KW", "_QPSOLVERS_PROOF",
        "_quadprog_proof", "_piqp_proof"]),
    "shields.shieldtypes": ("shields.shield", [
        "TIMING_KEYS", "_ATOMIC", "InfoDict", "SafetyTerm", "GoalSpec", "StepContext",
        "_new_context", "ShieldResult", "alpha_dt_error"]),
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


@pytest.mark.parametrize("mod", ["shields.jit", "shields.barriers", "shields.problem",
                                 "shields.solvers", "shields.shield", "cbf_envs.vector",
                                 "shields.batch", "shields.batch_qp", "shields.batch_kernel",
                                 *sorted(MOVED)])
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


def test_problem_setup_is_a_base_of_problem():
    from shields.problem import Problem
    from shields.problemsetup import ProblemSetup

    assert issubclass(Problem, ProblemSetup)
    assert Problem.__module__ == "shields.problem"  # (its pickle path is unchanged)


def _old_path_pickle(obj, old: str) -> bytes:
    """``obj`` pickled as if its class still lived in ``old`` (a pickle of the old code)."""
    data = pickle.dumps(obj, protocol=0)
    new = type(obj).__module__.encode()
    assert b"c" + new + b"\n" in data
    return data.replace(b"c" + new + b"\n", b"c" + old.encode() + b"\n")


def test_pickles_of_the_old_module_paths_still_load():
    from shields.barriers import Connectivity, Disc, Ellipse, PairDistance
    from shields.shield import GoalSpec, SafetyTerm

    P = np.array([[0.3, 0.1], [-0.4, 0.2]])
    for obj, old in [
        (Disc(0, [1.0, 2.0], 0.5), "shields.barriers"),
        (Ellipse(1, [0.0, 0.0], [1.0, 0.5], 0.3), "shields.barriers"),
        (PairDistance(np.array([[0, 1]]), 0.2), "shields.barriers"),
        (Connectivity(0, 1, 0.1, 0.5), "shields.barriers"),
    ]:
        back = pickle.loads(_old_path_pickle(obj, old))
        assert type(back) is type(obj)
        np.testing.assert_array_equal(back.evaluate(P)[0], obj.evaluate(P)[0])
    term = pickle.loads(_old_path_pickle(SafetyTerm(Disc(0, [0.0, 0.0], 1.0), 2.0),
                                         "shields.shield"))
    assert type(term) is SafetyTerm and term.weight == 2.0
    goal = pickle.loads(_old_path_pickle(GoalSpec([Disc(0, [0.0, 0.0], 1.0)], 0.2),
                                         "shields.shield"))
    assert type(goal) is GoalSpec and goal.gamma == 0.2


def test_shields_still_imports_neither_cbf_envs_nor_agents():
    mods = ", ".join(["shields", "shields.shield", "shields.batch", "shields.batch_qp",
                      "shields.batch_kernel", *sorted(m for m in MOVED if m.startswith("shields"))])
    code = (f"import sys, importlib\nfor m in '{mods}'.split(', '): importlib.import_module(m)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('cbf_envs', 'agents')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "[]"
