"""The safety supervisor on the emulated rig: every cause of a stop leaves both drives disabled."""

from __future__ import annotations

import os
import signal

import pytest

from hicdev.devices import DeviceError
from hicdev.models.hand import PassiveHand
from hicdev.session import Session, estop_on_signals
from rigtools import Probe, emulator_process, rig_config

# Each test runs with the emulator here and in its own process (conftest.py).
pytestmark = pytest.mark.usefixtures("emulator_placement")

ENABLED = "OPERATION ENABLED"


def session(hand=None, cfg=None, **kw):
    sess = Session(cfg or rig_config(), lockstep=True, seed=2, participant=hand or PassiveHand(),
                   emulator_process=emulator_process(), **kw)
    return sess


def start(sess):
    sess.bring_up()
    app = sess.admittance_app()
    app.start()
    sess.make_loop(app)
    return Probe(sess), app


def emulated_states(sess):
    return [d.state for d in sess.rig.emulator.sim.drives]


def assert_stopped_within_a_cycle(probe, cause_cycle):
    """The drives' own state (emulator truth) and the driver's view leave ENABLED by the next cycle."""
    k = cause_cycle
    t, _, _, _, true_states, stopped = probe.rows[k]
    assert stopped
    _, _, _, seen, true_next, _ = probe.rows[k + 1]
    assert all(s != ENABLED for s in true_next), true_next
    assert all(s != ENABLED for s in seen), seen


def first_stopped_cycle(probe):
    return next(i for i, r in enumerate(probe.rows) if r[5])


def test_workspace_breach_disables_both_drives_by_the_next_cycle():
    sess = session(PassiveHand(mass=0.0, push=(15.0, 0.0)))
    try:
        probe, _ = start(sess)
        sess.loop.run(2.0, until=lambda: sess.safety.stopped and len(probe.rows) > first_stopped_cycle(probe) + 5)
        k = first_stopped_cycle(probe)
        assert sess.safety.stop.cause == "workspace"
        assert probe.rows[k][1][0] > 0.20 and probe.rows[k - 1][1][0] <= 0.20
        assert_stopped_within_a_cycle(probe, k)
        # It stays disabled: later cycles send no set-points and the drives stay off.
        sess.loop.run(0.2)
        assert all(s != ENABLED for s in emulated_states(sess))
    finally:
        sess.close()


def test_estop_api_call_stops_and_stays_stopped_until_reset():
    sess = session()
    try:
        probe, app = start(sess)
        sess.loop.run(0.1)
        sess.safety.estop("test button")
        sess.loop.run(0.1)
        k = first_stopped_cycle(probe)
        assert sess.safety.stop.cause == "estop"
        assert_stopped_within_a_cycle(probe, k)
        assert all(s != ENABLED for s in emulated_states(sess))
        # An explicit reset, then enabling again, is needed to move again.
        sess.safety.reset(sess.loop.t)
        assert all(s != ENABLED for s in emulated_states(sess))
        for axis in sess.rig.axes:
            axis.enable()
        app.start()
        sess.loop.run(0.05)
        assert emulated_states(sess) == [ENABLED, ENABLED]
    finally:
        sess.close()


def test_sigterm_is_an_estop():
    sess = session()
    try:
        probe, _ = start(sess)
        with estop_on_signals(sess.safety):
            sess.loop.run(0.05)
            os.kill(os.getpid(), signal.SIGTERM)
            sess.loop.run(0.05)
        assert sess.safety.stop.cause == "estop" and "SIGTERM" in sess.safety.stop.message
        assert all(s != ENABLED for s in emulated_states(sess))
    finally:
        sess.close()


def test_heartbeat_loss_stops_the_rig():
    sess = session()
    try:
        probe, _ = start(sess)
        sess.loop.run(0.2)
        sess.rig.emulator.sim.drives[1].power_off()  # x2 goes silent: no heartbeat, no TPDO
        sess.loop.run(0.5)
        assert sess.safety.stopped
        assert sess.safety.stop.cause in ("device", "no_answer")
        x1 = sess.rig.emulator.sim.drives[0]
        assert x1.state != ENABLED
    finally:
        sess.close()


