"""Virtual coupling (eq. 5.15) rendered through the two handles' I/O modules, over the bus in lockstep.

Two emulated handles on one bus, a passive hand at each (hand 1 pushes 1 N m for 2 s); each cycle the
controller reads both encoders, computes the spring torques and sends them as current commands. The
torque commanded in a cycle, as sent in the RPDO (converter code x torque per code), is k_VC times the
difference of the angles read in that cycle, within half a converter step.
"""

from __future__ import annotations

import struct

import pytest
from conftest import Wire

from hicdev.controllers.virtual_coupling import VirtualCoupling
from hicdev.drivers.cia401 import Cia401IoModule
from hicdev.drivers.cia406 import Cia406Encoder
from hicdev.drivers.wrist_actuator import AmplifierActuator
from hicdev.emulators.wrist_handle import WristHandleSim
from hicdev.models.passive_wrist import PassiveWrist
from hicdev.models.wrist_hardware import PEAK_CURRENT, SENSOR_CAPACITY, TORQUE_CONSTANT

NODES = ((21, 22), (23, 24))  # (I/O module, encoder) per handle
STEP = TORQUE_CONSTANT * PEAK_CURRENT / 32767  # N m per converter code


@pytest.fixture
def wire():
    """Lockstep only: the closed loop needs one SYNC per cycle in step with the test."""
    w = Wire("lockstep")
    yield w
    w.close()


def test_coupling_torque_as_sent_is_k_times_the_angle_difference_read(wire):
    hands = (PassiveWrist(push=1.0, push_start=0.0, push_duration=2.0), PassiveWrist())
    sims = [WristHandleSim(io, enc, seed=k, participant=h) for k, ((io, enc), h) in enumerate(zip(NODES, hands))]
    for sim in sims:
        wire.serve(sim)
        sim.power_on()
    port = wire.port(clock=sims[0].time)
    rpdo = {}
    port.taps.append(lambda t, arb, data, rx: None if rx else rpdo.__setitem__(arb, data))
    encs, acts = [], []
    for io_id, enc_id in NODES:
        enc = Cia406Encoder(port, enc_id, f"encoder {enc_id}")
        io = Cia401IoModule(port, io_id, f"io {io_id}")
        for dev in (enc, io):
            dev.find(2.0)
            dev.configure()
        act = AmplifierActuator(io, f"actuator {io_id}", TORQUE_CONSTANT, PEAK_CURRENT, SENSOR_CAPACITY,
                                torque_limit=5.0)
        act.enable()
        encs.append(enc)
        acts.append(act)
    coupling = VirtualCoupling(17.2, torque_limit=5.0)
    worst = peak = 0.0
    for _ in range(3000):
        port.send(0x080, b"")
        assert port.wait_until(lambda: all(e.pending for e in encs) and all(a.pending for a in acts), 1.0)
        for e, a in zip(encs, acts):
            e.read()
            a.read()
        t1, t2 = coupling.torques(encs[0].angle, encs[1].angle)
        acts[0].set_torque(t1)
        acts[1].set_torque(t2)
        for a in acts:
            a.write()
        sent = [struct.unpack("<Bh", rpdo[0x200 + io])[1] * STEP for io, _ in NODES]
        want = 17.2 * (encs[1].angle - encs[0].angle)
        worst = max(worst, abs(sent[0] - want), abs(sent[1] + want))
        peak = max(peak, encs[1].angle)
    assert worst <= STEP / 2 + 1e-12
    # The push moved the pair: 1 N m against two passive wrists of 2 N m/rad is 0.25 rad, and the spring
    # pulled the second handle along; relaxed, both come back.
    assert peak > 0.15
    assert abs(sims[0].handle.angle) < 0.1 and abs(sims[1].handle.angle) < 0.1
