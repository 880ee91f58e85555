"""Trajectory-following sessions (protocols/trajectory_following*.toml) read for the chapter-3 analyses.

One MCAP file per session (a resumed session is not joined here). From the recording:

- positions ``/axes`` (rig coordinates) moved to ARM coordinates with the protocol's
  ``handle_origin``; velocity and acceleration from a fifth-order Savitzky-Golay filter with a
  20 Hz cut-off (section 3.6.1; ``filters.savgol_window`` maps the cut-off to a window);
- the interaction force ``/force`` mapped to the rig axes (the rig's JR3 axis map and signs)
  and moved onto the positions' time base by the session's ``force_lag_s``;
- per repetition (trial) its samples: from its ``phase.tracking`` event (for the first, after
  the ``lead_in`` the participant was told, while they get going) to its
  ``trial.repetition_end``; repetitions without one (a timeout) are left out, and so is the last
  half Savitzky-Golay window before the admittance turns off (the cart's stop);
- ground truth (emulated arm only): ``/truth/desired`` (desired hand position, diagonal of the
  Cartesian D_x, K_x) interpolated onto the samples, and the arm's ``alpha_k``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hicdev.recording import reader as _reader
from hicdev.recording import schemas as _schemas
from hicdev.recording.summary import completeness_notes

from ..filters import savgol_filter, savgol_window
from ..recordings import RecordingError

DESIRED_TOPIC = "/truth/desired"
SG_ORDER = 5
SG_CUTOFF_HZ = 20.0
_WRENCH = ("fx", "fy", "fz", "mx", "my", "mz")
_FIELDS = {"/axes": ("x1", "x2"), "/force": _WRENCH,
           DESIRED_TOPIC: ("xd1", "xd2", "dxd1", "dxd2", "D11", "D22", "K11", "K22")}


@dataclass
class TrackingSession:
    """The samples of one trajectory-following session (arm coordinates, SI units)."""

    path: str
    t: np.ndarray            # (N,) s
    x: np.ndarray            # (N, 2) m
    dx: np.ndarray           # (N, 2) m/s
    ddx: np.ndarray          # (N, 2) m/s^2
    u: np.ndarray            # (N, 2) N, interaction force along the arm axes
    repetition: np.ndarray   # (N,) int, 1-based repetition of each sample, 0 outside the repetitions
    center: tuple[float, float]
    xd: np.ndarray | None = None      # (N, 2) m, the arm's true desired trajectory
    true_d: np.ndarray | None = None  # (N, 2) N s/m, diagonal of the true D_x
    true_k: np.ndarray | None = None  # (N, 2) N/m
    alpha_k: float | None = None
    notes: tuple[str, ...] = ()       # what the reader must be told: a truncated file, an incomplete session

    @property
    def repetitions(self) -> list[int]:
        return sorted(int(r) for r in np.unique(self.repetition) if r > 0)

    def select(self, reps) -> np.ndarray:
        """Indices of the samples of the given repetitions."""
        return np.flatnonzero(np.isin(self.repetition, list(reps)))

    @property
    def has_truth(self) -> bool:
        return self.xd is not None


def downsample(t: np.ndarray, idx: np.ndarray, hz: float) -> np.ndarray:
    """Every sample of ``idx`` nearest to a grid of ``hz`` starting at its first sample."""
    if idx.size == 0:
        return idx
    tt = t[idx]
    grid = np.arange(tt[0], tt[-1] + 1e-9, 1.0 / hz)
    pos = np.clip(np.searchsorted(tt, grid), 0, tt.size - 1)
    prev = np.clip(pos - 1, 0, tt.size - 1)
    pick = np.where(np.abs(tt[prev] - grid) < np.abs(tt[pos] - grid), prev, pos)
    return idx[np.unique(pick)]


def read_tracking_session(path: str | Path) -> TrackingSession:
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording")
    try:
        rec = _reader.read_channels(path, ("/axes", "/force", DESIRED_TOPIC, _schemas.EVENTS_TOPIC), _FIELDS)
    except (OSError, ValueError) as exc:
        raise RecordingError(f"{path}: cannot read the recording: {exc}") from None
    md = rec.metadata.get("protocol")
    if not md or md.get("task") != "tracking":
        raise RecordingError(f"{path}: not a trajectory-following session (protocol task "
                             f"{(md or {}).get('task')!r}; record one with protocols/trajectory_following.toml)")
    for topic in ("/axes", "/force"):
        if topic not in rec.channels:
            raise RecordingError(f"{path}: channel {topic} is missing")
    origin = json.loads(md["handle_origin"])
    axes = {"map": [0, 1], "sign": [1, 1], **json.loads(md.get("force_axes", "{}"))}
    period = float(md.get("period_s", "0.001"))
    lag = float(md.get("force_lag_s", "0"))
    ax, fc = rec.channels["/axes"], rec.channels["/force"]
    t = ax["t"]
    if t.size < 100:
        raise RecordingError(f"{path}: /axes has only {t.size} samples")
    x = np.stack([ax["x1"] + origin[0], ax["x2"] + origin[1]], 1)
    wrench = np.stack([fc[f] for f in _WRENCH], 1)
    m, s = axes["map"], axes["sign"]
    u_raw = np.stack([s[0] * wrench[:, m[0]], s[1] * wrench[:, m[1]]], 1)
    u = np.stack([np.interp(t + lag, fc["t"], u_raw[:, i]) for i in range(2)], 1)
    w = savgol_window(1.0 / period, SG_CUTOFF_HZ, SG_ORDER)
    dx = savgol_filter(x, w, SG_ORDER, 1, period)
    ddx = savgol_filter(x, w, SG_ORDER, 2, period)
    rep = _repetitions(rec.events, t, path)
    # the cart stops when the admittance turns off after the last repetition: the filter's half
    # window before it would smear that stop into the velocities and accelerations of the repetition
    for e in rec.events:
        if e.get("kind") == "admittance.off":
            rep[(t > e["t"] - (w // 2 + 1) * period) & (t <= e["t"] + 1e-7)] = 0
    text = md.get("text", "")
    center = _center(text, origin)
    sess = TrackingSession(str(path), t, x, dx, ddx, u, rep, center)
    sess.notes = tuple(completeness_notes(str(path), rec.metadata, rec.events, rec.truncated))
    des = rec.channels.get(DESIRED_TOPIC)
    if des is not None and des["t"].size > 1:
        interp = lambda name: np.interp(t, des["t"], des[name])  # noqa: E731
        sess.xd = np.stack([interp("xd1"), interp("xd2")], 1)
        sess.true_d = np.stack([interp("D11"), interp("D22")], 1)
        sess.true_k = np.stack([interp("K11"), interp("K22")], 1)
        gt = rec.metadata.get("ground_truth", {})
        if "alpha_k" in gt:
            sess.alpha_k = float(json.loads(gt["alpha_k"]))
    return sess


def _repetitions(events: list[dict], t: np.ndarray, path) -> np.ndarray:
    rep = np.zeros(t.size, dtype=int)
    lead_in = 0.0  # told with the go cue; only the repetition that starts there has it
    start: dict[int, float] = {}
    for e in events:
        kind = e.get("kind")
        if kind == "participant.instruct" and e.get("task") == "track_reference":
            lead_in = float(e.get("lead_in", 0.0))
        elif kind == "phase.tracking":
            start[int(e["trial"])] = e["t"] + lead_in
            lead_in = 0.0
        elif kind == "trial.repetition_end":
            n = int(e["trial"])
            if n in start:
                rep[(t >= start[n] - 1e-7) & (t < e["t"] - 1e-7)] = n
    if not rep.any():
        raise RecordingError(f"{path}: the session has no completed repetition")
    return rep


def _center(text: str, origin) -> tuple[float, float]:
    import tomllib

    try:
        c = tomllib.loads(text)["task"].get("center", origin)
    except (tomllib.TOMLDecodeError, KeyError):
        c = origin
    return (float(c[0]), float(c[1]))
