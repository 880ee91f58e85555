"""The coactivation analysis of chapter 5 (section 5.4.4): ``hicdev analyze coactivation SESSIONS...``.

A SESSION is a wrist-rig **recording** (MCAP) or a **trial table** (CSV).

From a recording (:func:`recording_trials`): the trials of its ``trial_start`` /
``trial_end`` events (the contract of the dyadic protocol: ``condition1``,
``condition2`` per participant), the processed EMG (``/emg/envelope``), the
handle angles (``/wrist/encoders``) and the target (``/wrist/target``). The
activations are torque-calibrated with the participant's EMG calibration
(:mod:`hicdev.analysis.emg_calibration`): the calibration holds in the same
recording, else ``--calibration FILE`` (a stored SESSION.emg-calibration.json
or a calibration recording), else the stored calibration beside the session:
a_FCR = gain_FCR x envelope (>= 0, flexes), a_ECRL = -gain_ECRL x envelope
(extends), a_RA = a_FCR + a_ECRL (eq. 5.37), a_CA = min(|a_FCR|, |a_ECRL|) (eq.
5.38); per trial the means over t_trial > 10 s (5.4.4) of |a_RA|, a_CA and
|e_theta| = |theta_t - theta_i|. Incomplete trials are left out.

A trial table has one row per participant and trial, those means
(docs/wrist-model.md, "The coactivation statistics"):

| column | meaning |
|---|---|
| ``participant`` | who, unique within the session (e.g. "left", "right") |
| ``condition`` | S1, S2 (solo before/after), CC, CN, NC, NN (subject, partner; 5.4.4) |
| ``trial`` | the trial's index in the session |
| ``abs_a_ra`` | mean abs(a_RA) over t > 10 s, torque-calibrated (eq. 5.37) |
| ``a_ca`` | mean a_CA over t > 10 s, torque-calibrated (eq. 5.38) |
| ``abs_error_deg`` | mean abs(e_theta) over t > 10 s, degrees |

Per participant, a_RA and a_CA are normalised by the maximum of that
participant's trial means over all its trials (5.4.4), then averaged per
interaction condition; the 2 x 2 repeated-measures ANOVA
(:mod:`hicdev.analysis.anova`) runs on normalised a_CA, normalised abs(a_RA)
and abs(e_theta). Participants are named ``SESSION:participant``.
"""

from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np

from hicdev.analysis.anova import format_anova, rm_anova_2x2

INTERACTION = ("CC", "CN", "NC", "NN")
CONDITIONS = ("S1", "S2", *INTERACTION)
TRIAL_COLUMNS = ("participant", "condition", "trial", "abs_a_ra", "a_ca", "abs_error_deg")
MEASURES = {"a_ca": "a_ca_n", "a_ra": "abs_a_ra_n", "abs_error": "abs_error_deg"}


