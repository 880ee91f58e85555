"""``hicdev display show``: the participant display with a rig file's geometry, to check a lab PC's monitors.

Draws a scene for some seconds at the display's frame rate: a window on the
named monitor (pyglet, the ``display`` extra), or with ``--png DIR`` headless
frames as PNG files (no display server needed). The target follows eq. 5.35
from t_t0 = 0 and the cursor follows it 80 ms late, so the picture moves as
in a trial. Prints the measured frame times and intervals at the end.
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from pathlib import Path

import click
import numpy as np

SCENES = ("wrist-clean", "wrist-noisy", "calibration", "axes")


def display_config(rig_file: str | None):
    """The ``[display]`` table of any rig file (linear axes or wrist), checked; defaults without a file."""
    from pydantic import ValidationError

    from hicdev.config import ConfigError, DisplayConfig, format_validation

    if rig_file is None:
        return DisplayConfig(), ((-0.2, 0.2), (-0.2, 0.2))
    try:
        data = tomllib.loads(Path(rig_file).read_text())
    except OSError as exc:
        raise ConfigError(f"{rig_file}: cannot read rig file: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{rig_file}: not valid TOML: {exc}") from None
    try:
        cfg = DisplayConfig.model_validate(data.get("display", {}))
    except ValidationError as exc:
        raise ConfigError(format_validation(f"{rig_file}: display", exc, model=DisplayConfig)) from None
    workspace = data.get("limits", {}).get("workspace", ((-0.2, 0.2), (-0.2, 0.2)))
    return cfg, workspace


def _target(t: float) -> float:
    return 0.3229 * math.sin(0.6464 * math.pi * t) * math.sin(0.3478 * math.pi * t)  # eq. 5.35, t_t0 = 0


@click.group("display")
def display() -> None:
    """The participant display (docs/display.md)."""


@display.command("show")
@click.option("--rig", "rig_file", default=None, help="rig file whose [display] table to use (default: the defaults)")
@click.option("--scene", type=click.Choice(SCENES), default="wrist-noisy", show_default=True)
@click.option("--seconds", type=click.FloatRange(0.1, 600), default=5.0, show_default=True)
@click.option("--screen", type=int, default=None, help="monitor index (default: the first of display.screens)")
@click.option("--png", "png_dir", type=click.Path(file_okay=False), default=None,
              help="headless: write the frames (2 per second) as PNG files here instead of opening a window")
def show(rig_file: str | None, scene: str, seconds: float, screen: int | None, png_dir: str | None) -> None:
    """Show SCENE for SECONDS, then print the measured frame times (JSON)."""
    from hicdev.config import ConfigError
    from hicdev.display import AxesDisplay, WristDisplay

    try:
        cfg, workspace = display_config(rig_file)
        screen = cfg.screens[0] if screen is None else screen
        if png_dir is None:
            from hicdev.display.window import WindowRenderer

            renderer = WindowRenderer(cfg, screen=screen)
        else:
            renderer = None
            Path(png_dir).mkdir(parents=True, exist_ok=True)
    except (ConfigError, RuntimeError) as exc:
        raise click.ClickException(str(exc)) from None
    records = []
    if scene == "axes":
        d = AxesDisplay(cfg, workspace, screen=screen, renderer=renderer, on_frame=records.append)
        d.show_goals([(0.0, 0.15, 0.01)])
    else:
        d = WristDisplay(cfg, screen=screen, renderer=renderer, on_frame=records.append)
        if scene == "calibration":
            d.calibration(0.0, 2.0)
        else:
            d.trial_start(0.0, scene.removeprefix("wrist-"))
    period, n = 1.0 / cfg.frame_rate_hz, int(round(seconds * cfg.frame_rate_hz))
    due = time.perf_counter()
    try:
        for k in range(n):
            t = k * period
            if scene == "axes":
                rec = d.draw(t, (0.1 * math.sin(t), 0.1 * math.sin(2 * t)))
            elif scene == "calibration":
                rec = d.draw(t, None, torque=2.0 * (1 - math.exp(-t)))
            else:
                rec = d.draw(t, _target(t - 0.08), target=_target(t))
            if png_dir is not None:
                if k % max(1, int(cfg.frame_rate_hz / 2)) == 0:
                    d.renderer.image.save(Path(png_dir) / f"frame{rec.frame:05d}.png")
                # headless frames are not paced by a monitor: keep to the frame rate on the wall clock
                # (a late frame moves the schedule on, it is not caught up)
                due = max(due + period, time.perf_counter())
                time.sleep(max(0.0, due - time.perf_counter()))
    finally:
        d.close()
    times = np.array([r.frame_time_s for r in records]) * 1e3
    intervals = np.array([r.frame_interval_s for r in records[1:]]) * 1e3
    click.echo(json.dumps({"scene": scene, "screen": screen, "frames": len(records),
                           "frame_time_ms": {"median": float(np.median(times)), "max": float(times.max())},
                           "frame_interval_ms": {"median": float(np.median(intervals)) if len(intervals) else None,
                                                 "max": float(intervals.max()) if len(intervals) else None},
                           "png": png_dir}))
