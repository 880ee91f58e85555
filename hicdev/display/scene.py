"""What a participant display shows, as shapes in screen metres: the same frame for every renderer.

Coordinates: metres on the physical screen, origin at its centre, y up. A
renderer (:mod:`hicdev.display.raster`, :mod:`hicdev.display.window`) maps them
to pixels with the rig file's ``display.pixels_per_m``.

The wrist scenes follow the thesis, section 5.4.2: a black background, a grey
dashed arc for the 1-DoF movement, a blue line cursor across the arc at the
wrist angle, the target as one red dot (clean) or a cloud of red dots (noisy),
the RMSE in degrees after a trial, a cue at block changes, and a yellow target
dot during EMG calibration. Angles are drawn 1:1 on the arc, measured from
vertical, positive to the right (assumed: the thesis gives no direction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

from hicdev.config import DisplayConfig

BLACK = (0, 0, 0)
GREY = (128, 128, 128)
BLUE = (0, 0, 255)
RED = (255, 0, 0)
YELLOW = (255, 255, 0)
WHITE = (255, 255, 255)
GREEN = (0, 200, 0)
TEAL = (0, 150, 150)

Color = tuple[int, int, int]
Point = tuple[float, float]


@dataclass(frozen=True)
class Dot:
    x: float
    y: float
    radius: float
    color: Color
    role: str


@dataclass(frozen=True)
class Segment:
    a: Point
    b: Point
    width: float       # m
    color: Color
    role: str


@dataclass(frozen=True)
class Text:
    x: float
    y: float
    text: str
    height: float      # m
    color: Color
    role: str


@dataclass(frozen=True)
class Scene:
    """One frame: a background and the shapes drawn on it in order."""

    background: Color
    shapes: tuple

    def of_role(self, role: str) -> list:
        return [s for s in self.shapes if s.role == role]


# --- the wrist rig -------------------------------------------------------------------------------------------

def pivot(cfg: DisplayConfig) -> Point:
    """The arc's centre: below the screen centre so that the arc's height is centred."""
    return 0.0, -cfg.arc_radius_m * (1 + math.cos(cfg.arc_span_rad)) / 2


def polar(cfg: DisplayConfig, radius: float, angle: float) -> Point:
    """A point at ``radius`` from the pivot, ``angle`` rad from vertical (positive to the right)."""
    px, py = pivot(cfg)
    return px + radius * math.sin(angle), py + radius * math.cos(angle)


@lru_cache(maxsize=16)
def _dashed_arc(cfg: DisplayConfig, dashes: int) -> tuple[Segment, ...]:
    return tuple(_arc_segments(cfg, dashes))


def dashed_arc(cfg: DisplayConfig, dashes: int = 24) -> list[Segment]:
    """The grey dashed arc: ``dashes`` dashes, each half of its share of the arc, drawn as chords of 4 pieces."""
    return list(_dashed_arc(cfg, dashes))


def _arc_segments(cfg: DisplayConfig, dashes: int) -> list[Segment]:
    span, out = cfg.arc_span_rad, []
    share = 2 * span / dashes
    width = max(2.0 / cfg.pixels_per_m, 0.001)
    for i in range(dashes):
        start = -span + i * share
        for j in range(4):
            a0, a1 = start + share / 2 * j / 4, start + share / 2 * (j + 1) / 4
            out.append(Segment(polar(cfg, cfg.arc_radius_m, a0), polar(cfg, cfg.arc_radius_m, a1), width, GREY, "arc"))
    return out


def cursor(cfg: DisplayConfig, angle: float, color: Color = BLUE) -> Segment:
    """The line cursor: radial, across the arc, at ``angle``."""
    half = cfg.cursor_length_m / 2
    return Segment(polar(cfg, cfg.arc_radius_m - half, angle), polar(cfg, cfg.arc_radius_m + half, angle),
                   max(3.0 / cfg.pixels_per_m, 0.0008), color, "cursor")


def wrist_scene(cfg: DisplayConfig, *, cursor_angle: float | None, dots: list[Point] = (),
                dot_color: Color = RED, dot_role: str = "target", texts: list[tuple[str, str]] = ()) -> Scene:
    """The wrist display: arc, the target dots (screen points), the cursor, then ``(role, text)`` lines."""
    shapes: list = dashed_arc(cfg)
    shapes += [Dot(x, y, cfg.dot_radius_m, dot_color, dot_role) for x, y in dots]
    if cursor_angle is not None:
        shapes.append(cursor(cfg, cursor_angle))
    for i, (role, text) in enumerate(texts):
        shapes.append(Text(0.0, cfg.screen_size_m[1] / 2 - 2 * cfg.text_height_m * (i + 1), text,
                           cfg.text_height_m, WHITE, role))
    return Scene(BLACK, tuple(shapes))


# --- the linear-axes rig -------------------------------------------------------------------------------------

def to_screen(cfg: DisplayConfig, workspace, point: tuple[float, float]) -> Point:
    """Rig coordinates (x1, x2 in m) to screen metres: the workspace's centre at the screen's centre, scaled."""
    (lo1, hi1), (lo2, hi2) = workspace
    return ((point[0] - (lo1 + hi1) / 2) * cfg.workspace_scale, (point[1] - (lo2 + hi2) / 2) * cfg.workspace_scale)


def axes_scene(cfg: DisplayConfig, workspace, *, cart: tuple[float, float] | None,
               goals: list[tuple[float, float, float]] = (), reference: list[tuple[float, float]] = (),
               texts: list[tuple[str, str]] = ()) -> Scene:
    """The linear-axes display: the workspace boundary box, the reference path, goal targets
    ``(x1, x2, radius)`` in rig metres, the cart dot, then text lines."""
    (lo1, hi1), (lo2, hi2) = workspace
    corners = [to_screen(cfg, workspace, c) for c in ((lo1, lo2), (hi1, lo2), (hi1, hi2), (lo1, hi2))]
    width = max(2.0 / cfg.pixels_per_m, 0.001)
    shapes: list = [Segment(corners[i], corners[(i + 1) % 4], width, GREY, "workspace") for i in range(4)]
    path = [to_screen(cfg, workspace, p) for p in reference]
    shapes += [Segment(path[i], path[i + 1], width, TEAL, "reference") for i in range(len(path) - 1)]
    for g1, g2, radius in goals:
        x, y = to_screen(cfg, workspace, (g1, g2))
        shapes.append(Dot(x, y, max(radius * cfg.workspace_scale, cfg.dot_radius_m), GREEN, "goal"))
    if cart is not None:
        x, y = to_screen(cfg, workspace, cart)
        shapes.append(Dot(x, y, cfg.dot_radius_m * 1.5, BLUE, "cart"))
    for i, (role, text) in enumerate(texts):
        shapes.append(Text(0.0, cfg.screen_size_m[1] / 2 - 2 * cfg.text_height_m * (i + 1), text,
                           cfg.text_height_m, WHITE, role))
    return Scene(BLACK, tuple(shapes))
