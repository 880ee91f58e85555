"""The headless renderer: a scene to an RGB image with Pillow, no display server and no GL.

Used by tests and wherever frames are wanted as pictures; it draws the same
:class:`~hicdev.display.scene.Scene` the window draws.
"""

from __future__ import annotations

from functools import lru_cache

from PIL import Image, ImageDraw, ImageFont

from hicdev.config import DisplayConfig
from hicdev.display.scene import Dot, Scene, Segment, Text


def size_px(cfg: DisplayConfig) -> tuple[int, int]:
    """The screen in pixels: its physical size times pixels per metre."""
    return round(cfg.screen_size_m[0] * cfg.pixels_per_m), round(cfg.screen_size_m[1] * cfg.pixels_per_m)


def to_px(cfg: DisplayConfig, x: float, y: float) -> tuple[float, float]:
    """Screen metres (origin centre, y up) to image coordinates (origin at the top left corner, y down;
    pixel (i, j) covers [i, i + 1) x [j, j + 1))."""
    w, h = size_px(cfg)
    return w / 2 + x * cfg.pixels_per_m, h / 2 - y * cfg.pixels_per_m


@lru_cache(maxsize=8)
def _font(px: int) -> ImageFont.ImageFont:
    return ImageFont.load_default(size=px)


class RasterRenderer:
    """Draws scenes into a Pillow image; :attr:`image` is the last frame."""

    def __init__(self, cfg: DisplayConfig) -> None:
        self.cfg = cfg
        self.image: Image.Image | None = None

    def render(self, scene: Scene) -> None:
        cfg, ppm = self.cfg, self.cfg.pixels_per_m

        def px(x, y):  # Pillow addresses pixel centres: pixel i covers [i - 0.5, i + 0.5)
            u, v = to_px(cfg, x, y)
            return u - 0.5, v - 0.5

        img = Image.new("RGB", size_px(cfg), scene.background)
        draw = ImageDraw.Draw(img)
        for s in scene.shapes:
            if isinstance(s, Segment):
                draw.line([px(*s.a), px(*s.b)], fill=s.color, width=max(1, round(s.width * ppm)))
            elif isinstance(s, Dot):
                x, y = px(s.x, s.y)
                r = s.radius * ppm
                draw.ellipse([x - r, y - r, x + r, y + r], fill=s.color)
            elif isinstance(s, Text):
                x, y = px(s.x, s.y)
                draw.text((x, y), s.text, fill=s.color, font=_font(max(8, round(s.height * ppm))), anchor="mm")
            else:
                raise TypeError(f"cannot draw {type(s).__name__}")
        self.image = img

    def flip(self) -> None:
        """Nothing to show: the frame is in :attr:`image`."""

    def close(self) -> None:
        self.image = None