def test_heartbeat_loss_alone_is_detected_within_three_periods():
    """TPDOs keep coming but heartbeats stop: supervision catches it within 3 heartbeat periods."""
    sess = session()
    try:
        probe, _ = start(sess)
        sess.loop.run(0.2)
        drive = sess.rig.emulator.sim.drives[0]
        drive._hb_s = 1e9  # the heartbeat producer stops (as if 0x1017 were cleared behind our back)
        drive._next_hb = 1e9
        t_silent = sess.loop.t
        sess.loop.run(0.5, until=lambda: sess.safety.stopped)
        assert sess.safety.stopped and sess.safety.stop.cause == "device"
        assert "heartbeat" in sess.safety.stop.message
        period = sess.config.rig.heartbeat_ms * 1e-3
        assert sess.safety.stop.time - t_silent <= 3 * period + 2 * sess.config.period
    finally:
        sess.close()


@pytest.mark.parametrize("code", [0x8611, 0x2310])
def test_drive_fault_emcy_stops_the_rig(code):
    sess = session()
    try:
        probe, _ = start(sess)
        sess.loop.run(0.1)
        sess.rig.emulator.sim.drives[0].inject_fault(code)
        sess.loop.run(0.05)
        assert sess.safety.stopped and sess.safety.stop.cause == "device"
        assert f"{code:04X}" in sess.safety.stop.message.upper()
        assert all(s != ENABLED for s in emulated_states(sess))
    finally:
        sess.close()


def test_following_error_from_a_blocked_cart_stops_the_rig():
    """A real following error: a strong push against the position loop makes the drive fault (EMCY 0x8611)."""
    cfg = rig_config(limits={"max_force": 5000.0, "max_velocity": 50.0},
                     emulator={"jr3_full_scales": (4000, 4000, 4000, 1200, 1200, 1200)})
    sess = session(PassiveHand(mass=0.0, push=(0.0, 0.0)), cfg=cfg)
    try:
        probe, app = start(sess)
        sess.loop.run(0.05)
        app.active = False  # hold the set-point while the hand shoves: the loop saturates
        sess.rig.emulator.sim.participant.push = (1200.0, 0.0)
        sess.rig.emulator.sim.participant.push_end = 1e9
        sess.loop.run(0.5, until=lambda: sess.safety.stopped)
        assert sess.safety.stopped and sess.safety.stop.cause == "device"
        assert "8611" in sess.safety.stop.message or "2310" in sess.safety.stop.message
    finally:
        sess.close()


def test_jr3_saturation_stops_the_rig():
    cfg = rig_config(limits={"max_force": 5000.0, "max_velocity": 50.0})
    sess = session(PassiveHand(mass=0.0, push=(0.0, 0.0)), cfg=cfg)
    try:
        probe, _ = start(sess)
        sess.loop.run(0.05)
        sess.rig.emulator.sim.participant.push = (260.0, 0.0)  # over the 200 N full scale
        sess.rig.emulator.sim.participant.push_end = 1e9
        sess.loop.run(0.2, until=lambda: sess.safety.stopped)
        sess.loop.run(0.01)
        assert sess.safety.stop.cause == "device" and "saturation" in sess.safety.stop.message
        k = first_stopped_cycle(probe)
        assert_stopped_within_a_cycle(probe, k)
    finally:
        sess.close()


def test_missing_jr3_answers_stop_the_rig():
    sess = session()
    try:
        probe, _ = start(sess)
        sess.loop.run(0.05)
        sess.rig.emulator.sim.jr3.drop_samples(50)
        sess.loop.run(0.1, until=lambda: sess.safety.stopped)
        assert sess.safety.stopped and sess.safety.stop.cause in ("no_answer", "device")
        assert all(s != ENABLED for s in emulated_states(sess))
    finally:
        sess.close()


def test_missing_jr3_acknowledge_fails_bring_up_with_drives_disabled():
    sess = session()
    try:
        sess.rig.emulator.sim.jr3.acks_muted = True
        with pytest.raises(DeviceError, match="acknowledge|ack"):
            sess.bring_up()
        assert all(s != ENABLED for s in emulated_states(sess))
    finally:
        sess.close()


