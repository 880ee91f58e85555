"""The CiA 402 driver against the emulated Copley drive, over every transport.

In lockstep nobody sends SYNC unless the test does: :meth:`Bench.cycle` sends
one and waits for the drive's TPDO, which is what moves simulated time.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import canopen

from hicdev.devices import Axis, DeviceError
from hicdev.drivers.canopen import SdoAbort, SdoClient, nmt_command
from hicdev.drivers.cia402 import CiA402Drive, eds_path, state_of
from hicdev.emulators.copley import CopleyDriveNode
from hicdev.emulators.node import NodeGroup
from hicdev.models.cart import CartAxis

NODE = 5


class Bench:
    """One emulated drive served on the wire, a controller port, the driver and a raw SDO client."""

    def __init__(self, wire, power: bool = True, **driver_kw):
        self.wire = wire
        self.node = CopleyDriveNode(NODE, CartAxis(8.0, 5.0, 300.0))
        self.sim = NodeGroup([self.node], period=lambda: self.node.cycle_period_s)
        wire.serve(self.sim)
        self.port = wire.port(clock=self.sim.time if wire.lockstep else None)
        self.sent: list[tuple[int, str]] = []
        self.port.taps.append(lambda t, arb, data, rx: None if rx else self.sent.append((arb, data.hex())))
        self.events = []
        driver_kw.setdefault("sdo_timeout", 0.5 * wire.slack)
        driver_kw.setdefault("state_timeout", 1.0 * wire.slack)
        self.drv = CiA402Drive(self.port, NODE, "x1", events=self.events.append, **driver_kw)
        self.sdo = SdoClient(self.port, NODE, timeout=0.5 * wire.slack, od=canopen.import_od(eds_path(), NODE))
        if power:
            self.node.power_on()

    def up(self) -> None:
        self.drv.find(2.0 * self.wire.slack)
        self.drv.configure()
        self.drv.enable()

    def cycle(self, n: int = 1) -> None:
        """n control cycles: SYNC, wait for TPDO1, read, write."""
        drv, port = self.drv, self.port
        for _ in range(n):
            port.send(0x080, b"")
            assert port.wait_until(lambda: drv.pending, 1.0 * self.wire.slack), "no TPDO after SYNC"
            drv.read()
            assert drv.fresh
            drv.write()

    def settle(self) -> None:
        """Let a threaded emulator finish what it was sent (an SDO round trip orders after it)."""
        self.sdo.read(0x1000)

    def cw(self, value: int) -> str:
        self.sdo.write(0x6040, 0, value)
        return state_of(self.sdo.read(0x6041))


@pytest.fixture
def bench(wire):
    return Bench(wire)


def kinds(events, kind):
    return [e for e in events if e.kind == kind]


def test_driver_is_an_axis(bench):
    assert isinstance(bench.drv, Axis)


def test_golden_frames_bootup_and_nmt_start(wire):
    b = Bench(wire, power=False)
    got = []
    b.port.subscribe(0x705, lambda m: got.append(bytes(m.data)))
    b.node.power_on()
    assert b.port.wait_until(lambda: got, 1.0 * wire.slack)
    assert got[0] == b"\x00"  # 705#00
    b.drv.find(1.0 * wire.slack)
    b.drv.configure()
    assert (0x000, "0105") in b.sent  # 000#0105
    b.settle()
    assert b.node.nmt_state == 0x05


def test_find_when_the_drive_booted_before(wire):
    b = Bench(wire, power=False)
    b.node.power_on()
    b.settle()
    # A driver started after the boot-up on a fresh port: it never saw the boot-up frame.
    port = wire.port(clock=b.sim.time if wire.lockstep else None)
    sent = []
    port.taps.append(lambda t, arb, data, rx: None if rx else sent.append((arb, data.hex())))
    late = CiA402Drive(port, NODE, "late", sdo_timeout=0.5 * wire.slack)
    late.find(2.0 * wire.slack)
    assert (0x000, "8205") in sent  # it had to ask: NMT reset communication of node 5
    assert late._hb.bootups >= 1
    late.configure()
    late.enable()
    assert b.node.state == "OPERATION ENABLED"


def test_find_when_the_drive_boots_after_find_started(wire):
    """The drive powers on only once find() has asked for it (NMT reset communication): no wall-clock race."""
    b = Bench(wire, power=False)
    timers = []

    def boot_when_asked(t, arb, data, rx):
        if not rx and arb == 0x000 and data == bytes((0x82, NODE)) and not timers:
            timers.append(threading.Timer(0.05, b.node.power_on))  # it boots a little later, on its own
            timers[0].start()

    b.port.taps.append(boot_when_asked)
    try:
        b.drv.find(10.0 * wire.slack)
    finally:
        for timer in timers:
            timer.join()
    assert timers and b.node.powered  # find() started before the drive booted, and found it
    assert b.drv._hb.bootups >= 1


def test_find_without_a_drive_says_so(wire):
    b = Bench(wire, power=False)
    with pytest.raises(DeviceError, match="no CANopen node 5"):
        b.drv.find(0.3)


def test_enable_verifies_every_transition(bench):
    bench.up()
    assert bench.drv.state == "OPERATION ENABLED" and bench.drv.enabled
    assert bench.node.state == "OPERATION ENABLED"
    controlwords = [bytes.fromhex(d[8:12]) for arb, d in bench.sent if arb == 0x605 and d.startswith("2b4060")]
    assert [int.from_bytes(c, "little") for c in controlwords][-3:] == [0x06, 0x07, 0x0F]
    bench.cycle(5)
    assert bench.drv.fresh and not bench.drv.pending and bench.drv.statusword & 0x6F == 0x27
    bench.drv.read()  # nothing new since
    assert not bench.drv.fresh
    bench.drv.disable()
    assert bench.node.state == "SWITCH ON DISABLED"


def _goto(b: Bench, state: str) -> None:
    paths = {
        "SWITCH ON DISABLED": [0x00],
        "READY TO SWITCH ON": [0x00, 0x06],
        "SWITCHED ON": [0x00, 0x06, 0x07],
        "OPERATION ENABLED": [0x00, 0x06, 0x07, 0x0F],
        "QUICK STOP ACTIVE": [0x00, 0x06, 0x07, 0x0F, 0x02],
    }
    if state == "FAULT":
        b.cw(0x00)
        b.node.inject_fault(0x4210)
        assert b.node.state == "FAULT"
        return
    for cw in [0x00, 0x80] + paths[state]:  # fault reset first (ignored unless in fault)
        b.cw(cw)
    assert b.node.state == state


# (from, controlword, to) : CiA 402 transitions; "to" == "from" is a refusal.
TRANSITIONS = [
    ("SWITCH ON DISABLED", 0x06, "READY TO SWITCH ON"),        # 2
    ("READY TO SWITCH ON", 0x07, "SWITCHED ON"),               # 3
    ("READY TO SWITCH ON", 0x0F, "OPERATION ENABLED"),         # 3 + 4
    ("SWITCHED ON", 0x0F, "OPERATION ENABLED"),                # 4
    ("OPERATION ENABLED", 0x07, "SWITCHED ON"),                # 5
    ("SWITCHED ON", 0x06, "READY TO SWITCH ON"),               # 6
    ("READY TO SWITCH ON", 0x00, "SWITCH ON DISABLED"),        # 7 disable voltage
    ("READY TO SWITCH ON", 0x02, "SWITCH ON DISABLED"),        # 7 quick stop
    ("OPERATION ENABLED", 0x06, "READY TO SWITCH ON"),         # 8
    ("OPERATION ENABLED", 0x00, "SWITCH ON DISABLED"),         # 9
    ("SWITCHED ON", 0x00, "SWITCH ON DISABLED"),               # 10
    ("SWITCHED ON", 0x02, "SWITCH ON DISABLED"),               # 10 quick stop
    ("OPERATION ENABLED", 0x02, "QUICK STOP ACTIVE"),          # 11
    ("QUICK STOP ACTIVE", 0x00, "SWITCH ON DISABLED"),         # 12
    ("FAULT", 0x80, "SWITCH ON DISABLED"),                     # 15
    # refusals
    ("SWITCH ON DISABLED", 0x0F, "SWITCH ON DISABLED"),
    ("SWITCH ON DISABLED", 0x07, "SWITCH ON DISABLED"),
    ("SWITCH ON DISABLED", 0x02, "SWITCH ON DISABLED"),
    ("READY TO SWITCH ON", 0x06, "READY TO SWITCH ON"),
    ("FAULT", 0x06, "FAULT"),
    ("FAULT", 0x0F, "FAULT"),
    ("QUICK STOP ACTIVE", 0x0F, "QUICK STOP ACTIVE"),          # 16 needs 0x605A = 5..8
    ("QUICK STOP ACTIVE", 0x06, "QUICK STOP ACTIVE"),
]


def test_every_transition_and_refusal(bench):
    b = bench
    b.sdo.write(0x2300, 0, 30)
    b.sdo.write(0x6060, 0, 8)
    failures = []
    for start, cw, expected in TRANSITIONS:
        _goto(b, start)
        got = b.cw(cw)
        if got != expected:
            failures.append(f"{start} + 0x{cw:04X}: expected {expected}, got {got}")
    assert not failures, "\n".join(failures)


def test_transition_16_with_quick_stop_option_6(bench):
    b = bench
    b.sdo.write(0x2300, 0, 30)
    b.sdo.write(0x605A, 0, 6)
    _goto(b, "QUICK STOP ACTIVE")
    assert b.cw(0x0F) == "OPERATION ENABLED"


def test_statusword_bits(bench):
    b = bench
    sw = b.sdo.read(0x6041)
    assert sw & 0x4F == 0x40 and not sw & 0x200 and not sw & 0x10  # switch on disabled, not remote
    b.sdo.write(0x2300, 0, 30)
    assert b.sdo.read(0x6041) & 0x200  # remote
    _goto(b, "READY TO SWITCH ON")
    assert b.sdo.read(0x6041) & 0x30 == 0x30  # voltage enabled, quick stop not active
    b.sdo.write(0x6060, 0, 8)
    _goto(b, "OPERATION ENABLED")
    sw = b.sdo.read(0x6041)
    assert sw & 0x6F == 0x27 and sw & 0x400 and sw & 0x1000  # target reached, CSP following
    b.cw(0x02)
    assert b.sdo.read(0x6041) & 0x6F == 0x07  # quick stop active: bit 5 low


def test_desired_state_gate(bench):
    b = bench
    assert b.cw(0x06) == "SWITCH ON DISABLED"  # 0x2300 = 0: controlword ignored
    b.drv.find(1.0 * b.wire.slack)
    with pytest.raises(DeviceError, match="0x2300"):
        b.drv.enable()
    b.sdo.write(0x2300, 0, 30)
    assert b.cw(0x06) == "READY TO SWITCH ON"
    assert b.cw(0x0F) == "OPERATION ENABLED"
    b.sdo.write(0x2300, 0, 0)  # leaving CANopen control disables the drive
    assert state_of(b.sdo.read(0x6041)) == "SWITCH ON DISABLED"
    assert b.cw(0x06) == "SWITCH ON DISABLED"


def test_mode_display_mirrors_mode_and_mode_change_refused_while_enabled(bench):
    b = bench
    assert b.sdo.read(0x6502) & 0x80  # CSP supported
    b.sdo.write(0x6060, 0, 1)
    assert b.sdo.read(0x6061) == 1
    b.sdo.write(0x2300, 0, 30)
    b.sdo.write(0x6060, 0, 8)
    assert b.sdo.read(0x6061) == 8
    _goto(b, "OPERATION ENABLED")
    with pytest.raises(SdoAbort) as info:
        b.sdo.write(0x6060, 0, 1)
    assert info.value.code == 0x08000022
    assert b.sdo.read(0x6061) == 8


def test_enable_from_fault_raises_then_fault_reset(bench):
    b = bench
    b.up()
    b.node.inject_fault(0x4210)
    b.cycle(2)
    assert b.drv.state == "FAULT"
    with pytest.raises(DeviceError, match=r"FAULT.*amplifier over-temperature.*fault_reset\(\)"):
        b.drv.enable()
    b.drv.fault_reset()
    assert b.drv.state == "SWITCH ON DISABLED"
    b.drv.enable()
    assert b.node.state == "OPERATION ENABLED"
    b.settle()
    b.port.poll(0.0)
    emcy = [e.data["code"] for e in kinds(b.events, "emcy")]
    assert emcy == [0x4210, 0x0000]
    assert kinds(b.events, "emcy")[-1].critical is False
    assert kinds(b.events, "fault") and kinds(b.events, "fault")[0].critical


def test_csp_tracks_with_one_period_lag(bench):
    b = bench
    b.up()
    # Control time as the loop keeps it: one period per SYNC, whatever the wall clock
    # does (an unpaced test loop under qemu TCG takes several ms a cycle).
    k = [0]
    b.port.now = lambda: k[0] * 1e-3
    v = 0.1  # m/s ramp
    x = b.drv.position
    velocities = []
    for _ in range(300):
        x += v * 1e-3
        b.drv.set_target(x)
        k[0] += 1
        b.cycle()
        velocities.append(b.drv.velocity)
    # The target sent in cycle k is latched at SYNC k+1 and reached over the following period.
    lag = x - b.node.position
    assert 0.5 * v * 1e-3 < lag < 3.5 * v * 1e-3, lag
    # Estimated from TPDO position differences over the cycle period.
    assert sorted(velocities[-50:])[25] == pytest.approx(v, rel=0.05)
    assert b.drv.position == pytest.approx(b.node._pos_counts * 1e-6)
    assert b.drv.target == pytest.approx(x, abs=1e-6)


def test_quick_stop_and_disable_in_one_cycle_both_apply(bench):
    b = bench
    b.up()
    b.node.cart.velocity = 0.3
    b.cycle(3)
    b.drv.emergency_stop(disable_now=True)
    b.settle()
    assert b.node.state == "SWITCH ON DISABLED"  # before any further SYNC
    rpdos = [d for arb, d in b.sent if arb == 0x205]
    assert rpdos[-2][:4] == "0200" and rpdos[-1][:4] == "0000"
    v0 = b.node.velocity
    b.cycle(20)
    assert 0 < b.node.velocity < v0  # coasting with friction only, motor off
    assert b.drv.state == "SWITCH ON DISABLED"


@pytest.mark.parametrize("option, final", [(2, "SWITCH ON DISABLED"), (6, "QUICK STOP ACTIVE"),
                                           (0, "SWITCH ON DISABLED")])
def test_quick_stop_options(wire, option, final):
    b = Bench(wire, quick_stop_option=option, quick_stop_decel=10.0)
    b.up()
    b.node.cart.velocity = 0.2
    x = b.drv.position
    for _ in range(20):  # move with the cart so the drive is tracking at speed
        x += 0.2e-3
        b.drv.set_target(x)
        b.cycle()
    b.drv.quick_stop()
    b.settle()
    assert b.node.state == ("SWITCH ON DISABLED" if option == 0 else "QUICK STOP ACTIVE")
    b.cycle(40)  # 0.2 m/s at 10 m/s^2 stops in 20 ms
    assert b.drv.state == final
    if option != 0:
        assert abs(b.node.velocity) < 0.01
    else:
        assert b.node.velocity > 0.15  # coasting


def test_following_error_emcy_reaches_event_sink(wire):
    b = Bench(wire, following_error_m=0.001)
    b.up()
    # Copley (CML Amp.cpp): 0x2120 the tracking-error window (a fault), 0x6065 the tracking-warning window
    assert (b.sdo.read(0x2120), b.sdo.read(0x6065)) == (1000, 500)
    b.drv.set_target(b.drv.position + 0.05)  # a 50 mm jump within one period
    for _ in range(5):
        b.cycle()
        if b.drv.state == "FAULT":
            break
    b.settle()
    b.port.poll(0.0)
    emcy = kinds(b.events, "emcy")
    assert emcy and emcy[0].data["code"] == 0x8611 and emcy[0].critical
    assert "following error" in emcy[0].message
    assert b.drv.state in ("FAULT", "FAULT REACTION ACTIVE")
    assert b.drv.latched_faults() & 0x200
    assert b.sdo.read(0x1001) & 0x01


def _track_then_jump(b: "Bench", push: float = 0.0) -> None:
    """Move with the cart so the drive tracks at 0.3 m/s for 20 cycles, let the hand push ``push`` N, then
    stage a 50 mm jump: the position error passes 0x2120 at once (the set-point acts two SYNCs later)."""
    b.node.cart.velocity = 0.3
    x = b.drv.position
    for _ in range(20):
        x += 0.3e-3
        b.drv.set_target(x)
        b.cycle()
    b.node.external_force = push
    b.drv.set_target(x + 0.05)


@pytest.mark.parametrize("decel", [10.0, 20.0])
def test_a_tracking_error_brakes_on_the_velocity_loop_at_0x2102_then_faults(wire, decel):
    """CML: "A tracking error causes the amplifier to abort any move in progress, and attempt to bring the
    motor to a stop using its velocity loop" (Amp.cpp, Amp::SetPositionErrorWindow) at the emergency-stop
    deceleration 0x2102 in 1000 counts/s^2 (CML_AmpStruct.h VelLoopConfig::estopDec; AmpParam.cpp
    Amp::GetVelLoopConfig). The driver sets it to the rig's quick-stop deceleration."""
    b = Bench(wire, following_error_m=0.001, quick_stop_decel=decel)
    b.up()
    assert b.sdo.read(0x2102) == round(decel * 1e6 / 1000)  # 1 um counts
    _track_then_jump(b)
    speeds, states = [], []
    for _ in range(60):
        b.cycle()
        speeds.append(b.node.cart.velocity)
        states.append(b.node.state)
        if states[-1] == "FAULT":
            break
    braking = np.array([v for v, st in zip(speeds, states) if st == "FAULT REACTION ACTIVE"])
    assert states[-1] == "FAULT" and abs(speeds[-1]) < 0.01  # stopped, then the motor off
    # the ramp between 80 % and 20 % of the speed at the fault, fitted per 1 ms cycle
    v0 = braking[0]
    mid = np.flatnonzero((braking < 0.8 * v0) & (braking > 0.2 * v0))
    rate = -np.polyfit(mid * 1e-3, braking[mid], 1)[0]
    assert rate == pytest.approx(decel, rel=0.1)
    assert len(braking) * 1e-3 <= v0 / decel + 0.012  # the velocity loop's lag and settling: ~10 ms
    b.settle()
    b.port.poll(0.0)
    emcy = kinds(b.events, "emcy")
    assert emcy and emcy[0].data["code"] == 0x8611
    assert b.drv.latched_faults() & 0x200


