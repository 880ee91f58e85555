"""The EMG calibration of chapter 5 (section 5.4.2) as a phase of a wrist-rig session.

:class:`EmgCalibrationPhase` follows the phase interface the dyadic protocol
engine runs before its first trial (``cycle(t, stopped)`` once per control
cycle, ``done``, ``summary()``): for each torque of the protocol file, in each
direction, the yellow target is shown (``WristDisplay.calibration``) and held
``hold_s``, then ``rest_s`` of rest; all the while each handle is held at the
angle it had when the phase began, by a stiff spring-damper whose torque the
actuator limits (``limits.torque_limit``). Emulated participants are told the
target (``{"event": "isometric", "torque": ...}``, the isometric mode of
:class:`~hicdev.models.wrist_participant.WristParticipant`).

Events (``emit(t, kind, fields)``): ``calibration_start`` {protocol, holds,
hold_s, rest_s, fit_window_s}, ``calibration_hold`` {index, torque_nm (flexion
positive), direction, hold_s}, ``calibration_rest`` {index}, ``calibration_end``
{holds}. :mod:`hicdev.analysis.emg_calibration` reads them back.

:func:`run_calibration` runs the phase alone (``hicdev run
protocols/emg_calibration.toml --rig rigs/wrist-dyad.toml``).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from hicdev.config import ConfigError, WristDyadConfig, _Strict, parse_toml, read_text

DIRECTION_SIGN = {"flexion": 1.0, "extension": -1.0}


class CalibrationSection(_Strict):
    name: str = "emg_calibration"
    reference: str = ""
    torques_nm: tuple[float, ...] = Field(min_length=1, description="N m, each > 0, in the order shown")
    directions: tuple[Literal["flexion", "extension"], ...] = Field(("flexion", "extension"), min_length=1)
    hold_s: float = Field(4.0, gt=0)
    rest_s: float = Field(5.0, ge=0)
    lead_in_s: float = Field(2.0, ge=0)
    fit_window_s: tuple[float, float] = Field((1.0, 4.0), description="part of each hold the fit uses, s")

    @model_validator(mode="after")
    def _check(self):
        if not all(math.isfinite(t) and t > 0 for t in self.torques_nm):
            raise ValueError(f"calibration.torques_nm: each torque must be > 0 N m, got {list(self.torques_nm)}")
        lo, hi = self.fit_window_s
        if not 0 <= lo < hi <= self.hold_s:
            raise ValueError(f"calibration.fit_window_s: [start, end] with 0 <= start < end <= hold_s "
                             f"({self.hold_s}), got [{lo}, {hi}]")
        return self


class HoldSection(_Strict):
    stiffness: float = Field(40.0, gt=0, description="N m/rad")
    damping: float = Field(0.1, ge=0, description="N m s/rad")


class CalibrationProtocol(_Strict):
    calibration: CalibrationSection
    hold: HoldSection = Field(default_factory=HoldSection)
    source: str = Field("", exclude=True)
    text: str = Field("", exclude=True)

    def schedule(self) -> list[tuple[float, float | None, str | None]]:
        """(start s, signed torque or None for rest, direction) of each segment; the end is the last start."""
        c = self.calibration
        out, t = [], 0.0
        if c.lead_in_s > 0:
            out.append((t, None, None))
            t += c.lead_in_s
        for torque in c.torques_nm:
            for d in c.directions:
                out.append((t, DIRECTION_SIGN[d] * torque, d))
                t += c.hold_s
                out.append((t, None, None))
                t += c.rest_s
        out.append((t, None, "end"))
        return out

    @property
    def duration(self) -> float:
        return self.schedule()[-1][0]


def load_calibration(path: str | Path) -> CalibrationProtocol:
    """A calibration protocol file, validated (errors name the file and field)."""
    return parse_toml(read_text(path, "protocol file"), str(path), CalibrationProtocol)


def is_calibration_protocol(path: str | Path) -> bool:
    """A file with a [calibration] table and no [task] (a trial protocol's) is a calibration protocol."""
    import tomllib

    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return False
    return "calibration" in data and "task" not in data


class EmgCalibrationPhase:
    """The calibration as a phase of a session on a :class:`~hicdev.wrist_rig.WristDyadRig`.

    ``display``: the participant display, a list of them (one per handle), or None.
    """

    def __init__(self, session, proto_path: str | Path, *, display, emit):
        self.proto = load_calibration(proto_path)
        self.path = str(proto_path)
        self.rig = session.rig
        self.limit = session.config.limits.torque_limit
        if display is None:
            self.displays = []
        elif isinstance(display, (list, tuple)):
            self.displays = list(display)
        else:
            self.displays = [display]
        self.emit = emit
        self.done = False
        self._segments = self.proto.schedule()
        self._next = 0
        self._t0: float | None = None
        self._hold_angles: list[float] = []
        self._holds = 0
        self.target: float | None = None

    @property
    def participants(self) -> list:
        return self.rig.participant or []

    def cycle(self, t: float, stopped: bool) -> None:
        if self.done:
            return
        if self._t0 is None:
            self._begin(t)
        while self._next < len(self._segments) and t - self._t0 >= self._segments[self._next][0] - 1e-9:
            self._enter(t, *self._segments[self._next])
            self._next += 1
            if self.done:
                return
        if not stopped:
            self._hold()
        for i, d in enumerate(self.displays):
            d.update(t, None, torque=self.rig.actuators[i].measured_torque)

    def _begin(self, t: float) -> None:
        self._t0 = t
        self._hold_angles = [enc.angle for enc in self.rig.encoders]
        c = self.proto.calibration
        holds = len(c.torques_nm) * len(c.directions)
        self.emit(t, "calibration_start", {"protocol": self.path, "holds": holds, "hold_s": c.hold_s,
                                           "rest_s": c.rest_s, "fit_window_s": list(c.fit_window_s),
                                           "hold_angles": self._hold_angles})

    def _enter(self, t: float, start: float, torque: float | None, direction: str | None) -> None:
        if direction == "end":
            self._show(t, None, end=True)
            self.emit(t, "calibration_end", {"holds": self._holds})
            self.done = True
            return
        self._show(t, torque)
        if torque is None:
            if self._holds:
                self.emit(t, "calibration_rest", {"index": self._holds - 1})
            return
        self.emit(t, "calibration_hold", {"index": self._holds, "torque_nm": torque, "direction": direction,
                                          "hold_s": self.proto.calibration.hold_s})
        self._holds += 1

    def _show(self, t: float, torque: float | None, end: bool = False) -> None:
        self.target = torque
        for d in self.displays:
            d.calibration(t, torque)
        ins = {"event": "isometric_end"} if end else {"event": "isometric", "torque": torque}
        for p in self.participants:
            if hasattr(p, "instruct"):
                p.instruct(ins)

    def _hold(self) -> None:
        """Each handle back to its start angle: a spring-damper, torque-limited."""
        h = self.proto.hold
        for enc, act, angle in zip(self.rig.encoders, self.rig.actuators, self._hold_angles):
            tau = -h.stiffness * (enc.angle - angle) - h.damping * enc.velocity
            act.set_torque(max(-self.limit, min(self.limit, tau)))
            act.write()

    def summary(self) -> dict:
        c = self.proto.calibration
        return {"protocol": self.path, "name": c.name, "torques_nm": list(c.torques_nm),
                "directions": list(c.directions), "hold_s": c.hold_s, "rest_s": c.rest_s,
                "holds_done": self._holds, "done": self.done,
                "hold": {"stiffness": self.proto.hold.stiffness, "damping": self.proto.hold.damping}}


def calibration_participants(config: WristDyadConfig, seed: int) -> list:
    """Emulated participants that can do the calibration: the wrist model (isometric mode) at each handle."""
    import numpy as np

    from hicdev.models.wrist_participant import WristParticipant

    seeds = np.random.SeedSequence([seed, 5]).generate_state(2)
    return [WristParticipant(seed=int(s), control_period=config.period) for s in seeds]


def run_calibration(config: WristDyadConfig, proto_path: str | Path, *, lockstep: bool = True,
                    seed: int | None = None, out=None, command: str = "", fifo_priority: int = 0,
                    on_session=None):
    """The calibration alone: bring up, run the phase to its end (or a safety stop), close. The session."""
    import json

    from hicdev.controllers.coupling_app import CouplingApp
    from hicdev.controllers.virtual_coupling import VirtualCoupling
    from hicdev.coupling_session import bring_up, coupling_session
    from hicdev.display.display import RecordOnlyRenderer, WristDisplay
    from hicdev.session import estop_on_signals

    proto = load_calibration(proto_path)
    run_seed = config.emulator.seed if seed is None else seed
    people = calibration_participants(config, run_seed) if config.rig.emulated else None
    sess = coupling_session(config, lockstep=lockstep, seed=seed, out=out, command=command or " ".join(sys.argv),
                            participants=people, fifo_priority=fifo_priority)

    class _App(CouplingApp):
        def cycle(self, t: float, stopped: bool) -> None:
            phase.cycle(t, stopped)
            self.tau = (0.0, 0.0)
            if self._ch is not None:
                self._record(t, *self.encoders, *self.actuators)

    with estop_on_signals(sess.safety):
        try:
            if on_session is not None:
                on_session(sess)
            bring_up(sess)
            displays = [WristDisplay(config.display, screen=i, seed=run_seed, renderer=RecordOnlyRenderer())
                        for i in range(2)]
            phase = EmgCalibrationPhase(sess, proto_path, display=displays, emit=sess._event)
            app = _App(sess.rig.encoders, sess.rig.actuators,
                       VirtualCoupling(0.0, config.limits.torque_limit, coupled=False, period=config.period),
                       sess.recorder)
            app.start()
            loop = sess.make_loop(app)
            loop.run(proto.duration + 1.0, until=lambda: phase.done or sess.safety.stopped)
            if sess.safety.stopped:
                loop.run(0.1)  # the stop is sent and seen
            if sess.recorder is not None:
                sess.recorder.add_metadata("calibration", {"summary": json.dumps(phase.summary())})
        finally:
            sess.close()
    sess.phase = phase
    return sess


def run_calibration_cli(proto_path: str, rig_file: str, *, lockstep: bool, seed: int | None, out: str | None,
                        overwrite: bool, record: bool, bus: str | None, fifo: int, command: str,
                        estop_key=None) -> None:
    """``hicdev run protocols/emg_calibration.toml --rig rigs/wrist-dyad.toml ...``."""
    import click

    from hicdev.config import load_wrist_rig
    from hicdev.console import EXIT_SAFETY_STOP, banner
    from hicdev.devices import DeviceError
    from hicdev.recording.background import RecordingError
    from hicdev.session import check_out
    from hicdev.wire.bus import BusError

    try:
        cfg = load_wrist_rig(rig_file)
        if bus is not None:
            cfg = cfg.with_bus(bus)
        load_calibration(proto_path)
        if out is None and record:
            out = f"emg_calibration-seed{cfg.emulator.seed if seed is None else seed}.mcap"
        check_out(out, overwrite)

        def on_session(sess) -> None:
            click.echo(banner("protocol emg_calibration", cfg, out, lockstep, sess.seed), err=True)
            if estop_key is not None:
                estop_key(sess.safety)

        sess = run_calibration(cfg, proto_path, lockstep=lockstep, seed=seed, out=out if record else None,
                               command=command, fifo_priority=fifo, on_session=on_session)
    except (BusError, ConfigError) as exc:
        raise click.ClickException(str(exc)) from None
    except (DeviceError, RecordingError) as exc:
        raise click.ClickException(f"session ended with the amplifiers disabled: {exc}") from None
    s = sess.phase.summary()
    click.echo(f"calibration: {s['holds_done']} holds{'' if s['done'] else ' (ended early)'}"
               + (f"; recorded {out}" if sess.recorded else ""), err=True)
    if sess.safety.stopped:
        click.echo(f"safety stop: {sess.safety.stop.message if sess.safety.stop else ''}", err=True)
        sys.exit(EXIT_SAFETY_STOP)


def run_if_calibration(what: str, rig_file: str, *, unsupported: dict | None = None, **kwargs) -> bool:
    """``hicdev run WHAT``: run WHAT if it is a calibration protocol file (True), else leave it (False).

    The default rig (linear-axes) becomes the wrist rig (rigs/wrist-dyad.toml); ``unsupported``
    names options given that a calibration run does not take (refused, not ignored).
    """
    import click

    from hicdev.rigfiles import resolve_protocol

    try:
        path = resolve_protocol(what)
    except ConfigError:
        return False
    if not is_calibration_protocol(path):
        return False
    given = [k for k, v in (unsupported or {}).items() if v]
    if given:
        raise click.ClickException(f"{', '.join(given)}: not for the EMG calibration (yet)")
    if rig_file == "linear-axes":
        from hicdev.cli_wrist import DEFAULT_RIG

        rig_file = DEFAULT_RIG
    from hicdev.rigfiles import resolve_rig

    try:
        rig_file = resolve_rig(rig_file)
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None
    run_calibration_cli(path, rig_file, **kwargs)
    return True
