import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cbf_envs.plot import plot_run
from cbf_envs.render import Renderer
from cbf_envs.scenario import builtin_scenarios, load_scenario, scenario_from_dict
from cbf_envs.task import Task


def _rotated_ellipse_scenario(angle: float):
    return scenario_from_dict(
        {
            "name": "tilted",
            "dynamics": "unicycle",
            "arena": [-1.0, 1.0, -1.0, 1.0],
            "spec": "F r1.A & G !r1.O",
            "robots": [{"name": "r1", "start": [-0.8, -0.8, 0.0]}],
            "regions": {
                "A": {"shape": "disc", "center": [0.7, 0.7], "radius": 0.15},
                "O": {"shape": "ellipse", "center": [0.0, 0.0], "axes": [0.6, 0.1],
                      "angle": angle},
            },
        }
    )


@pytest.fixture
def surveillance():
    return load_scenario("surveillance")


@pytest.mark.parametrize("name", builtin_scenarios())
def test_renderer_frame_shape_dtype(name):
    sc = load_scenario(name)
    task = Task(sc)
    r = Renderer(sc)
    x = sc.initial_state()
    img = r.frame(x, [sc.make_dynamics().point(x)], 0, task)
    assert img.shape == (400, 640, 3)
    assert img.dtype == np.uint8
    assert img.flags.c_contiguous
    r.close()


@pytest.mark.parametrize("size", [(320, 200), (641, 333)])
def test_renderer_frame_size(surveillance, size):
    r = Renderer(surveillance, size=size)
    img = r.frame(surveillance.initial_state(), [], 0, Task(surveillance))
    assert img.shape == (size[1], size[0], 3)
    r.close()


def test_renderer_frame_changes_when_robots_move(surveillance):
    task = Task(surveillance)
    r = Renderer(surveillance)
    x0 = surveillance.initial_state()
    a = r.frame(x0, [x0[:, :2]], 0, task)
    x1 = x0.copy()
    x1[:, 0] += 0.2
    x1[:, 2] += 0.5
    b = r.frame(x1, [x0[:, :2], x1[:, :2]], 0, task)
    assert np.abs(a.astype(int) - b.astype(int)).sum() > 0
    # the same state again gives the same image (the background is restored each frame)
    c = r.frame(x0, [x0[:, :2]], 0, task)
    np.testing.assert_array_equal(a, c)
    r.close()


def test_renderer_frame_changes_with_stage(surveillance):
    task = Task(surveillance)
    r = Renderer(surveillance)
    x0 = surveillance.initial_state()
    a = r.frame(x0, [], 0, task)
    b = r.frame(x0, [], 3, task)
    assert not np.array_equal(a, b)
    r.close()


def _redness(img, rc, k=4):
    r, c = rc
    win = img[r - k:r + k + 1, c - k:c + k + 1].astype(float)
    return float(win[..., 0].mean() - win[..., 1].mean())


def test_renderer_rotated_ellipse():
    # O is the unsafe set of R1; it is tinted red. Lying (angle 0) it covers (0.45, 0),
    # standing (angle pi/2) it covers (0, 0.45) instead.
    for angle, inside, outside in ((0.0, (0.45, 0.0), (0.0, 0.45)),
                                   (np.pi / 2, (0.0, 0.45), (0.45, 0.0))):
        sc = _rotated_ellipse_scenario(angle)
        r = Renderer(sc, size=(400, 400))
        img = r.frame(sc.initial_state(), [], 0, Task(sc))
        assert _redness(img, r.pixel(*inside)) > 10
        assert _redness(img, r.pixel(*outside)) < 2
        r.close()


def test_renderer_close_refuses_frames(surveillance):
    r = Renderer(surveillance)
    r.close()
    r.close()  # idempotent
    with pytest.raises(RuntimeError, match="after close"):
        r.frame(surveillance.initial_state(), [], 0, Task(surveillance))


def test_renderer_bad_arguments(surveillance):
    with pytest.raises(ValueError, match="render size"):
        Renderer(surveillance, size=(10, 10))
    r = Renderer(surveillance)
    with pytest.raises(ValueError, match="stage 99 out of range"):
        r.frame(surveillance.initial_state(), [], 99, Task(surveillance))
    r.close()


def test_renderer_show_headless_warns_once(surveillance, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    r = Renderer(surveillance)
    img = r.frame(surveillance.initial_state(), [], 0, Task(surveillance))
    if sys.platform.startswith("linux"):
        with pytest.warns(UserWarning, match="not shown"):
            r.show(img)
    else:  # pragma: no cover
        r.show(img)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r.show(img)  # second call: silent
    r.close()


def test_renderer_show_draws_offscreen_with_dummy_sdl_driver(surveillance, monkeypatch):
    pytest.importorskip("pygame")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    import warnings

    r = Renderer(surveillance)
    img = r.frame(surveillance.initial_state(), [], 0, Task(surveillance))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r.show(img)
        r.show(img)
    assert r._window not in (None, False)
    r.close()


def test_renderer_headless_subprocess_without_display():
    code = textwrap.dedent(
        """
        import sys
        from cbf_envs.render import Renderer
        from cbf_envs.scenario import load_scenario
        from cbf_envs.task import Task
        sc = load_scenario("surveillance")
        r = Renderer(sc)
        img = r.frame(sc.initial_state(), [], 0, Task(sc))
        r.close()
        assert "matplotlib.pyplot" not in sys.modules, "render imported pyplot"
        print(img.shape, img.dtype)
        """
    )
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MPLBACKEND")}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(400, 640, 3) uint8"


@pytest.fixture(scope="module")
def surveillance_run():
    from agents.lasso_qp import LassoQPController
    from cbf_envs.sim import Simulation

    sc = load_scenario("surveillance")
    sim = Simulation(sc)
    ctl = LassoQPController(sim)
    for _ in range(200):
        sim.step(ctl.control())
    return sc, sim.trajectory()


def _is_png(path) -> bool:
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_plot_run_writes_png(surveillance_run, tmp_path):
    sc, traj = surveillance_run
    out = plot_run(sc, traj, None, tmp_path / "run.png")
    assert out == tmp_path / "run.png"
    assert out.stat().st_size > 10_000
    assert _is_png(out)


def test_plot_run_given_values_and_npz(surveillance_run, tmp_path):
    sc, traj = surveillance_run
    np.savez(tmp_path / "run.npz", **traj)
    loaded = dict(np.load(tmp_path / "run.npz"))
    T = len(loaded["t"])
    values = {"conn": np.linspace(1.0, -0.1, T)}
    out = plot_run(sc, loaded, values, str(tmp_path / "given.png"), lasso=sc.lasso())
    assert _is_png(out) and out.stat().st_size > 0


def test_plot_run_rejects_wrong_shape(surveillance_run, tmp_path):
    sc, traj = surveillance_run
    bad = dict(traj, positions=traj["positions"][:, :2])
    with pytest.raises(ValueError, match=r"shape \(T, 3, 2\)"):
        plot_run(sc, bad, None, tmp_path / "x.png")
