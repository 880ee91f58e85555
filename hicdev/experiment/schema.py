"""Protocol files: TOML that describes an experiment, validated before any device is enabled.

A protocol file has four tables (docs/protocols.md lists every field):

- ``[protocol]``: name, description, the arm-coordinate origin fallback;
- ``[task]``: ``kind = "static"`` (postures held open loop, section 4.5.2),
  ``kind = "dynamic"`` (point-to-point reaches under admittance control) or
  ``kind = "tracking"`` (the reference trajectory of Fig. 3.4 followed under
  admittance control, section 3.6.2);
- ``[perturbation]``: ``kind = "position"`` (static task) or ``"force"``
  (dynamic task), its profile and the angle set; none for the tracking task;
- ``[moves]``: how the cart is moved automatically (minimum-jerk set-points).

Positions are in ARM coordinates (the thesis's frame, shoulder at the origin):
arm = rig + handle_origin. Every error names the file, the field and the
reason, e.g. ``protocols/x.toml: task.wait: the range must be [low, high] with
0 <= low <= high, got [3.0, 1.0]``. :func:`check_against_rig` adds the checks
that need the rig file (force limit, workspace).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from hicdev.config import ArmConfig, ConfigError, RigConfig, parse_toml, read_text

#: the thesis's angle set Phi_pert = {(pi/12) k | k = 1..24 without 6, 12, 18, 24}, in degrees
THESIS_ANGLES_DEG = tuple(15.0 * k for k in range(1, 25) if k % 6 != 0)
DEFAULT_HANDLE_ORIGIN = (0.0, 0.45)

Point = tuple[float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite_point(name: str, p: Point) -> Point:
    if not all(math.isfinite(v) for v in p):
        raise ValueError(f"{name} must be finite, got {list(p)}")
    return p


def _range(v: tuple[float, float]) -> tuple[float, float]:
    lo, hi = v
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
        raise ValueError(f"the range must be [low, high] with 0 <= low <= high, got [{lo}, {hi}]")
    return v


class Header(_Strict):
    name: str = Field(min_length=1)
    description: str = ""
    reference: str = Field("", description="where the design comes from, e.g. a thesis section")
    handle_origin: Point = Field(DEFAULT_HANDLE_ORIGIN, description=(
        "m, arm coordinates of the rig origin; used when the rig file has no arm participant "
        "(whose own handle_origin wins)"))


class Moves(_Strict):
    """Automatic cart moves (admittance off): minimum-jerk set-points at a mean speed."""

    speed: float = Field(0.15, gt=0, le=0.5, description="m/s, mean speed of an automatic move")
    min_duration: float = Field(0.5, gt=0, description="s, shortest automatic move")
    settle: float = Field(0.3, ge=0, description="s held at the target after a move")
    skip_below: float = Field(0.001, ge=0, description="m; a move shorter than this is not made")


class StaticTask(_Strict):
    """Postures held open loop; each block is one position, each trial one perturbation."""

    kind: Literal["static"]
    positions: list[Point] = Field(min_length=1, description="m, arm coordinates; one block each")
    position_order: Literal["listed", "random"] = "listed"
    wait: tuple[float, float] = Field((1.0, 3.0), description="s, T_random before the perturbation onset")
    after: float = Field(0.3, ge=0, description="s held after the perturbation ends")
    voluntary_feedback: bool = Field(False, description="what the participant is told: react voluntarily or not")

    @field_validator("wait")
    @classmethod
    def _wait(cls, v):
        return _range(v)

    @field_validator("positions")
    @classmethod
    def _points(cls, v):
        for i, p in enumerate(v):
            _finite_point(f"position {i + 1}", p)
        return v


class DynamicTask(_Strict):
    """Point-to-point reaches under admittance control, some of them perturbed."""

    kind: Literal["dynamic"]
    start: Point = Field(description="m, arm coordinates")
    goal: Point = Field(description="m, arm coordinates")
    blocks: int = Field(ge=1)
    trials_per_block: int = Field(ge=1)
    perturbed_per_block: int = Field(ge=0)
    movement_duration: float = Field(2.0, gt=0, description="s, the instructed duration")
    beep_at: float = Field(2.0, gt=0, description="s after the go cue")
    wait: tuple[float, float] = Field((0.5, 1.5), description="s, random wait before the go cue, admittance on")
    goal_tolerance: float = Field(0.01, gt=0, description="m; goal reached within this distance ...")
    goal_speed: float = Field(0.05, gt=0, description="m/s ... and below this speed")
    movement_timeout: float = Field(5.0, gt=0, description="s after the go cue; the trial ends without the goal")
    hold_at_goal: float = Field(0.2, ge=0, description="s held at the goal (admittance off) before the return")
    voluntary_feedback: bool = True

    @field_validator("wait")
    @classmethod
    def _wait(cls, v):
        return _range(v)

    @model_validator(mode="after")
    def _check(self):
        _finite_point("start", self.start)
        _finite_point("goal", self.goal)
        if self.start == self.goal:
            raise ValueError("start and goal are the same point")
        if self.perturbed_per_block > self.trials_per_block:
            raise ValueError(f"perturbed_per_block ({self.perturbed_per_block}) exceeds trials_per_block "
                             f"({self.trials_per_block})")
        if self.movement_timeout < self.movement_duration:
            raise ValueError(f"movement_timeout ({self.movement_timeout} s) is shorter than movement_duration "
                             f"({self.movement_duration} s)")
        return self

    @property
    def trials(self) -> int:
        return self.blocks * self.trials_per_block


class TrackingTask(_Strict):
    """The reference trajectory (Fig. 3.4, hicdev.models.tasks.reference_path) followed under admittance.

    One trial per repetition, without pause: the participant is told once to follow the
    reference at their own pace; a repetition ends when the cart has come round the whole
    path (the engine follows its progress along the path).
    """

    kind: Literal["tracking"]
    center: Point = Field(DEFAULT_HANDLE_ORIGIN, description="m, arm coordinates of the central circle's centre")
    radius: float = Field(0.04, gt=0, le=0.05, description="m, of the circle and the four arcs")
    repetitions: int = Field(15, ge=1, le=100)
    wait: tuple[float, float] = Field((1.0, 1.0), description="s at the start, admittance on, before the go cue")
    lead_in: float = Field(1.0, ge=0, description="s the participant takes to get going (told with the go cue)")
    repetition_timeout: float = Field(60.0, gt=0, description="s; a slower repetition ends the trial (timeout)")
    hold_at_end: float = Field(0.5, ge=0, description="s held (admittance off) after the last repetition")
    admittance_mass: tuple[float, float] = Field((5.0, 5.0), description="kg, M_x,adm the rig must render")
    admittance_damping: tuple[float, float] = Field((15.0, 15.0), description="N s/m, D_x,adm the rig must render")
    voluntary_feedback: bool = True

    @field_validator("wait")
    @classmethod
    def _wait(cls, v):
        return _range(v)

    @model_validator(mode="after")
    def _check(self):
        _finite_point("center", self.center)
        return self

    @property
    def start(self) -> Point:
        """The start dot of Fig. 3.4: the east point of the central circle (reference_path's first sample)."""
        return (round(self.center[0] + self.radius, 9), float(self.center[1]))


class _PerturbationBase(_Strict):
    T_rho1: float = Field(gt=0, description="s, duration of the first sinusoid pair (eq. 4.13)")
    T_pert: float = Field(gt=0, description="s, total duration; T_rho2 = T_pert - T_rho1")
    angles_deg: list[float] = Field(description="deg, the angle set Phi_pert")
    repetitions: int = Field(1, ge=1, description="static: per position; dynamic: over the session")

    @field_validator("angles_deg")
    @classmethod
    def _angles(cls, v):
        if not v:
            raise ValueError("the angle set is empty: list at least one perturbation angle")
        if any(not math.isfinite(a) for a in v):
            raise ValueError(f"angles must be finite, got {v}")
        if len({round(a % 360.0, 9) for a in v}) != len(v):
            raise ValueError(f"angles repeat (modulo 360 deg): {v}")
        return v

    @model_validator(mode="after")
    def _durations(self):
        if self.T_pert <= self.T_rho1:
            raise ValueError(f"T_pert ({self.T_pert} s) must exceed T_rho1 ({self.T_rho1} s)")
        return self


class PositionPerturbationSpec(_PerturbationBase):
    """The static task's open-loop position perturbation of the set-point."""

    kind: Literal["position"]
    amplitude: float = Field(gt=0, le=0.05, description="m, peak displacement")


class ForcePerturbationSpec(_PerturbationBase):
    """The dynamic task's force perturbation added to the admittance input (eq. 4.14)."""

    kind: Literal["force"]
    amplitude: float = Field(gt=0, description="N, alpha_pert, the first peak")
    onset_x2: float = Field(description="m, arm coordinates: the onset when the cart's x2 reaches this")


class ProtocolFile(_Strict):
    protocol: Header
    task: StaticTask | DynamicTask | TrackingTask = Field(discriminator="kind")
    perturbation: PositionPerturbationSpec | ForcePerturbationSpec | None = Field(None, discriminator="kind")
    moves: Moves = Field(default_factory=Moves)
    source: str = Field("", exclude=True)
    text: str = Field("", exclude=True)

    @model_validator(mode="after")
    def _pairing(self):
        task, pert = self.task, self.perturbation
        if task.kind == "tracking":
            if pert is not None:
                raise ValueError("perturbation: the tracking task has no perturbation; remove the table")
            return self
        if pert is None:
            raise ValueError(f"perturbation: the {task.kind} task needs a [perturbation] table")
        if task.kind == "static" and pert.kind != "position":
            raise ValueError("perturbation.kind: the static task (open loop) needs a 'position' perturbation")
        if task.kind == "dynamic":
            if pert.kind != "force":
                raise ValueError("perturbation.kind: the dynamic task (admittance) needs a 'force' perturbation")
            _dynamic_counts(task, pert)
            s2, g2, o2 = task.start[1], task.goal[1], pert.onset_x2
            if not min(s2, g2) < o2 < max(s2, g2):
                raise ValueError(f"perturbation.onset_x2: {o2} m is not between start x2 {s2} m and goal x2 {g2} m")
        return self

    @property
    def name(self) -> str:
        return self.protocol.name


def _dynamic_counts(task: DynamicTask, pert: ForcePerturbationSpec) -> None:
    perturbed = task.blocks * task.perturbed_per_block
    planned = len(pert.angles_deg) * pert.repetitions
    if perturbed != planned:
        raise ValueError(
            f"task.perturbed_per_block: {task.blocks} blocks x {task.perturbed_per_block} perturbed trials = "
            f"{perturbed}, but {len(pert.angles_deg)} angles x {pert.repetitions} repetitions = {planned}")


_TAGS = {"static", "dynamic", "tracking", "position", "force"}


def parse_protocol(text: str, source: str = "<protocol>") -> ProtocolFile:
    return parse_toml(text, source, ProtocolFile, tuple(_TAGS))


def load_protocol(path: str | Path) -> ProtocolFile:
    return parse_protocol(read_text(path, "protocol file"), str(path))


def handle_origin(proto: ProtocolFile, rig: RigConfig) -> Point:
    """Arm coordinates of the rig origin: the rig's arm participant if it has one, else the protocol's."""
    part = rig.emulator.participant
    if rig.rig.emulated and isinstance(part, ArmConfig):
        return tuple(part.handle_origin)
    return tuple(proto.protocol.handle_origin)


def protocol_points(proto: ProtocolFile) -> list[tuple[str, Point, float]]:
    """(field, arm position, excursion in m around it) of every place the cart is sent."""
    task, pert = proto.task, proto.perturbation
    if task.kind == "static":
        return [(f"task.positions[{i}]", p, pert.amplitude) for i, p in enumerate(task.positions)]
    if task.kind == "tracking":  # the arcs reach 2 r from the centre along both axes
        return [("task.center", task.center, 2.0 * task.radius)]
    return [("task.start", task.start, 0.0), ("task.goal", task.goal, 0.0)]


def check_against_rig(proto: ProtocolFile, rig: RigConfig) -> None:
    """Refuse a protocol this rig cannot run safely; raises ConfigError naming file, field and reason."""
    errors = []
    src = proto.source or "<protocol>"
    pert = proto.perturbation
    task = proto.task
    if task.kind == "tracking":
        for name, want, have in (("admittance_mass", task.admittance_mass, rig.admittance.mass),
                                 ("admittance_damping", task.admittance_damping, rig.admittance.damping)):
            if any(abs(a - b) > 1e-9 for a, b in zip(want, have)):
                errors.append(f"{src}: task.{name}: the protocol needs {list(want)}, the rig renders "
                              f"admittance.{name.split('_')[1]} = {list(have)} ({rig.source or 'rig file'})")
    if pert is not None and pert.kind == "force" and pert.amplitude > rig.limits.max_force:
        errors.append(f"{src}: perturbation.amplitude: {pert.amplitude} N exceeds the rig's limits.max_force "
                      f"{rig.limits.max_force} N ({rig.source or 'rig file'})")
    ox, oy = handle_origin(proto, rig)
    for field, (x1, x2), margin in protocol_points(proto):
        r1, r2 = x1 - ox, x2 - oy
        for i, (r, (lo, hi)) in enumerate(zip((r1, r2), rig.limits.workspace)):
            if not (lo < r - margin and r + margin < hi):
                errors.append(
                    f"{src}: {field}: x{i + 1} = {(x1, x2)[i]} m (arm) is {r:+.3f} m on the rig"
                    f"{f' +- {margin} m perturbation' if margin else ''}, outside the rig's limits.workspace "
                    f"[{lo}, {hi}] m (handle origin {ox}, {oy} m)")
    if errors:
        raise ConfigError("\n".join(errors))
