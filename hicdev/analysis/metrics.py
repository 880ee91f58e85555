"""Validation metrics of section 4.5 (eqs. 4.28-4.31).

- NRMSE (4.28), per sample over the n = 2 dimensions, each normalised by the maximum
  absolute real value of that dimension over the interval::

      NRMSE(t) = sqrt(1/n sum_i ((theta_i(t) - theta_hat_i(t)) / theta_max_i)^2)

  :func:`mean_nrmse` averages it over the estimation interval (Remark 4.7).
- NAE: |theta - theta_hat| / |theta_norm| elementwise; the normaliser defaults to the
  real value.
- RSS (4.31) = 1/n sum_i sum_j (theta_ij - theta_hat_ij)^2 over n dimensions and h points;
  AIC (4.29) = 2 p + h ln(RSS); BIC (4.30) = ln(h) p + h ln(RSS), p parameters.
"""

from __future__ import annotations

import numpy as np


def nrmse(real: np.ndarray, estimate: np.ndarray, normalizer: np.ndarray | None = None) -> np.ndarray:
    """Per-sample NRMSE (eq. 4.28) of (h, n) arrays; returns (h,)."""
    real, estimate = _pair(real, estimate, "nrmse")
    if real.ndim != 2:
        raise ValueError(f"nrmse: arrays must be (samples, dimensions), got shape {real.shape}")
    scale = np.max(np.abs(real), axis=0) if normalizer is None else np.asarray(normalizer, dtype=float)
    if np.any(scale <= 0):
        raise ValueError(f"nrmse: normalising values must be positive, got {scale} (is the real value all zero?)")
    return np.sqrt(np.mean(((real - estimate) / scale) ** 2, axis=1))


def mean_nrmse(real: np.ndarray, estimate: np.ndarray) -> float:
    """NRMSE averaged over the interval (Remark 4.7)."""
    return float(np.mean(nrmse(real, estimate)))


def nae(real: np.ndarray, estimate: np.ndarray, normalizer: np.ndarray | None = None) -> np.ndarray:
    """Normalised absolute error, elementwise."""
    real, estimate = _pair(real, estimate, "nae")
    scale = np.abs(real) if normalizer is None else np.abs(np.asarray(normalizer, dtype=float))
    if np.any(scale == 0):
        raise ValueError("nae: a normalising value is zero; pass a normalizer")
    return np.abs(real - estimate) / scale


def window_nae(real: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """NAE of a 2x2 impedance estimate against the true matrices of a window of trials (n, 2, 2).

    Section 4.5.4: the errors are normalised by "the maximum real values of the elements"
    of D_q and K_q (each averaged over [0, T_est]). Read here as the largest magnitude of
    any element of the true matrices of the window, one normaliser per matrix. Table 4.3
    supports that reading: its off-diagonal NAEs are smaller than the diagonal ones
    although the off-diagonal elements are about half as large.
    """
    real = np.asarray(real, dtype=float)
    return nae(real.mean(axis=0), estimate, np.full(real.shape[1:], np.abs(real).max()))


def rss(real: np.ndarray, estimate: np.ndarray) -> float:
    """Residual sum of squares (eq. 4.31) of (h, n) arrays, averaged over the n dimensions."""
    real, estimate = _pair(real, estimate, "rss")
    if real.ndim != 2:
        raise ValueError(f"rss: arrays must be (points, dimensions), got shape {real.shape}")
    return float(np.sum((real - estimate) ** 2) / real.shape[1])


def aic(rss_value: float, n_params: int, n_points: int) -> float:
    """Akaike information criterion of a least-squares fit (eq. 4.29)."""
    _check_rss(rss_value, n_points)
    return 2.0 * n_params + n_points * np.log(rss_value)


def bic(rss_value: float, n_params: int, n_points: int) -> float:
    """Bayesian information criterion of a least-squares fit (eq. 4.30)."""
    _check_rss(rss_value, n_points)
    return np.log(n_points) * n_params + n_points * np.log(rss_value)


def _pair(real: np.ndarray, estimate: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    real, estimate = np.asarray(real, dtype=float), np.asarray(estimate, dtype=float)
    if real.shape != estimate.shape:
        raise ValueError(f"{name}: real {real.shape} and estimate {estimate.shape} differ in shape")
    return real, estimate


def _check_rss(rss_value: float, n_points: int) -> None:
    if not rss_value > 0:
        raise ValueError(f"information criterion: RSS must be positive, got {rss_value!r}")
    if n_points < 1:
        raise ValueError(f"information criterion: need at least one data point, got {n_points}")
