"""``hicdev analyze bayesian``: the chapter-3 analyses of a set of trajectory-following sessions.

Which session feeds which analysis:

- sessions with ground truth (the emulated arm) and fewer than 15 repetitions: the simulation
  study (3.5.3-3.5.4), labelled ``high`` or ``low`` by the arm's alpha_K (nearer 16800 or
  3360 N/m, section 3.5.2); the intention inference on the ``high`` one;
- sessions with at least 15 repetitions: the experiment analysis (3.6.4), their SMSE curves
  pooled (one curve per validation repetition and random order, as the thesis averages).

The JSON keeps the issue's shape: ``simulation.{x,t}.{high,low}``, ``intention`` (gamma = t,
high EMV set at the top, both gammas and EMV sets under ``by_gamma``), ``experiment``.
Plots (``--report DIR``) are drawn with matplotlib's Agg canvas.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from threadpoolctl import threadpool_limits

from . import study
from .sessions import TrackingSession, read_tracking_session

ALPHA_K = {"high": 16800.0, "low": 3360.0}
EXPERIMENT_REPETITIONS = 15


def stiffness_label(s: TrackingSession) -> str:
    return min(ALPHA_K, key=lambda k: abs(np.log(s.alpha_k / ALPHA_K[k])))


def analyze(paths, *, report_dir=None, repeats: int = 100, seed: int = 0, tell=None) -> dict:
    """All analyses the given sessions allow; returns the JSON object (and writes plots).

    ``tell(notes)`` hears what the sessions' reader must know (truncated files, incomplete sessions).
    """
    sessions = [read_tracking_session(p) for p in paths]
    if tell is not None:
        tell([n for s in sessions for n in s.notes])
    sim: dict[str, TrackingSession] = {}
    exp: list[TrackingSession] = []
    for s in sessions:
        if len(s.repetitions) >= EXPERIMENT_REPETITIONS:
            exp.append(s)
        elif s.has_truth and s.alpha_k:
            label = stiffness_label(s)
            if label in sim:
                raise ValueError(f"two {label}-stiffness simulation sessions: {sim[label].path} and {s.path}")
            sim[label] = s
        else:
            raise ValueError(f"{s.path}: {len(s.repetitions)} repetitions and no ground truth: neither a "
                             f"simulation session (emulated arm) nor an experiment ({EXPERIMENT_REPETITIONS} "
                             "repetitions)")
    out: dict = {}
    # BLAS threads fight each other on a shared machine; one thread is many times faster there
    with threadpool_limits(1):
        if sim:
            out["simulation"] = {g: {label: study.simulation_grid(s, g, seed=seed) for label, s in sim.items()}
                                 for g in study.SIM}
            for g in out["simulation"].values():
                for grid in g.values():
                    if "true_d" in grid:
                        grid["near_truth"] = study.near_truth(grid)
        intent = {}
        if "high" in sim:
            intent = {g: study.intention(sim["high"], g, seed=seed) for g in study.SIM}
            out["intention"] = _intention_json(intent)
        experiment = _experiment(exp, repeats, seed) if exp else None
        if experiment is not None:
            out["experiment"] = experiment
    if report_dir is not None:
        write_plots(Path(report_dir), out, intent, sim.get("high"))
    return out


def _intention_json(intent: dict) -> dict:
    top = intent["t"]
    by = {g: {k: ({kk: vv for kk, vv in v.items() if kk not in ("xd", "sd")} if isinstance(v, dict) else v)
              for k, v in r.items() if k not in ("t", "x", "true_xd")} for g, r in intent.items()}
    return {"gamma": "t", "emv": "high", "rms_xd_error_m": top["high"].get("rms_xd_error_m"),
            "rms_x_error_m": top.get("rms_x_error_m"), "by_gamma": by}


def _experiment(sessions: list[TrackingSession], repeats: int, seed: int) -> dict:
    parts = [study.experiment(s, repeats=repeats, seed=seed + i) for i, s in enumerate(sessions)]
    out = {"h": parts[0]["h"], "repeats": repeats, "sessions": len(parts)}
    for scen in ("identical", "different"):
        # pooled mean and SD over every curve of every session (equal numbers of curves each)
        means = np.array([p[scen]["mean"] for p in parts])
        sds = np.array([p[scen]["sd"] for p in parts])
        mean = means.mean(0)
        sd = np.sqrt(np.mean(sds**2 + means**2, 0) - mean**2)
        out[scen] = {"mean": mean.tolist(), "sd": sd.tolist(),
                     "candidates": [p[scen]["candidates"] for p in parts],
                     "references": {k: float(np.mean([p[scen]["references"][k] for p in parts]))
                                    for k in parts[0][scen]["references"]}}
    return out


# ----------------------------------------------------------------------------- text and plots


def format_text(res: dict) -> str:
    lines = []
    for g, by in res.get("simulation", {}).items():
        for label, grid in by.items():
            sm, ml = np.array(grid["smse"]), np.array(grid["msll"])
            i, j = np.unravel_index(np.argmin(sm), sm.shape)
            lines.append(f"simulation gamma={g} {label} stiffness: naive SMSE {grid['naive_smse']:.4f} "
                         f"MSLL {grid['naive_msll']:.3f}; Bayesian SMSE {sm.min():.4f}..{sm.max():.4f} "
                         f"(best mu_d {grid['mu_d'][i]:g}, mu_k {grid['mu_k'][j]:g}), MSLL "
                         f"{ml.min():.3f}..{ml.max():.3f}")
            nt = grid.get("near_truth")
            if nt:
                lines.append(f"  true x1 d {grid['true_d']:.2f} N s/m, k {grid['true_k']:.1f} N/m; {nt['cells']} "
                             f"cells within 30 %: SMSE <= {nt['smse_max']:.4f} (below naive: "
                             f"{nt['smse_below_naive']}), MSLL <= {nt['msll_max']:.3f} (below naive: "
                             f"{nt['msll_below_naive']})")
    it = res.get("intention")
    if it:
        for g, r in it["by_gamma"].items():
            for name in ("low", "high"):
                e = r[name].get("rms_xd_error_m")
                lines.append(f"intention gamma={g} {name} EMVs (mu_d {r[name]['mu_d']:g}, mu_k {r[name]['mu_k']:g}): "
                             f"RMS |x_d inferred - x_d true| {1e3 * e:.3f} mm vs |x - x_d true| "
                             f"{1e3 * r['rms_x_error_m']:.3f} mm, mean SD {1e3 * r[name]['mean_sd_m']:.3f} mm"
                             if e is not None else f"intention gamma={g} {name}: no ground truth")
    ex = res.get("experiment")
    if ex:
        for scen in ("identical", "different"):
            m = ex[scen]["mean"]
            lines.append(f"experiment {scen} regions: mean SMSE h=2 {m[0]:.4f}, h=10 {m[8]:.4f}, "
                         f"h=50 {m[-1]:.4f} ({ex['repeats']} repeats x 5 validation repetitions x "
                         f"{ex['sessions']} session(s))")
            r = ex[scen]["references"]
            lines.append(f"  every candidate: SMSE {r['smse_all_candidates']:.4f}; naive GP {r['smse_naive']:.4f}; "
                         f"rig admittance law {r['smse_admittance']:.4f}")
    return "\n".join(lines) + "\n"


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def write_plots(folder: Path, res: dict, intent: dict, high: TrackingSession | None) -> list[Path]:
    out = []
    for g, by in res.get("simulation", {}).items():
        for label, grid in by.items():
            out.append(_plot_grid(folder / f"simulation_{g}_{label}.png", grid, f"gamma = {g}, {label} stiffness"))
    for g, r in intent.items():
        out.append(_plot_intention(folder / f"intention_{g}.png", r, g))
    if "experiment" in res:
        out.append(_plot_experiment(folder / "experiment_smse.png", res["experiment"]))
    return out


def _plot_grid(path: Path, grid: dict, title: str) -> Path:
    fig = Figure(figsize=(10, 4))
    for ax, key in zip(fig.subplots(1, 2), ("smse", "msll")):
        z = np.array(grid[key])
        mesh = ax.pcolormesh(grid["mu_k"], grid["mu_d"], z, shading="nearest")
        fig.colorbar(mesh, ax=ax)
        if "true_d" in grid:  # the arm's mean x1 impedance, the thesis' red lines
            ax.axhline(grid["true_d"], color="red")
            ax.axvline(grid["true_k"], color="red")
        ax.set_xlabel("mu_k [N/m]")
        ax.set_ylabel("mu_d [N s/m]")
        ax.set_title(f"{key.upper()} (naive GP {grid['naive_' + key]:.3g})")
    fig.suptitle(title)
    return _save(fig, path)


def _plot_intention(path: Path, r: dict, gamma: str) -> Path:
    """Left: the paths in the plane; right: x1 against the true x_d,1 over time, inferred +- 5 SD."""
    fig = Figure(figsize=(11, 4.5))
    ax_xy, ax_t = fig.subplots(1, 2)
    x, t = np.array(r["x"]), np.array(r["t"])
    ref = np.array(r["true_xd"]) if "true_xd" in r else x  # without truth: relative to the measured x
    ref_name = "true x_d,1" if "true_xd" in r else "x1"
    ax_xy.plot(x[:, 0], x[:, 1], color="0.6", lw=1, label="measured x")
    if "true_xd" in r:
        ax_xy.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="true x_d")
        ax_t.plot(t, 1e3 * (x[:, 0] - ref[:, 0]), color="0.6", lw=1, label="measured x1")
    for name, color in (("low", "tab:orange"), ("high", "tab:blue")):
        m, sd = np.array(r[name]["xd"]), np.array(r[name]["sd"])
        ax_xy.plot(m[:, 0], m[:, 1], color=color, lw=1, label=f"inferred x_d ({name} EMVs)")
        e = 1e3 * (m[:, 0] - ref[:, 0])
        ax_t.plot(t, e, color=color, lw=1, label=f"inferred x_d,1, {name} EMVs (+- 5 SD)")
        ax_t.fill_between(t, e - 5e3 * sd[:, 0], e + 5e3 * sd[:, 0], color=color, alpha=0.2)
    ax_xy.set_aspect("equal")
    ax_xy.set_xlabel("x1 [m]")
    ax_xy.set_ylabel("x2 [m]")
    ax_xy.legend(fontsize=7)
    ax_t.axhline(0.0, color="k", lw=0.5)
    ax_t.set_xlabel("t [s]")
    ax_t.set_ylabel(f"minus {ref_name} [mm]")
    ax_t.legend(fontsize=7)
    fig.suptitle(f"inferred desired trajectory, gamma = {gamma}, high-stiffness arm")
    return _save(fig, path)


def _plot_experiment(path: Path, ex: dict) -> Path:
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for scen, color in (("identical", "tab:blue"), ("different", "tab:red")):
        m, sd = np.array(ex[scen]["mean"]), np.array(ex[scen]["sd"])
        ax.errorbar(ex["h"], m, yerr=sd, color=color, capsize=2, lw=1, label=f"{scen} regions (+- 1 SD)")
    ax.set_yscale("log")
    ax.set_xlabel("training points h")
    ax.set_ylabel("SMSE")
    ax.legend()
    return _save(fig, path)
