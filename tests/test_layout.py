"""The code reads as steps: no module of the three packages over ``MAX_LINES`` lines and
no function over ``MAX_FUNC`` lines (issue 16's rule of thumb, checked so that it keeps
holding). A function's length counts from its first statement after the docstring: a
long ``Parameters`` section is documentation, not steps.

A module or function that must grow past these splits where a concept ends; there is
no list of exceptions here on purpose.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cbf_envs", "shields", "agents")
MAX_LINES = 420
MAX_FUNC = 60


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def _code_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    body = node.body
    doc = (isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
           and isinstance(body[0].value.value, str))
    start = body[1].lineno if doc and len(body) > 1 else node.lineno
    return node.end_lineno - start + 1


def test_the_packages_have_sources():
    assert len(_sources()) > 50


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_module_and_function_sizes(path: Path):
    text = path.read_text()
    n = text.count("\n")
    assert n <= MAX_LINES, f"{path.relative_to(ROOT)} has {n} lines (> {MAX_LINES}): split it"
    long = [f"{node.name} ({_code_lines(node)} lines from line {node.lineno})"
            for node in ast.walk(ast.parse(text))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and _code_lines(node) > MAX_FUNC]
    assert not long, f"{path.relative_to(ROOT)}: functions over {MAX_FUNC} lines: {long}"
