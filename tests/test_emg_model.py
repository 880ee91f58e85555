"""The surface EMG model: amplitude follows activation, noise and mains, faults, seeded and chunk-invariant."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from hicdev.models.emg import ActivationFunction, ConstantActivation, EmgModelConfig, SurfaceEmgModel


def test_rms_follows_activation_and_other_channels_carry_noise():
    cfg = EmgModelConfig(mains_uv=0.0)
    uv = SurfaceEmgModel(cfg, seed=4).generate(np.tile([0.5, 0.25], (50_000, 1)))
    assert np.std(uv[:, 0]) == pytest.approx(np.hypot(0.5 * 250.0, np.hypot(2.0, 0.2)), rel=0.03)
    assert np.std(uv[:, 1]) == pytest.approx(np.hypot(0.25 * 200.0, np.hypot(2.0, 0.2)), rel=0.03)
    assert np.std(uv[:, 5]) == pytest.approx(np.hypot(2.0, 0.2), rel=0.03)


def test_emg_is_band_limited_and_mains_sits_at_50_hz():
    uv = SurfaceEmgModel(EmgModelConfig(), seed=2).generate(np.tile([1.0, 0.0], (100_000, 1)))
    f, p = signal.welch(uv[:, 0], fs=250.0, nperseg=1024)
    band = (f > 25) & (f < 95) & (np.abs(f - 50) > 3)
    assert p[band].mean() > 50 * p[f < 8].mean()                 # little below the 20 Hz corner
    f, p = signal.welch(uv[:, 4], fs=250.0, nperseg=1000)
    assert f[np.argmax(p)] == pytest.approx(50.0, abs=0.3)


def test_per_channel_gain_scales_the_muscle_signal():
    gains = (2.0, 0.5) + (1.0,) * 6
    a = np.tile([0.4, 0.4], (40_000, 1))
    base = SurfaceEmgModel(EmgModelConfig(mains_uv=0.0), seed=1).generate(a)
    scaled = SurfaceEmgModel(EmgModelConfig(mains_uv=0.0, channel_gain=gains), seed=1).generate(a)
    assert np.std(scaled[:, 0]) / np.std(base[:, 0]) == pytest.approx(2.0, rel=0.01)
    assert np.std(scaled[:, 1]) / np.std(base[:, 1]) == pytest.approx(0.5, rel=0.02)


def test_seeded_and_the_same_in_one_block_or_many():
    a = ActivationFunction(lambda t: (0.5 + 0.5 * np.sin(t), 0.2 * t / 10)).activation(np.arange(3000) / 250)
    whole = SurfaceEmgModel(seed=9).generate(a)
    model = SurfaceEmgModel(seed=9)
    parts = np.concatenate([model.generate(a[i:i + 41]) for i in range(0, len(a), 41)])
    assert np.array_equal(whole, parts)
    assert not np.array_equal(whole, SurfaceEmgModel(seed=10).generate(a))


def test_faults_loose_electrode_and_saturation():
    a = ConstantActivation(0.3, 0.3).activation(np.zeros(20_000))
    model = SurfaceEmgModel(seed=3)
    model.set_fault("loose", 0)
    model.set_fault("saturation", 1)
    uv = model.generate(a)
    f, p = signal.welch(uv[:, 0], fs=250.0, nperseg=1000)
    assert p[np.argmin(np.abs(f - 50))] > 100 * np.median(p)   # mains dominates a loose contact
    assert np.mean(uv[:, 1]) > 187_500                           # beyond the ADC range at gain 24
    with pytest.raises(ValueError, match="unknown electrode fault"):
        model.set_fault("wet", 0)
