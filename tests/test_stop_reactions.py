"""How a stop ends, by class of event (issue 9, item 6), measured on the emulated carts' true motion.

Limits, the E-stop and sensor events brake on the quick-stop ramp and then disable; only a drive's own
fault, or a drive that is gone, disables at once. Each test pushes the cart to 0.3 m/s under admittance,
raises one event, and reads the cart's true velocity (the emulator's physics) cycle by cycle.
"""

from __future__ import annotations

import numpy as np
import pytest

from hicdev.models.hand import PassiveHand
from hicdev.session import Session
from rigtools import emulator_process, rig_config

# Each test runs with the emulator here and in its own process (conftest.py).
pytestmark = pytest.mark.usefixtures("emulator_placement")

V_START = 0.3   # m/s when the event is raised


class Moving:
    """An admittance session whose x1 cart moves at V_START, with the emulator's truth per cycle."""

    def __init__(self, **cfg):
        self.cfg = rig_config(limits={"max_force": 5000.0, "max_velocity": 50.0}, **cfg)
        self.sess = Session(self.cfg, lockstep=True, seed=4, participant=PassiveHand(mass=0.0, push=(8.0, 0.0)),
                            emulator_process=emulator_process())
        self.rows = []  # (t, true x1 velocity, drive state, stopped)
        self.sess.bring_up()
        app = self.sess.admittance_app()
        app.start()
        loop = self.sess.make_loop(app)
        prev = loop.on_cycle_end
        self.sim = self.sess.rig.emulator.sim

        def hook(t):
            prev(t)
            d = self.sim.drives[0]
            self.rows.append((t, d.velocity, d.state, self.sess.safety.stopped))

        loop.on_cycle_end = hook
        loop.run(2.0, until=lambda: self.sim.drives[0].velocity >= V_START)
        assert self.sim.drives[0].velocity >= V_START and not self.sess.safety.stopped
        self.k0 = len(self.rows)

    def run_until_disabled(self, seconds=1.0):
        self.sess.loop.run(seconds, until=lambda: self.sim.drives[0].state == "SWITCH ON DISABLED")
        self.sess.loop.run(0.01)

    def after(self):
        rows = self.rows[self.k0:]
        k_stop = next(i for i, r in enumerate(rows) if r[3])
        return rows[k_stop:]

    def close(self):
        self.sess.close()


def mean_deceleration(rows) -> float:
    """v0 / (time from the stop to standstill): the true speed's first crossing of 0, interpolated.

    The drive's position loop lags its ramp by a few ms at the start and catches up at the end, so the
    time to standstill, not the slope in between, is what the ramp sets.
    """
    t = np.array([r[0] for r in rows])
    v = np.array([r[1] for r in rows]) * np.sign(rows[0][1])
    j = int(np.argmax(v <= 0.0))
    assert j > 0, v
    t_rest = t[j - 1] + (t[j] - t[j - 1]) * v[j - 1] / (v[j - 1] - v[j])
    return v[0] / (t_rest - t[0])


def assert_ramped_then_disabled(m: Moving):
    rows = m.after()
    assert rows[0][2] in ("QUICK STOP ACTIVE", "OPERATION ENABLED")  # braking, not off
    decel = mean_deceleration(rows)
    target = m.cfg.axes["x1"].quick_stop_decel
    assert decel == pytest.approx(target, rel=0.10), f"braked at {decel:.2f} m/s^2, ramp {target} m/s^2"
    states = [r[2] for r in rows]
    assert "QUICK STOP ACTIVE" in states and states[-1] == "SWITCH ON DISABLED"
    assert m.sess.safety.stop.reaction == "quick_stop"


def test_jr3_saturation_brakes_on_the_quick_stop_ramp_then_disables():
    m = Moving()
    try:
        m.sim.jr3.applied_wrench[2] = 900.0  # Fz beyond its 400 N full scale; the carts feel nothing
        m.run_until_disabled()
        assert m.sess.safety.stop.cause == "device" and "saturation" in m.sess.safety.stop.message
        assert_ramped_then_disabled(m)
    finally:
        m.close()


def test_a_stalled_jr3_brakes_on_the_ramp():
    m = Moving()
    try:
        m.sim.jr3.stall_sensor()  # the board answers SYNC with the last sample and a frozen counter
        m.run_until_disabled()
        assert m.sess.safety.stop.cause == "device" and "stalled" in m.sess.safety.stop.message
        assert_ramped_then_disabled(m)
    finally:
        m.close()


def test_a_jr3_that_stops_answering_brakes_on_the_ramp():
    """Lost JR3 frames: in lockstep the loop's answer check (1 cycle) fires before the counter check."""
    m = Moving()
    try:
        m.sim.jr3.drop_samples(1000)
        m.run_until_disabled()
        assert m.sess.safety.stop.cause == "no_answer" and "jr3" in m.sess.safety.stop.message
        assert_ramped_then_disabled(m)
    finally:
        m.close()


def test_the_estop_brakes_on_the_ramp():
    m = Moving()
    try:
        m.sess.safety.estop("test")
        m.run_until_disabled()
        assert m.sess.safety.stop.cause == "estop"
        assert_ramped_then_disabled(m)
    finally:
        m.close()


# -- the drive's own events ------------------------------------------------------
def assert_disabled_at_once(m: Moving):
    rows = m.after()
    assert rows[0][2] == "SWITCH ON DISABLED" or rows[0][2] == "FAULT", rows[0]  # off in the cycle of the stop
    assert m.sess.safety.stop.reaction == "disable"
    # Unpowered, the cart coasts on its viscous friction only: far from the ramp's deceleration.
    v = [abs(r[1]) for r in rows[:10]]
    assert v[-1] > 0.5 * V_START, v


def test_a_drive_fault_disables_at_once():
    m = Moving()
    try:
        m.sim.drives[0].inject_fault(0x2310)  # I2t over-current: the drive cannot be trusted to brake
        m.sess.loop.run(0.05)
        assert m.sess.safety.stop.cause == "device" and "2310" in m.sess.safety.stop.message
        assert_disabled_at_once(m)
    finally:
        m.close()


def test_a_drive_warning_emcy_brakes_on_the_ramp():
    """A PDO length error (EMCY 0x8210, CiA 301 protocol error class): the drive can still brake."""
    m = Moving()
    try:
        rogue = m.sess.rig.port
        rogue.send(0x205, b"\x0f\x00")  # a 2-byte RPDO1 to x1: the drive answers EMCY 0x8210
        m.run_until_disabled()
        assert m.sess.safety.stop.cause == "device" and "8210" in m.sess.safety.stop.message
        assert_ramped_then_disabled(m)
    finally:
        m.close()


def test_a_drive_that_is_gone_disables_at_once():
    m = Moving()
    try:
        m.sim.drives[1].power_off()  # x2 vanishes: no TPDO, no heartbeat
        m.sess.loop.run(0.05)
        assert m.sess.safety.stop.reaction == "disable"
        assert m.sim.drives[0].state == "SWITCH ON DISABLED"
        assert_disabled_at_once(m)
    finally:
        m.close()
