"""The recorder that encodes in a child process: same bytes, and failures that stop the session."""

from __future__ import annotations

import os
import signal

import pytest

from hicdev.models.hand import PassiveHand
from hicdev.recording import Recorder, read_recording
from hicdev.recording.background import BackgroundRecorder, RecordingError
from hicdev.session import Session
from rigtools import rig_config


def feed(rec):
    ch = rec.define_channel("/x", {"a": "m", "s": ""}, "test")
    rec.add_metadata("run", {"seed": "1"})
    for k in range(300):
        t = k * 0.001
        rec.frame(t, 0x080, b"", False)
        rec.frame(t, 0x185, bytes([k & 0xFF, 1, 2, 3, 4, 5]), True)
        ch.write(t, (k * 1e-3, "on" if k % 2 else "off"))
        if k == 150:
            rec.event(t, "mark", note="half")
        rec.tick(t)
    rec.close()


def test_same_bytes_as_the_in_process_recorder(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    feed(Recorder(a))
    feed(BackgroundRecorder(b))
    assert a.read_bytes() == b.read_bytes()
    r = read_recording(b)
    assert len(r.frames.t) == 600 and r.events[0]["kind"] == "mark"


def test_handing_over_every_10_ms_still_writes_the_same_chunks(tmp_path):
    """Real time hands the child its data every 10 ms (a 50 ms batch cost one cycle 300-600 us); the
    child still writes one chunk per flush_interval of data time: the same file as the in-process recorder."""
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    feed(Recorder(a))
    rec = BackgroundRecorder(b, send_interval=0.01)
    sent = []
    inner = rec._send
    rec._send = lambda msg: (sent.append(msg[0]), inner(msg))
    feed(rec)
    assert sent.count("batch") >= 30  # 300 ms of data in 10 ms hand-overs (and the final one)
    assert a.read_bytes() == b.read_bytes()


def test_numpy_scalars_in_some_batches_give_the_same_bytes(tmp_path):
    import numpy as np

    def feed_numpy(rec):
        ch = rec.define_channel("/x", {"a": "m", "s": ""}, "test")
        for k in range(120):  # numpy scalars in some batches only: each batch takes its own way
            t = k * 0.001
            v = np.float64(k * 1e-3) if 40 <= k < 60 else k * 1e-3
            ch.write(t, (v, np.int64(k) if k == 100 else k))
            rec.tick(t)
        rec.close()

    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    feed_numpy(Recorder(a))
    feed_numpy(BackgroundRecorder(b))
    assert a.read_bytes() == b.read_bytes()
    assert len(read_recording(b).channels["/x"]["t"]) == 120


def test_unwritable_file_is_a_clear_error():
    with pytest.raises(RecordingError, match="No space left|Errno 28"):
        rec = BackgroundRecorder("/dev/full")
        feed(rec)


def test_refused_channel_raises_in_the_caller(tmp_path):
    rec = BackgroundRecorder(tmp_path / "c.mcap")
    try:
        rec.define_channel("/x", {"a": "m"})
        with pytest.raises(RecordingError, match="already used"):
            rec.define_channel("/x", {"a": "m"})
    finally:
        rec.close()


def test_recorder_dying_mid_run_ends_the_session_with_drives_disabled(tmp_path):
    sess = Session(rig_config(), lockstep=True, seed=1, participant=PassiveHand(), out=tmp_path / "d.mcap")
    sess.bring_up()
    app = sess.admittance_app()
    app.start()
    loop = sess.make_loop(app)
    loop.run(0.2)
    os.kill(sess.recorder._proc.pid, signal.SIGKILL)
    sess.recorder._proc.wait(5)
    with pytest.raises(RecordingError):
        try:
            loop.run(1.0)
        finally:
            drives = sess.rig.emulator.sim.drives
            sess.rig.close()
            assert all(d.state != "OPERATION ENABLED" for d in drives)
            with pytest.raises(RecordingError):
                sess.recorder.close()


CHILD = """
import sys, time
from hicdev.recording.background import BackgroundRecorder
rec = BackgroundRecorder(sys.argv[1], flush_interval=0.05)
ch = rec.define_channel('/x', {'a': 'm'})
t0 = time.monotonic()
k = 0
while True:
    t = time.monotonic() - t0
    rec.frame(t, 0x080, b'', False)
    ch.write(t, (t,))
    rec.tick(t)
    if k == 200:
        print('running', flush=True)
    k += 1
    time.sleep(0.001)
"""


def test_killed_controller_leaves_a_complete_file(tmp_path):
    """SIGKILL of the recording process: the recorder child finishes the file (not truncated)."""
    import subprocess
    import sys
    import time

    out = tmp_path / "k.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "running"
        time.sleep(0.3)
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 15
    rec = read_recording(out)
    while rec.truncated and time.monotonic() < deadline:
        time.sleep(0.1)
        rec = read_recording(out)
    assert not rec.truncated
    assert len(rec.channels["/x"]["t"]) > 200


def test_a_stalled_recorder_raises_instead_of_freezing_the_loop(tmp_path):
    """SIGSTOP the child (a disk that hangs): flushes queue up, then RecordingError; never a blocked send."""
    import time

    rec = BackgroundRecorder(tmp_path / "stall.mcap", flush_interval=0.001)
    ch = rec.define_channel("/x", {"a": "m", "b": "m", "c": "m", "d": "m"})
    os.kill(rec._proc.pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        with pytest.raises(RecordingError, match="stalled"):
            for k in range(200000):
                t = k * 1e-4
                for _ in range(8):
                    rec.frame(t, 0x185, b"\x01\x02\x03\x04\x05\x06", True)
                ch.write(t, (t, t, t, t))
                rec.tick(t)
        assert time.monotonic() - t0 < 30
    finally:
        os.kill(rec._proc.pid, signal.SIGCONT)
        rec._proc.kill()
        rec._proc.wait()


def test_in_lockstep_the_loop_waits_for_a_recorder_that_is_behind(tmp_path, monkeypatch):
    """wait_when_behind (lockstep sessions): a child paused for a while costs time, not the recording."""
    import contextlib
    import threading
    import time

    from hicdev.recording import background
    from hicdev.recording.reader import read_recording

    monkeypatch.setattr(background, "STALL_TIMEOUT", 20.0)
    rec = BackgroundRecorder(tmp_path / "behind.mcap", flush_interval=0.001, wait_when_behind=True)
    ch = rec.define_channel("/x", {"a": "m"})
    os.kill(rec._proc.pid, signal.SIGSTOP)
    threading.Timer(1.0, os.kill, (rec._proc.pid, signal.SIGCONT)).start()  # the machine frees up
    n = 60000
    t0 = time.monotonic()
    try:
        for k in range(n):
            t = k * 1e-4
            rec.frame(t, 0x185, b"\x01\x02\x03\x04\x05\x06" * 40, True)  # big batches fill the socket
            ch.write(t, (t,))
            rec.tick(t)
        rec.close()
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(rec._proc.pid, signal.SIGCONT)
    assert time.monotonic() - t0 > 0.9  # it did wait for the paused child
    assert len(read_recording(tmp_path / "behind.mcap").channels["/x"]["a"]) == n


def test_in_lockstep_a_recorder_that_takes_nothing_is_still_an_error(tmp_path, monkeypatch):
    from hicdev.recording import background

    monkeypatch.setattr(background, "STALL_TIMEOUT", 0.5)
    rec = BackgroundRecorder(tmp_path / "stuck.mcap", flush_interval=0.001, wait_when_behind=True)
    ch = rec.define_channel("/x", {"a": "m"})
    os.kill(rec._proc.pid, signal.SIGSTOP)
    try:
        with pytest.raises(RecordingError, match="took no data for 0.5 s"):
            for k in range(200000):
                t = k * 1e-4
                rec.frame(t, 0x185, b"\x01\x02\x03\x04\x05\x06" * 40, True)
                ch.write(t, (t,))
                rec.tick(t)
    finally:
        os.kill(rec._proc.pid, signal.SIGCONT)
        rec._proc.kill()
        rec._proc.wait()
