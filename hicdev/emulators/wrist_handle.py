"""One emulated wrist handle: the I/O module and the encoder counter on the bus, the hardware behind them.

I/O module analog out -> amplifier command, digital out bit 0 -> enable;
amplifier current x torque constant -> motor torque on the handle; the hand's
torque through the TRT-100 -> analog in; amplifier fault -> digital in bit 0;
the handle's angle -> quadrature lines -> the counter module. Ground truth
(true angle, current, torques) is in the models' attributes.
"""

from __future__ import annotations

from hicdev.emulators.cia401 import IoModule
from hicdev.emulators.cia406 import EncoderModule
from hicdev.emulators.node import NodeGroup
from hicdev.models.quadrature import QuadratureEncoder
from hicdev.models.wrist_hardware import BrushAmplifier, TorqueSensor, WristHandle

FAULT_LINE, ENABLE_LINE = 0x01, 0x01  # digital in bit 0, digital out bit 0 (this rig's wiring)


class WristHandleSim(NodeGroup):
    """The nodes of one handle; :attr:`hand_torque` (N m) is what the person applies.

    With a ``participant`` (:class:`~hicdev.models.interface.WristHandleParticipant`) the hand's torque
    is the participant's each cycle, from the handle's state at the cycle's start, and the inertia the
    participant brings (its ``inertia``, a hand holding the handle rigidly) turns with the handle.
    """

    def __init__(self, io_node: int, encoder_node: int, seed: int = 0, period: float = 0.001,
                 sensor_noise: float | None = None, participant=None):
        self.amplifier = BrushAmplifier()
        self.handle = WristHandle()
        self.sensor = TorqueSensor(seed=seed) if sensor_noise is None else TorqueSensor(noise=sensor_noise, seed=seed)
        self.quadrature = QuadratureEncoder()
        self.io = IoModule(io_node)
        self.encoder = EncoderModule(encoder_node, self.quadrature)
        self.hand_torque = 0.0
        self.participant = participant
        if participant is not None:
            self.handle.set_added_inertia(getattr(participant, "inertia", 0.0))
            participant.reset(0.0, self.handle.angle)
        super().__init__([self.io, self.encoder], period)
        self._sample_inputs()

    def power_on(self) -> None:
        for node in self.nodes:
            node.power_on()

    def _sample_inputs(self) -> None:
        self.io.set_inputs(self.sensor.volts(self.handle.hand_torque), FAULT_LINE if self.amplifier.fault else 0)

    def advance(self, dt: float) -> None:
        io, amp, handle = self.io, self.amplifier, self.handle
        if self.participant is not None:
            self.hand_torque = self.participant.step(self.t, dt, handle.angle, handle.velocity,
                                                     handle.motor_torque, None)
        amp.enabled = bool(io.digital_out & ENABLE_LINE)
        current = amp.step(dt, io.analog_out_v)
        handle.step(dt, current, self.hand_torque)
        self._sample_inputs()
        self.encoder.shaft_angle = handle.angle
        self.encoder.advance(dt)
