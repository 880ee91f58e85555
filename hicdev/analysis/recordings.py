"""Session recordings (MCAP) read into the analysis's :class:`~hicdev.analysis.fji.Trial` lists.

Reads what a protocol session recorded (docs/protocols.md, docs/recording.md): metadata
and events only, never the engine or the emulators (architecture rule 4).

- A session is one MCAP file or a set of resumed parts sharing one ``session_id``
  (``protocol`` metadata); the parts are joined in part order and every trial is taken
  from the part whose ``trial.end`` says it was completed. Given the last part alone, the
  earlier ones are found through each part's ``previous`` path when those files exist.
- Only completed trials. Samples are the per-cycle channels: positions ``/axes`` (rig
  coordinates) moved to ARM coordinates with the protocol's ``handle_origin``
  (arm = rig + origin, the thesis' shoulder-centred frame); the measured interaction
  force ``/force`` (JR3 sensor frame) mapped to the rig axes with the rig's JR3 axis map
  and signs; the perturbation force ``u_pert`` from ``/admittance``.
- A trial's samples: dynamic task from 0.2 s before the go cue (hand at rest, admittance
  on) to 30 ms before the cycle the admittance turns off at the goal. Not later: there the
  cart stops from the goal speed (up to 5 cm/s) within a cycle, a velocity step whose jerk
  spreads over the whole spectrum and would swamp the unperturbed jerk ESD above ~2 Hz.
  Each trial also carries ``CONTEXT`` samples either side (``Trial.context``), only for the
  Savitzky-Golay windows at its ends. Static
  task: from the start of the random wait to the end of the trial (>= 1 s of held
  posture before the onset, the perturbation and the hold after).
- The onset is the ``perturbation.onset`` event's sample; the posture group of a static
  trial is its block (one block per position).
- Ground truth (emulated rigs only): ``ground_truth`` metadata (pi, arm lengths) and per
  perturbed trial the ``/truth/twin`` rows and the ``truth.twin`` event (true D_q, K_q).
  The twin Trial equals the recorded trial before the onset, follows the twin rows after
  it and, past their end, continues with the recorded trial's increments.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hicdev.recording import reader as _reader
from hicdev.recording import schemas as _schemas
from hicdev.recording.reader import Recording

from .fji import Trial

PROTOCOL = "protocol"
GROUND_TRUTH = "ground_truth"
TWIN_TOPIC = "/truth/twin"
PRE_GO_S = 0.2  # s of rest before the go cue kept in a dynamic trial
END_BEFORE_OFF_S = 0.03  # s: a dynamic trial ends this long before the admittance turns off
#: samples read on either side of a trial only as the Savitzky-Golay filter's context: its
#: edge fits ring with jerks ten times the movement's, a flat floor under the jerk ESD
CONTEXT = 50
#: defaults of a rig file (hicdev.config) for recordings whose protocol metadata lacks them
_DEFAULT_ADMITTANCE = {"mass": [5.0, 5.0], "damping": [20.0, 20.0], "handle_mass": [0.3, 0.3]}
_DEFAULT_FORCE_AXES = {"map": [0, 1], "sign": [1, 1]}
_WRENCH = ("fx", "fy", "fz", "mx", "my", "mz")
#: the topics the analysis reads; the raw CAN frames (most of a file) are skipped undecoded
TOPICS = ("/axes", "/force", "/admittance", TWIN_TOPIC)


#: the columns the analysis uses (_PartArrays), parsed with the read; others are parsed when first used
_FIELDS = {"/axes": ("x1", "x2"), "/force": _WRENCH, "/admittance": ("upert1", "upert2"),
           TWIN_TOPIC: ("trial", "x1", "x2", "f1", "f2")}


def read_recording(path: str | Path) -> Recording:
    """The events, metadata and analysis channels of a recording (also a killed one), as arrays."""
    return _reader.read_channels(path, (*TOPICS, _schemas.EVENTS_TOPIC), _FIELDS)


class RecordingError(ValueError):
    """A recording that cannot be analysed; the text names the file and the reason."""


@dataclass
class SessionData:
    """One session's trials and what the analysis needs to know about the rig and the truth."""

    task: str                        # "static" | "dynamic"
    protocol: str
    session_id: str
    paths: list[str]
    trials: list[Trial]              # completed trials in session order
    trial_numbers: list[int]
    handle_origin: tuple[float, float]
    admittance: dict[str, list[float]]  # mass, damping, handle_mass (diagonals)
    positions: list[tuple[float, float]] = field(default_factory=list)  # static postures (arm coords)
    truth: dict | None = None        # ground_truth metadata: pi, l1, l2, ...
    true_D: np.ndarray | None = None  # (n_perturbed, 2, 2) in perturbed-trial order
    true_K: np.ndarray | None = None
    incomplete: list[int] = field(default_factory=list)
    force_lag_s: float = 0.0         # how far /force lags /axes (protocol metadata), s
    planned: int = 0                 # trials in the session's plan (0: not recorded)
    truncated: list[str] = field(default_factory=list)  # parts whose writer did not finish
    seed: str = ""                   # the protocol's seed (protocol metadata)
    versions: dict[str, str] = field(default_factory=dict)  # software that recorded it (first part)

    def notes(self) -> list[str]:
        """What the reader of an analysis must be told: truncated parts, trials the session lacks."""
        out = [f"{p}: the recording is truncated: its writer did not finish" for p in self.truncated]
        if self.planned and len(self.trials) < self.planned:
            out.append(f"session {self.session_id[:8]} ({self.protocol}): incomplete: {len(self.trials)} of "
                       f"{self.planned} trials completed ({len(self.incomplete)} ended incomplete); the "
                       "analysis uses the completed ones")
        return out

    @property
    def perturbed(self) -> list[Trial]:
        return [t for t in self.trials if t.perturbed]

    @property
    def has_twins(self) -> bool:
        return bool(self.perturbed) and all(t.twin is not None for t in self.perturbed)


