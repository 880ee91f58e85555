"""Filters of chapter 4: Savitzky-Golay smoothing/differentiation and the zero-phase high-pass.

Savitzky-Golay (section 4.6.1): the thesis filters with a 7th-order filter "with a
cut-off frequency of 50 Hz". A Savitzky-Golay filter is specified by its polynomial
order and window length, so the cut-off is mapped to a window: :func:`savgol_window`
returns the odd window whose smoothing response has its -3 dB point closest to the
requested cut-off at the given sample rate, computed from the filter's own frequency
response. At 1 kHz, order 7, 50 Hz this is 47 samples (47 ms); at the thesis' 4 kHz it
is 185. (Schafer's rule of thumb f_c/(fs/2) ~ (N+1)/(3.2 M - 4.6), window 2M+1, gives
53 and 203: it is an approximation for large M.) Derivatives (velocity, acceleration,
jerk) come from the same polynomial fits.

High-pass (Remark 4.1): a 10th-order Butterworth designed as second-order sections
and run forward and backward (``sosfiltfilt``): zero phase, squared magnitude.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from scipy import ndimage, signal

SG_ORDER = 7
SG_CUTOFF_HZ = 50.0
HP_ORDER = 10


@lru_cache(maxsize=64)
def savgol_matrix(window: int, polyorder: int, deriv: int = 0, dt: float = 1.0) -> np.ndarray:
    """(window, window) matrix W: row p applied to one window of samples gives the
    ``deriv``-th derivative of the least-squares polynomial at position p of that window.

    The abscissa is scaled to [-1, 1] before the fit: scipy's ``savgol_coeffs`` fits on
    raw sample indices and, for order 7, loses all precision above ~177 samples (the
    window the thesis' 4 kHz data needs), so the coefficients are computed here.
    """
    _check_window(window, polyorder)
    if not 0 <= deriv <= polyorder:
        raise ValueError(f"savgol_matrix: derivative order {deriv} must lie in [0, polyorder={polyorder}]")
    half = window // 2
    u = (np.arange(window) - half) / half
    powers = np.arange(polyorder + 1)
    fit = np.linalg.pinv(u[:, None] ** powers)  # (order+1, window): samples -> polynomial coefficients
    falling = np.array([np.prod(np.arange(j - deriv + 1, j + 1)) if j >= deriv else 0.0 for j in powers])
    basis = falling * u[:, None] ** np.clip(powers - deriv, 0, None)
    matrix = basis @ fit / (half * dt) ** deriv
    matrix.flags.writeable = False
    return matrix


def savgol_filter(x: np.ndarray, window: int, polyorder: int, deriv: int = 0, dt: float = 1.0) -> np.ndarray:
    """Savitzky-Golay filter along axis 0; the edges take the fit of the first/last window."""
    x = np.asarray(x, dtype=float)
    if x.shape[0] < window:
        raise ValueError(f"savgol_filter: {x.shape[0]} samples are fewer than the window of {window}")
    w = savgol_matrix(window, polyorder, deriv, dt)
    half = window // 2
    n = x.shape[0]
    out = ndimage.correlate1d(x, w[half], axis=0, mode="constant")
    out[:half] = np.tensordot(w[:half], x[:window], axes=(1, 0))
    out[n - half :] = np.tensordot(w[half + 1 :], x[n - window :], axes=(1, 0))
    return out


def savgol_cutoff_hz(window: int, polyorder: int, fs: float) -> float:
    """-3 dB frequency [Hz] of the Savitzky-Golay smoother with this window and order."""
    coeffs = savgol_matrix(window, polyorder)[window // 2]
    freqs, response = signal.freqz(coeffs, worN=max(4096, 64 * window), fs=fs)
    magnitude = np.abs(response)
    below = np.flatnonzero(magnitude < 1.0 / np.sqrt(2.0))
    if below.size == 0:
        return fs / 2.0
    k = below[0]  # the response is 1 at DC and falls monotonically to this first -3 dB bin
    frac = (magnitude[k - 1] - 1.0 / np.sqrt(2.0)) / (magnitude[k - 1] - magnitude[k])
    return float(freqs[k - 1] + frac * (freqs[k] - freqs[k - 1]))


@lru_cache(maxsize=64)
def savgol_window(fs: float, cutoff_hz: float = SG_CUTOFF_HZ, polyorder: int = SG_ORDER) -> int:
    """Odd window length whose Savitzky-Golay -3 dB cut-off is closest to ``cutoff_hz``."""
    if not (fs > 0 and np.isfinite(fs)):
        raise ValueError(f"savgol_window: sample rate must be positive, got {fs!r}")
    if not (0 < cutoff_hz < fs / 2):
        raise ValueError(f"savgol_window: cut-off {cutoff_hz!r} Hz must lie in (0, fs/2 = {fs / 2} Hz)")
    # The cut-off falls monotonically with the window: bracket, then bisect over odd windows.
    lo = hi = (polyorder + 2) | 1
    while savgol_cutoff_hz(hi, polyorder, fs) > cutoff_hz:
        lo, hi = hi, 2 * hi + 1
    while hi - lo > 2:
        mid = ((lo + hi) // 2) | 1
        if savgol_cutoff_hz(mid, polyorder, fs) > cutoff_hz:
            lo = mid
        else:
            hi = mid
    err_lo = abs(savgol_cutoff_hz(lo, polyorder, fs) - cutoff_hz)
    err_hi = abs(savgol_cutoff_hz(hi, polyorder, fs) - cutoff_hz)
    return lo if err_lo <= err_hi else hi


def savgol_kinematics(
    x: np.ndarray,
    fs: float,
    cutoff_hz: float = SG_CUTOFF_HZ,
    polyorder: int = SG_ORDER,
    n_derivatives: int = 3,
) -> tuple[np.ndarray, ...]:
    """Smoothed ``x`` and its first ``n_derivatives`` time derivatives along axis 0.

    For a position this is (position, velocity, acceleration, jerk) with the default 3.
    """
    window = savgol_window(float(fs), float(cutoff_hz), int(polyorder))
    x = np.asarray(x, dtype=float)
    if x.shape[0] < window:
        raise ValueError(
            f"savgol_kinematics: {x.shape[0]} samples are fewer than the filter window "
            f"({window} samples for order {polyorder}, {cutoff_hz} Hz at {fs} Hz)"
        )
    return tuple(savgol_filter(x, window, polyorder, k, 1.0 / fs) for k in range(n_derivatives + 1))


def butter_highpass_sos(cutoff_hz: float, fs: float, order: int = HP_ORDER) -> np.ndarray:
    """Butterworth high-pass of ``order`` as second-order sections (Remark 4.1)."""
    if not (0 < cutoff_hz < fs / 2):
        raise ValueError(f"butter_highpass_sos: cut-off {cutoff_hz!r} Hz must lie in (0, fs/2 = {fs / 2} Hz)")
    return signal.butter(order, cutoff_hz, btype="highpass", fs=fs, output="sos")


def highpass_zero_phase(
    data: np.ndarray,
    cutoff_hz: float | Sequence[float],
    fs: float,
    order: int = HP_ORDER,
    pad_s: float | None = None,
) -> np.ndarray:
    """High-pass ``data`` (n_samples[, n_channels]) forward and backward, one cut-off per channel.

    The signal is padded with ``pad_s`` seconds of zeros on both sides before filtering
    (default: 3 periods of the lowest cut-off) so the long transients of a ~2 Hz
    10th-order filter settle outside the data; zeros continue a jerk recorded from rest
    to rest.
    """
    data = np.asarray(data, dtype=float)
    squeeze = data.ndim == 1
    if squeeze:
        data = data[:, None]
    if data.ndim != 2:
        raise ValueError(f"highpass_zero_phase: data must be (n_samples, n_channels), got shape {data.shape}")
    cutoffs = np.broadcast_to(np.asarray(cutoff_hz, dtype=float), (data.shape[1],))
    if not np.all(cutoffs > 0):
        raise ValueError(f"highpass_zero_phase: cut-offs must be positive, got {cutoffs}")
    pad = int(round((3.0 / cutoffs.min() if pad_s is None else pad_s) * fs))
    zeros = np.zeros((pad, data.shape[1]))
    padded = np.concatenate([zeros, data, zeros])
    out = np.empty_like(data)
    for ch, fc in enumerate(cutoffs):
        sos = butter_highpass_sos(float(fc), fs, order)
        out[:, ch] = signal.sosfiltfilt(sos, padded[:, ch], padtype=None)[pad : pad + data.shape[0]]
    return out[:, 0] if squeeze else out


def _check_window(window: int, polyorder: int) -> None:
    if window % 2 != 1 or window <= polyorder:
        raise ValueError(f"Savitzky-Golay window must be odd and longer than the order {polyorder}, got {window}")
