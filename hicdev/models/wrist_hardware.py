"""The hardware of one wrist handle (thesis section 5.4.1): amplifier, motor, torque sensor, inertia.

- :class:`BrushAmplifier`: a current-mode DC brush amplifier (Copley 413C in
  the thesis): a +-10 V command is +-peak current; the current follows with a
  first-order loop of ``bandwidth_hz``; an I2t budget folds the current back
  to the continuous limit; enable and fault lines.
- :class:`TorqueSensor`: the TRT-100 reaction torque sensor, 100 lb-in =
  11.29 Nm capacity both directions, +-10 V at capacity, Gaussian noise,
  saturating at capacity.
- :class:`WristHandle`: the manipulandum's inertia (0.0013 kg m^2, thesis
  Remark 5.11) turned by the motor (torque = torque constant x current) and
  the hand.

Every number not from the thesis is marked assumed, here and in docs/devices.md.
Scalar Python: each is stepped once per 1 ms cycle.
"""

from __future__ import annotations

import math

import numpy as np

PEAK_CURRENT = 20.0        # A (assumed: a 413C-class brush amplifier)
CONTINUOUS_CURRENT = 10.0  # A (assumed)
PEAK_TIME = 2.0            # s at peak current before the I2t foldback (assumed)
CURRENT_BANDWIDTH = 2000.0 # Hz, current loop (assumed)
PEAK_TORQUE = 15.0         # N m, Mavilor MSS8 (thesis 5.4.1)
TORQUE_CONSTANT = PEAK_TORQUE / PEAK_CURRENT  # N m/A (assumed: the peak current gives the thesis's peak torque)
SENSOR_CAPACITY = 11.29    # N m = 100 lb-in, TRT-100 (thesis 5.4.1; devices.md)
SENSOR_NOISE = 0.01        # N m standard deviation (assumed)
HANDLE_INERTIA = 0.0013    # kg m^2, manipulandum (thesis Remark 5.11)
HANDLE_DAMPING = 0.001     # N m s/rad, bearing friction (assumed)
FULL_SCALE_V = 10.0        # V at the converters' full scale


class BrushAmplifier:
    """Current-mode amplifier: :meth:`step` with the command in volts; :attr:`current` in A."""

    def __init__(self, peak_current: float = PEAK_CURRENT, continuous_current: float = CONTINUOUS_CURRENT,
                 peak_time: float = PEAK_TIME, bandwidth_hz: float = CURRENT_BANDWIDTH):
        if not 0 < continuous_current <= peak_current:
            raise ValueError(f"need 0 < continuous current <= peak current, got {continuous_current!r}, "
                             f"{peak_current!r} A")
        self.peak_current = float(peak_current)
        self.continuous_current = float(continuous_current)
        self.bandwidth_hz = float(bandwidth_hz)
        self._budget = (peak_current ** 2 - continuous_current ** 2) * peak_time  # A^2 s above continuous
        self.i2t = 0.0            # A^2 s used of the budget
        self.current = 0.0        # A
        self.enabled = False      # enable line
        self.fault = False        # fault line (latched until power cycle or reset)
        self.foldback = False
        self._alpha_key = (math.nan, math.nan)  # (dt, bandwidth) of the cached alpha
        self._alpha = 0.0

    def inject_fault(self) -> None:
        """An amplifier fault (short circuit, over-temperature): output off, fault line high."""
        self.fault = True

    def reset_fault(self) -> None:
        self.fault = False

    def step(self, dt: float, command_v: float) -> float:
        """Advance ``dt`` s with ``command_v`` volts on the command input; the current (A) at the end."""
        if not self.enabled or self.fault:
            self.current = 0.0  # output stage off
        else:
            # clamps as comparisons (max/min calls cost more than the rest of the step); the same values
            v = FULL_SCALE_V if command_v > FULL_SCALE_V else -FULL_SCALE_V if command_v < -FULL_SCALE_V else command_v
            target = v / FULL_SCALE_V * self.peak_current
            limit = self.continuous_current if self.foldback else self.peak_current
            target = limit if target > limit else -limit if target < -limit else target
            if (dt, self.bandwidth_hz) != self._alpha_key:  # the same every cycle: exp() once
                self._alpha_key = (dt, self.bandwidth_hz)
                self._alpha = 1.0 - math.exp(-2.0 * math.pi * self.bandwidth_hz * dt)
            self.current += self._alpha * (target - self.current)
        excess = self.current * self.current - self.continuous_current ** 2
        i2t = self.i2t + excess * dt
        self.i2t = i2t if i2t > 0.0 else 0.0
        if self.i2t >= self._budget:
            self.foldback = True
        elif self.i2t == 0.0:
            self.foldback = False
        return self.current


