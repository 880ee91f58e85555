"""Surface EMG processing of chapter 5 and the EMG clock, as plain functions on arrays.

Thesis, section 5.4.1: signals are collected "at a downsampled rate of 0.1 kHz"
and "filtered by a fifth order Savitzky-Golay filter with a cut-off frequency
of 10 Hz". It does not say how the raw EMG becomes an amplitude before that.
The choices here (docs/emg.md):

1. high-pass 20 Hz, 4th-order Butterworth, zero phase: removes electrode
   offset, motion artefact and baseline wander (De Luca et al. 2010, J.
   Biomech. 43:1573, recommend a 20 Hz corner);
2. notch at the mains frequency and its harmonics below Nyquist (50, 100 Hz at
   250 Hz; IIR notch, Q = 30, zero phase): the loose-electrode fault shows how
   much mains a bad contact picks up;
3. full-wave rectification (absolute value);
4. anti-alias low-pass 40 Hz (4th-order Butterworth, zero phase) and linear
   interpolation onto the 100 Hz storage grid, on control time (the sample
   times come from the clock mapping below, so drift is corrected here);
5. the thesis' fifth-order Savitzky-Golay at 10 Hz on the 100 Hz series (window
   from :func:`hicdev.analysis.filters.savgol_window`: the -3 dB point nearest
   10 Hz).

The clock: in lockstep sample k of a stream started at control time t_b is at
t_b + (k + 1) / rate exactly; in real time :func:`fit_sample_clock` fits an
offset and a rate (the board's crystal drifts against the host's) to the host
arrival times, as the line that lies below every arrival and closest to them
(delays only ever add, so the lower edge is the transport's fixed latency):
its start is the board's start as the host sees it, plus that latency.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize, signal

from hicdev.analysis.filters import savgol_filter, savgol_window

HIGHPASS_HZ = 20.0
NOTCH_Q = 30.0
ANTIALIAS_HZ = 40.0
STORE_HZ = 100.0
SG_ORDER = 5
SG_CUTOFF_HZ = 10.0


@dataclass(frozen=True)
class SampleClock:
    """Control time of EMG sample k: ``start + (k + 1) * period`` (sample 0 is one period after the start)."""

    start: float
    period: float
    nominal_rate: float

    @property
    def drift_ppm(self) -> float:
        """How much faster than nominal the source samples, in parts per million."""
        return (1.0 / (self.period * self.nominal_rate) - 1.0) * 1e6

    def times(self, index: np.ndarray) -> np.ndarray:
        return self.start + (np.asarray(index, dtype=float) + 1.0) * self.period


def lockstep_clock(t_start: float, rate: float) -> SampleClock:
    """The exact mapping in lockstep: sample k belongs to t_start + (k + 1) / rate."""
    return SampleClock(t_start, 1.0 / rate, rate)


def fit_sample_clock(index: np.ndarray, arrival: np.ndarray, rate: float) -> SampleClock:
    """Start and period from host arrival times (s) of samples ``index``, in real time.

    The line a + b k with a + b k <= arrival_k for every k that minimises the
    summed gaps (a linear programme; scipy's HiGHS). Arrival times must be on
    the control clock's time base.
    """
    k = np.asarray(index, dtype=float)
    t = np.asarray(arrival, dtype=float)
    if k.shape != t.shape or k.ndim != 1 or k.size < 2:
        raise ValueError(f"fit_sample_clock: need two or more (index, arrival) pairs, got shapes {k.shape}, {t.shape}")
    if np.ptp(k) <= 0:
        raise ValueError("fit_sample_clock: the sample indices do not span any time")
    k0, t0 = k[0], t[0]
    kk, tt = k - k0, t - t0  # centred for conditioning
    res = optimize.linprog(c=[-kk.size, -kk.sum()], A_ub=np.column_stack([np.ones_like(kk), kk]), b_ub=tt,
                           bounds=[(None, None), (0.5 / rate, 2.0 / rate)], method="highs")
    if not res.success:
        raise ValueError(f"fit_sample_clock: no clock fits these arrivals ({res.message})")
    a, b = res.x
    return SampleClock(t0 + a - b * (k0 + 1.0), b, rate)


def _zero_phase(sos: np.ndarray, x: np.ndarray) -> np.ndarray:
    pad = min(x.shape[0] - 1, 3 * (2 * sos.shape[0] + 1) * 10)
    return signal.sosfiltfilt(sos, x, axis=0, padlen=pad)


def clean(uv: np.ndarray, fs: float, mains_hz: float = 50.0) -> np.ndarray:
    """Steps 1-2: high-pass 20 Hz and mains notches, along axis 0."""
    x = np.asarray(uv, dtype=float)
    x = _zero_phase(signal.butter(4, HIGHPASS_HZ, btype="highpass", fs=fs, output="sos"), x)
    f = mains_hz
    while f < fs / 2:
        b, a = signal.iirnotch(f, NOTCH_Q, fs=fs)
        x = _zero_phase(signal.tf2sos(b, a), x)
        f += mains_hz
    return x


def envelope(uv: np.ndarray, sample_time: np.ndarray, fs: float, t_out: np.ndarray | None = None,
             mains_hz: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """Raw EMG (n, channels) in uV at control times ``sample_time`` -> (t_out, envelope) at 100 Hz.

    ``t_out`` defaults to the 100 Hz grid of control time inside the samples' span.
    """
    x = np.asarray(uv, dtype=float)
    ts = np.asarray(sample_time, dtype=float)
    if x.shape[0] != ts.shape[0]:
        raise ValueError(f"envelope: {x.shape[0]} samples but {ts.shape[0]} sample times")
    window = savgol_window(STORE_HZ, SG_CUTOFF_HZ, SG_ORDER)
    if x.shape[0] < 2 * window * fs / STORE_HZ:
        raise ValueError(f"envelope: {x.shape[0]} samples are too few (need {2 * window / STORE_HZ:g} s)")
    rectified = np.abs(clean(x, fs, mains_hz))
    smooth = _zero_phase(signal.butter(4, ANTIALIAS_HZ, fs=fs, output="sos"), rectified)
    if t_out is None:
        first = np.ceil(round(ts[0] * STORE_HZ, 9)) / STORE_HZ
        t_out = first + np.arange(int(np.floor(round((ts[-1] - first) * STORE_HZ, 9))) + 1) / STORE_HZ
    t_out = np.asarray(t_out, dtype=float)
    squeeze = smooth.ndim == 1
    smooth = smooth[:, None] if squeeze else smooth
    stored = np.column_stack([np.interp(t_out, ts, smooth[:, c]) for c in range(smooth.shape[1])])
    env = savgol_filter(stored, window, SG_ORDER)
    return t_out, env[:, 0] if squeeze else env
