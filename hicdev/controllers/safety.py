"""The safety supervisor: any doubt stops the rig, and it stays stopped until an explicit reset.

Causes of a stop: a workspace breach, an over-force or over-speed, an E-stop
(key, signal or API call, any thread), and every critical device event
(heartbeat loss, drive fault or EMCY, JR3 saturation or a missing acknowledge,
a cycle with no answer). A stop sends quick stop and then disable to every
axis in the same cycle (the drives apply the controlword on receipt), and
records why.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable

from hicdev.devices import Axis, DeviceEvent


@dataclass
class Stop:
    time: float
    cause: str      # "workspace", "force", "velocity", "estop", "device", "no_answer"
    message: str


class SafetySupervisor:
    def __init__(self, axes: list[Axis], workspace, max_force: float, max_velocity: float,
                 on_event: Callable[[float, str, dict], None] | None = None):
        self.axes = axes
        self.workspace = [tuple(r) for r in workspace]
        self.max_force = max_force
        self.max_velocity = max_velocity
        self.on_event = on_event or (lambda t, kind, fields: None)
        self.stop: Stop | None = None
        self._pending: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self.warnings: list[DeviceEvent] = []

    @property
    def stopped(self) -> bool:
        return self.stop is not None

    # -- inputs from anywhere ------------------------------------------
    def estop(self, reason: str = "E-stop") -> None:
        """Request a stop; safe from signal handlers and other threads, acted on at once if idle."""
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
    def check(self, t: float, position, velocity, force) -> bool:
        """Check one cycle's samples; stop now if anything is wrong. Returns True when stopped."""
        if self._pending:
            with self._lock:
                pending, self._pending = self._pending, []
            if self.stop is None:
                cause, msg = pending[0]
                self.trigger(t, cause, msg)
        if self.stop is not None:
            return True
        for i, (lo, hi) in enumerate(self.workspace):
            if not lo <= position[i] <= hi:
                self.trigger(t, "workspace", f"x{i + 1} = {position[i]:+.4f} m is outside [{lo}, {hi}] m")
                return True
        for i in range(len(velocity)):
            if abs(velocity[i]) > self.max_velocity:
                self.trigger(t, "velocity", f"x{i + 1} moves at {velocity[i]:+.3f} m/s, limit {self.max_velocity}")
                return True
        for i in range(len(force)):
            if abs(force[i]) > self.max_force:
                self.trigger(t, "force", f"force {i + 1} is {force[i]:+.1f} N, limit {self.max_force}")
                return True
        return False

    def trigger(self, t: float, cause: str, message: str) -> None:
        """Quick stop and disable every axis now; the first cause is the one kept."""
        if self.stop is None:
            self.stop = Stop(t, cause, message)
            self.on_event(t, "safety.stop", {"cause": cause, "message": message})
        for axis in self.axes:
            try:
                axis.emergency_stop()
            except Exception as exc:  # a dead bus must not hide the other axes' stop
                self.on_event(t, "safety.stop_failed", {"device": axis.name, "message": str(exc)})

    def reset(self, t: float) -> None:
        """Explicit reset after a stop: clears the latch; enabling again is the caller's decision."""
        if self.stop is not None:
            self.on_event(t, "safety.reset", {"after": self.stop.cause})
        self.stop = None
        with self._lock:
            self._pending.clear()