def test_a_tracking_error_against_a_steady_push_still_ends_in_fault(wire):
    """A hand pushing on: the emulated velocity loop (a P loop, assumed) lets the cart creep at push / gain,
    so the reaction ends VELOCITY_STOP_SETTLE after the command reached zero instead of running forever."""
    from hicdev.emulators.copley import STANDSTILL, VELOCITY_STOP_SETTLE

    b = Bench(wire, following_error_m=0.001, quick_stop_decel=20.0)
    b.up()
    assert 30.0 / b.node.kd > STANDSTILL  # a 30 N push along the motion creeps above STANDSTILL
    _track_then_jump(b, push=30.0)
    reaction = 0
    for _ in range(400):
        b.cycle()
        reaction += b.node.state == "FAULT REACTION ACTIVE"
        if b.node.state == "FAULT":
            break
    assert b.node.state == "FAULT"
    assert 0.3 / 20.0 + VELOCITY_STOP_SETTLE - 0.005 <= reaction * 1e-3 <= 0.3 / 20.0 + VELOCITY_STOP_SETTLE + 0.01


def _braking_after_a_tracking_error(wire, **kw) -> "Bench":
    b = Bench(wire, following_error_m=0.001, quick_stop_decel=10.0, **kw)
    b.up()
    _track_then_jump(b)
    for _ in range(5):
        b.cycle()
        if b.node.state == "FAULT REACTION ACTIVE":
            return b
    raise AssertionError(f"no fault reaction: {b.node.state}")


