"""Issue 10 item 7: every fault of the wrist rig ends with both enable lines off and both current commands at
zero within one cycle, the event recorded; a module the controller lost, or a controller that died, leaves
the module to switch its own outputs off within its heartbeat consumer time (rigs/wrist-dyad.toml: 100 ms).

The session is the one `hicdev run coupling` builds (coupling_session), driven cycle by cycle in lockstep.
A fault is injected into the emulator between two cycles; it shows on the wire at the next SYNC (cycle k).
"Within one cycle": the controller's frames of cycle k (before SYNC k+1) carry RPDO1 = 00 0000 (enable
off, current command 0) to both I/O modules, and the emulated modules' outputs are off at its end.
"""

from __future__ import annotations

import os
import time
import uuid

import pytest

from hicdev.config import load_wrist_rig
from hicdev.coupling_session import bring_up, coupling_app, coupling_session, run_coupling
from hicdev.recording import read_recording
from hicdev.wrist_rig import HANDLES

RIG = "rigs/wrist-dyad.toml"
STOP_RPDO = bytes(3)
SLACK = float(os.environ.get("HICDEV_TIME_SLACK", "1"))  # qemu's slower wall clock (tests/conftest.py)  # digital outputs 0, analog output 0


class Run:
    """A coupling session in lockstep, one cycle per :meth:`step`; every frame tagged with its cycle."""

    def __init__(self, tmp_path, cfg=None):
        self.cfg = (cfg or load_wrist_rig(RIG)).with_bus(f"virtual:safety-{uuid.uuid4().hex[:8]}")
        self.out = tmp_path / "run.mcap"
        self.sess = coupling_session(self.cfg, lockstep=True, out=self.out)
        self.loop = None
        self.frames: list[tuple[int, int, bytes, bool]] = []
        self.sess.rig.port.taps.append(
            lambda t, arb, data, rx: self.frames.append((self.loop.k if self.loop else -1, arb, bytes(data), rx)))
        bring_up(self.sess)
        self.app = coupling_app(self.sess)
        self.app.start()
        self.loop = self.sess.make_loop(self.app)
        self.sess.clock.answer_timeout = 0.2  # wall s a silent node costs once (a dead node, not a slow one)
        self.handles = self.sess.rig.emulator.handles
        self.rpdo = [0x200 + self.cfg.handles[h].io_node_id for h in HANDLES]

    def step(self, n: int = 1) -> int:
        """n cycles; the index of the last."""
        for _ in range(n):
            k = self.loop.k
            self.loop.step()
        return k

    def run_until_stop(self, limit: int = 500) -> int:
        for _ in range(limit):
            k = self.step()
            if self.sess.safety.stopped:
                return k
        raise AssertionError("no safety stop")

    def sent(self, k: int, arb: int) -> list[bytes]:
        return [d for c, a, d, rx in self.frames if c == k and a == arb and not rx]

    def assert_off_in(self, k: int, reachable=(0, 1)) -> None:
        for i in (0, 1):
            assert self.sent(k, self.rpdo[i])[-1] == STOP_RPDO, f"handle {i + 1}: no stop RPDO in cycle {k}"
        for i in reachable:
            io = self.handles[i].io
            assert io.digital_out == 0 and io.analog_out_code == 0, f"handle {i + 1}'s module outputs are on"
        # The amplifiers see the lines over the next period: off, no current, from SYNC k+1 on.
        self.step()
        for i in reachable:
            assert not self.handles[i].amplifier.enabled and self.handles[i].amplifier.current == 0.0

    def close_and_events(self) -> list[dict]:
        self.sess.close()
        return read_recording(self.out).events


@pytest.fixture
def runs(tmp_path):
    """Run(cfg) factory; every session closed at the end, also after a failed assertion."""
    made = []

    def make(cfg=None):
        made.append(Run(tmp_path, cfg))
        return made[-1]

    yield make
    for r in made:
        r.sess.close()


def _warm(run: Run) -> None:
    """Coupled and pushing: both amplifiers enabled, a current command on the wire."""
    run.step(600)
    assert all(h.io.digital_out == 1 for h in run.handles)
    assert run.handles[1].io.analog_out_code != 0
    assert not run.sess.safety.stopped


