"""The participant link (issue 4): the protocol's instructions reach an emulated arm in another process.

First the link on its own, over real local sockets, against the real emulated rig's simulation
(instructions queued, applied at the next cycle exactly as a direct ``instruct()`` is), its
refusals and failures. Then the acceptance test: ``hicdev emulate`` in one process, ``hicdev run
PROTOCOL`` in another, over python-can-remote and the link, in lockstep; the arm reaches every
goal and the recorded /axes are identical to the same protocol run in one process.
"""

from __future__ import annotations

import importlib.util
import signal
import socket
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest
from click.testing import CliRunner

from hicdev.cli import main
from hicdev.config import ConfigError, load_rig, parse_rig
from hicdev.experiment.engine import run_protocol
from hicdev.recording.reader import read_recording
from hicdev.rig import EmulatedRig
from hicdev.session import Session
from hicdev.wire.participant_link import LinkError, ParticipantLink
from test_cross_process import (HICDEV, REPO, RUN_TIMEOUT, START_TIMEOUT, free_port, read, start, stop,
                                wait_for_line, wait_for_port)
from test_protocol_run import DYNAMIC_SHORT

ARM_RIG = REPO / "rigs" / "linear-axes-arm.toml"
ARM_CLIENT = REPO / "rigs" / "linear-axes-arm-client.toml"
SYNC = 0x080
REACH = {"task": "reach", "start": [0.0, 0.45], "goal": [0.05, 0.50], "duration": 0.5}

# The acceptance protocol: DYNAMIC_SHORT of tests/test_protocol_run.py with 2 trials, 1 perturbed.
DYNAMIC_LINK = (DYNAMIC_SHORT.replace('name = "dynamic_short"', 'name = "dynamic_link"')
                .replace("trials_per_block = 3", "trials_per_block = 2"))
assert DYNAMIC_LINK.count("dynamic_link") == 1 and "trials_per_block = 2" in DYNAMIC_LINK


def addr() -> str:
    return f"127.0.0.1:{free_port()}"


def client_rig_text(link: str) -> str:
    text = ARM_CLIENT.read_text()
    assert 'participant_link = "127.0.0.1:47001"' in text
    return text.replace("127.0.0.1:47001", link)


@pytest.fixture
def served_arm():
    """The chapter-4 arm rig's simulation with its instruction listener (bus: a private lockstep hub)."""
    link = addr()
    emu = EmulatedRig(load_rig(ARM_RIG), bus_url="virtual:participant-link-unit", lockstep=True,
                      instructions=link)
    yield emu, link
    emu.close()


def run_cycles(sim, n: int) -> list[tuple[float, float, float, float]]:
    sim.holding = True  # no controller tares the JR3 here: the hand is on the handle from the start
    rows = []
    for _ in range(n):
        sim.on_sync()
        d1, d2 = sim.drives
        rows.append((d1.position, d2.position, *sim.hand_force))
    return rows


# -- the link on its own -------------------------------------------------------------
def test_an_instruction_over_the_link_acts_at_the_same_cycle_as_a_direct_one(served_arm):
    emu, link_addr = served_arm
    direct = EmulatedRig(load_rig(ARM_RIG), bus_url="virtual:participant-link-direct", lockstep=True)
    try:
        link = ParticipantLink.connect(link_addr, seed=0)
        assert link.participant == "ArmParticipant" and link.emulator_seed == 0
        before = run_cycles(emu.sim, 20)
        assert before == run_cycles(direct.sim, 20)
        link.instruct(dict(REACH))
        assert len(emu.sim.inbox) == 1  # queued, not applied: the listener never touches the arm
        assert emu.sim.participant.task_name == "hold"
        direct.sim.participant.instruct(dict(REACH))
        linked, ref = run_cycles(emu.sim, 300), run_cycles(direct.sim, 300)
        assert not emu.sim.inbox and emu.sim.participant.task_name == "reach"
        assert linked == ref  # bit for bit
        assert abs(linked[-1][2]) + abs(linked[-1][3]) > 1.0  # the arm pushes: it is reaching
        link.close()
    finally:
        direct.close()


def test_a_refused_instruction_raises_the_participants_reason(served_arm):
    emu, link_addr = served_arm
    link = ParticipantLink.connect(link_addr, seed=0)
    with pytest.raises(ValueError, match="unknown task 'fly'"):
        link.instruct({"task": "fly"})
    with pytest.raises(ValueError, match="goal must be two numbers"):
        link.instruct({"task": "reach", "goal": "far"})
    assert not emu.sim.inbox
    link.instruct({"cue": "go"})  # the arm hears cues (and ignores them)
    assert len(emu.sim.inbox) == 1
    assert emu.listener.received == 1
    link.close()
    # after one controller leaves, the next session connects
    ParticipantLink.connect(link_addr, seed=0).close()


