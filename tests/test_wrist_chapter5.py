"""The model-only chapter-5 study reproduces the thesis' qualitative results (section 5.5, model 3).

Pooled over seeds 1-3, 50 dyad trials per condition and seed, the scenario SDs
of the stored fit. What the thesis reports and our model does not give is
marked xfail (strict) with the numbers, and is in docs/wrist-model.md.
"""

from __future__ import annotations

import numpy as np
import pytest

from hicdev.models.wrist import WristParams
from hicdev.models.wrist_dyad import chapter5_conditions, pool
from hicdev.models.wrist_fit import load_scenarios

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def model3():
    scen = load_scenarios()
    runs = [chapter5_conditions(WristParams(interaction="3"), seed, scen["clean"], scen["noisy"],
                                scen["sigma_vc"], n=50, solo=False) for seed in (1, 2, 3)]
    return {k: c.summary() for k, c in pool(runs).items()}


def test_tracking_error_orders_cc_cn_nc_nn(model3):
    e = [model3[k]["abs_error_deg"] for k in ("CC", "CN", "NC", "NN")]
    assert e == sorted(e) and len(set(e)) == 4, e


def test_mean_stiffness_orders_cn_cc_nc_and_nc_is_close_to_nn(model3):
    m = {k: v["k_w_mean"] for k, v in model3.items()}
    assert m["CN"] > m["CC"] > m["NC"], m
    assert abs(m["NC"] - m["NN"]) <= 0.15 * min(m["NC"], m["NN"]), m


def test_temporal_mean_maximum_of_cn_is_plausible_and_above_nc(model3):
    assert 10.0 <= model3["CN"]["k_w_max"] <= 35.0
    assert model3["CN"]["k_w_max"] > model3["NC"]["k_w_max"]


@pytest.mark.xfail(strict=True, reason="our NC maximum is about 8.6 Nm/rad (thesis 14.24). It follows from the "
                                       "stated parameters: even solo, eq. 5.26-5.29 give at most 14.3 Nm/rad at any "
                                       "sigma_v (thesis SC 20.13), and with eta_int,3 <= 0 (noisy sigma_v above the "
                                       "sign change) NC stays below 9.8; docs/wrist-model.md, 'The stiffness levels'")
def test_temporal_mean_maximum_of_nc_is_plausible(model3):
    assert 10.0 <= model3["NC"]["k_w_max"] <= 35.0


@pytest.fixture(scope="module")
def solo():
    from hicdev.models.wrist_dyad import Condition, simulate

    scen, p = load_scenarios(), WristParams(interaction="3")
    out = {}
    for name, key in (("SC", "clean"), ("SN", "noisy")):
        runs = [simulate(p, 50, (scen[key],), seed, label=name) for seed in (1, 2, 3)]
        out[name] = Condition(abs(np.concatenate([r.error[0] for r in runs])),
                              np.concatenate([r.k_w[0] for r in runs]), runs[0].t).summary()
    return out


def test_solo_stiffness_falls_with_visual_noise(solo):
    assert solo["SC"]["k_w_mean"] > solo["SN"]["k_w_mean"] > 2.0  # the dead zone of eq. 5.28 (5.5.3, Fig. 5.11b)


@pytest.mark.xfail(strict=True, reason="the solo maxima are SC 11.1, SN 6.8 Nm/rad (thesis 20.13, 17.19, 5.6): the "
                                       "levels the thesis' parameters give in a literal implementation; "
                                       "bench/bench_wrist_levels.py, docs/wrist-model.md")
def test_solo_maxima_are_the_thesis(solo):
    assert solo["SC"]["k_w_max"] == pytest.approx(20.13, rel=0.15)
    assert solo["SN"]["k_w_max"] == pytest.approx(17.19, rel=0.15)
