"""``cbf-envs export S --robotarium DIR``: a Robotarium submission of the project's controller.

The bundle is one self-contained file, ``DIR/main.py``, in the shape of the
Robotarium's examples::

    r = robotarium.Robotarium(number_of_robots=N, show_figure=..., initial_conditions=...,
                              sim_in_real_time=...)
    x = r.get_poses(); r.step()
    for k in range(STEPS):
        x = r.get_poses()
        dxu = controller(x)                      # the project's policy (+ shield)
        r.set_velocities(np.arange(N), dxu)
        r.step()
    r.call_at_scripts_end()

It runs with rps and its own dependencies only (numpy, scipy, matplotlib, cvxopt): the
controller is :class:`agents.rps_controller.RpsController`, and main.py carries the
*source files* of it and of every project module it imports (found by following the
imports, :func:`vendored_modules`), loaded from memory by a small import hook, with the
kernels run as Python (no numba: ``NUMBA_DISABLE_JIT=1``) and the QPs solved by cvxopt
(:class:`~agents.rps_controller.CvxoptSolver`: no DAQP). The scenario travels as the
data of its TOML file, a trained SB3 model (``--policy MODEL.zip``) as the numpy
weights of its deterministic actor (no torch). So nothing is rewritten: the bundle runs
the modules the project runs, and ``tests/test_robotarium.py`` checks that it returns
the same velocities as the project's env on the same poses.

The bundle always uses the Robotarium's input limits (``limits = "robotarium"``, see
:mod:`shields.dynamics`): a submission with errors is rejected.

``DIR/README.md`` lists the vendored modules with the SHA-256 of each source and says
what to upload (main.py alone).
"""

from __future__ import annotations

import ast
import base64
import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np

__all__ = ["export_robotarium", "vendored_modules", "mlp_from_model", "FORBIDDEN"]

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


def mlp_from_model(model):
    """The deterministic actor of an SB3 PPO or SAC ``MlpPolicy`` as an
    :class:`~agents.rps_controller.MLP` (numpy float32 weights).
    """
    import torch.nn as nn

    from agents.rps_controller import MLP

    pol = model.policy
    name = type(model).__name__
    if name == "PPO":
        fe = getattr(pol, "pi_features_extractor", pol.features_extractor)
        seq, head, squash = list(pol.mlp_extractor.policy_net), pol.action_net, False
    elif name == "SAC":
        fe = pol.actor.features_extractor
        seq, head, squash = list(pol.actor.latent_pi), pol.actor.mu, True
    else:
        raise ValueError(f"export takes PPO or SAC models, got {name}")
    if type(fe).__name__ != "FlattenExtractor":
        raise ValueError(
            f"export takes MlpPolicy models (FlattenExtractor), got {type(fe).__name__}"
        )
    acts = {nn.Tanh: "tanh", nn.ReLU: "relu"}
    layers = []
    for m in seq + [head]:
        if isinstance(m, nn.Linear):
            layers.append([m.weight.detach().cpu().numpy(), m.bias.detach().cpu().numpy(), ""])
        elif type(m) in acts and layers:
            layers[-1][2] = acts[type(m)]
        else:
            raise ValueError(f"export cannot translate the layer {m!r} of the policy")
    return MLP([tuple(lay) for lay in layers], squash=squash)