def test_another_fault_during_the_velocity_loop_stop_turns_the_motor_off_at_once(wire):
    """A short circuit while the drive brakes after a tracking error is latched, sent and ends the braking."""
    b = _braking_after_a_tracking_error(wire)
    b.node.inject_fault(0x2320)
    assert b.node.state == "FAULT" and b.node.latched_faults & 0x204 == 0x204
    b.settle()
    b.port.poll(0.0)
    assert [e.data["code"] for e in kinds(b.events, "emcy")] == [0x8611, 0x2320]


def test_a_fault_reset_waits_for_the_fault_reaction_to_end(wire):
    """CiA 402: the controlword, a reset's edge included, is ignored in FAULT REACTION ACTIVE. With no SYNC
    the emulated drive does not advance, so the reaction cannot end: a clear error; once it has, the reset."""
    b = _braking_after_a_tracking_error(wire, state_timeout=0.2)
    with pytest.raises(DeviceError, match="still in FAULT REACTION ACTIVE"):
        b.drv.fault_reset()
    while b.node.state != "FAULT":
        b.cycle()
    b.drv.fault_reset()
    assert b.node.state == "SWITCH ON DISABLED"
    b.drv.enable()
    assert b.drv.state == "OPERATION ENABLED"


def test_a_tracking_error_at_0x2102_zero_brakes_at_the_force_limit(wire):
    """0x2102 = 0: "the deceleration is unlimited" (CML VelLoopConfig::estopDec): the amplifier's force
    limit is what brakes (300 N on 8 kg here, about 37 m/s^2)."""
    b = Bench(wire, following_error_m=0.001)
    b.up()
    b.sdo.write(0x2102, 0, 0)
    _track_then_jump(b)
    braking = []
    while b.node.state != "FAULT" and len(braking) < 40:
        b.cycle()
        if b.node.state == "FAULT REACTION ACTIVE":
            braking.append(b.node.cart.velocity)
    assert b.node.state == "FAULT" and abs(b.node.cart.velocity) < 0.01
    limit = b.node.cart.force_limit / b.node.cart.mass  # 37.5 m/s^2
    assert (braking[1] - braking[4]) / 3e-3 == pytest.approx(limit, rel=0.1)  # at the force limit


