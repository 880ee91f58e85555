"""What a participant display frame costs (issue 11 item 2).

    .venv/bin/python bench/bench_display.py [--frames 300] [--window]

Draws the noisy wrist scenario (arc, cursor, eight moving dots) at the rig
file's default geometry (1920 x 1081 px) and reports the measured frame times
(FrameRecord.frame_time_s: building the scene, drawing, flipping) of the
headless Pillow raster, of the record-only renderer (what a lockstep session
pays per frame: the scene and its record, no pixels) and, with --window, of the pyglet renderer on an
off-screen EGL context (Mesa's software GL here; a lab PC's GPU is faster and
flips on vsync). Segments alternate between the renderers so that machine
load hits both alike.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from hicdev.config import DisplayConfig
from hicdev.display import RecordOnlyRenderer, WristDisplay


def frames(display: WristDisplay, n: int, start: int) -> list[float]:
    out = []
    for k in range(start, start + n):
        t = k / 60
        target = 0.3229 * math.sin(0.6464 * math.pi * t) * math.sin(0.3478 * math.pi * t)
        out.append(display.draw(t, angle=0.9 * target, target=target).frame_time_s)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--window", action="store_true", help="also the pyglet renderer, headless (EGL)")
    args = ap.parse_args()
    cfg = DisplayConfig()
    displays = {"raster": WristDisplay(cfg, seed=1),
                "record only (lockstep)": WristDisplay(cfg, seed=1, renderer=RecordOnlyRenderer())}
    if args.window:
        from hicdev.display.window import WindowRenderer

        displays["pyglet (EGL, software)"] = WristDisplay(cfg, seed=1, renderer=WindowRenderer(cfg, headless=True))
    for d in displays.values():
        d.trial_start(0.0, "noisy")
    times = {name: [] for name in displays}
    segment = 50
    for start in range(0, args.frames, segment):
        for name, d in displays.items():
            times[name] += frames(d, min(segment, args.frames - start), start)
    print(f"# {args.frames} frames of the noisy scenario at {cfg.screen_size_m} m x {cfg.pixels_per_m} px/m")
    for name, ts in times.items():
        ts = np.array(ts[5:]) * 1e3
        print(f"{name}: frame time median {np.median(ts):.2f} ms, 95th percentile {np.percentile(ts, 95):.2f} ms "
              f"(budget at {cfg.frame_rate_hz:.0f} Hz: {1e3 / cfg.frame_rate_hz:.1f} ms)")


if __name__ == "__main__":
    main()
