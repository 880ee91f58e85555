"""The statistics of chapter 5 (section 5.4.4): the 2 x 2 repeated-measures ANOVA, subject noise x partner noise.

Input: a long table, one row per participant and condition, columns
``participant``, ``subject_noise`` ("clean"/"noisy"), ``partner_noise``
("clean"/"noisy") and the value (a participant's mean over t > 10 s of one
condition: normalised a_CA, |a_RA| or |e_theta|). Every participant must have
all four conditions once.

What is computed, all by pingouin (no statistics of our own):

- Mauchly's test of sphericity over the four conditions taken as one
  within-subject factor (``pingouin.sphericity``: chi^2 with 5 degrees of
  freedom, the thesis' chi^2(5)); in a 2 x 2 design each factor alone has two
  levels and is trivially spherical.
- The two-way repeated-measures ANOVA (``pingouin.rm_anova``): F and p of the
  subject's noise, the partner's noise and their interaction, df (1, n - 1).
- When Mauchly's test rejects sphericity (p < alpha), the Huynh-Feldt
  correction: epsilon of the four-level factor (``pingouin.epsilon``,
  correction "hf"), both degrees of freedom of every effect multiplied by it and
  p taken from the F distribution at those degrees of freedom (scipy), as the
  thesis does (5.4.4: chi^2(5) = 20.68, p < 1e-3, so Huynh-Feldt, epsilon 0.808).
- Bonferroni post hoc tests (``pingouin.pairwise_tests``, padjust "bonf"): the
  partner's noise within each level of the subject's noise (paired t tests),
  the thesis' "partner's visual noise ... when the subject is experiencing the
  clean scenario (p = 0.003) ... the noisy scenario (p = 0.980)".
"""

from __future__ import annotations

import math

import numpy as np

LEVELS = ("clean", "noisy")
COLUMNS = ("participant", "subject_noise", "partner_noise")
EFFECTS = {"subject_noise": "subject", "partner_noise": "partner", "subject_noise * partner_noise": "interaction"}


def _frame(table, value: str):
    import pandas as pd

    df = pd.DataFrame(table)
    missing = [c for c in (*COLUMNS, value) if c not in df.columns]
    if missing:
        raise ValueError(f"the table needs columns {list((*COLUMNS, value))}; missing {missing}")
    df = df[[*COLUMNS, value]].copy()
    for col in ("subject_noise", "partner_noise"):
        bad = sorted(set(df[col]) - set(LEVELS))
        if bad:
            raise ValueError(f"{col} must be one of {LEVELS}, got {bad}")
    values = pd.to_numeric(df[value], errors="coerce")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{value} must be finite numbers; row {int(np.flatnonzero(~np.isfinite(values))[0])} is not")
    df[value] = values.astype(float)
    counts = df.groupby(["participant", "subject_noise", "partner_noise"]).size()
    if (counts != 1).any():
        who, s, p = counts[counts != 1].index[0]
        raise ValueError(f"participant {who!r} has {counts[(who, s, p)]} rows for subject {s} / partner {p}; need one")
    per = df.groupby("participant").size()
    if (per != 4).any():
        raise ValueError(f"participant {per[per != 4].index[0]!r} lacks a condition: each needs all four "
                         "(subject clean/noisy x partner clean/noisy)")
    if len(per) < 3:
        raise ValueError(f"the repeated-measures ANOVA needs at least 3 participants, got {len(per)}")
    df["condition"] = df["subject_noise"].str[0].str.upper() + df["partner_noise"].str[0].str.upper()
    df["participant"] = df["participant"].astype(str)
    return df


def _columns(frame):
    """pingouin's column names without the separator that changed between versions (p-unc, p_unc)."""
    return frame.rename(columns=lambda c: str(c).replace("-", "_"))


def rm_anova_2x2(table, value: str = "value", alpha: float = 0.05) -> dict:
    """The 2 x 2 repeated-measures ANOVA of section 5.4.4 as a JSON-able dict (module doc)."""
    import pingouin as pg
    from scipy import stats

    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    df = _frame(table, value)
    spher = pg.sphericity(df, dv=value, within="condition", subject="participant")
    violated = bool(spher.pval < alpha)
    eps = float(pg.epsilon(df, dv=value, within="condition", subject="participant", correction="hf"))
    aov = _columns(pg.rm_anova(df, dv=value, within=["subject_noise", "partner_noise"], subject="participant",
                               detailed=True))
    out: dict = {
        "participants": int(df["participant"].nunique()),
        "sphericity": {"W": float(spher.W), "chi2": float(spher.chi2), "dof": int(spher.dof), "p": float(spher.pval),
                       "violated": violated},
        "correction": {"method": "huynh-feldt" if violated else None, "epsilon": eps},
    }
    for _, row in aov.iterrows():
        df1, df2, f = float(row["ddof1"]), float(row["ddof2"]), float(row["F"])
        scale = eps if violated else 1.0
        p = float(stats.f.sf(f, df1 * scale, df2 * scale))
        out[EFFECTS[row["Source"]]] = {"F": f, "df1": df1, "df2": df2, "df1_corrected": df1 * scale,
                                       "df2_corrected": df2 * scale, "p": p, "p_uncorrected": float(row["p_unc"])}
    post = _columns(pg.pairwise_tests(df, dv=value, within=["subject_noise", "partner_noise"], subject="participant",
                                      padjust="bonf"))
    simple = post[post["Contrast"] == "subject_noise * partner_noise"]
    out["posthoc"] = {}
    for _, row in simple.iterrows():
        out["posthoc"][f"partner_given_subject_{row['subject_noise']}"] = {
            "A": row["A"], "B": row["B"], "T": float(row["T"]), "dof": float(row["dof"]),
            "p": float(row["p_corr"]), "p_uncorrected": float(row["p_unc"]), "adjust": "bonferroni"}
    return out


def format_anova(name: str, res: dict) -> str:
    """The thesis' sentence-style report of one ANOVA, as plain lines."""
    s = res["sphericity"]
    lines = [f"{name} ({res['participants']} participants)",
             f"  Mauchly: W = {s['W']:.3f}, chi2({s['dof']}) = {s['chi2']:.2f}, p = {_p(s['p'])}"
             + ("  -> Huynh-Feldt, epsilon = %.3f" % res["correction"]["epsilon"] if s["violated"] else "")]
    for key in ("subject", "partner", "interaction"):
        e = res[key]
        lines.append(f"  {key}: F({e['df1_corrected']:.3g}, {e['df2_corrected']:.3g}) = {e['F']:.2f}, p = {_p(e['p'])}")
    for key, e in res["posthoc"].items():
        lines.append(f"  post hoc {key.replace('_', ' ')}: t({e['dof']:.0f}) = {e['T']:.2f}, p = {_p(e['p'])} (Bonferroni)")
    return "\n".join(lines)


def _p(p: float) -> str:
    return f"{p:.3g}" if p >= 1e-3 or p == 0 else f"{p:.1e}" if math.isfinite(p) else "nan"