@pytest.mark.parametrize("payload", [b"", b"\x00", b"\x00\x00", b"\x10\x23\x01"])
def test_a_short_emcy_is_an_error_not_an_error_reset(wire, payload):
    """An EMCY of fewer than 8 bytes (CiA 301 7.2.7.3) is malformed: it disables, and a 00 is not read as a reset."""
    b = Bench(wire)
    b.up()
    other = wire.port(clock=b.sim.time if wire.lockstep else None)
    other.send(0x080 + NODE, payload)
    b.cycle()
    b.port.poll(0.0)
    emcy = kinds(b.events, "emcy")
    assert len(emcy) == 1 and emcy[0].disable_now and emcy[0].data["malformed"]
    assert emcy[0].data["length"] == len(payload)
    assert f"{len(payload)} bytes" in emcy[0].message
    assert b.drv._emcy.malformed == 1 and b.drv.last_emcy is None


def test_wait_until_with_no_time_left_still_takes_what_is_queued(wire):
    b = Bench(wire)
    b.up()
    other = wire.port(clock=b.sim.time if wire.lockstep else None)
    seen = []
    other.subscribe(0x180 + NODE, seen.append)
    b.port.send(0x080, b"")
    assert other.wait_until(lambda: bool(seen), 1.0 * wire.slack)  # so it is queued on b.port's bus too
    assert not b.drv.pending
    assert b.port.wait_until(lambda: b.drv.pending, 0.0)


