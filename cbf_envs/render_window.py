"""The ``human`` render mode of :class:`cbf_envs.render.Renderer`: frames shown in a
pygame window, headless-safe (a missing pygame or display warns once through
``gymnasium.logger`` and shows nothing; it never raises for that).
"""

from __future__ import annotations

import os
import sys

import numpy as np


class WindowMixin:
    """``show(frame)`` for a renderer with ``scenario``, ``_window`` (None until shown,
    False after a refusal), ``_clock`` and ``_warned`` (the messages already given).
    """

    def _warn_once(self, msg: str) -> None:
        if msg not in self._warned:
            self._warned.add(msg)
            from gymnasium import logger

            logger.warn(msg)

    def show(self, frame: np.ndarray, fps: float | None = None) -> None:
        """Show a frame in a window (``human`` render mode) with pygame.

        Headless, set ``SDL_VIDEODRIVER=dummy`` (as Gymnasium's own pygame envs need) to
        draw to an off-screen window. Without pygame, or on Linux without
        ``DISPLAY``/``WAYLAND_DISPLAY``/a dummy SDL driver, it warns once
        through ``gymnasium.logger`` and does nothing; it never raises for that.
        """
        if self._window is False:
            return
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        try:
            import pygame
        except ImportError:
            self._warn_once(
                "render_mode='human' needs pygame (pip install pygame); frames are not shown. "
                "Use render_mode='rgb_array' for images."
            )
            self._window = False
            return
        if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY")
            or os.environ.get("WAYLAND_DISPLAY")
            or os.environ.get("SDL_VIDEODRIVER") in ("dummy", "offscreen")
        ):
            self._warn_once(
                "render_mode='human': no display (DISPLAY is not set); frames are not shown. "
                "Use render_mode='rgb_array' for images."
            )
            self._window = False
            return
        img = np.asarray(frame, dtype=np.uint8)
        if self._window is None:
            try:
                pygame.display.init()  # not pygame.init(): no audio device needed
                self._window = pygame.display.set_mode((img.shape[1], img.shape[0]))
                pygame.display.set_caption(f"cbf-envs: {self.scenario.name}")
                self._clock = pygame.time.Clock()
            except pygame.error as e:
                self._warn_once(f"render_mode='human': cannot open a window ({e}); not shown")
                self._window = False
                return
        surf = pygame.surfarray.make_surface(np.transpose(img, (1, 0, 2)))
        self._window.blit(surf, (0, 0))
        pygame.event.pump()
        pygame.display.flip()
        if fps:
            self._clock.tick(fps)

