"""Cycle applications: what the control loop computes each cycle.

An application sees device interfaces only (axes, a force function) and a
recorder. The loop calls ``positions()``, ``velocities()`` and ``forces()`` for
the safety check, then ``cycle(t, stopped)``.
"""

from __future__ import annotations

from typing import Callable

from hicdev.controllers.admittance import Admittance


class AdmittanceApp:
    """Admittance control of two axes from the measured interaction force."""

    def __init__(self, axes, force: Callable[[], tuple[float, float]], admittance: Admittance,
                 recorder=None, perturbation: Callable[[float], tuple[float, float]] | None = None,
                 wrench: Callable[[], list] | None = None):
        self.axes = axes
        self.force = force
        self.adm = admittance
        self.perturbation = perturbation
        self.active = True
        self.u_pert = (0.0, 0.0)
        self._wrench = wrench
        self._ch = None
        if recorder is not None:
            self._ch = (
                recorder.define_channel("/axes", {"x1": "m", "x2": "m", "v1": "m/s", "v2": "m/s",
                                                  "target1": "m", "target2": "m",
                                                  "statusword1": "", "statusword2": ""},
                                        "cart positions, velocities, set-points and CiA 402 statuswords"),
                recorder.define_channel("/force", {"fx": "N", "fy": "N", "fz": "N",
                                                   "mx": "N m", "my": "N m", "mz": "N m"},
                                        "JR3 wrench in the sensor frame"),
                recorder.define_channel("/admittance", {"u1": "N", "u2": "N", "upert1": "N", "upert2": "N",
                                                        "v1": "m/s", "v2": "m/s", "a1": "m/s^2", "a2": "m/s^2"},
                                        "admittance input force (eq. 3.40), perturbation, virtual state"),
            )

    def start(self) -> None:
        a, b = self.axes
        self.adm.reset((a.position, b.position))
        a.set_target(a.position)
        b.set_target(b.position)

    def positions(self):
        a, b = self.axes
        return (a.position, b.position)

    def velocities(self):
        a, b = self.axes
        return (a.velocity, b.velocity)

    def forces(self):
        return self.force()

    def cycle(self, t: float, stopped: bool) -> None:
        a, b = self.axes
        f = self.force()
        if not stopped and self.active:
            up = self.perturbation(t) if self.perturbation is not None else (0.0, 0.0)
            self.u_pert = up
            x = self.adm.update(f, up)
            a.set_target(x[0])
            b.set_target(x[1])
            a.write()
            b.write()
        if self._ch is not None:
            adm = self.adm
            ch_axes, ch_force, ch_adm = self._ch
            ch_axes.write(t, (a.position, b.position, a.velocity, b.velocity, a.target, b.target,
                              a.statusword, b.statusword))
            if self._wrench is not None:
                ch_force.write(t, self._wrench())
            ch_adm.write(t, (adm.u[0], adm.u[1], self.u_pert[0], self.u_pert[1],
                             adm.v[0], adm.v[1], adm.a[0], adm.a[1]))