def test_over_force_and_over_speed_stop_the_rig():
    for limits, push, cause in (({"max_force": 8.0}, (10.0, 0.0), "force"),
                                ({"max_velocity": 0.2}, (10.0, 0.0), "velocity")):
        sess = session(PassiveHand(mass=0.0, push=push), cfg=rig_config(limits=limits))
        try:
            probe, _ = start(sess)
            sess.loop.run(1.0, until=lambda: sess.safety.stopped)
            assert sess.safety.stop.cause == cause
            assert all(s != ENABLED for s in emulated_states(sess))
        finally:
            sess.close()


def test_a_stop_brakes_the_cart_on_the_ramp_instead_of_letting_it_coast():
    sess = session(PassiveHand(mass=0.0, push=(15.0, 0.0)))
    try:
        probe, _ = start(sess)
        sess.loop.run(2.0, until=lambda: sess.safety.stopped)
        sess.loop.run(0.3)
        k = first_stopped_cycle(probe)
        v_stop = abs(probe.rows[k][2][0])
        assert v_stop > 0.3  # it was moving fast when it left the workspace
        states = [r[4][0] for r in probe.rows[k:]]
        j = k + states.index("SWITCH ON DISABLED")
        speeds = [abs(r[2][0]) for r in probe.rows[k:j + 1]]
        assert max(speeds) <= v_stop + 0.01 and speeds[-1] < 0.02  # braked to rest, then disabled
        assert probe.rows[j][0] - probe.rows[k][0] < sess.safety.ramp_timeout
    finally:
        sess.close()


def test_admittance_starts_where_the_cart_is():
    """Bring-up reads position actual: the first set-point holds the cart, it does not jump to 0."""
    sess = session(PassiveHand(mass=0.0))
    try:
        for d, x in zip(sess.rig.emulator.sim.drives, (0.05, -0.03)):
            d.cart.position = x
        probe, app = start(sess)
        assert app.adm.x == pytest.approx([0.05, -0.03], abs=2e-6)
        sess.loop.run(0.2)
        assert not sess.safety.stopped
        assert [r for r in probe.rows[-1][1]] == pytest.approx([0.05, -0.03], abs=1e-4)
    finally:
        sess.close()


def test_a_drive_put_in_nmt_stopped_is_still_disabled():
    """NMT stop leaves CiA 402 enabled and silences PDO and SDO: the stop goes through pre-operational."""
    sess = session()
    try:
        probe, _ = start(sess)
        sess.loop.run(0.1)
        sess.rig.port.send(0x000, bytes((0x02, 5)))  # NMT stop to node 5, as a stray tool might
        sess.loop.run(0.5, until=lambda: sess.safety.stopped)
        # The next heartbeat (100 ms) shows STOPPED; the stop is then resent via pre-operational.
        sess.loop.run(0.3)
        assert sess.safety.stopped
        assert all(s != ENABLED for s in emulated_states(sess))
    finally:
        sess.close()


def test_drives_brake_by_themselves_when_the_controller_goes_silent():
    """The drives consume the controller's heartbeat (0x1016): a hung or killed controller is caught there."""
    sess = session()
    try:
        probe, _ = start(sess)
        sess.loop.run(0.3)
        assert emulated_states(sess) == [ENABLED, ENABLED]
        emcy = []
        sess.rig.port.subscribe(0x085, lambda m: emcy.append(bytes(m.data)))
        for _ in range(700):  # SYNCs keep the emulated clock going; no loop, so no heartbeat
            sess.rig.port.sync()
            sess.rig.port.poll(0.0)
        drives = sess.rig.emulator.sim.drives
        assert all(d.state != ENABLED for d in drives)
        sess.rig.port.poll(0.0)  # an emulator in another process: what it sent before answering is here now
        assert all(d.nmt_state == 0x7F for d in drives)  # pre-operational: set-points no longer apply
        assert any(e[:2] == bytes((0x30, 0x81)) for e in emcy)  # EMCY 0x8130 heartbeat error
    finally:
        sess.close()
