"""``hicdev analyze emg-calibration SESSION``: the linear relation processed EMG -> wrist torque per muscle.

Thesis 5.4.2: the calibration relates each muscle's EMG to the torque it makes.
From a recording of :class:`~hicdev.experiment.emg_calibration.EmgCalibrationPhase`:
for each hold (``calibration_hold`` events) the mean processed envelope
(``/emg/envelope``; computed from ``/emg/raw`` by the same chain if the
recording has none) and the mean measured torque (``/wrist/torque``) over the
protocol's fit window; per participant one least-squares fit over all its
holds of the model the thesis' activations obey (eq. 5.37: the net torque is
a_RA = a_FCR + a_ECRL, FCR flexing, ECRL extending):

    torque = gain_FCR x envelope_FCR - gain_ECRL x envelope_ECRL

(no intercept: no muscle active, no torque). The gain (N m per uV) makes a
torque-calibrated activation, a = gain x envelope. Fitting each muscle alone
on its own direction's holds with an intercept (the antagonist's share) was
the first design: its gains scatter about 4.5 % (SD) over seeds, because a 3 s
mean of an EMG envelope itself scatters about 3 %; the joint model halves that
(docs/emg.md, "Calibration"). ``offset`` is what the fit leaves over on the
muscle's own holds (mean residual, N m); ``r2`` is over those holds.
``true_gain`` is the emulator's (metadata ``emg``), absent on a real rig.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hicdev.analysis.emg import envelope

MUSCLE_KEYS = ("fcr1", "ecrl1", "fcr2", "ecrl2")
SUFFIX = ".emg-calibration.json"


def session_envelope(rec) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(t, {muscle key: envelope uV}) of a recording: ``/emg/envelope``, or made from ``/emg/raw``."""
    env = rec.channels.get("/emg/envelope")
    if env is not None and len(env["t"]):
        return env["t"], {k: env[k] for k in MUSCLE_KEYS}
    raw = rec.channels.get("/emg/raw")
    if raw is None or not len(raw["t"]):
        raise ValueError(f"{rec.path}: no EMG recorded (/emg/raw); was the rig file's [emg] table there?")
    chans = json.loads(rec.metadata.get("emg", {}).get("channels", "{}")) or {
        "fcr1": 1, "ecrl1": 2, "fcr2": 3, "ecrl2": 4}
    uv = np.column_stack([raw[f"ch{chans[k]}"] for k in MUSCLE_KEYS])
    t, e = envelope(uv, raw["t"], 250.0)
    return t, {k: e[:, i] for i, k in enumerate(MUSCLE_KEYS)}


def _window_mean(t: np.ndarray, x: np.ndarray, lo: float, hi: float) -> float:
    sel = (t >= lo) & (t < hi)
    if not sel.any():
        raise ValueError(f"no samples in [{lo:.2f}, {hi:.2f}) s")
    return float(np.mean(x[sel]))


def hold_means(rec) -> list[dict]:
    """Per hold of the calibration: its torque, direction, and per participant the window means."""
    start = next((e for e in rec.events if e["kind"] == "calibration_start"), None)
    holds = [e for e in rec.events if e["kind"] == "calibration_hold"]
    if start is None or not holds:
        raise ValueError(f"{rec.path}: no EMG calibration in this recording (no calibration_start / "
                         "calibration_hold events)")
    w0, w1 = start["fit_window_s"]
    t_env, env = session_envelope(rec)
    torque = rec.channels.get("/wrist/torque")
    if torque is None:
        raise ValueError(f"{rec.path}: no /wrist/torque channel")
    end = rec.end
    out = []
    for h in holds:
        lo, hi = h["t"] + w0, h["t"] + w1
        if hi > end + 1e-9 or hi > t_env[-1] + 0.01:
            break  # the session ended inside this hold: the holds before it still count
        row = {"index": h["index"], "torque_nm": h["torque_nm"], "direction": h["direction"]}
        for i in (1, 2):
            row[f"torque{i}"] = _window_mean(torque["t"], torque[f"measured{i}"], lo, hi)
            for m in ("fcr", "ecrl"):
                row[f"{m}{i}"] = _window_mean(t_env, env[f"{m}{i}"], lo, hi)
        out.append(row)
    return out


