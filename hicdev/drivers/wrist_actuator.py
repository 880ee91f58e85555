"""A wrist handle's actuator through a CiA 401 I/O module; implements ``devices.WristActuator``.

The wiring (docs/devices.md, "Wrist rig"): analog output 1 = amplifier current
command, +-10 V = +-peak current; digital output bit 0 = amplifier enable;
analog input 1 = TRT-100 torque sensor, +-10 V = +-capacity; digital input
bit 0 = amplifier fault. Torque = torque constant x current. Nothing of this
is CAN-specific above :class:`~hicdev.drivers.cia401.Cia401IoModule`.
"""

from __future__ import annotations

from typing import Callable

from hicdev.devices import DeviceError, DeviceEvent
from hicdev.drivers.cia401 import FULL_SCALE_CODE, Cia401IoModule

ENABLE_LINE, FAULT_LINE = 0x01, 0x01


class AmplifierActuator:
    """Torque in N m to a current-mode amplifier, torque sensed by an analog sensor, over ``io``."""

    def __init__(self, io: Cia401IoModule, name: str, torque_constant: float, peak_current: float,
                 sensor_capacity: float, torque_limit: float | None = None,
                 events: Callable[[DeviceEvent], None] | None = None):
        if not (torque_constant > 0 and peak_current > 0 and sensor_capacity > 0):
            raise ValueError(f"{name}: torque constant, peak current and sensor capacity must be > 0")
        peak_torque = torque_constant * peak_current
        if torque_limit is not None and not 0 < torque_limit <= peak_torque:
            raise ValueError(f"{name}: torque limit {torque_limit!r} N m must be in (0, {peak_torque:g}] "
                             "(the peak current's torque)")
        self.io, self.name, self.events = io, name, events
        self.torque_constant, self.peak_current, self.sensor_capacity = torque_constant, peak_current, sensor_capacity
        self.torque_limit = peak_torque if torque_limit is None else float(torque_limit)
        self._nm_per_code = peak_torque / FULL_SCALE_CODE     # command: code -> N m
        self._sensor_nm_per_code = sensor_capacity / FULL_SCALE_CODE
        self._code = 0
        self._enable = False
        self._fault = False

    def _emit(self, kind: str, message: str, **data) -> None:
        if self.events is not None:
            self.events(DeviceEvent(self.name, kind, message, self.io.port.now(), data, True, True))

    def enable(self) -> None:
        """Enable line on (torque zero); refused while the amplifier reports a fault."""
        self.io.read()
        if self.io.digital_in & FAULT_LINE:
            raise DeviceError(f"{self.name}: cannot enable: the amplifier's fault line is high")
        self._enable, self._code = True, 0
        self.write()

    def disable(self) -> None:
        self._enable, self._code = False, 0
        self.write()

    def emergency_stop(self) -> None:
        """Enable off and zero current now (one RPDO; never blocks)."""
        self._enable, self._code = False, 0
        if self.io.started:
            self.io.set_outputs(0, 0)
            self.io.write()

    def set_torque(self, torque: float) -> None:
        """Stage a torque (N m), clipped to the torque limit; :meth:`write` sends it."""
        if torque != torque:
            raise ValueError(f"{self.name}: torque is NaN")
        t = max(-self.torque_limit, min(self.torque_limit, torque))
        self._code = round(t / self._nm_per_code)

    def write(self) -> None:
        self.io.set_outputs(ENABLE_LINE if self._enable else 0, self._code if self._enable else 0)
        self.io.write()

    def read(self) -> None:
        self.io.read()
        fault = bool(self.io.digital_in & FAULT_LINE)
        if fault and not self._fault:
            self._emit("fault", f"{self.name}: the amplifier's fault line is high", digital_in=self.io.digital_in)
        self._fault = fault

    @property
    def commanded_torque(self) -> float:
        """N m as sent: the converter code times the torque per code (0 while disabled)."""
        return (self._code if self._enable else 0) * self._nm_per_code

    @property
    def commanded_current(self) -> float:
        return self.commanded_torque / self.torque_constant

    @property
    def measured_torque(self) -> float:
        return self.io.analog_in_code * self._sensor_nm_per_code

    @property
    def enabled(self) -> bool:
        return self._enable

    @property
    def fault(self) -> bool:
        return self._fault

    @property
    def fresh(self) -> bool:
        return self.io.fresh

    @property
    def pending(self) -> bool:
        return self.io.pending
