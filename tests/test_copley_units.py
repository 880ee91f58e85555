"""Copley's units on the wire (CML AmpUnits.cpp) and the target a drive holds when it is enabled."""

from __future__ import annotations

import canopen
import pytest

from rigtools import rig_config
from test_cia402 import Bench

from hicdev.drivers.cia402 import CiA402Drive, eds_path
from hicdev.rig import LinearAxesRig
from hicdev.specs.copley_units import from_drive, to_drive


def test_cml_conversions_with_literal_values():
    # 20 m/s^2 on a 1e6 counts/m encoder: 2e7 counts/s^2 = 2,000,000 units of 10 counts/s^2.
    assert to_drive("acceleration", 20.0, 1e6) == 2_000_000
    # 0.1 m/s: 1e5 counts/s = 1,000,000 units of 0.1 counts/s.
    assert to_drive("velocity", 0.1, 1e6) == 1_000_000
    assert to_drive("position", 0.0123, 1e6) == 12_300
    assert to_drive("jerk", 1000.0, 1e6) == 10_000_000
    assert from_drive("acceleration", 2_000_000, 1e6) == pytest.approx(20.0)
    assert from_drive("velocity", 1_000_000, 1e6) == pytest.approx(0.1)


def test_eds_units_and_quick_stop_default():
    od = canopen.import_od(eds_path(), 5)
    assert od[0x6085].unit == "10 counts/s^2" and od[0x6084].unit == "10 counts/s^2"
    assert od[0x606C].unit == "0.1 counts/s"
    assert od[0x6085].default == 2_000_000  # 20 m/s^2 at 1e6 counts/m


def test_default_rig_downloads_quick_stop_decel_in_units_of_10_counts_per_s2():
    """rigs/linear-axes.toml: quick_stop_decel 20 m/s^2 (config default), counts_per_m 1e6 -> 2,000,000."""
    cfg = rig_config()
    assert [(a.quick_stop_decel, a.counts_per_m) for a in cfg.axes.values()] == [(20.0, 1e6)] * 2
    rig = LinearAxesRig(cfg, lockstep=True)
    sent = []
    rig.port.taps.append(lambda t, arb, data, rx: None if rx else sent.append((arb, bytes(data).hex())))
    try:
        rig.bring_up()
    finally:
        rig.close()
    # CiA 301 expedited download, 4 bytes: 23 85 60 00 + 2,000,000 = 0x001E8480 little-endian.
    for node in (5, 6):
        assert (0x600 + node, "2385600080841e00") in sent


def test_emulated_velocity_actual_is_in_tenths_of_counts_per_s(wire):
    b = Bench(wire)
    b.node.cart.velocity = 0.1
    b.node._update_feedback()  # the encoder reads the pushed cart
    assert b.sdo.read(0x606C) == 1_000_000


@pytest.mark.parametrize("option, ramp", [(1, 5.0), (2, 20.0), (5, 5.0), (6, 20.0)])
def test_quick_stop_ramps_on_the_object_cia402_assigns(option, ramp):
    """1 and 5 brake on 0x6084 (5 m/s^2 here), 2 and 6 on 0x6085 (20 m/s^2): 0.2 m/s stops in 40 / 10 ms."""
    from conftest import Wire

    wire = Wire("lockstep")
    try:
        b = Bench(wire, quick_stop_option=option)
        b.up()
        b.sdo.write(0x6084, 0, to_drive("acceleration", 5.0, 1e6))
        b.sdo.write(0x6085, 0, to_drive("acceleration", 20.0, 1e6))
        x = b.drv.position
        b.node.cart.velocity = 0.2
        for _ in range(5):  # track at speed
            x += 0.2e-3
            b.drv.set_target(x)
            b.cycle()
        b.drv.quick_stop()
        b.settle()
        t0, v0 = b.sim.time(), b.node.velocity
        while b.node.velocity > 0.02:
            b.cycle()
            assert b.sim.time() - t0 < 0.2, "no stop"
        # From v0 to 0.02 m/s at the ramp's deceleration (the PD loop lags it by a few ms).
        assert b.sim.time() - t0 == pytest.approx((v0 - 0.02) / ramp, abs=0.004)
    finally:
        wire.close()


def test_emulator_keeps_the_target_it_holds_when_enabled(wire):
    """0x607A written by SDO survives enable operation: the drive does not pick a target itself."""
    b = Bench(wire)
    b.node.cart.position = 0.010
    b.node._update_feedback()
    b.sdo.write(0x2300, 0, 30)
    b.sdo.write(0x6060, 0, 8)
    b.sdo.write(0x607A, 0, 4321)
    for cw in (0x06, 0x07, 0x0F):
        b.sdo.write(0x6040, 0, cw)
    assert b.node.state == "OPERATION ENABLED"
    assert b.sdo.read(0x607A) == 4321


def test_second_session_does_not_move_the_cart_when_it_enables(wire):
    """A first session leaves a target in the drive; the cart is then pushed; a second driver enables."""
    b = Bench(wire)
    b.up()
    x = b.drv.position
    for _ in range(20):
        x += 0.1e-3  # 2 mm at 0.1 m/s
        b.drv.set_target(x)
        b.cycle()
    b.drv.close()
    assert b.sdo.read(0x607A) == round(x * 1e6)
    b.node.cart.position -= 0.006  # pushed by hand while the motor is off
    b.node.cart.velocity = 0.0
    port = b.wire.port(clock=b.sim.time if wire.lockstep else None)
    second = CiA402Drive(port, 5, "x1-again", sdo_timeout=0.5 * wire.slack, state_timeout=1.0 * wire.slack)
    second.find(2.0 * wire.slack)
    second.configure()
    second.enable()
    before = b.node.position
    assert b.sdo.read(0x607A) == round(before * 1e6)
    for _ in range(10):  # the first SYNCs after enable: the drive follows 0x607A from here
        port.send(0x080, b"")
        assert port.wait_until(lambda: second.pending, 1.0 * wire.slack)
        second.read()
        second.write()
    assert abs(b.node.position - before) < 20e-6, (before, b.node.position)
    assert second.position == pytest.approx(before, abs=20e-6)
    second.close()


def test_options_1_and_5_get_the_ramp_in_profile_deceleration(wire):
    b = Bench(wire, quick_stop_option=1, quick_stop_decel=7.5)
    b.up()
    assert b.sdo.read(0x605A) == 1
    assert b.sdo.read(0x6084) == b.sdo.read(0x6085) == 750_000  # 7.5 m/s^2 in 10 counts/s^2
    with pytest.raises(ValueError, match="quick stop option 9"):
        CiA402Drive(b.port, 5, "x1", quick_stop_option=9)
