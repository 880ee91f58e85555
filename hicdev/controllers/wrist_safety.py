"""The safety supervisor of the dual wrist rig: any doubt ends in both enable lines off and zero current.

Causes of a stop (docs/safety.md, "Dual wrist rig"): a handle outside the
rig file's angle range, a torque reading beyond ``max_measured_torque`` (or at
the sensor's capacity), an E-stop (key, signal, API, any thread), and every
critical device event: the amplifier's fault line, an encoder alarm (an
illegal quadrature transition is one), an EMCY, a lost heartbeat, a node out
of NMT operational, a cycle with no answer (a lost encoder or I/O module).

There is one reaction, unlike the linear axes' brake-then-disable: a DC
motor on a wrist has no ramp worth waiting for, so every actuator gets its
emergency stop (enable line off, current command 0, one RPDO) in the cycle
the cause is seen, and again every 10 ms while stopped in case a frame was
lost. A module the controller cannot reach turns its own outputs off when the
controller's heartbeat stops reaching it (0x1016 with 0x6206/0x6207,
0x6443/0x6444; :class:`~hicdev.drivers.cia401.Cia401IoModule`). The stop
latches until :meth:`reset`.
"""

from __future__ import annotations

import threading
from typing import Callable

from hicdev.controllers.safety import Stop
from hicdev.devices import DeviceEvent, WristActuator

RESEND_EVERY = 0.01  # s between repeated stop frames while stopped


class WristSafety:
    def __init__(self, actuators: list[WristActuator], angle_range: tuple[float, float],
                 max_measured_torque: float, on_event: Callable[[float, str, dict], None] | None = None,
                 names: tuple[str, ...] = ("h1", "h2")):
        self.actuators = actuators
        self.angle_range = tuple(angle_range)
        self.max_measured_torque = float(max_measured_torque)
        self.names = names
        self.on_event = on_event or (lambda t, kind, fields: None)
        self.stop: Stop | None = None
        self.warnings: list[DeviceEvent] = []
        self._pending: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._resend_at = 0.0

    @property
    def stopped(self) -> bool:
        return self.stop is not None

    # -- inputs from anywhere ------------------------------------------
    def estop(self, reason: str = "E-stop") -> None:
        """Request a stop; safe from signal handlers and other threads; acted on in the next check."""
        with self._lock:
            self._pending.append(("estop", reason))

    def device_event(self, ev: DeviceEvent) -> None:
        """Sink for driver events: critical ones stop the rig, the rest are recorded."""
        self.on_event(ev.time, f"device.{ev.kind}", {"device": ev.device, "message": ev.message,
                                                    "critical": ev.critical, **ev.data})
        if ev.critical:
            with self._lock:
                self._pending.append(("device", f"{ev.device}: {ev.kind}: {ev.message}"))
        else:
            self.warnings.append(ev)

    # -- the cyclic check ----------------------------------------------
    def check(self, t: float, angles, velocities, torques) -> bool:
        """One cycle's angles (rad) and measured torques (N m); stop now if anything is wrong. True: stopped."""
        if self._pending:
            with self._lock:
                pending, self._pending = self._pending, []
            if self.stop is None:
                self.trigger(t, *pending[0])
        if self.stop is not None:
            if t >= self._resend_at:
                self._stop_all(t)
            return True
        lo, hi = self.angle_range
        for name, angle in zip(self.names, angles):
            if not lo <= angle <= hi:
                self.trigger(t, "angle", f"{name} at {angle:+.4f} rad is outside [{lo}, {hi}] rad")
                return True
        for name, torque in zip(self.names, torques):
            if abs(torque) > self.max_measured_torque:
                self.trigger(t, "torque", f"{name} reads {torque:+.3f} N m, limit {self.max_measured_torque} N m")
                return True
        return False

    def trigger(self, t: float, cause: str, message: str, disable_now: bool = True) -> None:
        """Stop now: every enable line off, every current command 0; the first cause is kept."""
        if self.stop is None:
            self.stop = Stop(t, cause, message, "disable")
            self.on_event(t, "safety.stop", {"cause": cause, "message": message, "reaction": "disable"})
        self._stop_all(t)

    def _stop_all(self, t: float) -> None:
        self._resend_at = t + RESEND_EVERY
        for act in self.actuators:
            try:
                act.emergency_stop()
            except Exception as exc:  # a dead bus must not keep the other handle's stop from going out
                self.on_event(t, "safety.stop_failed", {"device": act.name, "message": str(exc)})

    def reset(self, t: float) -> None:
        """Explicit reset after a stop: clears the latch; enabling again is the caller's decision."""
        if self.stop is not None:
            self.on_event(t, "safety.reset", {"after": self.stop.cause})
        self.stop = None
        with self._lock:
            self._pending.clear()
