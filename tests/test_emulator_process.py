"""The emulated rig in its own process (issue 17, item 1): the default in real time, never left behind.

The child is started and stopped by the session (hicdev/emulator_process.py) on a socket-pair bus
(hicdev/wire/pair.py); these tests check the bus, the life cycle on every way out (close, a failed
start, the controller killed), the participant's instructions, and the old thread option.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hicdev.config import load_rig
from hicdev.emulator_process import EmulatorProcess, EmulatorProcessError, Remote
from hicdev.models.hand import PassiveHand
from hicdev.session import Session, run_admittance
from hicdev.wire.pair import PairBus, PeerGone, socket_pair
from rigtools import RIG

ROOT = Path(__file__).resolve().parents[1]
ARM_RIG = ROOT / "rigs" / "linear-axes-arm.toml"
SLACK = float(os.environ.get("HICDEV_TIME_SLACK", "1"))


def gone(pid: int, timeout: float) -> bool:
    """Whether process ``pid`` has exited (or is a zombie no one reaped yet) within ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (FileNotFoundError, ProcessLookupError):
            return True
        if state in ("Z", "X"):
            return True
        time.sleep(0.05)
    return False


def test_the_pair_bus_carries_frames_in_order_with_their_flags_and_ends_when_a_side_closes():
    a, b = socket_pair()
    ours, theirs = PairBus(a, "a"), PairBus(b, "b")
    sent = [can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE, data=bytes(range(8)), is_extended_id=True),
            can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
            can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)]
    for m in sent:
        ours.send(m)
    got = [theirs.recv(1.0) for _ in sent]
    for s, g in zip(sent, got):
        assert (g.arbitration_id, g.is_extended_id, g.is_remote_frame, g.dlc) == \
               (s.arbitration_id, s.is_extended_id, s.is_remote_frame, s.dlc)
        if not s.is_remote_frame:
            assert bytes(g.data) == bytes(s.data)
    assert theirs.recv(0.0) is None
    # a control message is answered in order with frames; frames read while waiting are kept
    ours.send(sent[0])
    ours.send_control(("ping", 1))
    assert theirs.wait_control(1.0) == ("ping", 1)
    assert theirs.recv(0.0).arbitration_id == 0x181
    ours.shutdown()
    with pytest.raises(PeerGone, match="closed the bus"):
        theirs.recv(1.0)
    theirs.shutdown()


def test_corked_frames_cross_as_one_packet_in_order_and_read_nowait_keeps_that_order():
    a, b = socket_pair()
    ours, theirs = PairBus(a, "a"), PairBus(b, "b")
    controls = []
    theirs.on_control = controls.append
    burst = [can.Message(arbitration_id=0x181 + i, data=bytes([i] * (i % 9)), is_extended_id=False)
             for i in range(5)]
    burst.append(can.Message(arbitration_id=0x1ABCDE, data=b"\xAA", is_extended_id=True))
    ours.cork()
    for m in burst:
        ours.send(m)
    assert theirs.read_nowait() is None  # held: nothing on the wire yet
    ours.uncork()
    ours.send_control(("note", 1))
    ours.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    # one packet for the burst: the next read gets the first frame, the rest wait in order
    got = [theirs.read_nowait() for _ in range(len(burst) + 1)]
    assert [(g.arbitration_id, g.is_extended_id, bytes(g.data)) for g in got[:-1]] == \
           [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in burst]
    assert got[-1].arbitration_id == 0x080 and got[-1].dlc == 0
    assert controls == [("note", 1)] and theirs.read_nowait() is None
    # a corked burst read while a control reply is awaited is kept, in order, for recv()
    ours.cork()
    for m in burst[:3]:
        ours.send(m)
    ours.uncork()
    ours.send_control(("reply", 2))
    assert theirs.wait_control(1.0) == ("reply", 2)
    assert [theirs.recv(0.0).arbitration_id for _ in range(3)] == [0x181, 0x182, 0x183]
    # a control message sent while corked follows the frames held before it (wire order)
    ours.cork()
    ours.send(burst[0])
    ours.send_control(("after", 3))
    ours.send(burst[2])
    ours.uncork()
    assert theirs.wait_control(1.0) == ("after", 3)
    assert [theirs.recv(0.0).arbitration_id for _ in range(2)] == [0x181, 0x183]
    # one held frame goes as a plain frame packet; an empty cork sends nothing
    ours.cork()
    ours.uncork()
    ours.cork()
    ours.send(burst[1])
    ours.uncork()
    assert theirs.recv(1.0).arbitration_id == 0x182 and theirs.read_nowait() is None
    ours.shutdown()
    theirs.shutdown()


