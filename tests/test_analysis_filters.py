"""Savitzky-Golay filter and zero-phase Butterworth high-pass of chapter 4."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from hicdev.analysis.filters import (
    butter_highpass_sos,
    highpass_zero_phase,
    savgol_cutoff_hz,
    savgol_filter,
    savgol_kinematics,
    savgol_window,
)

FS = 1000.0


def test_savgol_window_maps_50_hz_to_the_closest_window():
    window = savgol_window(FS, 50.0, 7)
    assert window == 47
    err = abs(savgol_cutoff_hz(window, 7, FS) - 50.0)
    assert err < 1.0
    # Its neighbours are farther from 50 Hz and bracket it: the cut-off falls with the window.
    assert savgol_cutoff_hz(window - 2, 7, FS) > 50.0 > savgol_cutoff_hz(window + 2, 7, FS)
    assert abs(savgol_cutoff_hz(window - 2, 7, FS) - 50) > err
    assert abs(savgol_cutoff_hz(window + 2, 7, FS) - 50) > err


def test_savgol_window_scales_with_the_sample_rate_at_the_thesis_4_khz():
    window = savgol_window(4000.0, 50.0, 7)
    assert 170 < window < 200
    assert abs(savgol_cutoff_hz(window, 7, 4000.0) - 50.0) < 0.5
    # The coefficients stay exact there: smoothing keeps a constant, the 3rd derivative of t^3 is 6.
    t = np.arange(600) / 4000.0
    assert np.allclose(savgol_filter(np.ones(600), window, 7), 1.0, atol=1e-9)
    assert np.allclose(savgol_filter(t**3, window, 7, 3, 1 / 4000.0), 6.0, rtol=1e-6)


def test_savgol_filter_matches_scipy_where_scipy_is_accurate():
    x = np.random.default_rng(0).normal(size=(400, 2))
    for deriv in range(4):
        ours = savgol_filter(x, 47, 7, deriv, 1 / FS)
        ref = signal.savgol_filter(x, 47, 7, deriv=deriv, delta=1 / FS, axis=0, mode="interp")
        assert np.allclose(ours, ref, rtol=1e-6, atol=1e-6 * np.abs(ref).max())


def test_savgol_kinematics_are_exact_for_a_7th_degree_polynomial_including_the_edges():
    t = np.arange(300) / FS
    c = np.array([0.3, -1.0, 2.0, 5.0, -3.0, 1.0, 4.0, -2.0])  # coefficients of t^0..t^7
    poly = np.polynomial.Polynomial(c)
    x = np.stack([poly(t), -poly(t)], axis=1)
    out = savgol_kinematics(x, FS)
    for k, estimate in enumerate(out):
        exact = poly.deriv(k)(t) if k else poly(t)
        assert np.allclose(estimate[:, 0], exact, rtol=1e-7, atol=1e-7 * np.abs(exact).max())
        assert np.allclose(estimate[:, 1], -exact, rtol=1e-7, atol=1e-7 * np.abs(exact).max())


def test_savgol_refuses_too_short_data_and_bad_cutoffs():
    with pytest.raises(ValueError, match="fewer than the filter window"):
        savgol_kinematics(np.zeros((20, 2)), FS)
    with pytest.raises(ValueError, match="cut-off"):
        savgol_window(FS, 600.0, 7)


def test_butterworth_highpass_is_10th_order_sos_with_3_db_at_the_cutoff():
    sos = butter_highpass_sos(2.0, FS)
    assert sos.shape == (5, 6)
    freqs, response = signal.sosfreqz(sos, worN=[1.0, 2.0, 20.0], fs=FS)
    gain = np.abs(response)
    assert gain[1] == pytest.approx(1 / np.sqrt(2), rel=1e-3)
    assert gain[0] == pytest.approx(1 / np.sqrt(1 + 2.0**20), rel=1e-3)  # an octave below: order 10
    assert gain[2] == pytest.approx(1.0, abs=1e-6)


def _burst(t: np.ndarray, centre: float, freq: float, width: float) -> np.ndarray:
    return np.exp(-0.5 * ((t - centre) / width) ** 2) * np.cos(2 * np.pi * freq * (t - centre))


def test_forward_backward_highpass_leaves_no_phase_lag():
    t = np.arange(4000) / FS
    # A 10 Hz burst on a slow drift that starts and ends at rest, like a movement's jerk.
    x = _burst(t, 2.0, 10.0, 0.08) + 0.5 * np.sin(np.pi * t / t[-1]) ** 2
    y = highpass_zero_phase(x, 2.0, FS)
    target = _burst(t, 2.0, 10.0, 0.08)
    lags = np.arange(-20, 21)
    xcorr = [np.dot(np.roll(y, lag), target) for lag in lags]
    assert lags[int(np.argmax(xcorr))] == 0
    assert np.max(np.abs(y - target)) < 0.02
    # One pass of the same filter does lag: the test would see a phase error.
    one_way = signal.sosfilt(butter_highpass_sos(2.0, FS), x)
    assert lags[int(np.argmax([np.dot(np.roll(one_way, lag), target) for lag in lags]))] != 0


def test_highpass_takes_one_cutoff_per_channel():
    t = np.arange(3000) / FS
    x = np.stack([_burst(t, 1.5, 5.0, 0.3)] * 2, axis=1)
    y = highpass_zero_phase(x, [1.0, 20.0], FS)
    assert np.max(np.abs(y[:, 0] - x[:, 0])) < 0.01  # 5 Hz passes a 1 Hz high-pass
    assert np.max(np.abs(y[:, 1])) < 1e-3  # and is stopped by a 20 Hz one (squared: -250 dB/dec)


def test_highpass_refuses_bad_cutoffs():
    with pytest.raises(ValueError, match="cut-off"):
        highpass_zero_phase(np.zeros(100), 600.0, FS)
    with pytest.raises(ValueError, match="positive"):
        highpass_zero_phase(np.zeros((100, 2)), [1.0, -1.0], FS)
