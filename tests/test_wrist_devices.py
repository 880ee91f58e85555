"""The wrist rig's devices on the wire: the CiA 406 encoder and the CiA 401 I/O module with the amplifier
and torque sensor behind it, the real drivers against the emulators, over every transport.

In lockstep nobody sends SYNC unless the test does: :meth:`Bench.cycle` sends one and waits for both
TPDOs, which is what moves simulated time. Literal values come from the sources in docs/devices.md
("Wrist rig"): x4 decoding of 5000 cpr = 20 000 counts/rev, 16-bit converters at +-32767 = +-10 V
(assumed), the frames of CiA 301's SDO and PDO protocols.
"""

from __future__ import annotations

import math
import time

import canopen
import numpy as np
import pytest
from conftest import Wire

from hicdev.devices import DeviceError, WristActuator, WristEncoder
from hicdev.drivers import cia401 as io_driver
from hicdev.drivers.canopen import SdoAbort, SdoClient
from hicdev.drivers.cia401 import Cia401IoModule
from hicdev.drivers.cia406 import Cia406Encoder
from hicdev.drivers.wrist_actuator import AmplifierActuator
from hicdev.emulators import cia401 as io_emulator
from hicdev.emulators.wrist_handle import WristHandleSim
from hicdev.models.quadrature import GRAY, QuadratureEncoder, decode_x4
from hicdev.models.wrist_hardware import (FULL_SCALE_V, PEAK_CURRENT, SENSOR_CAPACITY, TORQUE_CONSTANT,
                                         BrushAmplifier, TorqueSensor)

IO, ENC, MASTER = 21, 22, 1
COUNT = 2 * math.pi / 20000  # rad per count


class Bench:
    """One emulated handle served on the wire, the controller's port, both drivers and the actuator."""

    def __init__(self, wire, power: bool = True, master_timeout_ms: int | None = None, heartbeat_ms: int = 20,
                 sensor_noise: float | None = None):
        # On a thread the module watches the wall clock: a stall of this loaded test process longer
        # than the timeout is a silent controller to it. Lockstep time stalls with the test.
        if master_timeout_ms is None:
            master_timeout_ms = 50 if wire.lockstep else int(500 * wire.slack)
        self.wire = wire
        self.sim = WristHandleSim(IO, ENC, seed=3, sensor_noise=sensor_noise)
        wire.serve(self.sim)
        self.port = wire.port(clock=self.sim.time if wire.lockstep else None)
        self.sent: list[tuple[int, str]] = []
        self.got: list[tuple[int, str]] = []
        self.port.taps.append(lambda t, arb, data, rx: (self.got if rx else self.sent).append((arb, data.hex())))
        self.events = []
        timeout = (0.5 if wire.lockstep else 2.0) * wire.slack  # a thread on a loaded machine may lag
        self.enc = Cia406Encoder(self.port, ENC, "wrist encoder", heartbeat_ms=heartbeat_ms,
                                 events=self.events.append, sdo_timeout=timeout)
        self.io = Cia401IoModule(self.port, IO, "wrist io", heartbeat_ms=heartbeat_ms, master_node_id=MASTER,
                                 master_timeout_ms=master_timeout_ms, error_mask=0x01, error_value=0x00,
                                 events=self.events.append, sdo_timeout=timeout)
        self.act = AmplifierActuator(self.io, "wrist actuator", TORQUE_CONSTANT, PEAK_CURRENT, SENSOR_CAPACITY,
                                     events=self.events.append)
        self.sdo_io = SdoClient(self.port, IO, timeout, canopen.import_od(io_driver.eds_path(), IO))
        self.heartbeats = True
        self._next_beat = 0.0
        if power:
            self.sim.power_on()

    def up(self) -> None:
        for dev in (self.enc, self.io):
            dev.find(2.0 * self.wire.slack)
            dev.configure()
        self.beat()

    def beat(self) -> None:
        self.port.send(0x700 + MASTER, b"\x05")  # the controller's heartbeat, operational
        self.last_beat = self.port.now()

    def cycle(self, n: int = 1) -> None:
        """n control cycles: SYNC, both TPDOs, read, write; the controller's heartbeat every 10 ms.

        Before bring-up (no TPDOs yet) a cycle is a SYNC and an SDO round trip that orders after it.
        """
        for _ in range(n):
            if not (self.enc.started and self.io.started):
                self.port.send(0x080, b"")
                self.settle()
                continue
            if self.heartbeats and self.port.now() >= self._next_beat:
                self.beat()
                self._next_beat = self.port.now() + 0.010
            self.port.send(0x080, b"")
            ok = self.port.wait_until(lambda: self.enc.pending and self.io.pending, 1.0 * self.wire.slack)
            assert ok, "no TPDOs after SYNC"
            self.enc.read()
            self.act.read()
            self.act.write()

    def turn_to(self, angle: float, step: float = 0.01) -> None:
        """Turn the shaft (rad) at most ``step`` per cycle, as a hand would (no jump the counter cannot follow)."""
        handle = self.sim.handle
        while abs(angle - handle.angle) > 1e-12:
            handle.angle += max(-step, min(step, angle - handle.angle))
            handle.velocity = 0.0
            self.cycle()

    def settle(self) -> None:
        self.sdo_io.read(0x1000)


