"""One linear axis: a cart of mass m on a rail with viscous friction, pushed by a motor.

(m + m_added) x'' = F_motor + F_external - b x'  with |F_motor| <= force_limit.

Scalar Python on purpose: a drive emulator calls :meth:`CartAxis.step` four
times per millisecond of simulated time, where a numpy call on one scalar
costs ten times the arithmetic.
"""

from __future__ import annotations

import math


class CartAxis:
    """Mass ``mass`` (kg), viscous friction ``viscous`` (N s/m), motor force limit ``force_limit`` (N)."""

    __slots__ = ("mass", "viscous", "force_limit", "position", "velocity", "motor_force", "_inv_mass")

    def __init__(self, mass: float, viscous: float = 0.0, force_limit: float = math.inf,
                 position: float = 0.0, velocity: float = 0.0):
        if not (mass > 0 and math.isfinite(mass)):
            raise ValueError(f"cart mass must be a positive finite number of kg, got {mass!r}")
        if not (viscous >= 0 and math.isfinite(viscous)):
            raise ValueError(f"viscous friction must be >= 0 N s/m, got {viscous!r}")
        if not force_limit > 0:
            raise ValueError(f"force limit must be > 0 N, got {force_limit!r}")
        self.mass = float(mass)
        self.viscous = float(viscous)
        self.force_limit = float(force_limit)
        self._inv_mass = 1.0 / self.mass
        self.position = float(position)
        self.velocity = float(velocity)
        self.motor_force = 0.0  # the force applied in the last step, after the limit

    def set_added_mass(self, kg: float) -> None:
        """Mass that moves with the cart from now on (a rigidly attached arm's endpoint inertia)."""
        self._inv_mass = 1.0 / (self.mass + kg)

    def reset(self, position: float = 0.0, velocity: float = 0.0) -> None:
        self.position = float(position)
        self.velocity = float(velocity)
        self.motor_force = 0.0

    def step(self, h: float, motor_force: float, external_force: float = 0.0) -> float:
        """Advance ``h`` seconds (semi-implicit Euler); returns the motor force applied after the limit."""
        limit = self.force_limit
        if motor_force > limit:
            motor_force = limit
        elif motor_force < -limit:
            motor_force = -limit
        v = self.velocity
        v += h * (motor_force + external_force - self.viscous * v) * self._inv_mass
        self.velocity = v
        self.position += h * v
        self.motor_force = motor_force
        return motor_force
