"""The lab renderer: one pyglet window per monitor, drawing the scenes of :mod:`hicdev.display.scene`.

pyglet (the optional extra ``hicdev[display]``) is pure Python on OpenGL
through ctypes: no compiled dependency, one window per monitor from its list
of screens, vsync'd flips. PsychoPy would bring wxPython, a pinned stack and
hundreds of megabytes for what is here a dot, a line and some text.

``headless=True`` opens an off-screen EGL context instead (pyglet's headless
option; Mesa's software renderer suffices), so the GL path is tested without a
display server; a lab PC opens real, full-screen windows.
"""

from __future__ import annotations

from hicdev.config import DisplayConfig
from hicdev.display.scene import Dot, Scene, Segment, Text


def _pyglet(headless: bool):
    try:
        import pyglet
    except ImportError:
        raise RuntimeError("the display window needs pyglet: pip install 'hicdev[display]' "
                           "(the headless renderer needs only Pillow)") from None
    if headless:
        pyglet.options["headless"] = True
    elif pyglet.options.get("headless"):
        raise RuntimeError("pyglet was already started headless in this process; a real window needs a new one")
    return pyglet


class WindowRenderer:
    """A window on monitor ``screen`` (index into pyglet's screens) drawing scenes; :meth:`flip` shows one."""

    def __init__(self, cfg: DisplayConfig, screen: int = 0, headless: bool = False) -> None:
        from hicdev.display.raster import size_px

        self.cfg = cfg
        pyglet = _pyglet(headless)
        self._pyglet = pyglet
        try:
            screens = pyglet.display.get_display().get_screens()
        except Exception as exc:  # pyglet raises its own per platform (no X server, no EGL)
            raise RuntimeError(f"cannot open a display window: {exc} (no display server? headless frames: "
                               "hicdev display show --png DIR)") from None
        if not 0 <= screen < len(screens):
            raise RuntimeError(f"display screen {screen} does not exist: this PC has {len(screens)} monitor(s)")
        width, height = size_px(cfg)
        fullscreen = cfg.fullscreen and not headless
        self.window = pyglet.window.Window(
            width=None if fullscreen else width, height=None if fullscreen else height,
            fullscreen=fullscreen, screen=screens[screen], vsync=not headless, visible=not headless,
            caption=f"hicdev participant display {screen}")
        self.size = (self.window.width, self.window.height)
        self._keep: list = []

    def _px(self, x: float, y: float) -> tuple[float, float]:
        # GL's origin is the bottom left, y up: metres from the centre map directly
        w, h = self.size
        return w / 2 + x * self.cfg.pixels_per_m, h / 2 + y * self.cfg.pixels_per_m

    def render(self, scene: Scene) -> None:
        pyglet, ppm = self._pyglet, self.cfg.pixels_per_m
        shapes, text = pyglet.shapes, pyglet.text
        self.window.switch_to()
        self.window.dispatch_events()
        pyglet.gl.glClearColor(*(c / 255 for c in scene.background), 1.0)
        self.window.clear()
        batch = pyglet.graphics.Batch()
        keep = []  # pyglet draws only shapes that are still referenced
        for s in scene.shapes:
            if isinstance(s, Segment):
                (x0, y0), (x1, y1) = self._px(*s.a), self._px(*s.b)
                keep.append(shapes.Line(x0, y0, x1, y1, thickness=max(1.0, s.width * ppm), color=s.color, batch=batch))
            elif isinstance(s, Dot):
                x, y = self._px(s.x, s.y)
                keep.append(shapes.Circle(x, y, s.radius * ppm, color=s.color, batch=batch))
            elif isinstance(s, Text):
                x, y = self._px(s.x, s.y)
                keep.append(text.Label(s.text, x=x, y=y, anchor_x="center", anchor_y="center",
                                       font_size=max(8, round(s.height * ppm * 0.75)), color=(*s.color, 255),
                                       batch=batch))
            else:
                raise TypeError(f"cannot draw {type(s).__name__}")
        batch.draw()
        self._keep = keep

    def flip(self) -> None:
        """Show the frame (waits for the monitor's vertical blank when vsync is on)."""
        self.window.flip()

    def pixels(self):
        """The drawn frame as (height, width, 3) uint8, top row first, like the raster image."""
        import numpy as np

        buf = self._pyglet.image.get_buffer_manager().get_color_buffer().get_image_data()
        data = np.frombuffer(buf.get_data("RGB", buf.width * 3), dtype=np.uint8)
        return data.reshape(buf.height, buf.width, 3)[::-1]

    def close(self) -> None:
        self.window.close()