def _stop_event(events) -> dict:
    stops = [e for e in events if e["kind"] == "safety.stop"]
    assert len(stops) == 1
    return stops[0]


def test_torque_reading_out_of_range_stops_in_the_cycle_it_is_read(runs):
    run = runs()
    _warm(run)
    hand = run.handles[0].participant
    hand.push, hand.push_start, hand.push_end = 11.0, 0.0, float("inf")  # beyond max_measured_torque 10 N m
    k = run.step()
    assert run.sess.safety.stopped and run.app.forces()[0] > 10.0
    run.assert_off_in(k)
    ev = _stop_event(run.close_and_events())
    assert ev["cause"] == "torque" and "h1 reads" in ev["message"]


def test_saturated_torque_reading_stops(runs):
    run = runs()
    _warm(run)
    hand = run.handles[1].participant
    hand.push, hand.push_start, hand.push_end = -40.0, 0.0, float("inf")  # far beyond the capacity
    k = run.step()
    assert run.app.forces()[1] == pytest.approx(-11.29)  # the converter's end: the TRT-100's capacity
    run.assert_off_in(k)
    assert _stop_event(run.close_and_events())["cause"] == "torque"


def test_amplifier_fault_line_stops_in_the_cycle_it_is_read(runs):
    run = runs()
    _warm(run)
    run.handles[1].amplifier.inject_fault()
    k = run.step()
    assert run.sess.safety.stopped and run.sess.rig.actuators[1].fault
    run.assert_off_in(k)
    events = run.close_and_events()
    assert "h2 actuator: fault" in _stop_event(events)["message"]
    assert any(e["kind"] == "device.fault" and e["device"] == "h2 actuator" for e in events)


def test_encoder_alarm_from_missed_counts_stops_in_the_cycle_it_is_read(runs):
    run = runs()
    _warm(run)
    run.handles[0].handle.velocity = 150.0  # rad/s: 477 counts in 1 ms, 200 samples: steps of 2 counts, 00 <-> 11
    k = run.step()
    assert run.sess.safety.stopped and run.sess.rig.encoders[0].alarms & 0x0001
    run.assert_off_in(k)
    events = run.close_and_events()
    assert "h1 encoder" in _stop_event(events)["message"]
    assert any(e["kind"] == "device.alarm" for e in events)


def test_illegal_quadrature_transition_stops_in_the_cycle_it_is_read(runs):
    run = runs()
    _warm(run)
    run.handles[1].quadrature.inject_glitch()  # both lines flip for one sample: 00 <-> 11
    k = run.step()
    assert run.handles[1].encoder.illegal_transitions >= 1
    assert run.sess.safety.stopped
    run.assert_off_in(k)
    events = run.close_and_events()
    assert "h2 encoder" in _stop_event(events)["message"]
    assert any(e["kind"] == "device.emcy" and e.get("code") == 0x7305 for e in events)


def test_lost_encoder_stops_in_the_first_cycle_it_does_not_answer(runs):
    run = runs()
    _warm(run)
    run.handles[1].encoder.power_off()
    k = run.step()
    assert run.sess.safety.stopped
    run.assert_off_in(k)
    ev = _stop_event(run.close_and_events())
    assert ev["cause"] == "no_answer" and "h2 encoder" in ev["message"]


def test_angle_out_of_range_stops_in_the_cycle_it_is_read(runs):
    cfg = load_wrist_rig(RIG)
    cfg = cfg.model_copy(update={"limits": cfg.limits.model_copy(update={"angle_range": (-0.1, 0.1)})})
    run = runs(cfg)
    k = run.run_until_stop(3000)  # the push (1 N m) takes handle 1 past 0.1 rad
    assert run.sess.rig.encoders[0].angle > 0.1
    run.assert_off_in(k)
    assert _stop_event(run.close_and_events())["cause"] == "angle"


def test_estop_stops_in_the_next_cycle(runs):
    run = runs()
    _warm(run)
    run.sess.safety.estop("E-stop key")
    k = run.step()
    run.assert_off_in(k)
    ev = _stop_event(run.close_and_events())
    assert ev["cause"] == "estop" and ev["reaction"] == "disable"


