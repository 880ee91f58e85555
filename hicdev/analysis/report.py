"""The impedance analysis of a static and a dynamic session (``hicdev analyze impedance``).

:func:`analyze_sessions` runs chapter 4 on two sessions read by
:func:`~hicdev.analysis.recordings.read_session`:

1. the high-pass cut-offs from the jerk ESDs of the dynamic session (all trials);
2. the static estimate of pi (T_est = 400 ms, one fit over all perturbed trials; FJI with
   the static session's own cut-offs, GOM, ERD), u_ext from the force sensor (admittance
   off);
3. the dynamic estimate of D_q, K_q (T_est = 115 ms, windows of 20 perturbed trials moved
   trial by trial) with each method's pi, u_ext from the force sensor with the rendered
   admittance's increments for the unperturbed force (``DYNAMIC_FORCE_SOURCE``; eq. 4.12
   alone is off by the loop's lag, fji.Interaction); both forces moved onto the positions'
   time base by the recording's ``force_lag_s``;
4. with ground truth (emulated rig): NRMSEs of the variational dynamics against the twins
   (Table 4.1), NAEs of pi, D_q, K_q (Table 4.3), and a reference fit of the true
   variational dynamics (perturbed minus twin) with the same estimator: the check that the
   twins and the trials are consistent, and the floor of what any isolation can reach.

:func:`format_tables` prints the thesis' tables; :func:`report_json` is the ``--json``
object of issue 4 (``impedance.report_dict``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import metrics
from .fji import Interaction, JerkESD, as_arm, segment, trial_signals, variational_dynamics
from .impedance import (
    METHODS, DynamicResult, NormalEquations, StaticResult, analyze_dynamic, analyze_static, fit_impedance,
    report_dict, session_cutoffs,
)
from .plots import write_report_plots
from .recordings import SessionData, arm_lengths_of

T_EST_STATIC = 0.400
T_EST_DYNAMIC = 0.115
WINDOW = 20
#: u_ext of the dynamic task: the force sensor, with the increments of the rendered admittance
#: for the unperturbed force (fji.Interaction explains why not eq. 4.12 on its own). The hand
#: feels M_adm x'' + D_adm x': hicdev's admittance (controllers/admittance.py) adds M_handle x''
#: to the sensor force, so the handle's inertia is not rendered on top.
DYNAMIC_FORCE_SOURCE = "sensor"
#: Table 4.1 (simulation): averaged NRMSEs of FJI, %; Table 4.3 is quoted in docs/chapter4.md
THESIS_NRMSE_FJI = {"dx": 1.33, "dv": 1.60, "da": 0.71, "du": 3.04}


@dataclass(frozen=True, eq=False)
class TruthFit:
    """The estimator on the true variational dynamics (perturbed minus twin)."""

    pi: np.ndarray | None           # static fit of pi (None without static twins)
    D_q: np.ndarray                 # mean over windows, pi fixed to the true pi
    K_q: np.ndarray
    nae_D: np.ndarray
    nae_K: np.ndarray


@dataclass(frozen=True, eq=False)
class ImpedanceReport:
    static: StaticResult
    dynamic: DynamicResult
    esd: JerkESD
    cutoff_hz: np.ndarray
    arm: tuple[float, float]
    positions: list[tuple[float, float]]
    true_pi: np.ndarray | None
    true_D: np.ndarray | None       # mean over perturbed trials
    true_K: np.ndarray | None
    truth_fit: TruthFit | None
    static_session: SessionData
    dynamic_session: SessionData


def _diag(values: Sequence[float]) -> np.ndarray:
    return np.asarray(values, dtype=float)


def analyze_sessions(static: SessionData, dynamic: SessionData, *, arm_lengths: Sequence[float] | None = None,
                     methods: Sequence[str] = METHODS, window: int = WINDOW, report_dir: str | Path | None = None
                     ) -> ImpedanceReport:
    """Chapter 4 on a static and a dynamic session; ``report_dir`` also writes the PNG plots."""
    if static.task != "static":
        raise ValueError(f"{static.paths[0]}: expected a static posture session, got a {static.task} one")
    if dynamic.task != "dynamic":
        raise ValueError(f"{dynamic.paths[0]}: expected a dynamic reaching session, got a {dynamic.task} one")
    arm = tuple(arm_lengths) if arm_lengths is not None else arm_lengths_of(dynamic, static)
    if arm is None:
        raise ValueError("the recordings carry no participant arm lengths (no ground truth): give them "
                         "(--arm-lengths L1 L2, metres)")
    adm = dynamic.admittance
    m_adm, d_adm = _diag(adm["mass"]), _diag(adm["damping"])
    m_h_static = _diag(static.admittance["handle_mass"])
    cutoffs, esd = session_cutoffs(dynamic.trials)  # jerks only
    true_pi = None
    if static.truth and "pi" in static.truth:
        true_pi = np.asarray(static.truth["pi"], dtype=float)
    # The static task's own ESDs (held posture vs. perturbed stretch) place its FJI cut-off; one
    # fit of pi, D, K over all 100 trials, as the thesis does (4.5.2).
    st = analyze_static(static.trials, arm, m_h_static, force_source="measured", force_lag_s=static.force_lag_s,
                        T_est=T_EST_STATIC, methods=methods, true_pi=true_pi)
    n_p = len(dynamic.perturbed)
    dy = analyze_dynamic(dynamic.trials, st.pi_by_method(), arm, m_adm, d_adm, _diag(adm["handle_mass"]),
                         force_source=DYNAMIC_FORCE_SOURCE, force_lag_s=dynamic.force_lag_s, T_est=T_EST_DYNAMIC,
                         window=min(window, n_p), methods=methods, cutoff_hz=cutoffs,
                         true_D=dynamic.true_D, true_K=dynamic.true_K)
    truth_fit = None
    if dynamic.has_twins and dynamic.true_D is not None and true_pi is not None:
        truth_fit = _truth_fit(static, dynamic, arm, true_pi, min(window, n_p))
    rep = ImpedanceReport(st, dy, esd, cutoffs, arm, static.positions or [(0.0, 0.45)], true_pi,
                          None if dynamic.true_D is None else dynamic.true_D.mean(axis=0),
                          None if dynamic.true_K is None else dynamic.true_K.mean(axis=0),
                          truth_fit, static, dynamic)
    if report_dir is not None:
        write_report_plots(report_dir, esd, cutoffs, st.pi, dy.D_q, dy.K_q, arm, rep.positions)
    return rep


def _true_variationals(session: SessionData, interaction: Interaction, arm, T_est: float):
    fs = 1.0 / float(np.median(np.diff(session.trials[0].t)))
    h = int(round(T_est * fs)) + 1
    out = []
    for trial in session.perturbed:
        meas = segment(trial_signals(trial, fs, interaction), trial.onset, h)
        star = segment(trial_signals(trial.twin, fs, interaction), trial.onset, h)
        out.append(variational_dynamics(meas, star, as_arm(arm)))
    return out


def _truth_fit(static: SessionData, dynamic: SessionData, arm, true_pi: np.ndarray, window: int) -> TruthFit:
    adm = dynamic.admittance
    inter = Interaction(_diag(adm["handle_mass"]), _diag(adm["mass"]), _diag(adm["damping"]),
                        DYNAMIC_FORCE_SOURCE, dynamic.force_lag_s)
    parts = [NormalEquations.from_variational(v) for v in _true_variationals(dynamic, inter, arm, T_EST_DYNAMIC)]
    fits = [fit_impedance(NormalEquations.total(parts[w:w + window]), true_pi) for w in range(len(parts) - window + 1)]
    d = np.array([f.D for f in fits])
    k = np.array([f.K for f in fits])
    td, tk = dynamic.true_D, dynamic.true_K
    nae_d = np.mean([metrics.window_nae(td[w:w + window], d[w])
                     for w in range(len(fits))], axis=0) * 100.0
    nae_k = np.mean([metrics.window_nae(tk[w:w + window], k[w])
                     for w in range(len(fits))], axis=0) * 100.0
    pi = None
    if static.has_twins:
        s_inter = Interaction(_diag(static.admittance["handle_mass"]), source="measured",
                              force_lag_s=static.force_lag_s)
        s_parts = [NormalEquations.from_variational(v)
                   for v in _true_variationals(static, s_inter, arm, T_EST_STATIC)]
        pi = fit_impedance(NormalEquations.total(s_parts)).pi
    return TruthFit(pi, d.mean(0), k.mean(0), nae_d, nae_k)


def report_json(rep: ImpedanceReport) -> dict:
    """The ``--json`` object of issue 4."""
    return report_dict(rep.static, rep.dynamic)


# ----------------------------------------------------------------------------- tables


def _row(label: str, values, fmt: str = "{:9.4f}", width: int = 10) -> str:
    return f"{label:<{width}}" + "".join(fmt.format(v) for v in values)


def _pm(mean, sd) -> str:
    return f"{mean:6.2f} ± {sd:5.2f}"


def format_tables(rep: ImpedanceReport) -> str:
    st, dy = rep.static, rep.dynamic
    lines = [f"static session {rep.static_session.session_id[:8]} ({len(rep.static_session.trials)} trials, "
             f"{st.n_perturbed} perturbed); dynamic session {rep.dynamic_session.session_id[:8]} "
             f"({len(rep.dynamic_session.trials)} trials, {dy.n_perturbed} perturbed); arm l1 = {rep.arm[0]} m, "
             f"l2 = {rep.arm[1]} m", ""]
    c = rep.cutoff_hz
    lines += ["High-pass cut-offs f_c,HP [Hz] (Fig. 4.5)", f"  x1 {c[0]:.2f}   x2 {c[1]:.2f}", ""]
    lines.append(f"Base inertial parameters pi [kg m^2] (static task, T_est = {T_EST_STATIC * 1e3:.0f} ms)")
    lines.append(_row("", ["pi1", "pi2", "pi3"], "{:>9}"))
    if rep.true_pi is not None:
        lines.append(_row("truth", rep.true_pi))
    if rep.truth_fit is not None and rep.truth_fit.pi is not None:
        lines.append(_row("twin fit", rep.truth_fit.pi))
    for name, m in st.methods.items():
        lines.append(_row(name, m.pi))
    lines.append("")
    for key, unit in (("D_q", "N m s/rad"), ("K_q", "N m/rad")):
        lines.append(f"Joint {'damping' if key == 'D_q' else 'stiffness'} {key} [{unit}] (dynamic task, "
                     f"T_est = {T_EST_DYNAMIC * 1e3:.0f} ms, mean ± SD over {len(dy.primary.fits)} windows)")
        lines.append(_row("", ["11", "12", "21", "22"], "{:>16}"))
        truth = rep.true_D if key == "D_q" else rep.true_K
        if truth is not None:
            lines.append(_row("truth", truth.ravel(), "{:16.3f}"))
        if rep.truth_fit is not None:
            tf = rep.truth_fit.D_q if key == "D_q" else rep.truth_fit.K_q
            lines.append(_row("twin fit", tf.ravel(), "{:16.3f}"))
        for name, m in dy.methods.items():
            mean, sd = (m.D_q, m.D_sd) if key == "D_q" else (m.K_q, m.K_sd)
            lines.append(f"{name:<10}" + "".join(f"{_pm(a, b):>16}" for a, b in zip(mean.ravel(), sd.ravel())))
        lines.append("")
    if dy.primary.nrmse_percent is not None:
        lines.append(f"NRMSE of the variational dynamics [%] averaged over [0, T_est] (Table 4.1; mean ± SD "
                     f"over {dy.n_perturbed} perturbed trials)")
        lines.append(_row("", ["dx", "dv", "da", "du_ext"], "{:>16}"))
        lines.append(_row("thesis FJI", THESIS_NRMSE_FJI.values(), "{:16.2f}"))
        for name, m in dy.methods.items():
            lines.append(f"{name:<10}" + "".join(f"{_pm(*m.nrmse_percent[k]):>16}" for k in ("dx", "dv", "da", "du")))
        lines.append("")
    if dy.primary.nae_percent is not None or st.primary.nae_percent is not None:
        lines.append("NAE of the estimates [%] (Table 4.3; D, K: mean over windows)")
        lines.append(_row("", ["pi1", "pi2", "pi3", "D11", "D12", "D21", "D22", "K11", "K12", "K21", "K22"],
                          "{:>8}"))
        if rep.truth_fit is not None:
            pi_part = [np.nan] * 3
            if rep.truth_fit.pi is not None and rep.true_pi is not None:
                pi_part = list(100.0 * metrics.nae(rep.true_pi, rep.truth_fit.pi))
            lines.append(_row("twin fit", [*pi_part, *rep.truth_fit.nae_D.ravel(), *rep.truth_fit.nae_K.ravel()],
                              "{:8.2f}"))
        for name in dy.methods:
            pi_nae = st.methods[name].nae_percent["pi"] if name in st.methods and st.methods[name].nae_percent \
                else [np.nan] * 3
            nae = dy.methods[name].nae_percent or {}
            dn = np.asarray(nae["D"][0]).ravel() if "D" in nae else [np.nan] * 4
            kn = np.asarray(nae["K"][0]).ravel() if "K" in nae else [np.nan] * 4
            lines.append(_row(name, [*pi_nae, *dn, *kn], "{:8.2f}"))
        lines.append("")
    if dy.primary.rss is not None:
        lines.append("Variational torque fit on the twins (eqs. 4.29-4.31, mean over windows)")
        lines.append(_row("", ["RSS", "AIC", "BIC"], "{:>14}"))
        for name, m in dy.methods.items():
            lines.append(_row(name, [m.rss, m.aic, m.bic], "{:14.4g}"))
    return "\n".join(lines).rstrip() + "\n"


__all__ = ["ImpedanceReport", "TruthFit", "analyze_sessions", "format_tables", "report_json"]
