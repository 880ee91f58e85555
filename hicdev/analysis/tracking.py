"""The tracking analysis of chapter 5 (section 5.4.4) on dyadic wrist-rig recordings.

``hicdev analyze tracking SESSION... [--json] [--report DIR]``: the recordings of
one or more sessions (parts of a resumed session, or several sessions pooled) from
``hicdev run dyadic_tracking --rig ...``. Per participant-specific condition (own
scenario, then the partner's: CC, CN, NC, NN; solo S1 before and S2 after the
interaction): the mean absolute tracking error |e_theta| = |theta_t - theta_w| (the
recorded target minus the encoder angle, deg) over t > 10 s of each trial, the
temporal mean curves (the mean over the condition's trials at each trial time,
Remark 5.14), and, from the emulated participant's recorded ground truth
(/wrist/model{i}; absent on a real rig, so null), the mean of k_w over t > 10 s
and the maximum of its temporal mean. Only complete trials count.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import click
import numpy as np

CONDITIONS = ("CC", "CN", "NC", "NN", "S1", "S2")
INTERACTION = ("CC", "CN", "NC", "NN")
STEADY_FROM = 10.0  # s: means over t > 10 s (5.4.4)
TARGET_TOPIC = "/wrist/target"
ENCODERS_TOPIC = "/wrist/encoders"


def model_topic(i: int) -> str:
    return f"/wrist/model{i}"


class TrackingError(ValueError):
    """A recording this analysis cannot read; the message is one line."""


@dataclass
class MemberTrial:
    """One participant in one trial: |e| at 1 kHz and k_w at the model rate, on trial time."""

    session: str
    trial: int
    participant: int
    condition: str
    t: np.ndarray            # s, trial time of the error samples
    abs_error: np.ndarray    # rad
    t_model: np.ndarray | None
    k_w: np.ndarray | None   # N m/rad


def _between(t: np.ndarray, t0: float, t1: float) -> slice:
    return slice(int(np.searchsorted(t, t0 - 1e-9)), int(np.searchsorted(t, t1 - 1e-9)))


def read_member_trials(path: str | Path) -> tuple[list[MemberTrial], dict]:
    """Every complete trial of one recording, per participant, and the recording's protocol metadata."""
    from hicdev.recording.reader import read_channels

    topics = [TARGET_TOPIC, ENCODERS_TOPIC, model_topic(1), model_topic(2)]
    try:  # the raw CAN frames, the bulk of the file, are skipped
        rec = read_channels(str(path), topics, {TARGET_TOPIC: ["theta_t"], ENCODERS_TOPIC: ["theta1", "theta2"],
                                                model_topic(1): ["k_w"], model_topic(2): ["k_w"]})
    except (OSError, ValueError) as exc:
        raise TrackingError(f"{path}: cannot read the recording: {exc}") from None
    md = rec.metadata.get("protocol") or {}
    if md.get("kind") != "dyadic":
        raise TrackingError(f"{path}: not a dyadic tracking session (no dyadic 'protocol' metadata; record one with "
                            "'hicdev run dyadic_tracking --rig rigs/wrist-dyad.toml')")
    for topic in (TARGET_TOPIC, ENCODERS_TOPIC):
        if topic not in rec.channels:
            raise TrackingError(f"{path}: the recording has no {topic} channel")
    tgt, enc = rec.channels[TARGET_TOPIC], rec.channels[ENCODERS_TOPIC]
    models = {i: rec.channels.get(model_topic(i)) for i in (1, 2)}
    ends = {e["trial"]: e for e in rec.events if e["kind"] == "trial_end"}
    out = []
    for ev in rec.events:
        if ev["kind"] != "trial_start":
            continue
        end = ends.get(ev["trial"])
        if end is None or not end.get("complete"):
            continue
        t0, t1 = ev["t"], end["t"]
        s = _between(tgt["t"], t0, t1)
        tt, theta_t = tgt["t"][s], tgt["theta_t"][s]
        idx = np.searchsorted(enc["t"], tt - 1e-9)
        if len(tt) == 0 or idx[-1] >= len(enc["t"]) or np.max(np.abs(enc["t"][idx] - tt)) > 1e-7:
            raise TrackingError(f"{path}: trial {ev['trial']}: target and encoder samples do not line up")
        for i in (1, 2):
            err = np.abs(theta_t - enc[f"theta{i}"][idx])
            m = models[i]
            t_m = k_w = None
            if m is not None:
                sm = _between(m["t"], t0, t1)
                t_m, k_w = m["t"][sm] - t0, m["k_w"][sm]
            out.append(MemberTrial(str(path), int(ev["trial"]), i, ev[f"condition{i}"], tt - t0, err, t_m, k_w))
    return out, md


