"""Virtual coupling of two wrist handles (thesis eq. 5.15): a virtual spring between the angles.

    tau_1 = k_VC (theta_2 - theta_1),   tau_2 = k_VC (theta_1 - theta_2)

each clipped to the rig's torque limit; uncoupled (solo trials) both are 0.
Only the spring of eq. 5.15: rendered through a 1 kHz loop with a one-cycle
delay it adds negative damping of about k_VC x delay per handle (see the
report of issue 10 and bench numbers to come), which a stiffer spring or a
lightly damped hand does not outweigh; a damper for that belongs here.
"""

from __future__ import annotations

import math


class VirtualCoupling:
    def __init__(self, stiffness: float, torque_limit: float, coupled: bool = True):
        if not (stiffness >= 0 and math.isfinite(stiffness)):
            raise ValueError(f"virtual spring stiffness must be a finite number >= 0 N m/rad, got {stiffness!r}")
        if not torque_limit > 0:
            raise ValueError(f"torque limit must be > 0 N m, got {torque_limit!r}")
        self.stiffness, self.torque_limit, self.coupled = float(stiffness), float(torque_limit), coupled

    def torques(self, angle_1: float, angle_2: float) -> tuple[float, float]:
        """The torques (N m) on handles 1 and 2 for the angles (rad) read this cycle."""
        if not self.coupled:
            return 0.0, 0.0
        lim = self.torque_limit
        tau = self.stiffness * (angle_2 - angle_1)
        tau = -lim if tau < -lim else lim if tau > lim else tau
        return tau, -tau