_MAIN = '''\
"""Robotarium submission: {title}.

Generated by `{command}` (cbf-envs {version}).
Runs with rps alone (numpy, scipy, matplotlib, cvxopt). The controller is the project's
own code, vendored below as source (module list and SHA-256 in README.md): the
kernels run as Python (no numba, NUMBA_DISABLE_JIT=1) and the QPs are solved by cvxopt.
Upload this one file to the Robotarium.
"""

import base64
import importlib.abc
import importlib.util
import io
import json
import os
import sys

import numpy as np

os.environ.setdefault("NUMBA_DISABLE_JIT", "1")

import rps.robotarium as robotarium  # noqa: E402

# -- the experiment ------------------------------------------------------------------
N = {n}
STEPS = {steps}
POLICY = {policy!r}
RESIDUAL = {residual!r}
SHIELD = {shield!r}
SHOW_FIGURE = os.environ.get("CBF_ENVS_SHOW_FIGURE", "0") == "1"
SIM_IN_REAL_TIME = os.environ.get("CBF_ENVS_REAL_TIME", "0") == "1"
initial_conditions = np.array({x0})

# -- the vendored project modules (loaded from these strings) --------------------------
_SOURCES = {sources}
_PACKAGES = {packages!r}
_SCENARIO = json.loads({scenario!r})
_WEIGHTS = {weights!r}


class _Vendored(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports the modules of _SOURCES from memory (ahead of any installed copy)."""

    def find_spec(self, name, path=None, target=None):
        if name not in _SOURCES:
            return None
        return importlib.util.spec_from_loader(name, self, origin="main.py",
                                               is_package=name in _PACKAGES)

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        name = module.__name__
        exec(compile(_SOURCES[name], "<main.py:" + name + ">", "exec"), module.__dict__)


sys.meta_path.insert(0, _Vendored())

from agents.rps_controller import MLP, CvxoptSolver, RpsController  # noqa: E402
from cbf_envs.scenario import scenario_from_dict  # noqa: E402

scenario = scenario_from_dict(_SCENARIO, source={name!r})
mlp = MLP.load(io.BytesIO(base64.b64decode(_WEIGHTS))) if _WEIGHTS else None
controller = RpsController(scenario, policy=POLICY, shield=SHIELD, solver=CvxoptSolver(),
                           mlp=mlp, residual=RESIDUAL)


def make_robotarium(show_figure):
    try:
        return robotarium.Robotarium(number_of_robots=N, show_figure=show_figure,
                                     initial_conditions=initial_conditions.copy(),
                                     sim_in_real_time=SIM_IN_REAL_TIME)
    except TypeError:
        if not show_figure:
            raise
        # rps 0.0.0 draws with RegularPolygon(xy, 4, r, angle, ...), which current
        # matplotlib refuses (radius and orientation are keyword-only); run without it.
        print("note: rps cannot draw with this matplotlib; running with show_figure=False")
        return make_robotarium(False)


r = make_robotarium(SHOW_FIGURE)
x = r.get_poses()
r.step()

task = controller.sim.task
prefix_step = None
for k in range(STEPS):
    x = r.get_poses()
    dxu = controller(x)
    if prefix_step is None and task.prefix_done:
        prefix_step = k
    r.set_velocities(np.arange(N), dxu)
    r.step()

counts = getattr(r, "_errors", {{}})  # (rps: cumulative iterations with each error)
errors = {{kind: int(counts.get(kind, 0)) for kind in ("actuator", "collision", "boundary")}}
print("cbf-envs: " + json.dumps({{"steps": STEPS, "stage": int(task.index),
                                  "prefix_done_step": prefix_step,
                                  "cycles": int(task.cycles), "robotarium_errors": errors}}))
r.call_at_scripts_end()
'''


