"""The trajectory-following protocol across processes over SocketCAN vcan0 (make test-vcan).

``hicdev emulate`` (the rig with the chapter-3 arm, rigs/linear-axes-arm-ch3.toml) in one process,
``hicdev run protocols/trajectory_following.toml`` (one repetition) with the client rig file in
another, in lockstep; the arm hears the go cue and the reference over the participant link and the
repetition ends when the cart has come round the path.
"""

from __future__ import annotations

import socket
import subprocess

import pytest

from conftest import VCAN, vcan_available
from hicdev.recording.reader import read_recording
from test_vcan_interop import HICDEV, REPO, SLACK, START_TIMEOUT, interrupt, start, wait_for_text

_NO_VCAN = vcan_available()
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(_NO_VCAN is not None, reason=_NO_VCAN or "")]

RIG = REPO / "rigs" / "linear-axes-arm-ch3.toml"
CLIENT = REPO / "rigs" / "linear-axes-arm-ch3-client.toml"
PROTOCOL = REPO / "protocols" / "trajectory_following.toml"
RUN_TIMEOUT = 600.0 * SLACK  # ~12 s of control time in lockstep, under qemu TCG


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_trajectory_following_in_two_processes_on_vcan(tmp_path):
    link = f"127.0.0.1:{free_port()}"
    proto = tmp_path / "one_repetition.toml"
    proto.write_text(PROTOCOL.read_text().replace("repetitions = 15", "repetitions = 1"))
    rig = tmp_path / "client.toml"
    rig.write_text(CLIENT.read_text().replace("127.0.0.1:47001", link))
    out = tmp_path / "client.mcap"
    bus = f"socketcan:{VCAN}"
    emulator = start([*HICDEV, "emulate", "linear-axes", "--rig", str(RIG), "--bus", bus, "--lockstep",
                      "--instructions", link, "--seed", "3"], tmp_path / "emulate.log")
    try:
        wait_for_text(emulator, "emulating", START_TIMEOUT)
        client = subprocess.run([*HICDEV, "run", str(proto), "--rig", str(rig), "--bus", bus, "--lockstep",
                                 "--seed", "3", "--out", str(out)],
                                cwd=REPO, capture_output=True, text=True, timeout=RUN_TIMEOUT)
        assert client.returncode == 0, (f"client exit {client.returncode}:\n{client.stderr}\n"
                                        f"emulator:\n{emulator.log_path.read_text()}")
        assert "1 trials completed (0 perturbed), 0 incomplete" in client.stderr, client.stderr
        assert interrupt(emulator) == 0, emulator.log_path.read_text()
    finally:
        interrupt(emulator)
    rec = read_recording(out)
    assert not rec.truncated, rec.problems
    kinds = [e["kind"] for e in rec.events]
    assert "trial.repetition_end" in kinds and "trial.timeout" not in kinds
    told = [e for e in rec.events if e["kind"] == "participant.instruct" and e.get("task") == "track_reference"]
    assert len(told) == 1
    rep = next(e for e in rec.events if e["kind"] == "trial.repetition_end")
    assert 9.0 < rep["movement_time"] < 12.0  # 9.6 s of path at the arm's pace plus its 1 s lead-in