def test_an_emulator_with_another_seed_is_refused(served_arm):
    _, link_addr = served_arm
    with pytest.raises(LinkError, match=r"emulator runs seed 0, this session's emulator seed is 3.*--seed 3"):
        ParticipantLink.connect(link_addr, seed=3)


def test_no_listener_is_a_clear_error_before_any_device_is_enabled(tmp_path):
    link_addr = addr()
    cfg = parse_rig(client_rig_text(link_addr), "client.toml").with_bus("virtual:participant-link-nobody")
    with pytest.raises(LinkError, match=rf"participant link {link_addr}: cannot connect.*"
                                        rf"hicdev emulate \.\.\. --instructions {link_addr}"):
        Session(cfg, lockstep=True)
    proto = tmp_path / "p.toml"
    proto.write_text(DYNAMIC_LINK)
    rig = tmp_path / "client.toml"
    rig.write_text(client_rig_text(link_addr))
    res = CliRunner().invoke(main, ["run", str(proto), "--rig", str(rig), "--bus", "virtual:participant-link-cli",
                                    "--lockstep", "--out", str(tmp_path / "x.mcap")])
    assert res.exit_code != 0
    assert f"participant link {link_addr}: cannot connect" in res.output
    assert "--instructions" in res.output and "Traceback" not in res.output


def test_a_silent_emulator_times_out_naming_the_address_and_the_link_stays_broken():
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    accepted = []
    thread = threading.Thread(target=lambda: accepted.append(server.accept()), daemon=True)
    thread.start()
    try:
        sock = socket.create_connection(("127.0.0.1", port), timeout=1.0)
        link = ParticipantLink(f"127.0.0.1:{port}", sock, timeout=0.2)
        with pytest.raises(LinkError, match=rf"participant link 127.0.0.1:{port}: no acknowledgement within 0.2 s"):
            link.instruct(dict(REACH))
        with pytest.raises(LinkError, match="broken earlier"):
            link.instruct({"task": "relax"})  # at once, no second wait
    finally:
        thread.join(1.0)
        for conn, _ in accepted:
            conn.close()
        server.close()


def test_wall_clock_emulator_applies_an_instruction_at_its_next_sync():
    """Real-time mode (no lockstep): the emulator's receive thread drains the inbox at the next SYNC."""
    link_addr = addr()
    bus_name = f"participant-link-rt-{link_addr}"
    emu = EmulatedRig(load_rig(ARM_RIG), bus_url=f"virtual:{bus_name}", lockstep=False, instructions=link_addr)
    ctl = can.Bus(interface="virtual", channel=bus_name, receive_own_messages=False)
    try:
        def sync_until(pred, timeout=5.0):
            deadline = time.monotonic() + timeout
            while not pred() and time.monotonic() < deadline:
                ctl.send(can.Message(arbitration_id=SYNC, data=b"", is_extended_id=False))
                time.sleep(0.002)
            return pred()

        assert sync_until(lambda: emu.sim.cycles >= 5)
        link = ParticipantLink.connect(link_addr, seed=0)
        link.instruct(dict(REACH))
        assert sync_until(lambda: emu.sim.participant.task_name == "reach")
        assert not emu.sim.inbox
        link.close()
    finally:
        ctl.shutdown()
        emu.close()
    assert emu.host.error is None and emu.listener is None


def test_rig_file_link_field_is_validated():
    text = client_rig_text("127.0.0.1:47001")
    assert parse_rig(text, "c.toml").rig.participant_link == "127.0.0.1:47001"
    with pytest.raises(ConfigError, match=r"^c\.toml: rig\.participant_link: expected HOST:PORT"):
        parse_rig(text.replace('"127.0.0.1:47001"', '"localhost"'), "c.toml")
    with pytest.raises(ConfigError, match=r"^c\.toml: rig\.participant_link: the port .* must lie in 1\.\.65535"):
        parse_rig(text.replace("47001", "70000"), "c.toml")
    with pytest.raises(ConfigError, match=r"^c\.toml: rig\.participant_link: only an emulator in another process"):
        parse_rig(text.replace("emulator_peer = true", "emulator_peer = false"), "c.toml")


def test_emulate_refuses_a_taken_instruction_address():
    with socket.create_server(("127.0.0.1", 0)) as taken:
        link_addr = f"127.0.0.1:{taken.getsockname()[1]}"
        res = CliRunner().invoke(main, ["emulate", "linear-axes", "--rig", str(ARM_RIG), "--bus",
                                        "virtual:participant-link-taken", "--duration", "0.1",
                                        "--instructions", link_addr])
    assert res.exit_code != 0
    assert f"cannot listen for instructions on {link_addr}" in res.output, res.output
    res = CliRunner().invoke(main, ["emulate", "linear-axes", "--rig", str(ARM_RIG), "--instructions", "nowhere"])
    assert res.exit_code == 1 and "expected HOST:PORT" in res.output


