"""Why a replay may differ from its recording: the run as recorded, and the likely causes of a mismatch.

An MCAP recording stores what the replay needs to reproduce its run: the
emulator seed (``run.seed``), the time base (``run.lockstep``) and the rig
file's text (``rig.text``), hence the JR3 firmware map. A candump log stores
none of it.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class RecordedRun:
    path: str
    is_log: bool                       # a candump log (no metadata)
    seed: int | None = None
    lockstep: bool | None = None
    emulated: bool | None = None
    rig_file: str = ""
    rig_text: str = ""
    versions: dict = field(default_factory=dict)


def recorded_run(path: str | Path) -> RecordedRun:
    """What ``path`` says about its run; a candump log (or an unreadable file) says nothing."""
    from hicdev.recording.reader import read_channels

    if Path(path).suffix.lower() != ".mcap":
        return RecordedRun(str(path), True)
    try:
        md = read_channels(str(path), ()).metadata
    except (OSError, ValueError):
        return RecordedRun(str(path), True)
    run, rig = md.get("run") or {}, md.get("rig") or {}
    seed = run.get("seed")
    return RecordedRun(str(path), False, int(seed) if seed not in (None, "") else None,
                       None if "lockstep" not in run else run["lockstep"] == "true",
                       None if "emulated" not in rig else rig["emulated"] == "true",
                       rig.get("file", ""), rig.get("text", ""), dict(md.get("versions") or {}))


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def _rig_differences(recorded_text: str, text: str) -> list[str]:
    try:
        a, b = _flat(tomllib.loads(recorded_text)), _flat(tomllib.loads(text))
    except tomllib.TOMLDecodeError:
        return ["(text differs)"]
    return sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k) and k != "rig.bus")


def likely_causes(rec: RecordedRun, cfg, seed_used: int) -> list[str]:
    """The causes to check first, most likely first; never empty."""
    causes = []
    if rec.is_log:
        causes.append(f"the seed: {rec.path} is a candump log and stores no seed; replayed with {seed_used}. "
                      "Give --seed as given to hicdev run, or replay the MCAP recording, which stores it")
    elif rec.seed is not None and rec.seed != seed_used:
        causes.append(f"the seed: replayed with {seed_used}, the recording ran with {rec.seed}")
    if rec.rig_text and rec.rig_text != cfg.text:
        keys = _rig_differences(rec.rig_text, cfg.text)
        if keys:
            causes.append(f"the rig file: {cfg.source} differs from the recorded one ({rec.rig_file}) in "
                          + ", ".join(keys))
        try:
            fw = _flat(tomllib.loads(rec.rig_text)).get("jr3.firmware", "new")
        except tomllib.TOMLDecodeError:
            fw = None
        if fw is not None and fw != cfg.jr3.firmware:
            causes.append(f"the JR3 firmware map: recorded with '{fw}', replayed with '{cfg.jr3.firmware}' "
                          "(the CAN IDs and counters differ between firmware records)")
    if rec.emulated is False:
        causes.append("the recording is from real hardware: the emulator's physics are not the rig's, so "
                      "measured values (TPDO positions, JR3 forces) differ")
    if rec.lockstep is False:
        causes.append("the recording ran in real time: its timing (heartbeats, late answers) is not reproducible "
                      "frame by frame")
    if not causes:
        rv = rec.versions.get("hicdev", "?")
        causes.append(f"none of seed, rig file or firmware map differs: the emulator itself may have changed "
                      f"since the recording (recorded with hicdev {rv})")
    return causes
