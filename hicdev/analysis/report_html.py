"""The HTML report of ``hicdev analyze impedance --report DIR`` (tables, figures, provenance).

Written with :class:`~hicdev.analysis.html.HtmlReport`: ``index.html``, each table as
CSV and all of them in ``tables.json``, and the figures as PNG:

- ``jerk_esd.png`` (Fig. 4.5b) and ``nrmse_time.png`` (Fig. 4.6, NRMSE over the time
  since the perturbation onset; needs twins), side by side in one section;
- ``endpoint_ellipses.png`` (Fig. 4.10): the truth (black, solid) and each method's
  estimate (coloured, dashed) at the static postures.
"""

from __future__ import annotations

import platform
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from . import metrics
from .html import HtmlReport
from .plots import plot_ellipses, plot_jerk_esd, plot_nrmse_time
from .report import T_EST_DYNAMIC, T_EST_STATIC, THESIS_NRMSE_FJI, ImpedanceReport

ELEMENTS = ("11", "12", "21", "22")
AIC_NOTE = ("RSS (eq. 4.31): squared residuals of the fitted variational joint torque (the method's pi, D_q, K_q) "
            "against the true variational torque (perturbed trial minus its twin) over [0, T_est] of every "
            "trial of a window, averaged over the 2 joints; AIC = 2 p + h ln(RSS) (eq. 4.29) and "
            "BIC = ln(h) p + h ln(RSS) (eq. 4.30), p the fit's parameters and h the points per joint; "
            "each the mean over the windows. Lower is better; only differences between methods mean anything.")