# -- acceptance: two processes, a protocol, the arm hears it ---------------------------
@pytest.mark.skipif(importlib.util.find_spec("can_remote") is None,
                    reason="python-can-remote is not installed (pip install python-can-remote): "
                           "no cross-process bus without SocketCAN")
def test_protocol_in_two_processes_reaches_like_one_process(tmp_path):
    """The arm in the emulator process hears every instruction and reaches every goal; in lockstep the
    recorded /axes (positions, velocities, set-points, status words) equal a one-process run's exactly:
    each instruction is queued before the controller sends the next SYNC and applied at that cycle,
    before the arm steps, as a direct instruct() is. (The one-process run also records ground truth,
    which runs on copies and leaves the simulation untouched.)"""
    seed = 3
    bus_port, link_addr = free_port(), addr()
    url = f"remote:ws://127.0.0.1:{bus_port}/"
    proto = tmp_path / "dynamic_link.toml"
    proto.write_text(DYNAMIC_LINK)
    rig = tmp_path / "linear-axes-arm-client.toml"
    rig.write_text(client_rig_text(link_addr))
    out = tmp_path / "two.mcap"
    procs: list[subprocess.Popen] = []
    try:
        server = start([sys.executable, "-m", "can_remote", "--interface=virtual", "--channel=0",
                        f"--port={bus_port}", "--host=127.0.0.1"], tmp_path / "server.log")
        procs.append(server)
        wait_for_port(bus_port, server, START_TIMEOUT)
        emulator = start([*HICDEV, "emulate", "linear-axes", "--rig", str(ARM_RIG), "--bus", url, "--lockstep",
                          "--instructions", link_addr, "--seed", str(seed)], tmp_path / "emulate.log")
        procs.append(emulator)
        wait_for_line(emulator, emulator.log_path, "emulating", START_TIMEOUT)
        client = subprocess.run([*HICDEV, "run", str(proto), "--rig", str(rig), "--bus", url, "--lockstep",
                                 "--seed", str(seed), "--out", str(out)],
                                cwd=REPO, capture_output=True, text=True, timeout=RUN_TIMEOUT)
        assert client.returncode == 0, f"client failed:\n{client.stderr}\nemulator:\n{read(emulator)}"
        assert "2 trials completed (1 perturbed), 0 incomplete" in client.stderr, client.stderr
        assert stop(emulator) == 0, read(emulator)
    finally:
        for proc in reversed(procs):
            stop(proc, signal.SIGTERM if proc is procs[0] else signal.SIGINT)

    two = read_recording(out)
    assert not two.truncated, two.problems
    assert two.metadata["rig"]["emulated"] == "false"
    told = [e for e in two.events if e["kind"] == "participant.instruct"]
    assert f"served {two.channels['/axes']['t'].size} SYNC cycles, {len(told)} instructions" in read(emulator)
    reached = [e["trial"] for e in two.events if e["kind"] == "trial.goal_reached"]
    ended = [(e["trial"], e["outcome"]) for e in two.events if e["kind"] == "trial.end"]
    assert reached == [1, 2] and ended == [(1, "completed"), (2, "completed")]

    one = read_recording(run_protocol(proto, load_rig(ARM_RIG), lockstep=True, seed=seed,
                                      out=tmp_path / "one.mcap").out)
    a, b = one.channels["/axes"], two.channels["/axes"]
    assert sorted(a) == sorted(b)
    for field in a:
        assert np.array_equal(a[field], b[field]), f"/axes {field} differs from the one-process run"
    events = [(e["t"], e["kind"]) for e in one.events if not e["kind"].startswith("truth.")]
    assert events == [(e["t"], e["kind"]) for e in two.events]



def test_an_instruction_the_arm_cannot_follow_is_kept_not_raised_in_the_emulator():
    """It passed the link's static checks; applying it fails (a goal out of reach): the rig goes on."""
    from hicdev.emulators.linear_axes import LinearAxesSim

    sim = LinearAxesSim(load_rig(REPO / "rigs" / "linear-axes-arm.toml"))
    sim.advance(1e-3)
    far = {"task": "reach", "start": [0.0, 0.30], "goal": [0.0, 0.90], "duration": 2.0}
    sim.inbox.append(far)
    sim.advance(1e-3)
    assert not sim.inbox
    assert [(ins, "out of reach" in why) for _, ins, why in sim.refused_instructions] == [(far, True)]
