"""Shared test set-up: headless rendering everywhere."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame 'human' windows off-screen
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import pytest  # noqa: E402


@pytest.fixture(params=["jit", "numpy"])
def kernels(request, monkeypatch):
    """Run a test with the compiled kernels of ``shields.jit`` and with the same kernels
    run as Python (objects read ``shields.jit.ENABLED`` when they are built: a RowSet
    built with it False calls its kernels' ``py_func``; there are no numpy twins)."""
    import shields.jit

    if request.param == "jit" and not shields.jit.ENABLED:
        pytest.skip("compiled kernels are off (NUMBA_DISABLE_JIT=1 or numba missing)")
    if request.param == "numpy":
        monkeypatch.setattr(shields.jit, "ENABLED", False)
    return request.param
