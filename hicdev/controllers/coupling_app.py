"""The cycle application of the dual wrist rig: the virtual coupling rendered through both actuators.

Each cycle, after the loop has read both encoders and both I/O modules: the
coupling torques (:class:`~hicdev.controllers.virtual_coupling.VirtualCoupling`)
from the angles read, staged and sent (one RPDO per module), unless the rig is
stopped; then the cycle is recorded on the channels of :data:`CHANNELS`.
"""

from __future__ import annotations

from typing import Callable

from hicdev.controllers.virtual_coupling import VirtualCoupling

# topic -> (fields with units, description); "" is a state or a dimensionless value
CHANNELS = {
    "/wrist/encoders": ({"theta1": "rad", "theta2": "rad", "omega1": "rad/s", "omega2": "rad/s",
                         "alarms1": "", "alarms2": ""},
                        "encoder angles as read (CiA 406 position value), velocity estimates, alarm bits 0x6503"),
    "/wrist/torque": ({"measured1": "N m", "measured2": "N m"},
                      "TRT-100 torque as read (CiA 401 analog input 0x6401 x capacity / full scale)"),
    "/wrist/command": ({"current1": "A", "current2": "A", "torque1": "N m", "torque2": "N m"},
                       "current commands as sent (analog output 0x6411) and their torque (x torque constant)"),
    "/wrist/coupling": ({"tau_vc1": "N m", "tau_vc2": "N m", "dtheta": "rad", "stiffness": "N m/rad",
                         "damping": "N m s/rad", "coupled": ""},
                        "virtual coupling torque (eq. 5.15 plus the delay-compensating damper) before the "
                        "converters, theta2 - theta1, the law's constants"),
    "/wrist/amplifiers": ({"enable1": "", "enable2": "", "fault1": "", "fault2": ""},
                          "amplifier enable lines (digital output bit 0) and fault lines (digital input bit 0)"),
}
TRUTH_CHANNEL = ("/wrist/truth", {"theta1": "rad", "theta2": "rad", "sensor1": "N m", "sensor2": "N m",
                                  "current1": "A", "current2": "A"},
                 "emulator ground truth (validation only): true angles, the torque through each sensor, "
                 "the amplifiers' currents, at the sample the controller read this cycle")


class CouplingApp:
    """Renders ``coupling`` between the handles of ``encoders`` and ``actuators`` ([h1, h2] each).

    ``truth()`` (emulated rig in lockstep only) returns the row of :data:`TRUTH_CHANNEL`.
    """

    def __init__(self, encoders, actuators, coupling: VirtualCoupling, recorder=None,
                 truth: Callable[[], tuple] | None = None):
        self.encoders, self.actuators, self.coupling = encoders, actuators, coupling
        self.tau = (0.0, 0.0)
        self._truth = truth
        self._ch = None
        self._truth_ch = None
        if recorder is not None:
            self._ch = [recorder.define_channel(topic, fields, desc) for topic, (fields, desc) in CHANNELS.items()]
            if truth is not None:
                self._truth_ch = recorder.define_channel(*TRUTH_CHANNEL)

    def start(self) -> None:
        self.coupling.reset()

    def positions(self):
        e1, e2 = self.encoders
        return (e1.angle, e2.angle)

    def velocities(self):
        e1, e2 = self.encoders
        return (e1.velocity, e2.velocity)

    def forces(self):
        a1, a2 = self.actuators
        return (a1.measured_torque, a2.measured_torque)

    def cycle(self, t: float, stopped: bool) -> None:
        (e1, e2), (a1, a2) = self.encoders, self.actuators
        if not stopped:
            self.tau = self.coupling.torques(e1.angle, e2.angle)
            a1.set_torque(self.tau[0])
            a2.set_torque(self.tau[1])
            a1.write()
            a2.write()
        else:
            self.tau = (0.0, 0.0)
        if self._ch is not None:
            self._record(t, e1, e2, a1, a2)

    def _record(self, t, e1, e2, a1, a2) -> None:
        enc, torque, command, coupling, amps = self._ch
        c = self.coupling
        enc.write(t, (e1.angle, e2.angle, e1.velocity, e2.velocity, e1.alarms, e2.alarms))
        torque.write(t, (a1.measured_torque, a2.measured_torque))
        command.write(t, (a1.commanded_current, a2.commanded_current, a1.commanded_torque, a2.commanded_torque))
        coupling.write(t, (self.tau[0], self.tau[1], e2.angle - e1.angle, c.stiffness, c.damping, int(c.coupled)))
        amps.write(t, (int(a1.enabled), int(a2.enabled), int(a1.fault), int(a2.fault)))  # 1/0: numeric columns
        if self._truth_ch is not None:
            self._truth_ch.write(t, self._truth())