def test_overcurrent_fault(wire):
    b = Bench(wire, following_error_m=2.0)
    b.up()
    b.node.external_force = 2000.0  # far beyond the 300 N the motor can hold
    for _ in range(200):
        b.cycle()
        if b.drv.state == "FAULT":
            break
    assert b.drv.state == "FAULT"
    assert b.drv.latched_faults() & 0x400
    b.settle()
    b.port.poll(0.0)
    assert [e.data["code"] for e in kinds(b.events, "emcy")][:1] == [0x2310]
    assert 0.045 < b.sim.time() < 0.08


def test_pdo_mapping_round_trip(bench):
    b = bench
    b.up()
    assert [b.sdo.read(0x1600, k) for k in range(3)] == [2, *CiA402Drive.RPDO1_MAP]
    assert [b.sdo.read(0x1A00, k) for k in range(3)] == [2, *CiA402Drive.TPDO1_MAP]
    assert b.sdo.read(0x1400, 2) == 255 and b.sdo.read(0x1800, 2) == 1
    b.drv.set_target(0.000123)
    b.drv.write()
    assert b.sdo.read(0x607A) == 123  # what the driver maps is what arrives
    frames = []
    b.port.subscribe(0x185, lambda m: frames.append(bytes(m.data)))
    b.cycle()
    sw, pos = int.from_bytes(frames[-1][:2], "little"), int.from_bytes(frames[-1][2:6], "little", signed=True)
    assert len(frames[-1]) == 6
    assert sw == b.sdo.read(0x6041) and pos == b.sdo.read(0x6064)
    assert b.drv.statusword == sw and b.drv.position == pytest.approx(pos * 1e-6)


