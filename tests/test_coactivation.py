"""The 2 x 2 repeated-measures ANOVA of section 5.4.4 (hicdev/analysis/anova.py).

On data made here with a known effect and with none; F values checked against
paired t tests (scipy), which a 2 x 2 within design reduces to (F = t^2).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from hicdev.analysis.anova import format_anova, rm_anova_2x2

CONDITIONS = [("clean", "clean"), ("clean", "noisy"), ("noisy", "clean"), ("noisy", "noisy")]


def table(n: int, effect: dict, sd=(1.0, 1.0, 1.0, 1.0), seed: int = 0) -> pd.DataFrame:
    """n participants, a random level each; ``effect`` adds to a condition's mean (keys CC, CN, NC, NN)."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        base = rng.normal(10.0, 2.0)
        for (s, p), noise in zip(CONDITIONS, sd):
            key = s[0].upper() + p[0].upper()
            rows.append({"participant": f"P{i:02d}", "subject_noise": s, "partner_noise": p,
                         "value": base + effect.get(key, 0.0) + rng.normal(0.0, noise)})
    return pd.DataFrame(rows)


def wide(df: pd.DataFrame) -> dict[str, np.ndarray]:
    df = df.assign(c=df.subject_noise.str[0].str.upper() + df.partner_noise.str[0].str.upper())
    w = df.pivot(index="participant", columns="c", values="value")
    return {c: w[c].to_numpy() for c in ("CC", "CN", "NC", "NN")}


def test_a_known_subject_effect_is_found_and_the_f_values_are_paired_t_squared():
    df = table(24, {"NC": 3.0, "NN": 3.0})  # the subject's noise raises the value, the partner's does nothing
    res = rm_anova_2x2(df)
    assert res["participants"] == 24
    assert res["subject"]["p"] < 1e-6 and res["subject"]["df1"] == 1 and res["subject"]["df2"] == 23
    w = wide(df)
    t_subject = stats.ttest_rel((w["NC"] + w["NN"]) / 2, (w["CC"] + w["CN"]) / 2).statistic
    t_partner = stats.ttest_rel((w["CN"] + w["NN"]) / 2, (w["CC"] + w["NC"]) / 2).statistic
    t_inter = stats.ttest_rel(w["NN"] - w["NC"], w["CN"] - w["CC"]).statistic
    assert res["subject"]["F"] == pytest.approx(t_subject**2, rel=1e-9)
    assert res["partner"]["F"] == pytest.approx(t_partner**2, rel=1e-9)
    assert res["interaction"]["F"] == pytest.approx(t_inter**2, rel=1e-9)
    assert res["partner"]["p"] > 0.01 and res["interaction"]["p"] > 0.01
    assert res["sphericity"]["dof"] == 5  # the thesis' chi^2(5): four conditions as one factor
    json.dumps(res)


def test_no_effect_gives_no_significant_effect():
    res = rm_anova_2x2(table(20, {}, seed=3))
    for key in ("subject", "partner", "interaction"):
        assert res[key]["p"] > 0.05, (key, res[key])
    for post in res["posthoc"].values():
        assert post["p"] > 0.05


def test_spherical_data_are_not_corrected():
    res = rm_anova_2x2(table(30, {"CN": 1.0}, seed=4))
    assert not res["sphericity"]["violated"] and res["sphericity"]["p"] >= 0.05
    assert res["correction"]["method"] is None
    for key in ("subject", "partner", "interaction"):
        assert res[key]["p"] == pytest.approx(res[key]["p_uncorrected"], rel=1e-9)
        assert res[key]["df2_corrected"] == res[key]["df2"]


def test_violated_sphericity_is_corrected_by_huynh_feldt():
    # very unequal variances across the four conditions: Mauchly rejects sphericity
    df = table(30, {"NC": 2.0, "NN": 2.5}, sd=(0.3, 0.3, 3.0, 3.0), seed=5)
    res = rm_anova_2x2(df)
    assert res["sphericity"]["violated"] and res["sphericity"]["p"] < 0.05
    eps = res["correction"]["epsilon"]
    assert res["correction"]["method"] == "huynh-feldt" and 1 / 3 <= eps < 1
    for key in ("subject", "partner", "interaction"):
        e = res[key]
        assert e["df1_corrected"] == pytest.approx(eps) and e["df2_corrected"] == pytest.approx(29 * eps)
        assert e["p"] == pytest.approx(stats.f.sf(e["F"], eps, 29 * eps), rel=1e-9)
    assert res["subject"]["F"] > 4 and res["subject"]["p"] > res["subject"]["p_uncorrected"]  # fewer df: larger p


