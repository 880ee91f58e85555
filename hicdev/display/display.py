"""Participant displays: what a protocol shows each person, frame by frame, and what was drawn.

One display per participant (per monitor). The protocol tells it what happens
(a trial starts in a scenario, a trial ends with its RMSE, a cue, an EMG
calibration target) and calls :meth:`update` from its loop with the control
time and the rig's state; the display draws a frame when one is due
(``display.frame_rate_hz``), measures how long it took, and hands a
:class:`FrameRecord` (cursor, dot positions, RMSE, cue, frame time) to
``on_frame``, for the session to record.

An emulated participant attached with ``participant=`` hears the same trial
events through its ``instruct`` (its scenario, whether it is coupled, the
partner's scenario, cues). It is not shown the dot cloud: its visual noise is
its own model's (eq. 5.19), so the noise is never counted twice
(docs/display.md).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from hicdev.config import DisplayConfig
from hicdev.display import scene as sc
from hicdev.display.cloud import DotCloud
from hicdev.display.raster import RasterRenderer

SCENARIOS = ("clean", "noisy")


@dataclass
class FrameRecord:
    """What one frame showed. Angles in rad, positions in screen metres (origin centre, y up)."""

    t: float                         # control time of the frame (s)
    frame: int                       # frame number on this display
    screen: int                      # monitor index
    mode: str                        # "idle", "trial", "calibration", "axes"
    cursor_angle: float | None = None
    target_angle: float | None = None
    scenario: str | None = None
    dots: list = field(default_factory=list)     # [[x, y], ...] of the target dots (red or yellow)
    dot_ids: list = field(default_factory=list)  # cloud dot identities (replacement is visible here)
    cart: list | None = None                     # linear axes: [x1, x2] rig m
    rmse_deg: float | None = None
    cue: str | None = None
    torque_target: float | None = None           # EMG calibration, N m (flexion positive)
    frame_time_s: float = 0.0                    # building and drawing this frame (wall clock)
    frame_interval_s: float | None = None        # wall clock since the previous frame was shown

    def to_json(self) -> dict:
        return asdict(self)


def trial_rmse(errors_rad) -> float:
    """Eq. 5.36: the RMSE of a trial's kinematic errors (rad in, rad out)."""
    e = np.asarray(errors_rad, dtype=float)
    if e.size == 0:
        raise ValueError("a trial's RMSE needs at least one error sample")
    return float(np.sqrt(np.mean(e**2)))


class RecordOnlyRenderer:
    """Draws nothing: the frames' contents are still recorded (lockstep sessions, where pixels are not
    wanted and a raster per frame would cost more than the control loop)."""

    def render(self, scene: sc.Scene) -> None:
        pass

    def flip(self) -> None:
        pass

    def close(self) -> None:
        pass


class _Screen:
    """The part every display shares: renderer, frame pacing, timing, records."""

    def __init__(self, cfg: DisplayConfig, screen: int, renderer, on_frame) -> None:
        self.cfg, self.screen = cfg, screen
        self.renderer = renderer if renderer is not None else RasterRenderer(cfg)
        self.on_frame = on_frame
        self.frames = 0
        self.last: FrameRecord | None = None
        self.last_scene: sc.Scene | None = None
        self._next_due: float | None = None
        self._shown_at: float | None = None

    def due(self, t: float) -> bool:
        """Whether a frame is due at control time t (the first call always is)."""
        return self._next_due is None or t >= self._next_due - 1e-9

    def _show(self, t: float, scene: sc.Scene, record: FrameRecord, started: float) -> FrameRecord:
        self.renderer.render(scene)
        self.renderer.flip()
        now = time.perf_counter()
        record.frame_time_s = now - started
        record.frame_interval_s = None if self._shown_at is None else now - self._shown_at
        self._shown_at = now
        period = 1.0 / self.cfg.frame_rate_hz
        nxt = t + period if self._next_due is None else self._next_due + period
        self._next_due = nxt if nxt > t else t + period  # late (or a jump in t): the schedule moves on
        self.frames += 1
        self.last, self.last_scene = record, scene
        if self.on_frame is not None:
            self.on_frame(record)
        return record

    def close(self) -> None:
        self.renderer.close()


