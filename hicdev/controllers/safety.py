"""The safety supervisor: any doubt stops the rig, and it stays stopped until an explicit reset.

Causes of a stop: a workspace breach, an over-force or over-speed, an E-stop
(key, signal or API call, any thread), and every critical device event
(heartbeat loss, drive fault or EMCY, JR3 saturation, a frame gap or a
missing acknowledge, a cycle with no answer). A stop sends quick stop to
every axis in the same cycle (the drives apply the controlword on receipt):
each drive brakes its cart on the quick-stop ramp and then disables itself,
so nothing coasts into an end stop with a hand on the handle. Only a drive's
own fault, or a drive that is gone (heartbeat lost, rebooted, out of NMT
operational, silent on SYNC), disables at once instead: that drive cannot be
trusted to brake, or cannot be reached to. The event says which
(``DeviceEvent.disable_now``). While stopped, every cycle checks the axes:
one still OPERATION ENABLED (the stop frame was lost) is sent the stop again,
and one not disabled within ``ramp_timeout`` is disabled outright.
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
    reaction: str = "quick_stop"  # "quick_stop" (ramp, then disable) or "disable" (at once)


class SafetySupervisor:
    def __init__(self, axes: list[Axis], workspace, max_force: float, max_velocity: float,
                 on_event: Callable[[float, str, dict], None] | None = None, ramp_timeout: float = 0.5):
        self.axes = axes
        self.workspace = [tuple(r) for r in workspace]
        self.max_force = max_force
        self.max_velocity = max_velocity
        self.on_event = on_event or (lambda t, kind, fields: None)
        self.stop: Stop | None = None
        self._pending: list[tuple[str, str, bool]] = []
        self._lock = threading.Lock()
        self.warnings: list[DeviceEvent] = []
        self.ramp_timeout = ramp_timeout  # s for a quick-stop ramp to end in switch on disabled
        self._resend_at = 0.0
        self._disabled_hard = False

    @property
    def stopped(self) -> bool:
        return self.stop is not None

    # -- inputs from anywhere ------------------------------------------
    def estop(self, reason: str = "E-stop") -> None:
        """Request a stop; safe from signal handlers and other threads, acted on at once if idle."""
        with self._lock:
            self._pending.append(("estop", reason, False))

    def device_event(self, ev: DeviceEvent) -> None:
        """Sink for driver events: critical ones stop the rig, the rest are recorded."""
        self.on_event(ev.time, f"device.{ev.kind}", {"device": ev.device, "message": ev.message,
                                                    "critical": ev.critical, **ev.data})
        if ev.critical:
            with self._lock:
                self._pending.append(("device", f"{ev.device}: {ev.kind}: {ev.message}", ev.disable_now))
        else:
            self.warnings.append(ev)

    # -- the cyclic check ----------------------------------------------
    def check(self, t: float, position, velocity, force) -> bool:
        """Check one cycle's samples; stop now if anything is wrong. Returns True when stopped."""
        if self._pending:
            with self._lock:
                pending, self._pending = self._pending, []
            if self.stop is None:
                cause, msg, disable_now = pending[0]
                self.trigger(t, cause, msg, disable_now=disable_now)
            elif any(p[2] for p in pending) and not self._disabled_hard:
                # A drive faulted or vanished while the others ramp: nobody waits for it to brake.
                self.on_event(t, "safety.disable_after_fault", {"message": next(p[1] for p in pending if p[2])})
                self._stop_axes(t, self.axes, disable_now=True)
                self._disabled_hard = True
        if self.stop is not None:
            self._follow_up(t)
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

    def trigger(self, t: float, cause: str, message: str, disable_now: bool = False) -> None:
        """Stop every axis now: quick stop on the ramp, or disable at once; the first cause is kept."""
        if self.stop is None:
            reaction = "disable" if disable_now else "quick_stop"
            self.stop = Stop(t, cause, message, reaction)
            self.on_event(t, "safety.stop", {"cause": cause, "message": message, "reaction": reaction})
            self._resend_at = t
            self._disabled_hard = disable_now
        self._stop_axes(t, self.axes, disable_now=disable_now)

    def _stop_axes(self, t: float, axes, disable_now: bool) -> None:
        for axis in axes:
            try:
                axis.emergency_stop(disable_now=disable_now)
            except Exception as exc:  # a dead bus must not hide the other axes' stop
                self.on_event(t, "safety.stop_failed", {"device": axis.name, "message": str(exc)})

    def _follow_up(self, t: float) -> None:
        """While stopped: resend a stop that did not arrive; disable what the ramp did not."""
        if t < self._resend_at:
            return
        self._resend_at = t + 0.01  # at most every 10 ms
        late = t - self.stop.time > self.ramp_timeout
        still_enabled = [a for a in self.axes if a.state == "OPERATION ENABLED"]
        if still_enabled and not late:
            self.on_event(t, "safety.stop_resent", {"devices": ",".join(a.name for a in still_enabled)})
            self._stop_axes(t, still_enabled, disable_now=False)
        if not self._disabled_hard and late:
            ramping = [a for a in self.axes if a.state in ("OPERATION ENABLED", "QUICK STOP ACTIVE")]
            if ramping:
                self.on_event(t, "safety.disable_after_ramp", {"devices": ",".join(a.name for a in ramping)})
                self._stop_axes(t, ramping, disable_now=True)
            self._disabled_hard = True

    def reset(self, t: float) -> None:
        """Explicit reset after a stop: clears the latch; enabling again is the caller's decision."""
        if self.stop is not None:
            self.on_event(t, "safety.reset", {"after": self.stop.cause})
        self.stop = None
        self._disabled_hard = False
        with self._lock:
            self._pending.clear()