def test_stop_frames_are_sent_again_while_stopped(runs):
    run = runs()
    _warm(run)
    run.sess.safety.estop()
    k = run.step()
    run.step(25)
    again = [c for c, a, d, rx in run.frames if a == run.rpdo[0] and not rx and c > k]
    assert again and all(c % 10 == k % 10 for c in again)  # every 10 ms
    assert all(d == STOP_RPDO for c, a, d, rx in run.frames if a in run.rpdo and not rx and c >= k)
    run.sess.close()


def test_lost_io_module_the_other_stops_at_once_and_the_lost_one_switches_itself_off(runs):
    run = runs()
    _warm(run)
    lost = run.handles[1].io
    last_beat = max(c for c, a, d, rx in run.frames if a == 0x700 + run.cfg.rig.master_node_id)
    lost.cut_cable()
    k = run.step()
    assert run.sess.safety.stopped
    run.assert_off_in(k, reachable=(0,))
    assert lost.digital_out == 1  # it heard nothing: still on, for now
    off = None
    for _ in range(300):
        c = run.step()
        if lost.digital_out == 0:
            off = c
            break
    assert off is not None and lost.analog_out_code == 0
    timeout_cycles = run.cfg.rig.master_timeout_ms  # 1 ms cycles
    # Within its consumer time after the last heartbeat it heard, and not before.
    assert timeout_cycles <= off - last_beat <= timeout_cycles + 1
    ev = _stop_event(run.close_and_events())
    assert ev["cause"] == "no_answer" and "h2 actuator" in ev["message"]  # the module's TPDO1 is its sample


def test_a_controller_that_dies_leaves_both_modules_to_switch_themselves_off(tmp_path):
    """On the wall clock (a dead controller stops lockstep time too): the emulator on its own thread."""
    from hicdev.wrist_rig import EmulatedWristDyad

    cfg = load_wrist_rig(RIG)
    cfg = cfg.model_copy(update={"rig": cfg.rig.model_copy(update={"bus": f"virtual:dead-{id(tmp_path)}",
                                                                   "emulated": False, "emulator_peer": True,
                                                                   "master_timeout_ms": 300})})
    emu = EmulatedWristDyad(cfg, lockstep=False)
    try:
        sess = run_coupling(cfg, 0.3, lockstep=False, out=None)  # ends like a crash: see below
        # run_coupling closed the rig cleanly (enable off); to see the modules' own reaction, a second
        # controller enables them and then dies without a word: no SYNC, no heartbeat, no RPDO.
        sess2 = coupling_session(cfg, lockstep=False)
        beats = []
        beat_id = 0x700 + cfg.rig.master_node_id
        sess2.rig.port.taps.append(lambda t, arb, data, rx: beats.append(time.monotonic()) if arb == beat_id else None)
        bring_up(sess2)
        loop = sess2.make_loop(coupling_app(sess2))
        loop.run(0.2)
        assert all(h.io.digital_out == 1 for h in emu.handles)
        died = time.monotonic()
        while any(h.io.digital_out for h in emu.handles) and time.monotonic() - died < 3.0 * SLACK:
            time.sleep(0.001)
        silent = time.monotonic() - beats[-1]
        assert all(h.io.digital_out == 0 and h.io.analog_out_code == 0 for h in emu.handles)
        # Off within the consumer time after the last heartbeat, never before; plus the host's 5 ms tick
        # and a loaded machine's jitter.
        assert 0.3 <= silent <= 0.3 + 0.1 * SLACK
        sess2.rig.port.close()
        sess2.rig.port = None
        sess2.rig.actuators = []  # nothing more is sent: the controller is dead
        sess2.close()
        assert sess.loop.stats.cycles > 0
    finally:
        emu.close()


def test_the_rig_files_torque_limit_bounds_every_current_command_on_the_wire(runs):
    import struct

    cfg = load_wrist_rig(RIG)
    cfg = cfg.model_copy(update={"limits": cfg.limits.model_copy(update={"torque_limit": 0.3})})
    run = runs(cfg)
    run.step(1500)  # the push (1 N m from 0.5 s) asks for more than 0.3 N m
    step = 0.75 * 20.0 / 32767
    codes = [struct.unpack("<Bh", d)[1] for c, a, d, rx in run.frames if a in run.rpdo and not rx and c >= 0]
    assert max(abs(c) for c in codes) == round(0.3 / step)  # reached, never passed
    assert not run.sess.safety.stopped