class TorqueSensor:
    """TRT-100: output volts for a true torque; noise from a seeded generator."""

    def __init__(self, capacity: float = SENSOR_CAPACITY, noise: float = SENSOR_NOISE, seed: int = 0):
        if not capacity > 0 or not noise >= 0:
            raise ValueError(f"torque sensor capacity must be > 0 and noise >= 0, got {capacity!r}, {noise!r}")
        self.capacity = float(capacity)
        self.noise = float(noise)
        self._rng = np.random.default_rng(seed)
        self._normals: list[float] = []  # standard normal draws, 1024 at a time (one numpy call, not one per sample)
        self._normal_i = 0

    def _normal(self) -> float:
        """The next standard normal draw: the same stream as one ``rng.normal`` call per sample."""
        i = self._normal_i
        if i >= len(self._normals):
            self._normals = self._rng.standard_normal(1024).tolist()
            i = 0
        self._normal_i = i + 1
        return self._normals[i]

    def volts(self, torque: float) -> float:
        # 0.0 + noise * z is what rng.normal(0.0, noise) returns, to the bit
        measured = torque + (0.0 + self.noise * self._normal() if self.noise else 0.0)
        measured = max(-self.capacity, min(self.capacity, measured))
        return measured / self.capacity * FULL_SCALE_V


class WristHandle:
    """The manipulandum on the motor shaft: J theta'' = tau_motor + tau_hand - b theta'."""

    def __init__(self, inertia: float = HANDLE_INERTIA, damping: float = HANDLE_DAMPING,
                 torque_constant: float = TORQUE_CONSTANT, angle: float = 0.0):
        if not inertia > 0 or not damping >= 0 or not torque_constant > 0:
            raise ValueError("handle inertia and torque constant must be > 0, damping >= 0")
        self.inertia, self.damping, self.torque_constant = float(inertia), float(damping), float(torque_constant)
        self._inv_inertia = 1.0 / self.inertia
        self.angle = float(angle)    # rad
        self.velocity = 0.0          # rad/s
        self.motor_torque = 0.0      # N m, last step
        self.hand_torque = 0.0       # N m, last step: what the torque sensor carries

    def set_added_inertia(self, inertia: float) -> None:
        """Inertia that turns with the handle from now on (a hand that holds it rigidly), kg m^2."""
        if not inertia >= 0:
            raise ValueError(f"added inertia must be >= 0 kg m^2, got {inertia!r}")
        self._inv_inertia = 1.0 / (self.inertia + inertia)

    def step(self, dt: float, current: float, hand_torque: float, substeps: int = 4) -> None:
        """Advance ``dt`` with the motor current (A) and the hand's torque (N m) held (semi-implicit Euler)."""
        tau = self.torque_constant * current
        self.motor_torque, self.hand_torque = tau, hand_torque
        h = dt / substeps
        inv_j, b = self._inv_inertia, self.damping
        v, x = self.velocity, self.angle
        for _ in range(substeps):
            v += h * (tau + hand_torque - b * v) * inv_j
            x += h * v
        self.velocity, self.angle = v, x