@pytest.fixture
def bench(wire):
    return Bench(wire)


def kinds(events, kind):
    return [e for e in events if e.kind == kind]


# --------------------------------------------------------------------------- models, literal values

def test_x4_decoding_counts_each_edge_and_flags_a_jump():
    # 00-01-11-10 forward: one count per edge (docs/devices.md, "Encoders").
    assert list(GRAY) == [0b00, 0b01, 0b11, 0b10]
    assert decode_x4(0b00, np.array([0b01, 0b11, 0b10, 0b00], dtype=np.uint8)) == (4, 0, 0b00)
    assert decode_x4(0b00, np.array([0b10, 0b11], dtype=np.uint8)) == (-2, 0, 0b11)
    assert decode_x4(0b00, np.array([0b11], dtype=np.uint8))[1] == 1   # 00 -> 11: illegal
    assert decode_x4(0b01, np.array([0b10], dtype=np.uint8))[1] == 1   # 01 -> 10: illegal
    enc = QuadratureEncoder()
    counts, illegal, _ = decode_x4(enc.state(0.0), enc.sample(0.0, 2 * math.pi, 0.5))  # 1 rev in 0.5 s
    assert (counts, illegal) == (20000, 0)  # 5000 cpr x4


def test_converters_are_16_bit_at_10_volts_in_emulator_and_driver():
    for f in (io_emulator.volts_to_code, io_driver.volts_to_code):
        assert (f(10.0), f(-10.0), f(0.0), f(5.0), f(12.0), f(-12.0)) == (32767, -32767, 0, 16384, 32767, -32768)
    assert io_driver.code_to_volts(32767) == 10.0


def test_amplifier_folds_back_to_continuous_current_after_its_i2t_budget():
    amp = BrushAmplifier(peak_current=20.0, continuous_current=10.0, peak_time=2.0)
    amp.enabled = True
    for _ in range(1000):
        amp.step(0.001, 10.0)
    assert amp.current == pytest.approx(20.0) and not amp.foldback
    for _ in range(1100):
        amp.step(0.001, 10.0)
    assert amp.foldback and amp.current == pytest.approx(10.0, abs=0.01)
    amp.enabled = False
    assert amp.step(0.001, 10.0) == 0.0


def test_amplifier_current_loop_follows_its_bandwidth_when_it_changes():
    # the loop's alpha is computed once per (dt, bandwidth): a new bandwidth or period takes effect at once
    amp = BrushAmplifier(bandwidth_hz=2000.0)
    amp.enabled = True
    assert amp.step(0.001, 5.0) == pytest.approx(10.0 * (1.0 - math.exp(-2.0 * math.pi * 2.0)))
    amp.current, amp.bandwidth_hz = 0.0, 100.0
    assert amp.step(0.001, 5.0) == pytest.approx(10.0 * (1.0 - math.exp(-2.0 * math.pi * 0.1)))
    amp.current = 0.0
    assert amp.step(0.0005, 5.0) == pytest.approx(10.0 * (1.0 - math.exp(-2.0 * math.pi * 0.05)))


def test_torque_sensor_noise_is_one_normal_draw_per_sample_of_its_seeded_generator():
    # drawn 1024 at a time: the same numbers, to the bit, as one rng.normal(0, noise) per sample
    sensor, rng = TorqueSensor(noise=0.01, seed=4), np.random.default_rng(4)
    got = [sensor.volts(1.0) for _ in range(3000)]
    want = [max(-SENSOR_CAPACITY, min(SENSOR_CAPACITY, 1.0 + rng.normal(0.0, 0.01))) / SENSOR_CAPACITY * FULL_SCALE_V
            for _ in range(3000)]
    assert got == want
    sensor.noise = 0.0  # noise off: no draw, the exact torque
    assert sensor.volts(2.0) == 2.0 / SENSOR_CAPACITY * FULL_SCALE_V