def test_a_corked_burst_is_one_packet_on_the_socket():
    a, b = socket_pair()
    ours = PairBus(a, "a")
    try:
        ours.cork()
        for i in range(4):
            ours.send(can.Message(arbitration_id=0x181 + i, data=b"\x01\x02", is_extended_id=False))
        ours.uncork()
        b.settimeout(1.0)
        pkt = b.recv(4096)
        assert pkt[0] == 2 and len(pkt) == 1 + 4 * 13  # FRAMES, four 13-byte records
        b.setblocking(False)
        with pytest.raises(BlockingIOError):
            b.recv(4096)
    finally:
        ours.shutdown()
        b.close()


def test_a_real_time_session_runs_its_emulators_in_a_child_process_that_ends_with_it(tmp_path):
    pids = []
    sess = run_admittance(load_rig(RIG), 0.3, lockstep=False, seed=1, out=tmp_path / "rt.mcap",
                          on_session=lambda s: pids.append(s.rig.emulator.pid))
    assert sess.loop.stats.cycles == 300
    assert pids and pids[0] != os.getpid()
    assert gone(pids[0], 5 * SLACK)
    # lockstep stays in this process
    with Session(load_rig(RIG), lockstep=True, seed=1) as lock:
        assert type(lock.rig.emulator).__name__ == "EmulatedRig"
    # and the old thread, on request (the benchmark compares it)
    sess = run_admittance(load_rig(RIG), 0.2, lockstep=False, seed=1, emulator_process=False)
    assert sess.loop.stats.cycles == 200


def test_the_child_keeps_its_long_lived_objects_out_of_the_collector():
    """A full collection of the child's whole heap held its serving thread for 54 ms (a chapter-4 protocol
    in real time: the session stopped on no_answer at the second trial's reach); frozen, no collection
    walks it."""
    proc = EmulatorProcess(load_rig(ARM_RIG), lockstep=False)
    try:
        assert proc.info["gc_frozen"] > 50_000  # the modules, dictionaries and models built at its start
    finally:
        proc.close()


def test_a_dynamic_protocol_runs_in_real_time_on_the_emulated_arm_rig(tmp_path):
    """The packaged dynamic protocol's first two trials on the wall clock, emulators in their own process
    (seed 0: on main before the child froze its heap, a 54 ms collection in the child stopped this run at
    the second trial's go cue, 4 times in 5 here; how long that collection takes depends on the machine,
    so the test above is the one that checks the cause)."""
    from hicdev.experiment.engine import run_protocol

    run = run_protocol(ROOT / "protocols" / "dynamic_reaching.toml", load_rig(ARM_RIG), lockstep=False, seed=0,
                       out=tmp_path / "dyn.mcap", max_trials=2)
    assert run.app.summary()["completed"] == 2
    assert not run.session.safety.stopped


def test_the_emulator_process_exits_when_its_controller_is_killed(tmp_path):
    code = ("import sys, time\n"
            "from hicdev.config import load_rig\n"
            "from hicdev.emulator_process import EmulatorProcess\n"
            f"emu = EmulatorProcess(load_rig({str(RIG)!r}))\n"
            "print(emu.pid, flush=True)\n"
            "time.sleep(60)\n")
    ctl = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        child = int(ctl.stdout.readline())
        assert not gone(child, 0.2)
        ctl.send_signal(signal.SIGKILL)
        ctl.wait(10)
        assert gone(child, 10 * SLACK), f"emulator process {child} outlived its killed controller"
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait()


