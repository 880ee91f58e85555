"""Units of the Copley amplifier's CANopen objects: the one table the driver and the emulator share.

Source: Copley Motion Library (CML), AmpUnits.cpp, ``Amp::PosUser2Load``,
``Amp::VelUser2Load``, ``Amp::AccUser2Load``, ``Amp::JrkUser2Load`` and their
doc comments (devices.md, "Checked against primary sources"): positions in
encoder counts, velocities in 0.1 counts/s, accelerations and decelerations in
10 counts/s^2, jerk in 100 counts/s^3. The velocity loop's limits (0x2100-0x2102)
are in 1000 counts/s^2 instead (CML AmpParam.cpp, ``Amp::GetVelLoopConfig``: "not
in standard amplifier units of 10 cts/sec^2. Rather, they are in 1000 cts/sec^2").

A drive value is ``SI value * counts_per_m / COUNTS_PER_UNIT[kind]``.
"""

from __future__ import annotations

# Encoder counts per drive unit, by kind of quantity.
COUNTS_PER_UNIT = {"position": 1.0, "velocity": 0.1, "acceleration": 10.0, "jerk": 100.0,
                   "vloop_acceleration": 1000.0}

# Kind of quantity of each object that carries one (index, sub).
OBJECT_KIND = {
    (0x6062, 0): "position", (0x6064, 0): "position", (0x607A, 0): "position", (0x60F4, 0): "position",
    (0x2120, 0): "position", (0x6065, 0): "position", (0x607D, 1): "position", (0x607D, 2): "position",
    (0x606C, 0): "velocity", (0x6081, 0): "velocity", (0x60FF, 0): "velocity",
    (0x6083, 0): "acceleration", (0x6084, 0): "acceleration", (0x6085, 0): "acceleration",
    (0x2102, 0): "vloop_acceleration",
}

# The unit text the EDS gives each of those objects.
UNIT_TEXT = {"position": "counts", "velocity": "0.1 counts/s", "acceleration": "10 counts/s^2",
             "jerk": "100 counts/s^3", "vloop_acceleration": "1000 counts/s^2"}


def si_per_unit(kind: str, counts_per_m: float) -> float:
    """SI units (m, m/s, m/s^2, m/s^3) in one drive unit of ``kind`` on an encoder of ``counts_per_m``."""
    return COUNTS_PER_UNIT[kind] / counts_per_m


def to_drive(kind: str, value: float, counts_per_m: float) -> int:
    """An SI value as the drive's integer units (rounded)."""
    return round(value * counts_per_m / COUNTS_PER_UNIT[kind])


def from_drive(kind: str, raw: int, counts_per_m: float) -> float:
    """A drive value in SI units."""
    return raw * COUNTS_PER_UNIT[kind] / counts_per_m