# --------------------------------------------------------------------------- encoder, CiA 406

def test_devices_implement_the_interfaces(bench):
    assert isinstance(bench.enc, WristEncoder) and isinstance(bench.act, WristActuator)


def test_encoder_bring_up_frames_and_zero_by_preset(wire):
    b = Bench(wire)
    b.turn_to(0.3)  # before bring-up nobody watches: the SYNCs still move time (TPDOs come after start)
    b.enc.find(2.0 * wire.slack)
    b.enc.configure()
    sdo = [d for arb, d in b.sent if arb == 0x600 + ENC]
    assert "2b00600004000000" in sdo   # 0x6000 = 0x0004: scaling on, code sequence CW up
    assert "23016000204e0000" in sdo   # 0x6001 = 20000 measuring units per revolution
    assert "23026000204e0000" in sdo   # 0x6002 = 20000: one revolution
    assert "23001a0120000460" in sdo   # TPDO1 entry 1 = 0x6004:00, 32 bits
    assert "23001a0210000365" in sdo   # TPDO1 entry 2 = 0x6503:00, 16 bits
    assert "2f00180201000000" in sdo   # TPDO1 on every SYNC
    assert "2303600000000000" in sdo   # preset 0x6003 = 0
    assert (0x000, "0116") in b.sent   # NMT start node 22
    b.enc.read()
    b.io.find(2.0 * wire.slack)
    b.io.configure()
    b.cycle()
    assert b.enc.angle == 0.0 and b.enc.position_counts == 0  # zero where the shaft stood
    b.turn_to(0.3 + 1000 * COUNT)  # 0.3 rad is count 954.93: 1000 counts on is 1954.93
    assert b.enc.position_counts == 1000 and b.enc.angle == pytest.approx(1000 * COUNT)


def test_encoder_angle_wraps_to_negative_and_follows_direction(wire):
    b = Bench(wire)
    b.up()
    b.turn_to(-0.25)
    assert b.enc.position_counts > 10000  # the position value wraps at the range 0x6002
    assert b.enc.angle == pytest.approx(-0.25, abs=COUNT)
    if wire.lockstep:  # on a thread the samples' spacing is the wall clock's (a slow VM: many periods)
        assert b.enc.velocity == pytest.approx(-10.0, abs=COUNT / 0.001)  # 0.01 rad per 1 ms cycle, +-1 count
    else:
        assert b.enc.velocity < 0
    b.turn_to(0.5)
    assert b.enc.angle == pytest.approx(0.5, abs=COUNT) and b.enc.healthy
    sdo = SdoClient(b.port, ENC, 0.5 * wire.slack, b.enc.od)
    assert sdo.read(0x6004) == b.enc.position_counts
    assert sdo.read(0x6500) == 0x0004 and sdo.read(0x6501) == 20000 and sdo.read(0x6504) == 0x0001
    with pytest.raises(SdoAbort) as info:
        sdo.write(0x6003, 0, 20000)  # a preset outside the range
    assert info.value.code == 0x06090030
    with pytest.raises(SdoAbort) as info:
        sdo.write(0x6004, 0, 5)      # the position value is read-only
    assert info.value.code == 0x06010002
    # Code sequence 1 (0x6000 bit 0): the count runs the other way.
    flipped = Cia406Encoder(b.port, ENC, "flipped", direction=-1, sdo_timeout=0.5 * wire.slack)
    b.enc.close()
    flipped.configure()
    b.enc = flipped
    b.turn_to(0.4)
    assert flipped.angle == pytest.approx(-(0.4 - 0.5), abs=COUNT)
    assert sdo.read(0x6500) == 0x0005


