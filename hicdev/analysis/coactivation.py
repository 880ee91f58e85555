"""The coactivation analysis of chapter 5 (section 5.4.4): ``hicdev analyze coactivation SESSIONS...``.

Input today: one **trial table** per session (CSV), one row per participant and
trial, the trial's means over t > 10 s (the rows a dyadic session's recording
gives once the wrist-rig recordings exist; docs/wrist-model.md, "The
coactivation statistics"):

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
    if path.suffix.lower() == ".mcap":
        raise ValueError(f"{path}: reading wrist-rig recordings is not built yet; give the session's trial table "
                         "(CSV, columns " + ", ".join(TRIAL_COLUMNS) + ")")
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


def analyze_tables(paths) -> dict:
    """The JSON result of ``hicdev analyze coactivation`` over the sessions' trial tables."""
    import pandas as pd

    if not paths:
        raise ValueError("give at least one session")
    trials = normalise(pd.concat([read_trial_table(p) for p in paths], ignore_index=True))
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
def analyze_coactivation(sessions: tuple[str, ...], as_json: bool, report_dir: str | None) -> None:
    """Chapter 5's coactivation statistics over dyadic sessions (section 5.4.4).

    Each SESSION is its trial table (CSV: participant, condition, trial, abs_a_ra, a_ca,
    abs_error_deg; docs/wrist-model.md). Prints per condition the mean normalised a_CA and
    abs(a_RA) and abs(e_theta), and the 2 x 2 repeated-measures ANOVA of each (Mauchly
    over the four conditions, Huynh-Feldt when violated, Bonferroni post hoc).
    """
    try:
        res = analyze_tables(sessions)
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