def test_a_participant_that_cannot_be_sent_fails_the_start_and_leaves_no_process():
    class Local(PassiveHand):  # a class defined in a function cannot be pickled to the child
        pass

    before = set(os.listdir("/proc"))
    with pytest.raises(Exception, match="cannot be sent to the emulator process"):
        Session(load_rig(RIG), lockstep=False, participant=Local())
    time.sleep(0.5 * SLACK)
    children = [p for p in set(os.listdir("/proc")) - before if p.isdigit() and not gone(int(p), 2 * SLACK)
                and "hicdev.emulator_process" in Path(f"/proc/{p}/cmdline").read_bytes().decode(errors="replace")]
    assert not children


def test_instructions_reach_the_participant_in_the_child_over_the_participant_link():
    emu = EmulatorProcess(load_rig(ARM_RIG))
    try:
        link = emu.participant
        assert link.participant == "ArmParticipant" and link.emulator_seed == load_rig(ARM_RIG).emulator.seed
        with pytest.raises(ValueError, match="unknown task 'fly'"):
            link.instruct({"task": "fly"})
        assert len(emu.sim.inbox) == 0
        link.instruct({"task": "reach", "start": [0.0, 0.45], "goal": [0.05, 0.50], "duration": 0.5})
        assert len(emu.sim.inbox) == 1
        # the inspection proxy reads, sets and calls in the child
        assert emu.sim.drives[0].state == "SWITCH ON DISABLED"
        emu.sim.drives[0].cart.position = 0.01
        assert emu.sim.drives[0].cart.position == 0.01
        with pytest.raises(AttributeError, match="no_such"):
            emu.sim.no_such
    finally:
        emu.close()
    assert gone(emu.pid, 5 * SLACK)
    with pytest.raises(EmulatorProcessError, match="is gone"):
        emu.sim.cycles


def test_on_a_bus_between_processes_the_child_serves_on_that_bus(tmp_path):
    """An emulated rig on python-can-remote (or vcan0): the child serves there, where other tools see it."""
    from test_cross_process import free_port, start, stop, wait_for_port

    port = free_port()
    url = f"remote:ws://127.0.0.1:{port}/"
    server = start([sys.executable, "-m", "can_remote", "--interface=virtual", "--channel=0", f"--port={port}",
                    "--host=127.0.0.1"], tmp_path / "server.log")
    try:
        wait_for_port(port, server, 15 * SLACK)
        watcher = can.Bus(interface="remote", channel=f"ws://127.0.0.1:{port}/")
        try:
            pids = []
            # lockstep: a real-time run over a websocket on a loaded machine may stop for late answers
            sess = run_admittance(load_rig(RIG).with_bus(url), 0.3, lockstep=True, seed=1, emulator_process=True,
                                  on_session=lambda s: pids.append(s.rig.emulator.pid))
            seen = set()
            while (msg := watcher.recv(0.2)) is not None:
                seen.add(msg.arbitration_id)
        finally:
            watcher.shutdown()
        assert sess.loop.stats.cycles > 0 and pids and gone(pids[0], 5 * SLACK)  # the websocket may be slow here
        assert {0x080, 0x185, 0x186, 0x601, 0x681} <= seen  # the controller's SYNC and the emulators' answers
    finally:
        stop(server, signal.SIGTERM)


def test_the_child_serves_the_jr3_channel_and_the_drives_on_one_thread():
    """A rig with the JR3 on a CAN channel of its own (jr3.bus): both pairs served by one thread of the child
    (hicdev.emulators.node.serve_together); in lockstep every cycle gets all its answers on both channels."""
    cfg = load_rig(ROOT / "rigs" / "linear-axes-2khz.toml")
    with Session(cfg, lockstep=True, seed=1, emulator_process=True) as sess:
        sess.bring_up()
        child = sess.rig.emulator
        for host in ("host", "sensor_host"):  # neither host has a thread of its own: the main thread serves both
            assert Remote(child, (host, "_thread", "is_alive"))() is False
        app = sess.admittance_app()
        app.start()
        frames = []
        sess.rig.jr3_port.taps.append(lambda t, arb, data, rx: frames.append(arb) if rx else None)
        stats = sess.make_loop(app).run(0.1)
        assert stats.cycles == 200 and stats.late_answers == 0
        assert sess.safety.stop is None
        ids = sess.rig.force.id_map
        jr3 = {ids.forces + cfg.jr3.node_id, ids.moments + cfg.jr3.node_id}
        # The JR3 answered every SYNC on its own channel, which gets one every second cycle (jr3.sync_every).
        assert sum(a in jr3 for a in frames) == 2 * 100