def analysis_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("hicdev", "numpy", "scipy", "matplotlib"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _nan3() -> list[float]:
    return [float("nan")] * 3


def write_html_report(rep: ImpedanceReport, folder: str | Path, command: str) -> Path:
    """Write the report into ``folder``; returns the path of index.html."""
    folder = Path(folder)
    st, dy = rep.static, rep.dynamic
    ss, ds = rep.static_session, rep.dynamic_session
    page = HtmlReport("Impedance analysis (chapter 4): feedback jerk isolation, GOM, ERD")
    page.paragraph(f"Static session {ss.session_id[:8]} ({ss.protocol}, {len(ss.trials)} trials, {st.n_perturbed} "
                   f"perturbed); dynamic session {ds.session_id[:8]} ({ds.protocol}, {len(ds.trials)} trials, "
                   f"{dy.n_perturbed} perturbed); arm l1 = {rep.arm[0]} m, l2 = {rep.arm[1]} m.")

    page.section("High-pass cut-offs (Fig. 4.5)")
    page.table("cutoffs", "High-pass cut-offs of FJI from the jerk ESDs of the dynamic session",
               ["axis", "f_c,HP [Hz]"], [["x1", float(rep.cutoff_hz[0])], ["x2", float(rep.cutoff_hz[1])]])

    page.section("Base inertial parameters (static task)")
    rows = []
    if rep.true_pi is not None:
        rows.append(["truth", *map(float, rep.true_pi)])
    if rep.truth_fit is not None and rep.truth_fit.pi is not None:
        rows.append(["twin fit", *map(float, rep.truth_fit.pi)])
    rows += [[name, *map(float, m.pi)] for name, m in st.methods.items()]
    page.table("pi", f"Base inertial parameters pi (T_est = {T_EST_STATIC * 1e3:.0f} ms, one fit over all perturbed "
               "trials); twin fit: the estimator on the true variational dynamics",
               ["", "pi1 [kg m^2]", "pi2 [kg m^2]", "pi3 [kg m^2]"], rows)

    page.section("Joint impedance (dynamic task)")
    for key, unit, label in (("D_q", "N m s/rad", "damping"), ("K_q", "N m/rad", "stiffness")):
        cols = [""] + [c for e in ELEMENTS for c in (f"{key[0]}{e} [{unit}]", f"SD {key[0]}{e} [{unit}]")]
        rows = []
        truth = rep.true_D if key == "D_q" else rep.true_K
        if truth is not None:
            rows.append(["truth (mean over trials)", *[v for x in truth.ravel() for v in (float(x), None)]])
        if rep.truth_fit is not None:
            tf = rep.truth_fit.D_q if key == "D_q" else rep.truth_fit.K_q
            rows.append(["twin fit", *[v for x in tf.ravel() for v in (float(x), None)]])
        for name, m in dy.methods.items():
            mean, sd = (m.D_q, m.D_sd) if key == "D_q" else (m.K_q, m.K_sd)
            rows.append([name, *[float(v) for pair in zip(mean.ravel(), sd.ravel()) for v in pair]])
        page.table(key, f"Joint {label} {key} (T_est = {T_EST_DYNAMIC * 1e3:.0f} ms; mean and SD over "
                   f"{len(dy.primary.fits)} windows of trials)", cols, rows)

    if dy.primary.nrmse_percent is not None:
        page.section("Accuracy against the ground truth")
        keys = ("dx", "dv", "da", "du")
        cols = [""] + [c for k in keys for c in (f"{k} [%]", f"SD {k} [%]")]
        rows = [["thesis FJI (Table 4.1)", *[v for k in keys for v in (THESIS_NRMSE_FJI[k], None)]]]
        rows += [[name, *[float(v) for k in keys for v in m.nrmse_percent[k]]] for name, m in dy.methods.items()]
        page.table("nrmse", f"NRMSE of the variational dynamics averaged over [0, T_est] (Table 4.1; mean and SD "
                   f"over {dy.n_perturbed} perturbed trials)", cols, rows, digits=3)
    if dy.primary.nae_percent is not None or st.primary.nae_percent is not None:
        cols = ["", *[f"pi{i} [%]" for i in (1, 2, 3)], *[f"D{e} [%]" for e in ELEMENTS], *[f"K{e} [%]" for e in ELEMENTS]]
        rows = []
        if rep.truth_fit is not None:
            pi_part = _nan3()
            if rep.truth_fit.pi is not None and rep.true_pi is not None:
                pi_part = list(100.0 * metrics.nae(rep.true_pi, rep.truth_fit.pi))
            rows.append(["twin fit", *map(float, pi_part), *map(float, rep.truth_fit.nae_D.ravel()),
                         *map(float, rep.truth_fit.nae_K.ravel())])
        for name, m in dy.methods.items():
            sm = st.methods.get(name)
            pi_nae = list(sm.nae_percent["pi"]) if sm is not None and sm.nae_percent else _nan3()
            nae = m.nae_percent or {}
            dn = np.asarray(nae["D"][0]).ravel() if "D" in nae else [float("nan")] * 4
            kn = np.asarray(nae["K"][0]).ravel() if "K" in nae else [float("nan")] * 4
            rows.append([name, *map(float, pi_nae), *map(float, dn), *map(float, kn)])
        page.table("nae", "NAE of the estimates (Table 4.3; D, K: mean over windows)", cols, rows, digits=3)
    if dy.primary.rss is not None:
        page.table("fit_criteria", "Variational torque fit: RSS, AIC, BIC (eqs. 4.29-4.31)",
                   ["", "RSS [(N m)^2]", "AIC", "BIC"],
                   [[name, m.rss, m.aic, m.bic] for name, m in dy.methods.items()], note=AIC_NOTE)

    folder.mkdir(parents=True, exist_ok=True)
    page.section("Jerk ESDs and the cut-offs (Fig. 4.5b); NRMSE since the perturbation onset (Fig. 4.6)")
    plot_jerk_esd(rep.esd, rep.cutoff_hz, folder / "jerk_esd.png")
    page.figure("jerk_esd.png", "Fig. 4.5b: averaged ESDs of the jerk per axis, unperturbed (psi_UP), perturbed "
                "(psi_P) and their difference, the feedback part (psi_FB, where positive), m^2/s^4 over Hz; the "
                "dashed line is the high-pass cut-off f_c.")
    if dy.truth is not None:
        plot_nrmse_time({name: m.variational for name, m in dy.methods.items()}, dy.truth, dy.fs,
                        folder / "nrmse_time.png")
        page.figure("nrmse_time.png", "Fig. 4.6: NRMSE (eq. 4.28, %) of each method's variational position, "
                    "velocity, acceleration and external force against the true ones (perturbed minus twin), "
                    "over the time since the perturbation onset [ms]; mean over the perturbed trials, band +- 1 SD.")
    else:
        page.paragraph("Fig. 4.6 needs the twins of the emulated rig (ground truth); these recordings have none.")

    page.section("Endpoint impedance (Fig. 4.10)")
    estimates = {}
    truth_label = None
    if rep.true_pi is not None and rep.true_D is not None and rep.true_K is not None:
        truth_label = "truth"
        estimates[truth_label] = (rep.true_pi, rep.true_D, rep.true_K)
    for name, m in dy.methods.items():
        pi = st.methods[name].pi if name in st.methods else st.pi
        estimates[f"{name} estimate"] = (pi, m.D_q, m.K_q)
    plot_ellipses(estimates, rep.arm, rep.positions, folder / "endpoint_ellipses.png", truth=truth_label)
    which = ("black solid: the truth (the arm model's pi and mean D_q, K_q); dashed, one colour each: "
             if truth_label else "no ground truth in these recordings; ") + \
        ", ".join(f"{n} estimate" for n in dy.methods) + " (legend in each panel)"
    page.figure("endpoint_ellipses.png", "Fig. 4.10: endpoint inertia M_x [kg], damping D_x [N s/m] and stiffness "
                f"K_x [N/m] ellipses at the static postures ({which}); each panel's title gives its scale.")

    seeds = {"static": ss.seed or None, "dynamic": ds.seed or None}
    versions = {**analysis_versions(), **{f"recorded with {k}": v for k, v in ds.versions.items()}}
    page.provenance(command=command, seeds=seeds, versions=versions, inputs=[*ss.paths, *ds.paths])
    return page.write(folder)


__all__ = ["write_html_report"]