def test_remap_tpdo_by_the_cia301_procedure(bench):
    b = bench
    b.up()
    nmt_command(b.port, "pre-operational", NODE)
    with pytest.raises(SdoAbort) as info:  # mapping of a valid PDO cannot change
        b.sdo.write(0x1A00, 0, 0)
    assert info.value.code == 0x08000022
    b.sdo.write(0x1800, 1, 0x80000185)
    b.sdo.write(0x1A00, 0, 0)
    with pytest.raises(SdoAbort) as info:  # not mappable
        b.sdo.write(0x1A00, 1, 0x60650020)
    assert info.value.code == 0x06040041
    for k, entry in enumerate((0x60410010, 0x60640020, 0x60F40020), 1):
        b.sdo.write(0x1A00, k, entry)
    with pytest.raises(SdoAbort) as info:  # 80 bits do not fit a CAN frame
        b.sdo.write(0x1A00, 0, 3)
    assert info.value.code == 0x06040042
    b.sdo.write(0x1A00, 3, 0x60610008)  # mode display instead: 56 bits
    b.sdo.write(0x1A00, 0, 3)
    b.sdo.write(0x1800, 2, 2)  # every 2nd SYNC
    b.sdo.write(0x1800, 1, 0x185)
    nmt_command(b.port, "start", NODE)
    frames = []
    b.port.subscribe(0x185, lambda m: frames.append(bytes(m.data)))
    for _ in range(4):
        b.port.send(0x080, b"")
    b.settle()
    b.port.poll(0.0)
    assert len(frames) == 2 and all(len(f) == 7 for f in frames)
    assert int.from_bytes(frames[-1][:2], "little") & 0x6F == 0x27
    assert frames[-1][6] == 8  # CSP