def read_trial_table(path: str | Path):
    """One session's trial table (CSV, module doc), checked; participants renamed SESSION:who."""
    import pandas as pd

    path = Path(path)
    try:
        df = pd.read_csv(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read a trial table: {exc}") from None
    missing = [c for c in TRIAL_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: a trial table needs columns {list(TRIAL_COLUMNS)}; missing {missing}")
    bad = sorted(set(df["condition"].astype(str)) - set(CONDITIONS))
    if bad:
        raise ValueError(f"{path}: condition must be one of {CONDITIONS}, got {bad}")
    for col in ("abs_a_ra", "a_ca", "abs_error_deg"):
        v = pd.to_numeric(df[col], errors="coerce")
        if not (np.all(np.isfinite(v)) and (v >= 0).all()):
            raise ValueError(f"{path}: {col} must be finite values >= 0 (means of absolute values)")
        df[col] = v.astype(float)
    if df.duplicated(["participant", "trial"]).any():
        raise ValueError(f"{path}: a participant's trial appears twice")
    df = df.copy()
    df["participant"] = path.stem + ":" + df["participant"].astype(str)
    return df


def _calibration_gains(rec, path: Path, calibration: str | None) -> dict[str, float]:
    from hicdev.analysis.emg_calibration import SUFFIX, calibrate, load_gains

    if calibration is not None:
        return load_gains(calibration)
    if any(e["kind"] == "calibration_hold" for e in rec.events):
        res = calibrate(path)
        return {f"{m.lower()}{i}": res["participants"][str(i)]["muscles"][m]["gain"]
                for i in (1, 2) for m in ("FCR", "ECRL")}
    stored = Path(str(path) + SUFFIX)
    if stored.exists():
        return load_gains(stored)
    raise ValueError(f"{path}: no EMG calibration: the recording has no calibration holds, no {stored.name} "
                     "is beside it and no --calibration was given (hicdev analyze emg-calibration CAL.mcap)")


def recording_trials(path: str | Path, calibration: str | None = None, after: float = 10.0):
    """A wrist-rig recording's trial table (module doc); participants named SESSION:1, SESSION:2."""
    import pandas as pd

    from hicdev.analysis.emg_calibration import session_envelope
    from hicdev.recording import read_recording

    path = Path(path)
    try:
        rec = read_recording(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the recording: {exc}") from None
    gains = _calibration_gains(rec, path, calibration)
    t_env, env = session_envelope(rec)
    enc, target = rec.channels.get("/wrist/encoders"), rec.channels.get("/wrist/target")
    if enc is None or target is None:
        raise ValueError(f"{path}: a dyadic session needs /wrist/encoders and /wrist/target")
    theta_t = np.interp(enc["t"], target["t"], target["theta_t"])
    ends = {e["trial"]: e for e in rec.events if e["kind"] == "trial_end"}
    rows = []
    for start in (e for e in rec.events if e["kind"] == "trial_start"):
        end = ends.get(start["trial"])
        if end is None or not end.get("complete", False):
            continue
        lo, hi = start["t"] + after, end["t"]
        se, sk = (t_env > lo) & (t_env <= hi), (enc["t"] > lo) & (enc["t"] <= hi)
        if not se.any() or not sk.any():
            raise ValueError(f"{path}: trial {start['trial']} has no samples after t_trial > {after:g} s")
        for i in (1, 2):
            a_fcr = gains[f"fcr{i}"] * env[f"fcr{i}"][se]
            a_ecrl = -gains[f"ecrl{i}"] * env[f"ecrl{i}"][se]
            err = np.degrees(np.abs(theta_t[sk] - enc[f"theta{i}"][sk]))
            rows.append({"participant": f"{path.stem}:{i}", "condition": start[f"condition{i}"],
                         "trial": int(start["trial"]), "abs_a_ra": float(np.mean(np.abs(a_fcr + a_ecrl))),
                         "a_ca": float(np.mean(np.minimum(np.abs(a_fcr), np.abs(a_ecrl)))),
                         "abs_error_deg": float(np.mean(err))})
    if not rows:
        raise ValueError(f"{path}: no complete trials (trial_start / trial_end events)")
    df = pd.DataFrame(rows)
    bad = sorted(set(df["condition"]) - set(CONDITIONS))
    if bad:
        raise ValueError(f"{path}: condition must be one of {CONDITIONS}, got {bad}")
    return df


def read_session_trials(path: str | Path, calibration: str | None = None, after: float = 10.0):
    """A SESSION argument: a recording (.mcap) or a trial table (CSV)."""
    if Path(path).suffix.lower() == ".mcap":
        return recording_trials(path, calibration, after)
    return read_trial_table(path)


def normalise(trials):
    """a_RA and a_CA over each participant's maximum trial mean (5.4.4): columns abs_a_ra_n, a_ca_n."""
    out = trials.copy()
    for col in ("abs_a_ra", "a_ca"):
        peak = out.groupby("participant")[col].transform("max")
        if (peak <= 0).any():
            who = out.loc[peak <= 0, "participant"].iloc[0]
            raise ValueError(f"participant {who}: all {col} trial means are 0, cannot normalise")
        out[col + "_n"] = out[col] / peak
    return out


def condition_means(trials):
    """Per participant and interaction condition: the mean of its trials (long table for the ANOVA)."""
    inter = trials[trials["condition"].isin(INTERACTION)]
    means = inter.groupby(["participant", "condition"], as_index=False)[list(MEASURES.values())].mean()
    means["subject_noise"] = means["condition"].str[0].map({"C": "clean", "N": "noisy"})
    means["partner_noise"] = means["condition"].str[1].map({"C": "clean", "N": "noisy"})
    return means


def analyze_tables(paths, calibrations=(), after: float = 10.0) -> dict:
    """The JSON result of ``hicdev analyze coactivation`` over the sessions (recordings or trial tables);
    ``calibrations[i]`` (if given) is session i's stored EMG calibration."""
    import pandas as pd

    if not paths:
        raise ValueError("give at least one session")
    if calibrations and len(calibrations) != len(paths):
        raise ValueError(f"--calibration: give one per session ({len(paths)}), or none; got {len(calibrations)}")
    cals = list(calibrations) or [None] * len(paths)
    trials = normalise(pd.concat([read_session_trials(p, c, after) for p, c in zip(paths, cals)],
                                 ignore_index=True))
    means = condition_means(trials)
    summary = means.groupby("condition")[list(MEASURES.values())].agg(["mean", "sem"])
    conditions = {}
    for c in INTERACTION:
        if c not in summary.index:
            raise ValueError(f"no participant has trials in condition {c}")
        row = summary.loc[c]
        conditions[c] = {"a_ca": row[("a_ca_n", "mean")], "a_ca_sem": row[("a_ca_n", "sem")],
                         "a_ra": row[("abs_a_ra_n", "mean")], "a_ra_sem": row[("abs_a_ra_n", "sem")],
                         "abs_error_deg": row[("abs_error_deg", "mean")],
                         "abs_error_deg_sem": row[("abs_error_deg", "sem")]}
        conditions[c] = {k: float(v) for k, v in conditions[c].items()}
    anova = {name: rm_anova_2x2(means, value=col) for name, col in MEASURES.items()}
    return {"participants": int(means["participant"].nunique()), "sessions": [str(p) for p in paths],
            "conditions": conditions, "anova": anova}


def plot_conditions(res: dict, report_dir: str | Path) -> list[Path]:
    """Figs. 5.5 and 5.9 style: the four conditions' means with +- SEM error bars, one PNG per measure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = []
    folder = Path(report_dir)
    folder.mkdir(parents=True, exist_ok=True)
    for key, label in (("a_ca", "coactivation $a_{CA,n}$"), ("a_ra", "$|a_{RA,n}|$"),
                       ("abs_error_deg", r"$|e_\theta|$ (deg)")):
        fig = Figure(figsize=(4, 3.2), layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        means = [res["conditions"][c][key] for c in INTERACTION]
        sems = [res["conditions"][c][key + "_sem"] for c in INTERACTION]
        ax.bar(INTERACTION, means, yerr=sems, capsize=4, color="0.6")
        ax.set_ylabel(label + ", t > 10 s")
        ax.set_title(f"{res['participants']} participants, mean +- SEM")
        path = folder / f"{key}.png"
        fig.savefig(path, dpi=120)
        out.append(path)
    return out


@click.command("coactivation")
@click.argument("sessions", nargs=-1, required=True, metavar="SESSION...")
@click.option("--json", "as_json", is_flag=True, help="print only the JSON object of the results")
@click.option("--report", "report_dir", type=click.Path(file_okay=False), default=None,
              help="folder for the plots (a_ca.png, a_ra.png, abs_error_deg.png; mean +- SEM per condition)")
@click.option("--calibration", "calibrations", multiple=True, metavar="FILE",
              help="recordings only: session i's EMG calibration (SESSION.emg-calibration.json or a calibration "
                   "recording), once per session in order; default: the calibration in the recording, else the "
                   "stored one beside it")
@click.option("--after", type=float, default=10.0, show_default=True,
              help="recordings only: the trial's means are over t_trial > this (s; 5.4.4)")
def analyze_coactivation(sessions: tuple[str, ...], as_json: bool, report_dir: str | None,
                         calibrations: tuple[str, ...], after: float) -> None:
    """Chapter 5's coactivation statistics over dyadic sessions (section 5.4.4).

    Each SESSION is a wrist-rig recording (MCAP: trial events, EMG, encoders, target; the
    activations torque-calibrated by the EMG calibration) or a trial table (CSV: participant,
    condition, trial, abs_a_ra, a_ca, abs_error_deg; docs/wrist-model.md). Prints per
    condition the mean normalised a_CA and abs(a_RA) and abs(e_theta), and the 2 x 2
    repeated-measures ANOVA of each (Mauchly over the four conditions, Huynh-Feldt when
    violated, Bonferroni post hoc).
    """
    try:
        res = analyze_tables(sessions, calibrations, after)
        plots = plot_conditions(res, report_dir) if report_dir else []
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    for p in plots:
        click.echo(f"plot: {p}", err=True)
    if as_json:
        click.echo(json.dumps(res))
        return
    click.echo(f"{res['participants']} participants")
    for c, v in res["conditions"].items():
        click.echo(f"{c}: a_CA {v['a_ca']:.3f} +- {v['a_ca_sem']:.3f}, |a_RA| {v['a_ra']:.3f} +- {v['a_ra_sem']:.3f}, "
                   f"|e| {v['abs_error_deg']:.3f} +- {v['abs_error_deg_sem']:.3f} deg")
    for name, a in res["anova"].items():
        click.echo(format_anova(name, a))
