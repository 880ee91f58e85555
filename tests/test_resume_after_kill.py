"""Issue 4: a session killed (SIGKILL) after trial 37 and resumed continues at trial 38 in the planned order.

The 180-trial dynamic protocol's structure (3 blocks of 60, 20 perturbed per block, every angle
3 times), with short timings so that it runs in seconds, on rigs/linear-axes.toml with the
scripted Reacher participant. Part 1 runs in a child process that SIGKILLs itself when the
go cue of trial 38 sounds; the background recorder finishes the file. Part 2 resumes from it.
The recorded trials 1-180 of both parts must be the plan of an uninterrupted session with the
same seed, and the analysis must read the two files as one session.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from hicdev.analysis.recordings import read_session
from hicdev.config import load_rig
from hicdev.experiment.engine import run_protocol
from hicdev.experiment.plan import expand
from hicdev.experiment.schema import load_protocol
from hicdev.recording.reader import read_recording

from test_protocol_run import ROOT, Reacher

RIG = ROOT / "rigs" / "linear-axes.toml"
SEED = 7


def quick_dynamic_protocol(tmp_path: Path) -> Path:
    """protocols/dynamic_reaching.toml with short waits and movements, its structure unchanged."""
    text = (ROOT / "protocols" / "dynamic_reaching.toml").read_text()
    for key, value in (("movement_duration", "0.6"), ("beep_at", "0.6"), ("wait", "[0.1, 0.2]"),
                       ("movement_timeout", "2.0"), ("hold_at_goal", "0.05"), ("goal_tolerance", "0.01"),
                       ("goal_speed", "0.05"), ("speed", "0.5"), ("min_duration", "0.2"), ("settle", "0.05")):
        lines = text.splitlines()
        hits = [i for i, line in enumerate(lines) if line.split("=")[0].strip() == key]
        assert len(hits) == 1, key
        lines[hits[0]] = f"{key} = {value}"
        text = "\n".join(lines) + "\n"
    path = tmp_path / "dynamic_quick.toml"
    path.write_text(text)
    return path


def starts(rec) -> list[tuple[int, int, str, float | None]]:
    return [(e["trial"], e["block"], e["condition"], e["angle_deg"]) for e in rec.events if e["kind"] == "trial.start"]


def test_a_session_killed_after_trial_37_resumes_at_38_in_the_planned_order(tmp_path):
    proto = quick_dynamic_protocol(tmp_path)
    plan = expand(load_protocol(proto), SEED)
    assert len(plan.trials) == 180
    first, second = tmp_path / "part1.mcap", tmp_path / "part2.mcap"
    child = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(ROOT / "tests")!r})
        from test_protocol_run import Reacher
        from hicdev.config import load_rig
        from hicdev.experiment.engine import run_protocol

        class KilledOnTrial38(Reacher):
            def instruct(self, instruction):
                super().instruct(instruction)
                if self.gos == 38:  # the go cue of trial 38: trials 1-37 are complete
                    os.kill(os.getpid(), signal.SIGKILL)

        run_protocol({str(proto)!r}, load_rig({str(RIG)!r}), lockstep=True, seed={SEED}, out={str(first)!r},
                     participant=KilledOnTrial38())
    """)
    proc = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr[-2000:]

    rec1 = read_recording(first)  # finished by the recorder process after the kill
    done1 = [e["trial"] for e in rec1.events if e["kind"] == "trial.end" and e["outcome"] == "completed"]
    assert done1 == list(range(1, 38))

    run2 = run_protocol(proto, load_rig(RIG), lockstep=True, resume=first, out=second, participant=Reacher())
    assert run2.completed
    rec2 = read_recording(second)
    md1, md2 = rec1.metadata["protocol"], rec2.metadata["protocol"]
    assert (md2["first_trial"], md2["part"], md2["seed"]) == ("38", "2", str(SEED))
    assert md2["session_id"] == md1["session_id"] and md2["plan"] == md1["plan"] == plan.to_json()

    planned = [(t.trial, t.block, t.condition, t.angle_deg) for t in plan.trials]
    recorded = [s for s in starts(rec1) if s[0] <= 37] + starts(rec2)
    assert [s[0] for s in starts(rec2)] == list(range(38, 181))
    assert recorded == planned  # trials 1-180 in the order of an uninterrupted session

    session = read_session([first, second])
    assert session.trial_numbers == list(range(1, 181)) and session.incomplete == []
    assert sum(t.perturbed for t in session.trials) == 60
    assert read_session(second).trial_numbers == session.trial_numbers  # found through 'previous'