# ----------------------------------------------------------------------------- parts


@dataclass
class _Part:
    rec: Recording
    md: dict[str, str]
    part: int


def _protocol_md(rec: Recording) -> dict[str, str]:
    md = rec.metadata.get(PROTOCOL)
    if not md:
        raise RecordingError(f"{rec.path}: no '{PROTOCOL}' metadata: not a protocol session recording "
                             "(record it with `hicdev run PROTOCOL ...`)")
    for key in ("session_id", "part", "task", "handle_origin"):
        if key not in md:
            raise RecordingError(f"{rec.path}: protocol metadata lacks '{key}'")
    return md


def _gather(paths: Sequence[str | Path]) -> list[_Part]:
    """The given parts plus the earlier parts their ``previous`` paths name (when those files exist)."""
    seen: dict[str, _Part] = {}
    todo = [Path(p) for p in paths]
    while todo:
        path = todo.pop()
        key = str(path.resolve())
        if key in seen:
            continue
        if not path.is_file():
            raise RecordingError(f"{path}: no such recording")
        try:
            rec = read_recording(path)
        except (OSError, ValueError) as exc:
            raise RecordingError(f"{path}: cannot read the recording: {exc}") from None
        md = _protocol_md(rec)
        seen[key] = _Part(rec, md, int(md["part"]))
        prev = md.get("previous", "")
        if prev:
            cand = Path(prev)
            if not cand.is_absolute() and not cand.exists():
                cand = path.parent / Path(prev).name
            if cand.is_file():
                todo.append(cand)
    parts = sorted(seen.values(), key=lambda p: p.part)
    ids = {p.md["session_id"] for p in parts}
    if len(ids) != 1:
        listing = ", ".join(f"{p.rec.path} (session {p.md['session_id'][:8]}, part {p.part})" for p in parts)
        raise RecordingError(f"these recordings belong to {len(ids)} different sessions: {listing}")
    numbers = [p.part for p in parts]
    if len(set(numbers)) != len(numbers):
        raise RecordingError(f"session {parts[0].md['session_id'][:8]}: part numbers repeat: "
                             + ", ".join(f"{p.rec.path} = part {p.part}" for p in parts))
    return parts


# ----------------------------------------------------------------------------- one part


def _json_md(md: dict[str, str], key: str, default):
    return json.loads(md[key]) if key in md else default


