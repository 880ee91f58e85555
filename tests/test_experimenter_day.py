"""The experimenter's day (issue 14): no recording lost or overwritten, nothing silent.

Each test runs the real command (click's runner, or a subprocess where signals matter)
on the emulated rig.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from hicdev.cli import main
from hicdev.config import ConfigError, load_rig
from hicdev.devices import DeviceError
from hicdev.experiment.engine import format_summary, run_protocol
from hicdev.experiment.progress import Progress
from hicdev.recording import Recorder
from hicdev.rig import EmulatedRig
from hicdev.session import run_admittance
from rigtools import RIG, ROOT
from test_protocol_run import STATIC_SHORT

CLIENT_RIG = ROOT / "rigs" / "linear-axes-client.toml"
HICDEV = [sys.executable, "-m", "hicdev.cli"]


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def admittance(out, *extra):
    return invoke("run", "admittance", "--rig", RIG, "--duration", "0.3", "--lockstep", "--seed", "1",
                  "--out", out, *extra)


@pytest.mark.parametrize("cmd", [["scan"], ["zero"], ["rigs"]])
def test_the_new_commands_have_help(cmd):
    res = invoke(*cmd, "--help")
    assert res.exit_code == 0 and "Usage:" in res.output


# -- never lose a recording ----------------------------------------------------------------
def test_an_existing_out_is_refused_unless_overwrite(tmp_path):
    out = tmp_path / "run.mcap"
    out.write_bytes(b"precious")
    res = admittance(out)
    assert res.exit_code == 1 and f"{out} exists" in res.output and "--overwrite" in res.output
    assert out.read_bytes() == b"precious"
    res = admittance(out, "--overwrite")
    assert res.exit_code == 0, res.output
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_a_bus_that_cannot_be_opened_leaves_the_recording_untouched(tmp_path):
    out = tmp_path / "run.mcap"
    assert admittance(out).exit_code == 0
    before = out.read_bytes()
    res = admittance(out, "--overwrite", "--bus", "socketcan:nosuchcan9")
    assert res.exit_code == 1 and "cannot be opened" in res.output
    assert out.read_bytes() == before  # today: replaced by an empty recording
    fresh = tmp_path / "fresh.mcap"
    assert admittance(fresh, "--bus", "socketcan:nosuchcan9").exit_code == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]  # no empty file, no .partial


def test_a_failed_bring_up_leaves_no_recording(tmp_path):
    # a client rig on a bus nobody serves: the drives are not found at bring-up
    cfg = load_rig(CLIENT_RIG).with_bus("virtual:nobody-serves-this")
    out = tmp_path / "run.mcap"
    with pytest.raises(DeviceError):
        run_admittance(cfg, 1.0, lockstep=True, out=out)
    assert list(tmp_path.iterdir()) == []


def test_admittance_records_by_default_and_says_where(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = invoke("run", "admittance", "--rig", RIG, "--duration", "0.2", "--lockstep", "--seed", "4")
    assert res.exit_code == 0, res.output
    made = list(tmp_path.glob("admittance-seed4-*.mcap"))
    assert len(made) == 1
    assert f"recording to {made[0].name}" in res.output and f"recording: {made[0].name}" in res.output
    res = invoke("run", "admittance", "--rig", RIG, "--duration", "0.2", "--lockstep", "--no-record")
    assert res.exit_code == 0, res.output
    assert len(list(tmp_path.glob("*.mcap"))) == 1 and "not recording" in res.output


@pytest.mark.parametrize("value", ["nan", "inf", "0", "-1"])
def test_a_bad_duration_is_a_one_line_error(tmp_path, value):
    for cmd in (["run", "admittance", "--lockstep", "--out", tmp_path / "x.mcap"], ["emulate", "linear-axes"]):
        res = invoke(*cmd, "--rig", RIG, "--duration", value)
        assert res.exit_code == 1, res.output
        assert res.output.strip().splitlines() == [res.output.strip()]
        assert res.output.startswith("Error: --duration: must be a finite number of seconds > 0")
    assert not (tmp_path / "x.mcap").exists()


def test_options_a_command_would_ignore_are_refused(tmp_path):
    proto = tmp_path / "static_short.toml"
    proto.write_text(STATIC_SHORT)
    res = invoke("run", proto, "--rig", RIG, "--lockstep", "--duration", "5", "--out", tmp_path / "p.mcap")
    assert res.exit_code == 1 and "--duration: a protocol run lasts as long as its trials" in res.output
    other = tmp_path / "other.mcap"
    other.write_bytes(b"x")
    res = invoke("run", "admittance", "--rig", RIG, "--lockstep", "--resume", other, "--out", tmp_path / "a.mcap")
    assert res.exit_code == 1 and "--resume: only a protocol session can be resumed" in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.mcap", "static_short.toml"]


@pytest.fixture(scope="module")
def stopped_session(tmp_path_factory):
    """A static session of 4 trials E-stopped after its first (as a Ctrl-C would), and its protocol file."""
    d = tmp_path_factory.mktemp("stopped")
    proto = d / "static_short.toml"
    proto.write_text(STATIC_SHORT)
    sessions = []

    class StopAfterFirst(Progress):
        def trial_done(self, t, completed):
            super().trial_done(t, completed)
            sessions[0].safety.estop("E-stop key")

    run = run_protocol(proto, load_rig(RIG), lockstep=True, seed=3, out=d / "part1.mcap",
                       progress=StopAfterFirst("static_short", 4, enabled=False),
                       on_session=lambda sess, seed: sessions.append(sess))
    assert run.app.summary()["completed"] == 1
    return d, proto, run


def test_the_printed_resume_command_is_complete_and_works_when_pasted(stopped_session, monkeypatch):
    d, proto, run = stopped_session
    monkeypatch.chdir(d)
    line = next(x for x in format_summary(run, str(RIG), str(proto)) if x.startswith("resume with: "))
    args = shlex.split(line.removeprefix("resume with: "))
    for flag in ("--rig", "--bus", "--lockstep", "--seed", "--resume", "--out"):
        assert flag in args, line
    assert args[args.index("--seed") + 1] == "3" and args[args.index("--bus") + 1] == "virtual:linear-axes"
    res = CliRunner().invoke(main, args[1:])
    assert res.exit_code == 0, res.output
    assert "3 trials completed" in res.output and Path(args[args.index("--out") + 1]).is_file()


def test_a_lockstep_session_is_not_resumed_in_real_time(stopped_session, tmp_path):
    d, proto, run = stopped_session
    with pytest.raises(ConfigError, match="ran in lockstep; it cannot go on in real time"):
        run_protocol(proto, load_rig(RIG), lockstep=False, resume=d / "part1.mcap", out=tmp_path / "p2.mcap")
    assert not (tmp_path / "p2.mcap").exists()


def test_export_says_when_a_session_is_incomplete_and_strict_refuses(stopped_session, tmp_path):
    d, _, _ = stopped_session
    log = tmp_path / "s.log"
    res = invoke("export", "candump", d / "part1.mcap", "-o", log)
    assert res.exit_code == 0 and "warning:" in res.stderr and "1 of 4 trials completed" in res.stderr
    res = invoke("export", "candump", d / "part1.mcap", "-o", tmp_path / "t.log", "--strict")
    assert res.exit_code == 1 and "1 of 4 trials completed" in res.stderr
    assert not (tmp_path / "t.log").exists()


def test_export_says_when_a_recording_is_truncated(tmp_path):
    out = tmp_path / "run.mcap"
    assert admittance(out).exit_code == 0
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(out.read_bytes()[: out.stat().st_size // 2])
    res = invoke("export", "candump", cut, "-o", tmp_path / "cut.log")
    assert res.exit_code == 0 and "truncated" in res.stderr
    assert invoke("export", "candump", cut, "-o", tmp_path / "cut2.log", "--strict").exit_code == 1


def test_analyze_says_when_a_session_is_incomplete_and_strict_refuses(stopped_session):
    d, _, _ = stopped_session
    part = d / "part1.mcap"
    res = invoke("analyze", "impedance", part, part, "--strict")
    assert res.exit_code == 1 and "incomplete: 1 of 4 trials completed" in res.stderr, res.output


def test_inspect_of_an_empty_or_message_less_file_fails(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert invoke("inspect", empty).exit_code == 1
    bare = tmp_path / "bare.mcap"
    Recorder(str(bare)).close()
    res = invoke("inspect", bare)
    assert res.exit_code == 1 and "holds no message" in res.output


# -- exit codes --------------------------------------------------------------------------
def test_exit_codes_completed_safety_stop_failure(tmp_path):
    assert admittance(tmp_path / "ok.mcap").exit_code == 0
    pushy = tmp_path / "pushy.toml"
    pushy.write_text(RIG.read_text().replace("max_force = 150.0", "max_force = 2.0"))  # the hand pushes 6 N
    res = invoke("run", "admittance", "--rig", pushy, "--duration", "2", "--lockstep", "--out", tmp_path / "s.mcap")
    assert res.exit_code == 3 and "SAFETY STOP" in res.output, res.output
    assert (tmp_path / "s.mcap").is_file()  # a stopped run keeps its recording
    assert invoke("run", "admittance", "--rig", RIG, "--bogus").exit_code == 1  # bad input
    assert admittance(tmp_path / "f.mcap", "--bus", "socketcan:nosuchcan9").exit_code == 1
    for text in ((ROOT / "README.md").read_text(), invoke("run", "--help").output):
        assert "3 a safety stop" in " ".join(text.replace("*", "").split()), text[-400:]


def test_make_demo_overwrites_its_own_file():
    demo = [ln for ln in (ROOT / "Makefile").read_text().splitlines() if "--out demo.mcap" in ln]
    assert demo and all("--overwrite" in ln for ln in demo)


# -- lockstep against a real-time emulator -------------------------------------------------
def test_lockstep_against_an_emulator_in_real_time_is_refused(tmp_path):
    cfg = load_rig(CLIENT_RIG).with_bus("virtual:realtime-emulator")
    emu = EmulatedRig(load_rig(RIG), bus_url="virtual:realtime-emulator", lockstep=False)
    try:
        with pytest.raises(DeviceError, match=r"--lockstep: the emulator on virtual:realtime-emulator runs in "
                                              r"real time .*start it with 'hicdev emulate \.\.\. --lockstep'"):
            run_admittance(cfg, 1.0, lockstep=True, out=tmp_path / "c.mcap")
    finally:
        emu.close()
    assert not (tmp_path / "c.mcap").exists()


# -- never silent -------------------------------------------------------------------------
def test_real_time_admittance_prints_a_banner_and_a_live_status_line(tmp_path):
    # Heartbeats slow enough that a machine with every core busy (stalls of 0.6 s seen) does not stop
    # the session: this test is about what it prints, not about supervision (tests/test_safety.py).
    text = RIG.read_text()
    assert "heartbeat_ms = 100\n" in text
    rig = tmp_path / "linear-axes.toml"
    rig.write_text(text.replace("heartbeat_ms = 100\n", "heartbeat_ms = 1000\nmaster_heartbeat_ms = 1000\n"
                                                        "master_timeout_ms = 10000\n", 1))
    out = tmp_path / "rt.mcap"
    res = invoke("run", "admittance", "--rig", rig, "--duration", "1.3", "--out", out)
    assert res.exit_code == 0, res.output
    first = res.stderr.splitlines()[0]
    for part in ("linear-axes", f"bus {load_rig(RIG).rig.bus}", "real time", f"recording to {out}",
                 "press e, space or Ctrl-C to stop"):
        assert part in first, first
    status = [ln for ln in res.stderr.splitlines() if ln.startswith("t ")]
    assert status, res.stderr
    assert re.search(r"t +1\.\d\d s +force +[-+]\d+\.\d\d +[-+]\d+\.\d\d N +position +[-+][\d.]+ +[-+][\d.]+ mm +"
                     r"late answers \d+, skipped cycles \d+", status[0]), status[0]


def _start_emulator(tmp_path, *extra, ignore_sigint=False):
    log = tmp_path / "emulate.log"
    fh = open(log, "w")
    pre = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if ignore_sigint else None
    proc = subprocess.Popen([*HICDEV, "emulate", "linear-axes", "--rig", str(RIG), *extra], stdout=fh,
                            stderr=subprocess.STDOUT, preexec_fn=pre, cwd=tmp_path)
    deadline = time.monotonic() + 20
    while "Ctrl-C to stop" not in log.read_text():
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)
    return proc, log


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT-background", "SIGTERM"])
def test_emulate_stops_on_a_signal_with_its_summary(tmp_path, sig):
    # A job started with '&' by a non-interactive shell has SIGINT ignored; the emulator still hears it.
    proc, log = _start_emulator(tmp_path, "--bus", f"virtual:emulate-{sig.name}", ignore_sigint=True)
    proc.send_signal(sig)
    assert proc.wait(10) == 0
    text = log.read_text()
    assert f"stopped by {sig.name}: served 0 SYNC cycles" in text and "Traceback" not in text, text


@pytest.mark.skipif(__import__("importlib").util.find_spec("can_remote") is None,
                    reason="python-can-remote is not installed: no bus that can vanish")
def test_emulate_on_a_vanished_bus_says_so_in_one_line(tmp_path):
    from test_cross_process import free_port, wait_for_port

    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "can_remote", "--interface=virtual", "--channel=0",
                               f"--port={port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_port(port, server, 15)
        proc, log = _start_emulator(tmp_path, "--bus", f"remote:ws://127.0.0.1:{port}/")
        server.kill()
        server.wait(5)
        assert proc.wait(20) == 1
    finally:
        server.kill()
    text = log.read_text()
    errors = [ln for ln in text.splitlines() if ln.startswith("Error:")]
    assert len(errors) == 1 and "Traceback" not in text, text


def test_rig_files_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = invoke("run", "admittance", "--rig", "linear-axes", "--duration", "0.1", "--lockstep", "--no-record")
    assert res.exit_code == 0, res.output
    res = invoke("rigs")
    assert res.exit_code == 0
    for p in (ROOT / "rigs").glob("*.toml"):
        assert p.stem in res.output
    res = invoke("run", "admittance", "--rig", "linear-axis", "--lockstep")
    assert res.exit_code == 1 and "did you mean linear-axes" in res.output


def test_did_you_mean_for_subcommands_protocols_and_rig_keys(tmp_path):
    res = invoke("rnu")
    assert res.exit_code == 1 and "Did you mean 'run'" in res.output
    res = invoke("run", "static_postur", "--rig", RIG, "--lockstep")
    assert res.exit_code == 1 and "did you mean static_posture" in res.output
    bad = tmp_path / "typo.toml"
    bad.write_text(RIG.read_text().replace("cutoff_hz", "cutof_hz"))
    res = invoke("run", "admittance", "--rig", bad, "--lockstep")
    assert res.exit_code == 1 and "jr3.cutof_hz: Extra inputs are not permitted (did you mean cutoff_hz?)" in res.output


# -- replay -------------------------------------------------------------------------------
def _readme_block(title: str) -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = text.split(title, 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    return [ln.split("#", 1)[0].strip() for ln in block.splitlines() if ln.strip()]


def test_the_readme_replay_example_works_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # the recording the README's "Using it" makes (shorter), then "Replaying a session" as written
    run = next(ln for ln in _readme_block("## Using it") if " run admittance " in ln)
    args = shlex.split(run)[1:]
    args[args.index("--duration") + 1] = "1"
    args[args.index("--rig") + 1] = str(RIG)
    assert invoke(*args).exit_code == 0
    for line in _readme_block("### Replaying a session"):
        args = [str(RIG) if a == "rigs/linear-axes.toml" else a for a in shlex.split(line)[1:]]
        res = invoke(*args)
        assert res.exit_code == 0, (line, res.output)
        if args[0] == "replay" and args[1].endswith(".mcap"):
            assert "seed 1: from the recording's metadata" in res.output


def test_a_failed_replay_names_the_likely_causes_first(tmp_path):
    out = tmp_path / "run.mcap"
    assert admittance(out).exit_code == 0
    res = invoke("replay", out, "--rig", RIG, "--seed", "2")
    assert res.exit_code == 1
    lines = res.stdout.splitlines()
    causes = lines.index("likely causes, most likely first:")
    assert "the seed: replayed with 2, the recording ran with 1" in lines[causes + 1]
    assert causes < min(i for i, ln in enumerate(lines) if "0x" in ln)

