"""Which project modules a Robotarium bundle vendors (:func:`vendored_modules`): every
import followed from the controller's modules within ``cbf_envs``, ``shields`` and
``agents``, refusing a module that imports one of :data:`FORBIDDEN` at module level.
"""

from __future__ import annotations

import ast
from pathlib import Path

_PACKAGES = ("cbf_envs", "shields", "agents")
_SEEDS = ("agents.rps_controller", "agents.greedy", "cbf_envs.observation", "cbf_envs.sim")
#: Modules a bundle may not import at module level (rps's dependencies only).
FORBIDDEN = ("numba", "daqp", "piqp", "qpsolvers", "gymnasium", "pettingzoo", "torch",
             "stable_baselines3", "pygame", "imageio")


def _root() -> Path:
    """The directory holding the packages ``cbf_envs``, ``shields``, ``agents``."""
    import cbf_envs.sim

    return Path(cbf_envs.sim.__file__).resolve().parent.parent


def _module_file(root: Path, name: str) -> Path | None:
    p = root.joinpath(*name.split("."))
    if (p / "__init__.py").exists():
        return p / "__init__.py"
    f = p.with_suffix(".py")
    return f if f.exists() else None


def _imports(tree: ast.AST) -> list[tuple[str, bool]]:
    """``(module, at_module_level)`` of every import in ``tree`` (absolute names; for
    ``from pkg import name`` both ``pkg`` and ``pkg.name``).
    """
    out = []
    top = set()
    for node in tree.body:  # module level, also inside a module-level if/try
        for sub in ast.walk(node) if not isinstance(node, (ast.FunctionDef, ast.ClassDef,
                                                           ast.AsyncFunctionDef)) else ():
            top.add(id(sub))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, id(node) in top))
            out += [(f"{node.module}.{a.name}", id(node) in top) for a in node.names]
    return out


def vendored_modules(seeds=_SEEDS) -> dict[str, str]:
    """The project modules (name -> source) the bundle's controller imports.

    Follows every import (also those inside functions) from ``seeds`` within
    ``cbf_envs``, ``shields`` and ``agents``; the packages' ``__init__`` are replaced by
    empty ones (the real ones import gymnasium). Raises ValueError if a module imports
    one of :data:`FORBIDDEN` at module level.
    """
    root = _root()
    todo, seen, out = list(seeds), set(), {}
    while todo:
        name = todo.pop()
        if name in seen or name.split(".")[0] not in _PACKAGES or name in _PACKAGES:
            continue
        seen.add(name)
        f = _module_file(root, name)
        if f is None:  # `from pkg import function` names no module
            continue
        src = f.read_text()
        for mod, top in _imports(ast.parse(src, str(f))):
            if top and mod.split(".")[0] in FORBIDDEN:
                raise ValueError(
                    f"{name} imports {mod} at module level; a Robotarium bundle can only "
                    "use rps and its dependencies (numpy, scipy, matplotlib, cvxopt)"
                )
            todo.append(mod)
        out[name] = src
    for pkg in _PACKAGES:
        out[pkg] = f'"""{pkg} (vendored into a Robotarium bundle: submodules only)."""\n'
    return dict(sorted(out.items()))


def _packages(sources: dict[str, str]) -> tuple[str, ...]:
    """The vendored names that are packages (the top ones and any subpackage, e.g.
    ``cbf_envs.shapes``), so that the bundle's import hook lets them hold submodules.
    """
    root = _root()
    sub = tuple(n for n in sources if n not in _PACKAGES
                and (f := _module_file(root, n)) is not None and f.name == "__init__.py")
    return _PACKAGES + sub