def test_bonferroni_post_hoc_of_the_partner_within_each_subject_level():
    df = table(24, {"CN": 2.0}, seed=6)  # the partner matters only for a clean subject (the thesis' a_CA)
    res = rm_anova_2x2(df)
    w = wide(df)
    clean = res["posthoc"]["partner_given_subject_clean"]
    noisy = res["posthoc"]["partner_given_subject_noisy"]
    t = stats.ttest_rel(w["CC"], w["CN"])
    assert clean["T"] == pytest.approx(t.statistic, rel=1e-9)
    assert clean["p"] == pytest.approx(min(1.0, 2 * t.pvalue), rel=1e-9)  # Bonferroni over the two tests
    assert clean["p"] < 1e-3 and noisy["p"] > 0.05
    text = format_anova("a_CA", res)
    assert "chi2(5)" in text and "Bonferroni" in text


@pytest.mark.parametrize("change, message", [
    (lambda df: df.drop(index=3), "lacks a condition"),
    (lambda df: df.assign(subject_noise=df.subject_noise.replace("noisy", "foggy")), "must be one of"),
    (lambda df: df.assign(value=df.value.where(df.index != 5, np.nan)), "finite"),
    (lambda df: pd.concat([df, df.iloc[[0]]]), "rows for subject"),
    (lambda df: df.drop(columns="partner_noise"), "missing"),
])
def test_bad_tables_are_refused_with_one_line(change, message):
    with pytest.raises(ValueError, match=message):
        rm_anova_2x2(change(table(6, {})))


# --- hicdev analyze coactivation over per-session trial tables -------------------------------------------------

ORDER = ["S1"] * 5 + ["CC"] * 10 + ["CN"] * 10 + ["NC"] * 10 + ["NN"] * 10 + ["S2"] * 5


def write_sessions(folder, dyads: int, seed: int = 0) -> list[str]:
    """Trial tables of dyadic sessions where a clean subject coactivates more, most with a noisy partner."""
    rng = np.random.default_rng(seed)
    paths = []
    for d in range(dyads):
        rows = []
        for who in ("left", "right"):
            level = rng.uniform(0.5, 2.0)  # torque-calibrated units differ between people; normalising removes it
            for i, c in enumerate(ORDER):
                gain = {"CN": 1.3, "CC": 1.1}.get(c, 1.0)
                rows.append({"participant": who, "condition": c, "trial": i,
                             "abs_a_ra": abs(rng.normal(level, 0.1)),
                             "a_ca": level * gain * (1 + rng.normal(0, 0.05)),
                             "abs_error_deg": abs(rng.normal(1.0 + (c[0] == "N"), 0.1))})
        path = folder / f"dyad{d:02d}.csv"
        pd.DataFrame(rows).to_csv(path, index=False)
        paths.append(str(path))
    return paths


def test_cli_prints_the_issue_json_shape_and_finds_the_effects(tmp_path):
    from click.testing import CliRunner

    from hicdev.cli import main

    paths = write_sessions(tmp_path, dyads=6)
    result = CliRunner().invoke(main, ["analyze", "coactivation", *paths, "--json", "--report", str(tmp_path / "rep")])
    assert result.exit_code == 0, result.output
    res = json.loads(result.stdout)
    assert res["participants"] == 12
    c = res["conditions"]
    assert set(c) == {"CC", "CN", "NC", "NN"} and set(c["CC"]) >= {"a_ca", "a_ra", "abs_error_deg"}
    assert c["CN"]["a_ca"] > c["CC"]["a_ca"] > c["NC"]["a_ca"]
    assert max(c[k]["a_ca"] for k in c) <= 1.0  # normalised by each participant's largest trial mean
    a = res["anova"]["a_ca"]
    assert set(a) >= {"sphericity", "subject", "partner", "interaction"} and set(a["sphericity"]) >= {"W", "p"}
    assert a["subject"]["p"] < 1e-3 and set(a["subject"]) >= {"F", "p"}
    assert res["anova"]["abs_error"]["subject"]["p"] < 1e-3
    assert (tmp_path / "rep" / "a_ca.png").stat().st_size > 1000


def test_cli_refuses_bad_sessions_with_one_line(tmp_path):
    from click.testing import CliRunner

    from hicdev.cli import main

    bad = tmp_path / "bad.csv"
    bad.write_text("participant,condition,trial,abs_a_ra,a_ca\nleft,CC,0,1,1\n")
    for args, message in (([str(bad)], "missing ['abs_error_deg']"),
                          ([str(tmp_path / "s.mcap")], "cannot read the recording"),
                          ([str(tmp_path / "nothing.csv")], "cannot read")):
        result = CliRunner().invoke(main, ["analyze", "coactivation", *args])
        assert result.exit_code == 1 and message in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1