class _PartArrays:
    """The per-cycle channels of one part, as arrays on the /axes time base."""

    def __init__(self, rec: Recording, origin: tuple[float, float], force_axes: dict):
        ch = rec.channels
        for topic in ("/axes", "/force", "/admittance"):
            if topic not in ch:
                raise RecordingError(f"{rec.path}: channel {topic} is missing")
        ax = ch["/axes"]
        self.t = ax["t"]
        self.x = np.stack([ax["x1"] + origin[0], ax["x2"] + origin[1]], axis=1)
        wrench = np.stack([self._on_axes(rec, "/force", f) for f in _WRENCH], axis=1)
        m, s = force_axes["map"], force_axes["sign"]
        self.u_int = np.stack([s[0] * wrench[:, m[0]], s[1] * wrench[:, m[1]]], axis=1)
        self.u_pert = np.stack([self._on_axes(rec, "/admittance", "upert1"),
                                self._on_axes(rec, "/admittance", "upert2")], axis=1)
        self.twin = ch.get(TWIN_TOPIC)
        self.origin = origin

    def _on_axes(self, rec: Recording, topic: str, name: str) -> np.ndarray:
        c = rec.channels[topic]
        if name not in c:
            raise RecordingError(f"{rec.path}: channel {topic} has no field '{name}'")
        if c["t"].shape == self.t.shape and np.array_equal(c["t"], self.t):
            return c[name]
        idx = np.searchsorted(c["t"], self.t - 1e-7)  # the same cycles, written separately
        if np.any(idx >= c["t"].size) or np.any(np.abs(c["t"][np.minimum(idx, c['t'].size - 1)] - self.t) > 1e-6):
            raise RecordingError(f"{rec.path}: {topic} is not sampled on the cycles of /axes")
        return c[name][idx]

    def window(self, t0: float, t1: float) -> slice:
        i0 = int(np.searchsorted(self.t, t0 - 1e-7))
        i1 = int(np.searchsorted(self.t, t1 + 1e-7))
        return slice(i0, i1)

    def twin_rows(self, trial: int, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(sample indices into t, twin x in arm coordinates, twin force) of one trial, or None."""
        tw = self.twin
        if tw is None:
            return None
        sel = tw["trial"] == trial
        if not np.any(sel):
            return None
        tt = tw["t"][sel]
        idx = np.searchsorted(t, tt - 1e-7)
        ok = (idx < t.size)
        ok[ok] &= np.abs(t[idx[ok]] - tt[ok]) < 1e-6
        idx = idx[ok]
        x = np.stack([tw["x1"][sel][ok] + self.origin[0], tw["x2"][sel][ok] + self.origin[1]], axis=1)
        f = np.stack([tw["f1"][sel][ok], tw["f2"][sel][ok]], axis=1)
        return idx, x, f


def _events_by_trial(events: list[dict]) -> dict[int, list[dict]]:
    out: dict[int, list[dict]] = {}
    for e in events:
        n = e.get("trial")
        if isinstance(n, int) and not isinstance(n, bool):
            out.setdefault(n, []).append(e)
    return out


def _first(evs: list[dict], kind: str) -> dict | None:
    return next((e for e in evs if e["kind"] == kind), None)


def _continue_with(base: np.ndarray, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``base`` with ``values`` at ``idx`` (a contiguous run); past the run, base's increments."""
    out = base.copy()
    if idx.size == 0:
        return out
    out[idx] = values
    end = int(idx[-1])
    out[end + 1:] = base[end + 1:] - base[end] + values[-1]
    return out


def _trial(part: _Part, arrays: _PartArrays, evs: list[dict], task: str, n: int):
    path = part.rec.path
    if task == "dynamic":
        go, off = _first(evs, "cue.go"), _first(evs, "admittance.off")
        if go is None or off is None:
            raise RecordingError(f"{path}: completed trial {n} lacks its cue.go or admittance.off event")
        sl = arrays.window(go["t"] - PRE_GO_S, off["t"] - END_BEFORE_OFF_S)
    else:
        wait, end = _first(evs, "phase.wait"), _first(evs, "trial.end")
        if wait is None or end is None:
            raise RecordingError(f"{path}: completed trial {n} lacks its phase.wait or trial.end event")
        sl = arrays.window(wait["t"], end["t"])
    if sl.stop - sl.start < 2:
        raise RecordingError(f"{path}: trial {n} has no samples on /axes between its events")
    ctx = min(CONTEXT, sl.start, arrays.t.size - sl.stop)
    sl = slice(sl.start - ctx, sl.stop + ctx)
    t, x = arrays.t[sl], arrays.x[sl]
    u_int, u_pert = arrays.u_int[sl], arrays.u_pert[sl]
    onset_ev = _first(evs, "perturbation.onset")
    start = _first(evs, "trial.start") or {}
    block = int(start.get("block", 1))
    name = f"{Path(path).name} trial {n}"
    if onset_ev is None:
        return Trial(t, x, False, None, u_pert, u_int, group=block - 1, name=name, context=ctx), None, start
    onset = int(np.searchsorted(t, onset_ev["t"] - 1e-7))
    twin = None
    rows = arrays.twin_rows(n, t)
    if rows is not None:
        idx, tx, tf = rows
        twin = Trial(t, _continue_with(x, idx, tx), False, None, None, _continue_with(u_int, idx, tf),
                     group=block - 1, name=f"{name} (twin)", context=ctx)
    trial = Trial(t, x, True, onset, u_pert, u_int, twin, group=block - 1, name=name, context=ctx)
    truth = _first(evs, "truth.twin")
    return trial, truth, start


def read_session(paths: str | Path | Sequence[str | Path]) -> SessionData:
    """One session (a file or resumed parts) as analysis trials; see the module docstring."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    if not paths:
        raise RecordingError("no recordings given")
    parts = _gather(paths)
    md0 = parts[0].md
    task = md0["task"]
    if any(p.md["task"] != task for p in parts):
        raise RecordingError("the parts of the session record different tasks")
    origin = tuple(float(v) for v in json.loads(md0["handle_origin"]))
    admittance = {**_DEFAULT_ADMITTANCE, **_json_md(md0, "admittance", {})}
    force_axes = {**_DEFAULT_FORCE_AXES, **_json_md(md0, "force_axes", {})}
    truth_md = parts[-1].rec.metadata.get(GROUND_TRUTH)
    truth = {k: json.loads(v) for k, v in truth_md.items()} if truth_md else None
    chosen: dict[int, tuple[_Part, list[dict]]] = {}
    incomplete: set[int] = set()
    for part in parts:
        by_trial = _events_by_trial(part.rec.events)
        for n, evs in by_trial.items():
            end = [e for e in evs if e["kind"] == "trial.end"]
            if any(e.get("outcome") == "completed" for e in end):
                chosen[n] = (part, evs)
            elif end:
                incomplete.add(n)
    if not chosen:
        raise RecordingError(f"{parts[-1].rec.path}: the session has no completed trial")
    arrays: dict[int, _PartArrays] = {}
    trials, numbers, d_true, k_true, positions = [], [], [], [], {}
    have_truth = True
    for n in sorted(chosen):
        part, evs = chosen[n]
        if part.part not in arrays:
            arrays[part.part] = _PartArrays(part.rec, origin, force_axes)
        trial, truth_ev, start = _trial(part, arrays[part.part], evs, task, n)
        trials.append(trial)
        numbers.append(n)
        if "start" in start:
            positions.setdefault(trial.group, tuple(float(v) for v in start["start"]))
        if trial.perturbed:
            if truth_ev is None:
                have_truth = False
            else:
                d_true.append(truth_ev["D_q"])
                k_true.append(truth_ev["K_q"])
    return SessionData(
        task, md0.get("name", ""), md0["session_id"], [p.rec.path for p in parts], trials, numbers, origin,
        admittance, [positions[g] for g in sorted(positions)], truth,
        np.array(d_true, dtype=float) if have_truth and d_true else None,
        np.array(k_true, dtype=float) if have_truth and k_true else None,
        sorted(incomplete - set(chosen)), float(md0.get("force_lag_s", 0.0)),
        int(md0.get("trials", 0) or 0), [p.rec.path for p in parts if p.rec.truncated], md0.get("seed", ""),
        dict(parts[0].rec.metadata.get("versions", {})),
    )


def arm_lengths_of(*sessions: SessionData) -> tuple[float, float] | None:
    """The participant's (l1, l2) from a session's ground truth, if any recorded them."""
    for s in sessions:
        if s.truth and "l1" in s.truth and "l2" in s.truth:
            return float(s.truth["l1"]), float(s.truth["l2"])
    return None


__all__ = ["RecordingError", "SessionData", "arm_lengths_of", "read_session"]
