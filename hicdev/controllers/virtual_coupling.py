"""Virtual coupling of two wrist handles (thesis eq. 5.15): a virtual spring between the angles.

    tau_1 = k_VC (theta_2 - theta_1),   tau_2 = k_VC (theta_1 - theta_2)

each clipped to the rig's torque limit; uncoupled (solo trials) both are 0.

Only the spring of eq. 5.15, not yet stable at twice the thesis's stiffness
on the emulated rig: rendered through a 1 kHz loop (angle read at SYNC,
torque applied over the next period) it adds negative damping of roughly
k_VC x delay, which passive hands of 0.02 Nm s/rad (assumed) do not outweigh
at 34.4 Nm/rad. ``bench/bench_coupling_stability.py`` (hand 1 pushes 1 Nm for
2 s, 20 s, torque limit 5 Nm) printed max |theta_1 - theta_2| per 2 s window:
at 17.2 Nm/rad 5.4e-2 ... 3.5e-4 rad (decays to a one-count limit cycle), at
34.4 Nm/rad 5.6e-2, 9.8e-2, 2.1e-1, then 2.2e-1 rad (grows to a limit cycle
at the torque limit). A damper (or a delay-compensated spring) belongs here.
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