def test_illegal_transition_sets_the_alarm_with_an_emcy_until_preset(wire):
    b = Bench(wire)
    b.up()
    b.turn_to(0.1)
    b.sim.quadrature.inject_glitch()
    b.cycle(2)
    assert b.enc.alarms == 0x0001 and not b.enc.healthy
    alarm = kinds(b.events, "alarm")
    assert len(alarm) == 1 and alarm[0].disable_now and "position error" in alarm[0].message
    # EMCY: code 0x7305 LE, error register 0x01 (generic), alarms 0x0001, warnings 0x0000 (Baumer EAM sec. 8).
    assert (0x080 + ENC, "0573010100000000") in b.got
    assert any(e.kind == "emcy" and e.data["code"] == 0x7305 and e.disable_now for e in b.events)
    sdo = SdoClient(b.port, ENC, 0.5 * wire.slack, b.enc.od)
    assert sdo.read(0x6503) == 0x0001 and sdo.read(0x1001) == 0x01 and sdo.read(0x1003, 1) == 0x7305
    b.cycle(5)
    assert len(kinds(b.events, "alarm")) == 1  # one report while the alarm lasts
    b.enc.zero()
    assert (0x080 + ENC, "0000000000000000") in b.got  # error reset, register 0
    b.cycle()
    assert b.enc.alarms == 0 and b.enc.angle == 0.0 and b.enc.healthy


def test_a_shaft_too_fast_for_the_counter_misses_counts_and_alarms(wire):
    b = Bench(wire)
    b.up()
    b.turn_to(0.04, step=0.04)  # 127 counts in 200 samples: followed
    assert b.enc.alarms == 0
    # 477 counts in 200 samples: steps of 2 and 3 counts between samples; a step of 2 is 00 <-> 11,
    # illegal. (Steps of 4 or 5 would alias to none or one, undetected: x4 decoding cannot see them.)
    b.turn_to(0.19, step=0.15)
    assert b.enc.alarms & 0x0001
    assert b.sim.encoder.illegal_transitions > 0


def test_encoder_heartbeat_loss_is_reported(wire):
    b = Bench(wire)
    b.up()
    b.cycle(5)
    b.sim.encoder.power_off()
    for _ in range(200):
        b.port.send(0x080, b"")
        b.port.wait_until(lambda: b.io.pending, 1.0 * wire.slack)
        if not wire.lockstep:
            time.sleep(0.001)
        b.enc.read()
        if kinds(b.events, "heartbeat_lost"):
            break
    lost = kinds(b.events, "heartbeat_lost")
    assert lost and lost[0].device == "wrist encoder" and lost[0].disable_now


# --------------------------------------------------------------------------- I/O module, CiA 401

def test_io_bring_up_maps_the_pdos_and_sets_the_error_reaction(wire):
    b = Bench(wire)
    b.up()
    sdo = b.sdo_io
    assert [sdo.read(0x1600, k) for k in range(sdo.read(0x1600, 0) + 1)] == [2, 0x62000108, 0x64110110]
    assert [sdo.read(0x1A00, k) for k in range(sdo.read(0x1A00, 0) + 1)] == [2, 0x60000108, 0x64010110]
    assert sdo.read(0x1400, 2) == 255 and sdo.read(0x1800, 2) == 1
    assert sdo.read(0x1016, 1) == (MASTER << 16) | b.io.master_timeout_ms
    assert (sdo.read(0x6206, 1), sdo.read(0x6207, 1), sdo.read(0x6443, 1), sdo.read(0x6444, 1)) == (1, 0, 1, 0)
    assert sdo.read(0x1029, 1) == 0
    assert sdo.read(0x1000) & 0xFFFF == 401
    with pytest.raises(SdoAbort) as info:  # a mapping changes only while its PDO is disabled (CiA 301)
        sdo.write(0x1600, 0, 0)
    assert info.value.code == 0x08000022


def test_torque_command_goes_out_as_the_literal_rpdo_and_drives_the_motor(wire):
    b = Bench(wire)
    b.up()
    b.act.enable()
    assert (0x200 + IO, "010000") in b.sent  # enable line on, command 0
    b.act.set_torque(1.0)
    b.cycle()
    # 1 N m = 1 / (15 N m / 32767) = 2184.5 codes -> 2184 = 0x0888; enable bit 0.
    assert (0x200 + IO, "018808") in b.sent
    assert b.act.commanded_torque == pytest.approx(2184 * 15.0 / 32767)
    b.cycle(5)
    assert b.sim.io.analog_out_code == 2184 and b.sim.amplifier.enabled
    # The current loop has settled (2 kHz, assumed): the motor's torque is what was sent.
    assert b.sim.handle.motor_torque == pytest.approx(b.act.commanded_torque, rel=1e-6)
    assert b.sim.handle.velocity > 0
    b.act.set_torque(-100.0)  # clipped to the peak current's torque
    b.cycle()
    assert b.act.commanded_torque == pytest.approx(-15.0)
    b.act.emergency_stop()
    assert b.sent[-1] == (0x200 + IO, "000000")
    b.settle()
    assert b.sim.io.digital_out == 0 and b.sim.io.analog_out_code == 0


