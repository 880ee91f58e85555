"""The trajectory-following protocol (chapter 3) cross-process over real SocketCAN (vcan0).

``hicdev emulate`` serves the emulated rig with the chapter-3 arm on vcan0 and hears the
protocol's instructions to the arm over the participant link (TCP on 127.0.0.1; the VM of
``make test-vcan`` brings lo up for it); ``hicdev run`` drives the protocol from another
process with the client rig file, in lockstep. Under qemu TCG a cycle takes tens of ms of
Python, and the arm plans the whole reference at the go cue: the client's lockstep answer
timeout is raised with HICDEV_LOCKSTEP_ANSWER_TIMEOUT (scaled by HICDEV_TIME_SLACK).

One short repetition (0.2 s wait, it times out 1.5 s after the go cue, 0.5 s of it after the
1 s lead-in: about 2.6 s of control time) keeps the run within the VM's budget; the recording
must equal, bit for bit, the same protocol run in one process.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import VCAN, vcan_available
from hicdev.config import load_rig
from hicdev.experiment.engine import run_protocol
from hicdev.experiment.schema import parse_protocol
from hicdev.recording.reader import read_recording
from hicdev.session import ANSWER_TIMEOUT_ENV

_NO_VCAN = vcan_available()
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(_NO_VCAN is not None, reason=_NO_VCAN or "")]

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = ROOT / "protocols" / "trajectory_following.toml"
RIG = ROOT / "rigs" / "linear-axes-arm-ch3.toml"
CLIENT_RIG = ROOT / "rigs" / "linear-axes-arm-ch3-client.toml"


def short_protocol(tmp_path: Path) -> Path:
    text = PROTOCOL.read_text()
    for old, new in (("repetitions = 15", "repetitions = 1"), ("repetition_timeout = 60.0", "repetition_timeout = 1.5"),
                     ("wait = [1.0, 1.0]", "wait = [0.2, 0.2]"), ("hold_at_end = 0.5", "hold_at_end = 0.1")):
        assert old in text, f"{PROTOCOL} no longer says {old!r}"
        text = text.replace(old, new)
    path = tmp_path / "short_tracking.toml"
    path.write_text(text)
    return path


def run_two_processes(tmp_path: Path, proto: Path, bus_url: str, out: Path) -> subprocess.CompletedProcess:
    from test_cross_process import HICDEV, REPO, SLACK, START_TIMEOUT, free_port, read, start, stop, wait_for_line

    link = f"127.0.0.1:{free_port()}"
    rig = tmp_path / "client.toml"
    rig.write_text(CLIENT_RIG.read_text().replace("socketcan:vcan0", bus_url).replace("127.0.0.1:47001", link))
    env = {**os.environ, ANSWER_TIMEOUT_ENV: str(2.0 * max(SLACK, 1.0))}
    emulator = start([*HICDEV, "emulate", "linear-axes", "--rig", str(RIG), "--bus", bus_url, "--lockstep",
                      "--instructions", link, "--seed", "3"], tmp_path / "emulate.log")
    try:
        wait_for_line(emulator, emulator.log_path, "emulating", START_TIMEOUT)
        client = subprocess.run([*HICDEV, "run", str(proto), "--rig", str(rig), "--bus", bus_url, "--lockstep",
                                 "--seed", "3", "--out", str(out)],
                                cwd=REPO, env=env, capture_output=True, text=True, timeout=300.0 * SLACK)
        assert client.returncode == 0, f"client failed:\n{client.stderr}\nemulator:\n{read(emulator)}"
        assert stop(emulator) == 0, read(emulator)
    finally:
        stop(emulator, signal.SIGINT)
    return client


def test_tracking_protocol_over_vcan_in_two_processes_equals_one_process(tmp_path):
    check_two_processes_equal_one(tmp_path, f"socketcan:{VCAN}")


def check_two_processes_equal_one(tmp_path: Path, bus_url: str) -> None:
    """The check itself, on any bus two processes share (also run over python-can-remote, by hand)."""
    proto = short_protocol(tmp_path)
    client = run_two_processes(tmp_path, proto, bus_url, tmp_path / "two.mcap")
    assert "1 trials completed (0 perturbed), 0 incomplete" in client.stderr, client.stderr
    two = read_recording(tmp_path / "two.mcap")
    kinds = [e["kind"] for e in two.events]
    told = [e for e in two.events if e["kind"] == "participant.instruct" and e.get("task") == "track_reference"]
    assert told and "phase.tracking" in kinds and "trial.timeout" in kinds, kinds
    # the arm followed the reference: the cart left the start dot along the path
    axes = two.channels["/axes"]
    after = axes["t"] >= told[0]["t"]
    moved = np.hypot(axes["x1"][after] - axes["x1"][after][0], axes["x2"][after] - axes["x2"][after][0])
    assert moved.max() > 0.01, f"the cart moved only {moved.max() * 1e3:.1f} mm after the go cue"
    one = read_recording(run_protocol(parse_protocol(proto.read_text(), str(proto)), load_rig(RIG),
                                      lockstep=True, seed=3, out=tmp_path / "one.mcap").out)
    a = one.channels["/axes"]
    for field in a:
        assert np.array_equal(a[field], axes[field]), f"/axes {field} differs from the one-process run"