def fit_participant(holds: list[dict], i: int) -> dict[str, dict]:
    """Participant i's FCR and ECRL gains: torque = g_FCR env_FCR - g_ECRL env_ECRL over all holds."""
    x = np.array([[h[f"fcr{i}"], -h[f"ecrl{i}"]] for h in holds])
    y = np.array([h[f"torque{i}"] for h in holds])
    signs = np.sign([h["torque_nm"] for h in holds])
    if not ((signs > 0).any() and (signs < 0).any()):
        raise ValueError(f"participant {i}: the calibration needs flexion and extension holds, got {len(holds)} "
                         "holds of one direction")
    gains = np.linalg.lstsq(x, y, rcond=None)[0]
    resid = y - x @ gains
    out = {}
    for name, k, sign in (("FCR", 0, 1.0), ("ECRL", 1, -1.0)):
        own = signs == sign
        yy, rr = y[own], resid[own]
        ss = float(np.sum((yy - yy.mean()) ** 2))
        out[name] = {"gain": float(gains[k]), "offset": float(np.mean(rr)),
                     "r2": float(1 - np.sum(rr**2) / ss) if ss > 0 else float("nan"),
                     "holds": int(own.sum()), "unit": "N m / uV"}
    return out


def calibrate(path: str | Path) -> dict:
    """The JSON result: per participant, per muscle gain, offset, r2 (and true_gain if emulated)."""
    from hicdev.recording import read_recording

    rec = read_recording(path)
    holds = hold_means(rec)
    true = json.loads(rec.metadata.get("emg", {}).get("true_gain_nm_per_uv", "{}"))
    people = {}
    for i in (1, 2):
        muscles = fit_participant(holds, i)
        for name, fit in muscles.items():
            m = name.lower()
            if f"{m}{i}" in true:
                fit["true_gain"] = float(true[f"{m}{i}"])
                fit["error_pct"] = 100.0 * (fit["gain"] / fit["true_gain"] - 1.0)
        people[str(i)] = {"muscles": muscles}
    return {"session": str(path), "participants": people, "muscles": people["1"]["muscles"],
            "holds": holds, "truncated": bool(rec.truncated)}


def store(result: dict, path: str | Path | None = None) -> Path:
    """The calibration beside its session (SESSION.emg-calibration.json), for later sessions."""
    out = Path(path) if path is not None else Path(str(result["session"]) + SUFFIX)
    keep = {k: result[k] for k in ("session", "participants")}
    out.write_text(json.dumps(keep, indent=1) + "\n")
    return out


def load_gains(path: str | Path) -> dict[str, float]:
    """{muscle key: gain} of a stored calibration (or of a calibration recording)."""
    p = Path(path)
    if p.suffix == ".mcap":
        res = calibrate(p)
    else:
        try:
            res = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{p}: cannot read a stored EMG calibration: {exc}") from None
    try:
        return {f"{m.lower()}{i}": float(res["participants"][str(i)]["muscles"][m]["gain"])
                for i in (1, 2) for m in ("FCR", "ECRL")}
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{p}: not an EMG calibration (missing {exc})") from None


def format_result(res: dict) -> str:
    lines = [f"EMG calibration of {res['session']} ({len(res['holds'])} holds)"]
    for who, person in res["participants"].items():
        for name, f in person["muscles"].items():
            line = (f"participant {who} {name:4s}: gain {f['gain']:.5f} N m/uV, offset {f['offset']:+.3f} N m, "
                    f"r2 {f['r2']:.4f}")
            if "true_gain" in f:
                line += f"; true {f['true_gain']:.5f} ({f['error_pct']:+.2f} %)"
            lines.append(line)
    return "\n".join(lines) + "\n"


def _command():
    import click

    @click.command("emg-calibration")
    @click.argument("session", metavar="SESSION")
    @click.option("--json", "as_json", is_flag=True, help="print only the JSON object of the results")
    @click.option("--no-store", is_flag=True, help="do not write SESSION.emg-calibration.json")
    def analyze_emg_calibration(session: str, as_json: bool, no_store: bool) -> None:
        """Fit each muscle's processed EMG -> torque gain from an EMG calibration recording (5.4.2).

        Per participant (handle 1, 2): FCR on the flexion holds, ECRL on the extension holds;
        gain (N m per uV of envelope), offset, r2, and true_gain when the emulator recorded it.
        The calibration is stored beside the session as SESSION.emg-calibration.json (later
        sessions' torque-calibrated activations: hicdev analyze coactivation).
        """
        try:
            res = calibrate(session)
            stored = None if no_store else store(res)
        except (ValueError, OSError) as exc:
            raise click.ClickException(str(exc)) from None
        if stored is not None:
            click.echo(f"calibration stored: {stored}", err=True)
            res["stored"] = str(stored)
        if as_json:
            click.echo(json.dumps(res))
            return
        click.echo(format_result(res), nl=False)

    return analyze_emg_calibration


analyze_emg_calibration = _command()