class WristDisplay(_Screen):
    """One participant's monitor on the dual wrist rig (thesis 5.4.2).

    ``seed`` makes the dot clouds reproducible (trial i draws from
    SeedSequence([seed, screen, i])); ``renderer`` defaults to the headless
    raster, a :class:`~hicdev.display.window.WindowRenderer` shows it on a monitor.
    """

    def __init__(self, cfg: DisplayConfig, *, screen: int = 0, seed: int = 0, renderer=None, participant=None,
                 on_frame=None) -> None:
        super().__init__(cfg, screen, renderer, on_frame)
        self.seed, self.participant = seed, participant
        self.mode = "idle"
        self.scenario: str | None = None
        self.cloud: DotCloud | None = None
        self.rmse_deg: float | None = None
        self.cue_text: str | None = None
        self.torque_target: float | None = None
        self.trials = 0

    def _tell(self, instruction: dict) -> None:
        if self.participant is not None:
            self.participant.instruct(instruction)

    def trial_start(self, t: float, scenario: str, coupled: bool = False, partner_scenario: str | None = None) -> None:
        """A tracking trial begins: the target in ``scenario`` ("clean" or "noisy"); the RMSE and cue go."""
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {SCENARIOS}, got {scenario!r}")
        if coupled and partner_scenario not in SCENARIOS:
            raise ValueError(f"a coupled trial needs partner_scenario, one of {SCENARIOS}, got {partner_scenario!r}")
        if not coupled and partner_scenario is not None:
            raise ValueError("partner_scenario only with coupled = true")
        event = {"event": "trial_start", "scenario": scenario, "coupled": bool(coupled)}
        if coupled:
            event["partner_scenario"] = partner_scenario
        self._tell(event)
        self.mode, self.scenario = "trial", scenario
        self.rmse_deg = self.cue_text = self.torque_target = None
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.screen, self.trials]))
        self.cloud = DotCloud(self.cfg, rng, t) if scenario == "noisy" else None
        self.trials += 1
        self._next_due = None  # the trial's first frame at once

    def trial_end(self, t: float, rmse_rad: float | None = None) -> None:
        """The trial is over: the target goes; the RMSE (eq. 5.36, shown in degrees) if given."""
        if rmse_rad is not None and not (math.isfinite(rmse_rad) and rmse_rad >= 0):
            raise ValueError(f"rmse_rad must be a finite value >= 0, got {rmse_rad!r}")
        self._tell({"event": "trial_end"})
        self.mode, self.cloud = "idle", None
        self.rmse_deg = None if rmse_rad is None else math.degrees(rmse_rad)
        self._next_due = None

    def cue(self, t: float, text: str) -> None:
        """A visual cue (block change, 5.4.3), shown until the next trial starts."""
        if not isinstance(text, str) or not text:
            raise ValueError(f"a cue is a non-empty string, got {text!r}")
        self._tell({"cue": text})
        self.cue_text = text
        self._next_due = None

    def calibration(self, t: float, torque_nm: float | None) -> None:
        """EMG calibration (issue 12): a yellow target dot for a torque (flexion positive); None: rest."""
        if torque_nm is not None and not math.isfinite(torque_nm):
            raise ValueError(f"torque_nm must be finite or None, got {torque_nm!r}")
        self.mode = "calibration"
        self.torque_target, self.cloud, self.scenario = torque_nm, None, None
        self._next_due = None

    def update(self, t: float, angle: float | None, target: float | None = None,
               torque: float | None = None) -> FrameRecord | None:
        """Draw a frame if one is due: the wrist ``angle`` (cursor), the true ``target`` angle in a
        trial, the measured ``torque`` (N m) in calibration. Returns the record, or None (not due)."""
        return self.draw(t, angle, target, torque) if self.due(t) else None

    def draw(self, t: float, angle: float | None, target: float | None = None,
             torque: float | None = None) -> FrameRecord:
        started = time.perf_counter()
        cfg = self.cfg
        rec = FrameRecord(t=t, frame=self.frames, screen=self.screen, mode=self.mode, rmse_deg=self.rmse_deg,
                          cue=self.cue_text, scenario=self.scenario)
        dots, color, role, cursor = [], sc.RED, "target", angle
        if self.mode == "trial":
            if target is None:
                raise ValueError("a trial frame needs the target angle")
            rec.target_angle = float(target)
            if self.cloud is None:
                dots = [sc.polar(cfg, cfg.arc_radius_m, target)]
            else:
                radius, ang = self.cloud.polar(t, target)
                px, py = sc.pivot(cfg)
                dots = list(zip((px + radius * np.sin(ang)).tolist(), (py + radius * np.cos(ang)).tolist()))
                rec.dot_ids = self.cloud.ids.tolist()
        elif self.mode == "calibration":
            color, role = sc.YELLOW, "torque_target"
            rec.torque_target = self.torque_target
            if self.torque_target is not None:
                dots = [sc.polar(cfg, cfg.arc_radius_m, self.torque_target * cfg.torque_rad_per_nm)]
            cursor = None if torque is None else torque * cfg.torque_rad_per_nm
        rec.cursor_angle = None if cursor is None else float(cursor)
        rec.dots = [[float(x), float(y)] for x, y in dots]
        texts = []
        if self.rmse_deg is not None:
            texts.append(("rmse", f"RMSE {self.rmse_deg:.2f}\N{DEGREE SIGN}"))
        if self.cue_text is not None:
            texts.append(("cue", self.cue_text))
        scene = sc.wrist_scene(cfg, cursor_angle=cursor, dots=dots, dot_color=color, dot_role=role, texts=texts)
        return self._show(t, scene, rec, started)


