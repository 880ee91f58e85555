"""Issue 16 item 3: the recorder facing a full disk (ENOSPC) stops the session safely and keeps what it wrote.

The test makes its own small filesystem: a 256 KiB tmpfs in a user and mount
namespace of its own (``unshare -rm``, no privileges needed where user
namespaces are allowed), which nobody else sees and which is gone with the
namespace. Inside it, a lockstep admittance session records onto the tmpfs
until the disk is full. What is checked: the session ends with a
RecordingError naming ENOSPC in one line, every emulated drive is disabled
(their true state, from the emulators), and the file left on the full disk
reads back with every control cycle from the start up to where the disk filled.
The same is checked through ``hicdev run``: exit status 1 and one line.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from hicdev.recording.reader import read_recording
from rigtools import RIG

SIZE = 256 * 1024


def _unshare_reason() -> str | None:
    if shutil.which("unshare") is None:
        return "no unshare(1) on this machine (util-linux)"
    p = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                       capture_output=True, text=True)
    if p.returncode:
        return f"unprivileged user+mount namespaces are not allowed here ({p.stderr.strip()})"
    return None


REASON = _unshare_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=str(REASON))


def _in_small_fs(tmp_path, script: str) -> subprocess.CompletedProcess:
    small = tmp_path / "small"
    small.mkdir()
    sh = f"mount -t tmpfs -o size={SIZE} tmpfs '{small}' && exec \"$@\""
    return subprocess.run(["unshare", "-rm", "sh", "-c", sh, "sh", sys.executable, "-c", script],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)


def test_a_full_disk_stops_the_session_disables_the_drives_and_keeps_what_was_written(tmp_path):
    script = textwrap.dedent(f"""
        import json, shutil
        from hicdev.config import load_rig
        from hicdev.recording.background import RecordingError
        from hicdev.session import run_admittance

        seen = {{}}
        def on_session(s):
            seen["sess"] = s
            seen["sim"] = s.rig.emulator.sim
        try:
            run_admittance(load_rig({str(RIG)!r}), 600.0, lockstep=True, out="small/run.mcap", on_session=on_session)
            result = {{"error": None}}
        except RecordingError as exc:
            result = {{"error": str(exc)}}
        sess, sim = seen["sess"], seen["sim"]
        result["t_error"] = sess.loop.t
        result["drives"] = [d.state for d in sim.drives]
        result["free"] = shutil.disk_usage("small").free
        shutil.copy("small/run.mcap", "run.mcap")
        print(json.dumps(result))
    """)
    p = _in_small_fs(tmp_path, script)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    err = res["error"]
    assert err is not None, "the session ran 600 s on a 256 KiB disk without a recording error"
    assert "No space left on device" in err and "\n" not in err, err
    assert res["drives"] == ["SWITCH ON DISABLED", "SWITCH ON DISABLED"]
    assert res["free"] < 16 * 1024  # it really was the disk that filled

    rec = read_recording(tmp_path / "run.mcap")  # the file as the full disk holds it
    t = rec.channels["/axes"]["t"]
    k = np.rint(t / 1e-3).astype(int)
    assert k[0] == 0 and np.array_equal(k, np.arange(len(k)))  # every cycle from the start, none missing
    assert len(k) > 1000                                        # seconds of data kept
    assert 0 <= res["t_error"] - t[-1] < 1.0                    # lost: only the last unwritten flushes
    assert rec.metadata["rig"]["name"]


def test_hicdev_run_on_a_full_disk_says_so_in_one_line_and_exits_1(tmp_path):
    script = textwrap.dedent(f"""
        import subprocess, sys
        p = subprocess.run([sys.executable, "-m", "hicdev.cli", "run", "admittance", "--rig", {str(RIG)!r},
                            "--lockstep", "--duration", "600", "--out", "small/run.mcap"],
                           capture_output=True, text=True)
        sys.stdout.write(str(p.returncode) + "\\n" + p.stderr)
    """)
    p = _in_small_fs(tmp_path, script)
    assert p.returncode == 0, p.stderr[-2000:]
    code, *err = p.stdout.splitlines()
    assert code == "1"
    errors = [line for line in err if line.startswith("Error:")]
    assert len(errors) == 1, err
    assert "recording failed, session ended with the drives disabled" in errors[0]
    assert "No space left on device" in errors[0]