def test_heartbeat_and_its_loss_within_three_periods(wire):
    period = 0.050 if wire.lockstep else 0.300  # this VM stalls up to ~0.2 s: give a thread room
    b = Bench(wire, heartbeat_ms=round(period * 1e3))
    b.up()
    hb = []
    b.port.subscribe(0x705, lambda m: hb.append(bytes(m.data)))
    if wire.lockstep:
        b.cycle(200)
    else:
        b.port.wait_until(lambda: len(hb) >= 3, 2.0 * wire.slack)
        b.port.poll(0.0)
    assert hb and set(hb) == {b"\x05"}
    assert b.drv.check_heartbeat() and not kinds(b.events, "heartbeat_lost")
    b.node.power_off()
    t_off = b.port.now()
    deadline = time.monotonic() + 10.0 * wire.slack  # only a driver that never notices takes this long
    while b.drv.check_heartbeat():
        assert time.monotonic() < deadline, "heartbeat loss never detected"
        if wire.lockstep:
            b.port.send(0x080, b"")  # time moves on SYNC; the dead drive answers nothing
        else:
            time.sleep(0.002)
    lost = kinds(b.events, "heartbeat_lost")
    assert len(lost) == 1 and lost[0].critical
    assert lost[0].data["silent_s"] > 3 * period - 1e-9  # never before three periods of silence
    if wire.lockstep:  # in simulated time, to the cycle; on a thread the bound is the machine's load, not ours
        assert lost[0].time - t_off <= 3 * period + 0.002
    assert "node 5" in lost[0].message


def test_close_never_raises_on_a_dead_bus(bench):
    b = bench
    b.up()
    b.node.power_off()
    b.drv.sdo.timeout = 0.05
    b.drv.state_timeout = 0.05
    b.drv.close()  # no exception


def test_emulator_cycle_runs_enabled_and_publishes_every_cycle():
    """advance + sync_publish + sync_latch (NodeGroup.on_sync's order) for one drive at 1 kHz: it tracks
    and sends its TPDOs.

    What a cycle costs is measured by bench/bench_emulator_cycle.py (goal < 50 us), not here: a
    wall-clock bound in a unit test fails on a busy machine.
    """
    node = CopleyDriveNode(6, CartAxis(8.0, 5.0, 300.0))
    sent = []
    node.attach(lambda arb, data=b"": sent.append(data))
    node.power_on()
    node._on_nmt(b"\x01\x06")
    for index, value in ((0x2300, 30), (0x6060, 8)):
        obj = node._store[(index, 0)]
        node.write_object(obj, obj.encode(value))
    for cw in (0x06, 0x07, 0x0F):
        node._on_controlword(cw)
    assert node.state == "OPERATION ENABLED"
    sent.clear()
    target = 0
    for _ in range(2000):
        target += 10  # 10 mm/s
        node._rx_target = target
        node.advance(0.001)
        node.sync_publish()
        node.sync_latch()
    assert node.state == "OPERATION ENABLED" and len(sent) >= 2000
    assert abs(node.position - target * 1e-6) < 0.005  # it followed the 2 s ramp to 20 mm