def test_a_real_time_coupling_session_runs_the_wrist_rigs_emulators_in_a_child_process_that_ends_with_it(tmp_path):
    """Issue 10's wrist rig as the linear axes: in real time its emulators (both handles' encoder and I/O
    nodes, amplifiers, torque sensors, the passive wrists) answer from their own process; lockstep stays here."""
    from hicdev.config import load_wrist_rig
    from hicdev.coupling_session import coupling_session, run_coupling
    from hicdev.emulator_process import EmulatorProcess

    cfg = load_wrist_rig(ROOT / "rigs" / "wrist-dyad.toml")
    # a loaded machine can stall the controller past the modules' 100 ms watch of its heartbeat: not the point here
    cfg = cfg.model_copy(update={"rig": cfg.rig.model_copy(update={"master_timeout_ms": 10_000}),
                                 "emg": None})  # an emulated EMG board keeps the emulators here (next test)
    pids = []
    sess = run_coupling(cfg, 0.3, lockstep=False, seed=1, out=tmp_path / "rt.mcap",
                        on_session=lambda s: pids.append(s.rig.emulator.pid))
    assert sess.loop.stats.cycles == 300
    assert sess.safety.stop is None
    assert pids and pids[0] != os.getpid()
    assert gone(pids[0], 5 * SLACK)
    with coupling_session(cfg, lockstep=True, seed=1) as lock:
        assert not isinstance(lock.rig.emulator, EmulatorProcess)


def test_an_emulated_emg_board_keeps_the_wrist_rigs_emulators_in_this_process():
    """The pty board's signal is the participants' activations: in real time they stay where the board is."""
    from hicdev.config import load_wrist_rig
    from hicdev.devices import DeviceError
    from hicdev.wrist_rig import EmulatedWristDyad, WristDyadRig

    cfg = load_wrist_rig(ROOT / "rigs" / "wrist-dyad.toml")
    assert cfg.emg is not None and cfg.emg.port == "pty"
    rig = WristDyadRig(cfg, lockstep=False)
    try:
        assert isinstance(rig.emulator, EmulatedWristDyad) and rig.participant is not None
        assert rig.emg is not None
    finally:
        rig.close()
    with pytest.raises(DeviceError, match="emulated EMG board"):
        WristDyadRig(cfg, lockstep=False, emulator_process=True)


def test_in_real_time_the_recorders_hand_over_runs_while_the_devices_answer_and_loses_nothing(tmp_path):
    """The hand-over (pickling 10 ms of data) waits for no answer: in real time it runs between SYNC and the
    answers, with the last finished cycle's time; in lockstep at the cycle's end, as before."""
    from hicdev.recording.reader import read_recording

    sess = Session(load_rig(RIG), lockstep=False, seed=1, out=tmp_path / "rt.mcap")
    try:
        sess.bring_up()
        app = sess.admittance_app()
        app.start()
        loop = sess.make_loop(app)
        seen = []
        inner = sess.recorder.tick
        port = sess.rig.port

        def tick(t):
            seen.append((t, loop.t, port.sync_count))
            inner(t)

        sess.recorder.tick = tick
        syncs0 = port.sync_count
        loop = sess.make_loop(app)  # again, with the wrapped tick
        loop.run(0.3)
    finally:
        sess.close()
    assert len(seen) == 299  # every cycle but the first (nothing finished before it)
    for i, (t, t_cycle, syncs) in enumerate(seen):
        assert t == pytest.approx(t_cycle - loop.clock.period)  # the previous cycle's time, during this one
        assert syncs == syncs0 + i + 2  # this cycle's SYNC has gone out
    rec = read_recording(tmp_path / "rt.mcap")
    assert {topic: len(rec.channels[topic]["t"]) for topic in ("/axes", "/force", "/admittance")} == \
           {"/axes": 300, "/force": 300, "/admittance": 300}
    with Session(load_rig(RIG), lockstep=True, seed=1) as lock:
        lock.bring_up()
        assert lock.make_loop(lock.admittance_app()).while_answering is None
