"""Admittance control: the measured interaction force moves a virtual mass-damper.

u_adm = M_adm x'' + D_adm x' (thesis eq. 3.40). The drives render the
resulting position by high-gain position control (cyclic synchronous
position). The sensor sits under the handle, so it reads the hand's force
minus the handle's inertial force (eq. 4.12); adding M_handle x'' back makes
the rendered mass M_adm rather than M_adm + M_handle.

The virtual dynamics are integrated exactly for a force held over one period
(zero-order hold), so the rendered velocity does not depend on the period.
"""

from __future__ import annotations

import math


class Admittance:
    def __init__(self, mass, damping, handle_mass, period: float):
        self.M = [float(m) for m in mass]
        self.D = [float(d) for d in damping]
        self.Mh = [float(m) for m in handle_mass]
        self.T = period
        self._decay = [math.exp(-d * period / m) if d > 0 else 1.0 for m, d in zip(self.M, self.D)]
        self.x = [0.0, 0.0]
        self.v = [0.0, 0.0]
        self.a = [0.0, 0.0]
        self.u = [0.0, 0.0]

    def reset(self, position) -> None:
        self.x = [float(position[0]), float(position[1])]
        self.v = [0.0, 0.0]
        self.a = [0.0, 0.0]

    def update(self, force, u_pert=(0.0, 0.0)):
        """Advance one period under the measured force; returns the new position set-points."""
        T = self.T
        for i in (0, 1):
            u = force[i] + self.Mh[i] * self.a[i] + u_pert[i]
            M, D, e = self.M[i], self.D[i], self._decay[i]
            v = self.v[i]
            if D > 0:
                vinf = u / D
                v_new = vinf + (v - vinf) * e
                self.x[i] += vinf * T + (v - vinf) * (1.0 - e) * M / D
            else:
                v_new = v + u / M * T
                self.x[i] += (v + v_new) * 0.5 * T
            self.a[i] = (v_new - v) / T
            self.v[i] = v_new
            self.u[i] = u
        return self.x
