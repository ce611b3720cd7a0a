"""Shared test set-up: headless rendering everywhere."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame 'human' windows off-screen
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