def test_nmt_states_heartbeat_payload_and_reset_communication(wire):
    b = Bench(wire, heartbeat_ms=20)
    b.drv.find(1.0 * wire.slack)
    b.sdo.write(0x2300, 0, 30)
    b.sdo.write(0x1017, 0, 20)
    hb, tpdo = [], []
    b.port.subscribe(0x705, lambda m: hb.append(bytes(m.data)))
    b.port.subscribe(0x185, lambda m: tpdo.append(bytes(m.data)))

    def beats(n: int = 3) -> bytes:
        """The heartbeat payload after the last command (and some SYNCs for TPDOs)."""
        if wire.lockstep:  # time moves on SYNC: let n beats pass, then count n fresh ones
            for _ in range(25 * n):
                b.port.send(0x080, b"")
            hb.clear()
            for _ in range(25 * n):
                b.port.send(0x080, b"")
            b.port.poll(0.0)
        else:  # the wall clock: the last of n beats reports the state after the command
            for _ in range(5):
                b.port.send(0x080, b"")
            hb.clear()
            assert b.port.wait_until(lambda: len(hb) >= n, 2.0 * wire.slack)
        return hb[-1]

    assert beats() == b"\x7f" and not tpdo  # pre-operational: no PDOs
    nmt_command(b.port, "start", 6)  # another node: ignored
    assert beats() == b"\x7f"
    nmt_command(b.port, "start", 0)  # all nodes
    assert beats() == b"\x05" and tpdo
    nmt_command(b.port, "stop", NODE)
    assert beats() == b"\x04"
    nmt_command(b.port, "pre-operational", NODE)
    b.cw(0x06)
    assert b.node.state == "READY TO SWITCH ON"
    hb.clear()
    nmt_command(b.port, "reset communication", NODE)
    assert b.port.wait_until(lambda: hb, 1.0 * wire.slack) and hb[0] == b"\x00"  # boot-up again
    assert b.sdo.read(0x1017) == 0  # comm objects back to the EDS defaults
    assert b.node.state == "READY TO SWITCH ON"  # the application keeps its state
    nmt_command(b.port, "reset node", NODE)
    b.settle()
    assert b.node.state == "SWITCH ON DISABLED" and b.sdo.read(0x2300) == 0


def test_emergency_stop_ramps_a_moving_cart_to_rest_then_disables(bench):
    """Quick stop alone: braked at the 0x6085 ramp (not coasting), then switch on disabled (0x605A = 2)."""
    b = bench
    b.up()
    b.node.cart.velocity = 0.3
    b.cycle(2)
    b.drv.emergency_stop()
    b.settle()
    assert b.node.state == "QUICK STOP ACTIVE"
    b.cycle(60)  # 0.3 m/s at 20 m/s^2: 15 ms
    assert b.node.state == "SWITCH ON DISABLED"
    assert abs(b.node.velocity) < 0.01


def test_a_position_error_past_the_warning_window_alone_warns_and_does_not_fault(wire):
    """CML Amp::SetPositionWarnWindow: beyond 0x6065 "a tracking warning will result", a status bit; only
    0x2120 (Amp::SetPositionErrorWindow) makes the tracking error that faults. Before, the driver wrote its
    fault window to 0x6065, which on a Copley drive would never have faulted."""
    b = Bench(wire, following_error_m=0.02)
    b.up()
    b.sdo.write(0x6065, 0, 100)  # a 0.1 mm warning window; the fault window stays 20 mm
    b.drv.set_target(b.drv.position + 0.005)  # 5 mm ahead: past the warning window, inside the fault window
    warned = False
    for _ in range(5):
        b.cycle()
        warned |= bool(b.drv.statusword & 0x0080)  # statusword bit 7, warning, from the TPDO
    assert b.drv.state == "OPERATION ENABLED" and warned
    assert not kinds(b.events, "emcy")