class AxesDisplay(_Screen):
    """The participant's monitor on the linear-axes rig: workspace box, cart dot, goals, reference path."""

    def __init__(self, cfg: DisplayConfig, workspace, *, screen: int = 0, renderer=None, on_frame=None) -> None:
        super().__init__(cfg, screen, renderer, on_frame)
        self.workspace = tuple(tuple(float(v) for v in r) for r in workspace)
        self.goals: list[tuple[float, float, float]] = []
        self.reference: list[tuple[float, float]] = []
        self.cue_text: str | None = None

    def show_goals(self, goals) -> None:
        """Goal targets as (x1, x2, radius) in rig metres; [] hides them."""
        self.goals = [(float(a), float(b), float(r)) for a, b, r in goals]
        self._next_due = None

    def show_reference(self, points) -> None:
        """A reference trajectory (chapter 3) as (x1, x2) rig points; [] hides it."""
        self.reference = [(float(a), float(b)) for a, b in points]
        self._next_due = None

    def cue(self, text: str | None) -> None:
        self.cue_text = text
        self._next_due = None

    def update(self, t: float, cart: tuple[float, float] | None) -> FrameRecord | None:
        return self.draw(t, cart) if self.due(t) else None

    def draw(self, t: float, cart: tuple[float, float] | None) -> FrameRecord:
        started = time.perf_counter()
        texts = [("cue", self.cue_text)] if self.cue_text else []
        scene = sc.axes_scene(self.cfg, self.workspace, cart=cart, goals=self.goals, reference=self.reference,
                              texts=texts)
        rec = FrameRecord(t=t, frame=self.frames, screen=self.screen, mode="axes",
                          cart=None if cart is None else [float(cart[0]), float(cart[1])], cue=self.cue_text,
                          dots=[[d.x, d.y] for d in scene.of_role("goal")])
        return self._show(t, scene, rec, started)