def test_measured_torque_is_the_sensors_within_its_noise_and_saturates(wire):
    b = Bench(wire)
    b.up()
    for torque in (2.0, -5.5, 0.0):
        b.sim.hand_torque = torque
        b.cycle(2)
        truth = b.sim.handle.hand_torque
        # noise 0.01 N m (assumed), one LSB of a 16-bit converter over 11.29 N m = 0.00034 N m
        assert b.act.measured_torque == pytest.approx(truth, abs=5 * 0.01 + SENSOR_CAPACITY / 32767)
    for torque, code in ((20.0, 32767), (-30.0, -32767)):
        b.sim.hand_torque = torque
        b.cycle(2)
        assert b.io.analog_in_code == code  # saturates at the capacity, both directions
        assert b.act.measured_torque == pytest.approx(math.copysign(SENSOR_CAPACITY, torque))


def test_amplifier_fault_line_is_reported_and_refuses_enable(wire):
    b = Bench(wire)
    b.up()
    b.act.enable()
    b.cycle()
    b.sim.amplifier.inject_fault()
    b.cycle(2)
    assert b.act.fault and b.io.digital_in & 0x01
    fault = kinds(b.events, "fault")
    assert len(fault) == 1 and fault[0].disable_now
    assert b.sim.amplifier.current == 0.0  # a faulted amplifier drives no current
    b.act.disable()
    with pytest.raises(DeviceError, match="fault line"):
        b.act.enable()


def test_io_module_turns_its_outputs_off_by_itself_when_the_controller_goes_silent(wire):
    timeout_ms = 50 if wire.lockstep else 200
    b = Bench(wire, master_timeout_ms=timeout_ms)
    b.up()
    b.act.enable()
    b.act.set_torque(2.0)
    b.cycle(20)
    assert b.sim.io.digital_out == 0x01 and b.sim.io.analog_out_code != 0
    emcys = []
    b.port.subscribe(0x080 + IO, lambda m: emcys.append(bytes(m.data).hex()))
    if wire.lockstep:
        # The controller's heartbeat thread dies; SYNC still comes (the only clock in lockstep).
        b.heartbeats = False
        off_at = None
        for _ in range(200):
            b.port.send(0x080, b"")
            b.port.wait_until(lambda: b.io.pending, 1.0)
            b.io.read()
            if off_at is None and b.sim.io.digital_out == 0:
                off_at = b.port.now()
                assert b.sim.io.analog_out_code == 0
            if off_at is not None and b.port.now() > off_at + 0.01:
                break
        assert off_at is not None
        silent = off_at - b.last_beat
    else:
        # The controller dies: no SYNC, no heartbeat; the module's clock runs on.
        t0 = time.monotonic()
        while b.sim.io.digital_out != 0 and time.monotonic() - t0 < 2.0 * wire.slack:
            time.sleep(0.001)
        silent = time.monotonic() - b.last_beat  # the port's clock is the wall clock here
        assert b.sim.io.digital_out == 0 and b.sim.io.analog_out_code == 0
    # Never before the consumer time; in lockstep (simulated time) off within it to the cycle. On a
    # thread how late depends on the machine's load, so no upper bound is asserted there.
    assert timeout_ms * 1e-3 <= silent
    if wire.lockstep:
        assert silent <= timeout_ms * 1e-3 + 0.002
    b.port.wait_until(lambda: emcys, 1.0 * wire.slack)
    assert emcys[0] == "3081110000000000"  # EMCY 0x8130 heartbeat error, register 0x11
    assert b.sim.io.nmt_state == 0x7F          # 0x1029 = 0: pre-operational, RPDOs ignored
    b.port.send(0x200 + IO, bytes.fromhex("018808"))  # enable + 1 N m, as the controller would send it
    b.settle()
    assert b.sim.io.digital_out == 0 and b.sim.io.analog_out_code == 0
    # The module's next heartbeat says pre-operational: the driver reports it and refuses to write.
    for _ in range(100):  # SYNCs move lockstep time on to the module's next heartbeat
        if kinds(b.events, "state"):
            break
        b.port.send(0x080, b"")
        b.port.wait_until(lambda: kinds(b.events, "state"), 0.01 * wire.slack)
    assert kinds(b.events, "state")
    assert "left NMT operational" in kinds(b.events, "state")[0].message
    with pytest.raises(DeviceError, match="before configure"):
        b.act.write()