def _stack(curves: list[np.ndarray], times: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Trials of one condition on their common trial time (the shortest trial's samples)."""
    n = min(len(c) for c in curves)
    return times[0][:n], np.vstack([c[:n] for c in curves])


def summarize(trials: list[MemberTrial], steady_from: float = STEADY_FROM) -> dict:
    """Per condition: abs_error_deg, k_w_mean (t > steady_from), k_w_max (of the temporal mean), curves."""
    out = {}
    for cond in CONDITIONS:
        mine = [m for m in trials if m.condition == cond]
        if not mine:
            continue
        t, err = _stack([m.abs_error for m in mine], [m.t for m in mine])
        late = t > steady_from
        if not late.any():
            raise TrackingError(f"no samples after t = {steady_from:g} s in trials of {t[-1]:.3g} s; "
                                "give a smaller --from")
        res = {"abs_error_deg": float(np.degrees(err[:, late].mean())), "trials": len(mine),
               "abs_error_deg_per_trial": [float(np.degrees(e[late].mean())) for e in err],
               "curve_t": t, "abs_error_curve_deg": np.degrees(err.mean(axis=0)),
               "k_w_mean": None, "k_w_max": None}
        if all(m.k_w is not None and len(m.k_w) for m in mine):
            tm, kw = _stack([m.k_w for m in mine], [m.t_model for m in mine])
            mean_curve = kw.mean(axis=0)
            res.update(k_w_mean=float(kw[:, tm > steady_from].mean()), k_w_max=float(mean_curve.max()),
                       k_w_curve_t=tm, k_w_curve=mean_curve)
        out[cond] = res
    return out


def analyze(paths: Sequence[str | Path], steady_from: float = STEADY_FROM) -> tuple[dict, dict]:
    """(the JSON-able result, the conditions with their curves) of the recordings ``paths`` pooled."""
    trials, models = [], set()
    for p in paths:
        got, md = read_member_trials(p)
        trials += got
        models.add(md.get("interaction_model"))
    if not trials:
        raise TrackingError(f"{', '.join(map(str, paths))}: no complete trial recorded")
    conds = summarize(trials, steady_from)
    res = {"interaction_model": models.pop() if len(models) == 1 else sorted(map(str, models)),
           "sessions": [str(p) for p in paths], "steady_from_s": steady_from,
           "conditions": {k: {key: v[key] for key in ("abs_error_deg", "k_w_mean", "k_w_max", "trials")}
                          for k, v in conds.items()}}
    return res, conds


def analyze_paths(paths: Sequence[str | Path], steady_from: float = STEADY_FROM) -> dict:
    """The JSON-able result of the recordings ``paths`` pooled (without the curves)."""
    return analyze(paths, steady_from)[0]


# -- plots (Figs. 5.3-5.5, 5.11-5.16 in style) ----------------------------------
COLORS = {"CC": "tab:blue", "CN": "tab:green", "NC": "tab:orange", "NN": "tab:red", "S1": "0.3", "S2": "0.6"}


def write_plots(conds: dict, folder: str | Path, title: str = "") -> list[Path]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []

    def save(fig, name):
        FigureCanvasAgg(fig)
        fig.tight_layout()
        p = folder / name
        fig.savefig(p, dpi=110)
        paths.append(p)

    def curves(key_t, key_y, ylabel, name):
        if not any(v.get(key_y) is not None for v in conds.values()):
            return
        fig = Figure(figsize=(7, 4))
        ax = fig.add_subplot()
        for c, v in conds.items():
            if v.get(key_y) is not None:
                ax.plot(v[key_t], v[key_y], color=COLORS[c], label=f"{c} ({v['trials']})", lw=1)
        ax.set_xlabel("trial time (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.legend(fontsize=8)
        save(fig, name)

    def bars(key, ylabel, name):
        have = [c for c in CONDITIONS if c in conds and conds[c].get(key) is not None]
        if not have:
            return
        fig = Figure(figsize=(6, 4))
        ax = fig.add_subplot()
        ax.bar(have, [conds[c][key] for c in have], color=[COLORS[c] for c in have])
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        save(fig, name)

    curves("curve_t", "abs_error_curve_deg", "temporal mean |e_theta| (deg)", "abs_error_time.png")   # Fig. 5.3
    bars("abs_error_deg", "mean |e_theta|, t > 10 s (deg)", "abs_error.png")                        # Fig. 5.4
    fig = Figure(figsize=(7, 4))                                                                     # Fig. 5.5
    ax = fig.add_subplot()
    for c, v in conds.items():
        per = v["abs_error_deg_per_trial"]
        ax.plot(range(1, len(per) + 1), per, "o-", color=COLORS[c], ms=3, lw=1, label=c)
    ax.set_xlabel("trial of the condition (member-trials in recorded order)")
    ax.set_ylabel("mean |e_theta|, t > 10 s (deg)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    save(fig, "abs_error_trials.png")
    curves("k_w_curve_t", "k_w_curve", "temporal mean k_w (N m/rad)", "k_w_time.png")               # Figs. 5.11-5.14
    bars("k_w_mean", "mean k_w, t > 10 s (N m/rad)", "k_w.png")                                      # Figs. 5.15-5.16
    return paths


@click.command("tracking")
@click.argument("sessions", nargs=-1, required=True, metavar="SESSION...")
@click.option("--json", "as_json", is_flag=True, help="print only the JSON object of the results")
@click.option("--report", "report_dir", type=click.Path(file_okay=False), default=None,
              help="folder for the plots (temporal means and condition means of |e_theta| and k_w)")
@click.option("--from", "steady_from", type=float, default=STEADY_FROM, show_default=True,
              help="means over trial time t > this (s)")
def analyze_tracking(sessions: tuple[str, ...], as_json: bool, report_dir: str | None, steady_from: float) -> None:
    """Tracking error and k_w per participant-specific condition of dyadic wrist-rig recordings (5.4.4).

    SESSION: the recordings of 'hicdev run dyadic_tracking --rig ...' (the parts of a resumed session,
    or several sessions to pool).
    """
    if not (math.isfinite(steady_from) and steady_from >= 0):
        raise click.ClickException(f"--from: a trial time >= 0 s, got {steady_from}")
    try:
        res, conds = analyze(sessions, steady_from)
    except TrackingError as exc:
        raise click.ClickException(str(exc)) from None
    if report_dir is not None:
        written = write_plots(conds, report_dir, f"interaction model {res['interaction_model']}")
        if not as_json:
            click.echo(f"plots: {', '.join(str(p) for p in written)}", err=True)
    if as_json:
        click.echo(json.dumps(res, indent=1))
        return
    click.echo(f"interaction model {res['interaction_model']}, {len(sessions)} recording(s), means over t > "
               f"{steady_from:g} s")
    for c, v in res["conditions"].items():
        kw = "k_w -" if v["k_w_mean"] is None else f"k_w mean {v['k_w_mean']:.2f}, max {v['k_w_max']:.2f} N m/rad"
        click.echo(f"  {c}: |e| {v['abs_error_deg']:.3f} deg, {kw} ({v['trials']} member-trials)")