def export_robotarium(
    scenario: str,
    out_dir: str | Path,
    policy: str = "baseline",
    shield: bool = False,
    steps: int | None = None,
    force: bool = False,
) -> Path:
    """Write the Robotarium submission of ``policy`` (+ ``shield``) on ``scenario`` into
    ``out_dir`` (``main.py``, ``README.md``); return the path of ``main.py``.

    ``policy``: ``"baseline"`` (Algorithm 2), ``"greedy"``, ``"greedy-preposition"``
    or a path to an SB3 (residual or plain, :mod:`agents.residual`)
    ``MODEL.zip`` (PPO or SAC ``MlpPolicy``). ``steps``: control periods (default the
    scenario's ``max_steps``). An existing non-empty ``out_dir`` is refused unless
    ``force``.
    """
    from cbf_envs.robotarium import check_scenario, with_robotarium_limits
    from cbf_envs.scenario import load_scenario

    sc = load_scenario(scenario)
    check_scenario(sc)
    sc = with_robotarium_limits(sc)  # a submission keeps the testbed's limits
    steps = sc.max_steps if steps is None else int(steps)
    if steps <= 0:
        raise ValueError(f"steps must be a positive number of control periods, got {steps}")
    weights, kind, residual = "", policy, None
    if policy.endswith(".zip"):
        if not Path(policy).exists():
            raise ValueError(f"no model file {policy!r}")
        from agents.evaluate import load_model
        from agents.residual import residual_of

        model = load_model(policy)
        residual = residual_of(model, policy)  # a residual model adds its nominal
        from cbf_envs.env import LassoEnv

        want = LassoEnv(sc, plant="exact").observation_space.shape
        if model.observation_space.shape != want:
            raise ValueError(f"model {policy} expects observations of shape "
                             f"{model.observation_space.shape}, scenario {sc.name} gives {want}")
        buf = io.BytesIO()
        mlp_from_model(model).save(buf)
        weights, kind = base64.b64encode(buf.getvalue()).decode("ascii"), "mlp"
    elif policy not in ("baseline", "greedy", "greedy-preposition"):
        raise ValueError("export takes --policy baseline, greedy, greedy-preposition or "
                         f"MODEL.zip, got {policy!r}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{str(out)!r} exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not force:
        raise ValueError(f"{str(out)!r} is not empty; pass --force to overwrite its main.py")
    out.mkdir(parents=True, exist_ok=True)
    data = _scenario_data(sc)
    sources = vendored_modules()
    command = (f"cbf-envs export {scenario} --robotarium {out_dir} --policy {policy}"
               + (" --shield" if shield else "") + f" --steps {steps}")
    import cbf_envs

    src_lines = "{\n" + "".join(f"    {k!r}: {v!r},\n" for k, v in sources.items()) + "}"
    text = _MAIN.format(
        title=f"{sc.name}, policy {policy}{' + shield' if shield else ''}",
        command=command, version=getattr(cbf_envs, "__version__", "?"), n=sc.n, steps=steps,
        policy=kind, residual=residual, shield=bool(shield),
        x0=np.asarray(sc.initial_state()).T.tolist(),
        sources=src_lines, packages=_packages(sources), scenario=json.dumps(data),
        weights=weights,
        name=f"{sc.name}.toml",
    )
    main = out / "main.py"
    main.write_text(text)
    (out / "README.md").write_text(_readme(sc, command, sources, steps))
    return main


def _packages(sources: dict[str, str]) -> tuple[str, ...]:
    """The vendored names that are packages (the top ones and any subpackage, e.g.
    ``cbf_envs.shapes``), so that the bundle's import hook lets them hold submodules.
    """
    root = _root()
    sub = tuple(n for n in sources if n not in _PACKAGES
                and (f := _module_file(root, n)) is not None and f.name == "__init__.py")
    return _PACKAGES + sub


def _scenario_data(sc) -> dict:
    """The scenario's TOML data (its file's text, parsed), without a QP backend name
    (the bundle solves with cvxopt) and without ``plant``, with ``sc``'s ``limits``.
    """
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    from importlib import resources

    src = sc.source
    if src.startswith("builtin:"):
        text = (resources.files("cbf_envs") / "scenarios" / f"{src[8:]}.toml").read_text()
    else:
        text = Path(src).read_text()
    data = tomllib.loads(text)
    data.get("cbf", {}).pop("solver", None)
    data.pop("plant", None)
    if getattr(sc, "limits", None) is not None:
        data["limits"] = sc.limits
    return data


def _readme(sc, command: str, sources: dict[str, str], steps: int) -> str:
    rows = "\n".join(
        f"| {name} | {hashlib.sha256(src.encode()).hexdigest()[:16]} |"
        for name, src in sources.items()
    )
    return f"""# Robotarium submission: {sc.name}

Generated by `{command}`.

**Upload `main.py`** (it is the whole experiment: {sc.n} robots, {steps} control periods of
{sc.dt} s = {steps * sc.dt:.0f} s). Check it first with the Robotarium simulator:

    pip install robotarium-python-simulator
    python main.py

It prints a `cbf-envs: {{...}}` line (task stage, prefix step, suffix cycles, rps's error
counts) and rps's own report; a submission with errors is rejected.
`CBF_ENVS_SHOW_FIGURE=1` draws the robots (rps 0.0.0 cannot draw on current matplotlib;
main.py then runs without the figure), `CBF_ENVS_REAL_TIME=1` paces it at 0.033 s a step.

Vendored project modules (the source of each is inside main.py; SHA-256, first 16 hex):

| module | sha256 |
|---|---|
{rows}
"""