def test_io_module_heartbeat_loss_is_reported(wire):
    b = Bench(wire)
    b.up()
    b.cycle(3)
    b.sim.io.power_off()
    for _ in range(300):
        b.port.send(0x080, b"")
        b.port.wait_until(lambda: b.enc.pending, 1.0 * wire.slack)
        if not wire.lockstep:
            time.sleep(0.001)
        b.io.read()
        if kinds(b.events, "heartbeat_lost"):
            break
    lost = kinds(b.events, "heartbeat_lost")
    assert lost and lost[0].device == "wrist io"


# --------------------------------------------------------------------------- a passive hand at the handle

def test_passive_wrist_pushes_the_handle_to_its_static_deflection_and_the_sensor_reads_it(wire):
    from hicdev.models.passive_wrist import PassiveWrist

    hand = PassiveWrist(push=0.5, push_start=0.0, push_duration=10.0)
    b = Bench(wire)
    b.sim.participant = hand
    b.sim.handle.set_added_inertia(hand.inertia)
    hand.reset(0.0, 0.0)
    b.up()
    b.cycle(3000)  # 3 s: the 0.5 Nm push against 2 Nm/rad settles (envelope time constant 2 J / b = 0.5 s)
    assert b.enc.angle == pytest.approx(0.25, abs=0.01)   # 0.5 / 2.0 rad
    # The sensor carries the hand's torque: push minus the wrist spring, near zero at rest.
    assert b.act.measured_torque == pytest.approx(b.sim.handle.hand_torque, abs=5 * 0.01 + 11.29 / 32767)
    assert hand.ground_truth()["stiffness"] == 2.0


def test_find_refuses_a_node_of_another_profile(wire):
    b = Bench(wire)
    wrong = Cia406Encoder(b.port, IO, "encoder at the I/O module's id", sdo_timeout=b.enc.sdo.timeout)
    with pytest.raises(DeviceError, match=r"device type 0x000F0191, not a CiA 406 encoder \(profile 401\)"):
        wrong.find(2.0 * wire.slack)


def test_error_behaviour_stopped_puts_the_module_in_nmt_stopped():
    wire = Wire("lockstep")  # lockstep time: the controller keeps sending SYNC while its heartbeat stops
    try:
        b = Bench(wire)
        b.up()
        b.sdo_io.write(0x1029, 1, 2)  # CiA 301: communication error -> stopped
        b.cycle(5)
        b.heartbeats = False
        for _ in range(100):
            b.port.send(0x080, b"")
            b.port.poll(0.0)
        assert b.sim.io.nmt_state == 0x04 and b.sim.io.digital_out == 0
    finally:
        wire.close()


def test_virtual_coupling_clips_and_solo_is_uncoupled():
    from hicdev.controllers.virtual_coupling import VirtualCoupling

    vc = VirtualCoupling(17.2, torque_limit=5.0)
    assert vc.torques(0.0, 0.1) == pytest.approx((1.72, -1.72))
    assert vc.torques(0.0, 1.0) == (5.0, -5.0)
    assert VirtualCoupling(17.2, 5.0, coupled=False).torques(0.0, 1.0) == (0.0, 0.0)
    with pytest.raises(ValueError, match="stiffness"):
        VirtualCoupling(float("nan"), 5.0)


def test_error_mode_and_values_choose_which_outputs_change_and_to_what():
    wire = Wire("lockstep")
    try:
        b = Bench(wire)
        b.io.close()
        io = Cia401IoModule(b.port, IO, "io with other error values", heartbeat_ms=20, master_node_id=MASTER,
                            master_timeout_ms=50, error_mask=0x05, error_value=0x04, analog_error_code=-1000)
        io.find(2.0)
        io.configure()
        io.set_outputs(0x03, 1234)  # bits 0 and 1 on
        io.write()
        for n in range(100):  # SYNCs move time; the controller's heartbeat only for the first 10 ms
            if n < 10:
                b.beat()
            b.port.send(0x080, b"")
            b.port.poll(0.0)
            if n == 5:
                assert (b.sim.io.digital_out, b.sim.io.analog_out_code) == (0x03, 1234)
        # 0x6206 = 0x05: bits 0 and 2 take 0x6207 = 0x04 (bit 0 off, bit 2 on); bit 1 keeps its value.
        assert b.sim.io.digital_out == 0x06
        assert b.sim.io.analog_out_code == -1000  # 0x6443 = 1: the value of 0x6444
    finally:
        wire.close()
