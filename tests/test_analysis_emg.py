"""EMG processing (section 5.4.1 plus the documented choices) and the EMG clock mapping."""

from __future__ import annotations

import numpy as np
import pytest

from hicdev.analysis.emg import SG_ORDER, STORE_HZ, clean, envelope, fit_sample_clock, lockstep_clock
from hicdev.analysis.filters import savgol_cutoff_hz, savgol_window
from hicdev.models.emg import EmgModelConfig, SurfaceEmgModel

FS = 250.0


def test_the_thesis_savitzky_golay_is_fifth_order_near_10_hz_at_100_hz():
    window = savgol_window(STORE_HZ, 10.0, SG_ORDER)
    assert savgol_cutoff_hz(window, SG_ORDER, STORE_HZ) == pytest.approx(10.0, abs=1.0)


def test_envelope_is_proportional_to_activation_on_the_100_hz_control_grid():
    t = np.arange(int(40 * FS)) / FS
    a = np.column_stack([np.where(t < 20, 0.2, 0.6), np.full_like(t, 0.4)])
    uv = SurfaceEmgModel(EmgModelConfig(), seed=21).generate(a)
    clock = lockstep_clock(3.0, FS)
    t_out, env = envelope(uv, clock.times(np.arange(t.size)), FS)
    assert np.allclose(np.diff(t_out), 0.01) and t_out[0] == pytest.approx(3.01)
    low = env[(t_out > 5) & (t_out < 22), 0].mean()
    high = env[(t_out > 25) & (t_out < 42), 0].mean()
    assert high / low == pytest.approx(3.0, rel=0.05)
    ratio = env[t_out > 5, 1].mean() / env[(t_out > 5) & (t_out < 22), 0].mean()
    assert ratio == pytest.approx(0.4 * 200 / (0.2 * 250), rel=0.05)   # ECRL 0.4 x 200 uV vs FCR 0.2 x 250 uV


def test_mains_and_offset_are_removed_before_rectification():
    t = np.arange(int(20 * FS)) / FS
    mains = 300.0 * np.sin(2 * np.pi * 50 * t) + 80 * np.sin(2 * np.pi * 100 * t + 1) + 5000.0
    cleaned = clean(mains, FS)
    assert np.std(cleaned[500:-500]) < 0.02 * 300
    _, env = envelope(mains[:, None], t, FS)
    assert np.max(np.abs(env[100:-100])) < 5.0


def test_lockstep_clock_is_exact():
    c = lockstep_clock(1.5, FS)
    assert c.times(np.array([0, 1, 249])).tolist() == [1.5 + 1 / FS, 1.5 + 2 / FS, 1.5 + 250 / FS]
    assert c.drift_ppm == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("seed", [0, 17])
def test_clock_fit_recovers_offset_and_drift_from_delayed_arrivals(seed):
    rng = np.random.default_rng(seed)
    k = np.sort(rng.choice(20_000, 15_000, replace=False))    # with gaps
    drift = rng.uniform(-100, 100)
    period = 1 / (FS * (1 + drift * 1e-6))
    offset = rng.uniform(-5, 5)
    arrival = offset + k * period + 0.004 + rng.exponential(0.003, k.size)   # latency >= 4 ms, jittered
    arrival[rng.random(k.size) < 0.01] += 0.05                                # some late bursts
    fit = fit_sample_clock(k, arrival, FS)
    assert fit.drift_ppm == pytest.approx(drift, abs=1.0)
    assert fit.times(np.array([0]))[0] == pytest.approx(offset + 0.004, abs=2e-4)


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="two or more"):
        fit_sample_clock(np.array([1]), np.array([0.0]), FS)
    with pytest.raises(ValueError, match="sample times"):
        envelope(np.zeros((100, 2)), np.zeros(99), FS)
    with pytest.raises(ValueError, match="too few"):
        envelope(np.zeros((10, 2)), np.arange(10) / FS, FS)
