"""Process-level faults of the catalog: `hicdev run admittance` in real time as a subprocess, then a fault.

The run records to a file; what the rig did is read back from it: the
``safety.stop`` event, and the drives' CiA 402 state from every recorded TPDO1
statusword (the emulated drives run in the same process, so after the process
is gone the recording is the witness). Control time in the recording is
monotonic seconds since the session's origin (metadata ``clock.origin_monotonic``),
so the runner's own fault time goes on the same axis.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HICDEV = [sys.executable, "-m", "hicdev.cli"]
DISK_BYTES = 256 * 1024   # the small filesystem of the disk-full row
FAULT_AFTER = 1.0         # s after the recording appears (the first control cycle ran)
JUMP_S = 3600.0           # the clock jump: CLOCK_REALTIME an hour ahead, back, an hour behind, back
JUMP_HOLD_S = 0.3         # ... each for this long


def _state(sw: int) -> str:
    """CiA 402 state from statusword bits 0-6 (the patterns of CiA 402 table 30)."""
    if sw & 0x4F == 0x40:
        return "SWITCH ON DISABLED"
    if sw & 0x6F == 0x27:
        return "OPERATION ENABLED"
    if sw & 0x6F == 0x07:
        return "QUICK STOP ACTIVE"
    if sw & 0x4F in (0x08, 0x0F):
        return "FAULT"
    return "OTHER"


def drive_states(rec, node_ids) -> dict[int, list[tuple[float, str]]]:
    """(t, state) of every recorded TPDO1 of each drive (0x180 + node, statusword in bytes 0-1)."""
    out = {}
    for node in node_ids:
        fr = rec.frames.of_id(0x180 + node)
        out[node] = [(float(fr.t[i]), _state(int(fr.data[i, 0]) | int(fr.data[i, 1]) << 8))
                     for i in range(len(fr)) if fr.dlc[i] >= 2]
    return out


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def _recorder_pid(parent: int) -> int | None:
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes()
        except OSError:
            continue
        if fields[1] == str(parent) and b"hicdev.recording.background" in cmd:
            return int(d)
    return None


def can_set_wall_clock() -> bool:
    """True if this process may set CLOCK_REALTIME (CAP_SYS_TIME): tried by setting it to what it reads."""
    try:
        time.clock_settime(time.CLOCK_REALTIME, time.clock_gettime(time.CLOCK_REALTIME))
    except (PermissionError, OSError):
        return False
    return True


def jump_wall_clock(by_s: float, hold_s: float = JUMP_HOLD_S) -> None:
    """Move CLOCK_REALTIME by ``by_s`` for ``hold_s``, then put it back where it would have been.

    The way back is reckoned on CLOCK_MONOTONIC (which the jump does not move), so the machine's
    wall clock ends within microseconds of where it was; it is put back even if the wait is interrupted.
    """
    offset = time.clock_gettime(time.CLOCK_REALTIME) - time.monotonic()
    time.clock_settime(time.CLOCK_REALTIME, time.monotonic() + offset + by_s)
    try:
        time.sleep(hold_s)
    finally:
        time.clock_settime(time.CLOCK_REALTIME, time.monotonic() + offset)


def run_process_fault(entry: dict, rig_file: Path, workdir: Path):
    from hicdev.config import load_rig
    from hicdev.faults.runner import POWERED, Row, _check_no_children, _ms
    from hicdev.recording.reader import read_recording

    row = Row(entry["name"], entry["layer"], entry.get("deadline_ms"), entry["expected"])
    kind = entry["inject"]["kind"]
    if kind == "clock_jump" and not can_set_wall_clock():
        row.outcome = "not run"
        row.problems.append("a CLOCK_REALTIME jump needs CAP_SYS_TIME (root) on a machine of its own")
        return row
    if kind == "sigkill":
        return run_sigkill(row, rig_file, workdir)
    cfg = load_rig(rig_file)
    nodes = [cfg.axes[n].node_id for n in ("x1", "x2")]
    out = workdir / f"{kind}.mcap"
    run = [*HICDEV, "run", "admittance", "--rig", str(rig_file), "--duration", "20" if kind == "disk_full" else "3",
           "--overwrite"]
    if kind == "disk_full":
        small = workdir / "small"
        small.mkdir(exist_ok=True)
        inner = " ".join(f"'{a}'" for a in [*run, "--out", str(small / out.name)])
        # A user and mount namespace of its own: a 256 KiB tmpfs nobody else sees, gone with the process;
        # the recording is copied out before.
        script = (f"mount -t tmpfs -o size={DISK_BYTES} tmpfs '{small}' && {{ {inner}; rc=$?; "
                  f"cp '{small / out.name}' '{out}' 2>/dev/null; exit $rc; }}")
        cmd = ["unshare", "-rm", "sh", "-c", script]
    else:
        cmd = [*run, "--out", str(out)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    t_fault = recorder = None
    try:
        if kind != "disk_full":
            if not _wait_for(out, proc):
                raise RuntimeError(f"hicdev run did not start recording: {proc.communicate(timeout=30)[1][-500:]}")
            recorder = _recorder_pid(proc.pid)
            time.sleep(FAULT_AFTER)
            t_fault = time.monotonic()
            if kind == "sigterm":
                proc.send_signal(signal.SIGTERM)
            elif kind == "sigint":
                proc.send_signal(signal.SIGINT)
            elif kind == "sigkill":
                proc.send_signal(signal.SIGKILL)
            elif kind == "kill_recorder":
                if recorder is None:
                    raise RuntimeError("no recorder process found under hicdev run")
                os.kill(recorder, signal.SIGKILL)
            elif kind == "starve":
                proc.send_signal(signal.SIGSTOP)
                time.sleep(0.050)
                proc.send_signal(signal.SIGCONT)
            elif kind == "clock_jump":
                jump_wall_clock(+JUMP_S)
                jump_wall_clock(-JUMP_S)
        _, err = proc.communicate(timeout=60)
        t_exit = time.monotonic()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    row.stderr = err
    if recorder is not None:  # not our child: it finishes the file after the controller is gone, then ends
        deadline = time.monotonic() + 10
        while _alive(recorder) and time.monotonic() < deadline:
            time.sleep(0.02)
    rec = read_recording(out) if out.exists() else None
    if rec is None:
        row.outcome = "no recording"
        row.problems.append(f"no recording left (exit {proc.returncode}): {err.strip()[-300:]}")
        return row
    origin = float(rec.metadata.get("clock", {}).get("origin_monotonic", "nan"))
    t_inj = None if t_fault is None else t_fault - origin
    axes_t = rec.channels.get("/axes", {}).get("t")
    last = float(axes_t[-1]) if axes_t is not None and len(axes_t) else 0.0
    stop = next((e for e in rec.events if e["kind"] == "safety.stop"), None)
    states = drive_states(rec, nodes)
    code = proc.returncode
    if kind in ("sigterm", "sigint"):
        if stop is not None:
            row.outcome = "quick-stop ramp" if stop.get("reaction") == "quick_stop" else "disabled at once"
            row.detected_ms = _ms(stop["monotonic"] - t_fault)  # the wall clock: control time skips overruns
        else:
            row.outcome = f"no safety stop (exit {code})"
        if code != 3:
            row.problems.append(f"exit status {code}, not 3 (a safety stop)")
        row.lost_ms = 0.0 if rec.events and rec.events[-1]["kind"] == "rig.disabled" else None
        _check_states(row, states, t_inj, stop, cfg)
    elif kind in ("kill_recorder", "disk_full"):
        said = "recording failed, session ended with the drives disabled" in err
        row.outcome = "disabled at once" if code == 1 and said else f"exit {code}: {err.strip()[-200:]}"
        if kind == "kill_recorder":
            row.detected_ms = _ms(t_exit - t_fault)  # to the process's end: detection, close and exit
            row.lost_ms = _ms(max(0.0, t_inj - last))  # an upper bound: control time lags the wall by skipped cycles
        else:
            row.lost_ms = 0.0  # nothing could be written after the disk filled; what was written is read
            if "No space left on device" not in err:
                row.problems.append("the message does not name ENOSPC: " + err.strip()[-200:])
            row.disk_line = next((ln for ln in err.splitlines() if "No space" in ln), "")
        if len(axes_t if axes_t is not None else []) == 0:
            row.problems.append("nothing recorded before the fault is readable")
        _check_states(row, states, t_inj, None, cfg)
    elif kind in ("clock_jump", "starve"):  # the session must go on: every cycle recorded
        overruns = _stat(err, "overruns")
        cycles = _stat(err, "ran")
        row.lost_ms = _ms(((cycles or 0) - len(axes_t)) * cfg.period) if axes_t is not None else None
        if row.lost_ms:
            row.problems.append(f"recording has {len(axes_t)} samples, {cycles} cycles ran")
        row.overruns = overruns
        if kind == "starve":
            row.outcome = "recorded and continued" if code == 0 and stop is None else f"exit {code}, stop {stop}"
            if not overruns or overruns < 40:
                row.problems.append(f"{overruns} overruns counted for a 50 ms stall")
        else:
            # Control time goes on, never back, never by a second (a jump is an hour); skipped deadlines
            # skip periods, and how many a loaded machine skips says nothing of the jump: only counted.
            steps = np.diff(axes_t) if axes_t is not None and len(axes_t) > 1 else np.zeros(0)
            steady = bool(steps.size) and steps.min() > 0.5 * cfg.period and steps.max() < 1.0
            row.outcome = ("unaffected" if code == 0 and stop is None and steady
                           else f"exit {code}, stop {stop}, control time steady: {steady}")
    if row.detected_ms is not None and row.deadline_ms is not None and row.detected_ms > row.deadline_ms:
        row.problems.append(f"detected {row.detected_ms} ms after the fault, deadline {row.deadline_ms} ms")
    _check_no_children(row)
    if recorder is not None and _alive(recorder):
        row.problems.append(f"the recorder process {recorder} outlived the session")
    return row


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _stat(err: str, name: str) -> int | None:
    import re

    if name == "ran":
        m = re.search(r"ran (\d+) cycles", err)
    else:
        m = re.search(rf"{name} (\d+)", err)
    return int(m.group(1)) if m else None


def _check_states(row, states, t_inj, stop, cfg) -> None:
    from hicdev.faults.runner import POWERED

    if t_inj is not None and row.deadline_ms is not None:
        for node, seq in states.items():
            late = [t for t, s in seq if t > t_inj + row.deadline_ms * 1e-3 and s == "OPERATION ENABLED"]
            if late:
                row.problems.append(f"drive {node} OPERATION ENABLED at t = {late[0]:.3f} s, after the deadline")
    if stop is not None:
        ramp_end = stop["t"] + 1.0 / min(a.quick_stop_decel for a in cfg.axes.values()) + 0.5
        for node, seq in states.items():
            late = [t for t, s in seq if t > ramp_end and s in POWERED]
            if late:
                row.problems.append(f"drive {node} powered at t = {late[0]:.3f} s, after its ramp")
            if seq and seq[-1][1] in POWERED:
                row.problems.append(f"drive {node}'s last recorded state is {seq[-1][1]}")


# -- SIGKILL: the controller in one process, the emulated rig in another ---------------------------------
def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _listening(port: int, proc: subprocess.Popen, timeout: float = 15.0) -> None:
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"python-can-remote server exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"python-can-remote server did not listen on port {port}")


def _client_rig(rig_file: Path, workdir: Path, url: str) -> Path:
    """The same rig file as a client: no emulators here (they run in `hicdev emulate`), the bus shared."""
    text = Path(rig_file).read_text()
    if "emulated = true" not in text:
        raise RuntimeError(f"{rig_file}: expected 'emulated = true' to turn into a client rig")
    client = workdir / "client.toml"
    client.write_text(text.replace("emulated = true", "emulated = false\nemulator_peer = true"))
    return client


def run_sigkill(row, rig_file: Path, workdir: Path):
    """SIGKILL the controller; the drives in the other process must brake by themselves on its heartbeat.

    Three processes on python-can-remote (a virtual bus behind a websocket): the server,
    `hicdev emulate` (the drives, real time) and `hicdev run` (the controller), plus this
    runner as an observer on the same bus. After the kill the observer sends SYNC at the
    period, which only keeps the emulated drives' physics going (a real drive's own loop
    never stops), and reads each drive's statusword (0x6041) by SDO when its ramp is over.
    """
    from hicdev.config import load_rig
    from hicdev.drivers.canopen import SdoClient
    from hicdev.faults.runner import _check_no_children, _ms
    from hicdev.recording.reader import read_recording
    from hicdev.wire.bus import open_bus
    from hicdev.wire.port import CanPort

    cfg = load_rig(rig_file)
    nodes = [cfg.axes[n].node_id for n in ("x1", "x2")]
    port_no = _free_port()
    url = f"remote:ws://127.0.0.1:{port_no}/"
    out = workdir / "sigkill.mcap"
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    procs = []
    observer = None
    recorder = None
    try:
        server = subprocess.Popen([sys.executable, "-m", "can_remote", "--interface=virtual", "--channel=0",
                                   f"--port={port_no}"], **quiet)
        procs.append(server)
        _listening(port_no, server)
        emulator = subprocess.Popen([*HICDEV, "emulate", "linear-axes", "--rig", str(rig_file), "--bus", url], **quiet)
        procs.append(emulator)
        observer = CanPort(open_bus(url))
        emcy_at: dict[int, float] = {}
        for n in nodes:
            observer.subscribe(0x80 + n, lambda m, n=n: emcy_at.setdefault(n, time.monotonic())
                               if bytes(m.data[:2]) == b"\x30\x81" else None)
        observer.wait_until(lambda: False, 1.5)  # the emulator starts
        controller = subprocess.Popen([*HICDEV, "run", "admittance", "--rig", str(_client_rig(rig_file, workdir, url)),
                                       "--bus", url, "--duration", "10", "--out", str(out)], **quiet)
        procs.append(controller)
        if not _wait_for(out, controller, 30.0):
            raise RuntimeError(f"hicdev run did not start recording: {controller.communicate(timeout=30)[1][-400:]}")
        recorder = _recorder_pid(controller.pid)
        observer.wait_until(lambda: False, FAULT_AFTER)
        t_kill = time.monotonic()
        controller.send_signal(signal.SIGKILL)
        controller.wait(10)
        # The drives' own clock: SYNC at the rig's period, while their watch and their ramp run.
        period = cfg.period
        t_next = time.monotonic()
        end = t_kill + (row.deadline_ms or 0) * 1e-3 + 0.6
        # On, until every drive's EMCY is in (a loaded machine delays the relay; lateness is judged below).
        while time.monotonic() < end or (len(emcy_at) < len(nodes) and time.monotonic() < end + 3.0):
            t_next += period
            observer.sync()
            observer.poll(0.0)
            time.sleep(max(0.0, t_next - time.monotonic()))
        states = {}
        for n in nodes:
            sw = int.from_bytes(SdoClient(observer, n, timeout=1.0).upload(0x6041, 0)[:2], "little")
            states[n] = _state(sw)
    finally:
        if observer is not None:
            observer.close()
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    if recorder is not None:  # not our child: it finishes the file after the controller is gone, then ends
        deadline = time.monotonic() + 10
        while _alive(recorder) and time.monotonic() < deadline:
            time.sleep(0.02)
    late = [n for n in nodes if n not in emcy_at]
    if late:
        row.outcome = f"no heartbeat EMCY from drive {late[0]}"
    else:
        row.detected_ms = _ms(max(emcy_at.values()) - t_kill)
        braked = all(s == "SWITCH ON DISABLED" for s in states.values())
        row.outcome = "drives brake by themselves" if braked else f"drive states {states}"
    rec = read_recording(out) if out.exists() else None
    if rec is None or rec.truncated or not len(rec.channels.get("/axes", {}).get("t", [])):
        row.problems.append("the recording was not finished by the recorder process")
    else:
        origin = float(rec.metadata.get("clock", {}).get("origin_monotonic", "nan"))
        row.lost_ms = _ms(max(0.0, t_kill - origin - float(rec.channels["/axes"]["t"][-1])))  # an upper bound
    if row.detected_ms is not None and row.deadline_ms is not None and row.detected_ms > row.deadline_ms:
        row.problems.append(f"the drives braked {row.detected_ms} ms after the kill, deadline {row.deadline_ms} ms")
    _check_no_children(row)
    if recorder is not None and _alive(recorder):
        row.problems.append(f"the recorder process {recorder} outlived the session")
    return row
