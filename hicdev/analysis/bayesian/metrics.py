"""Prediction metrics of section 3.5: SMSE (eq. 3.34) and MSLL (eqs. 3.35-3.36).

Arrays are (h, n): h test samples of n output dimensions; both metrics are averaged over the
dimensions. MSLL follows Rasmussen & Williams (2006, section 2.5), the thesis' reference
[79]: the negative log probability of each test output under the model (eq. 3.36) minus that
under a Gaussian with the mean and variance of the training outputs, averaged over the test
samples. (Eq. 3.35 as printed adds the second log; the standardisation subtracts it.)
Negative MSLL: better than the trivial model.
"""

from __future__ import annotations

import numpy as np


def _cols(a) -> np.ndarray:
    a = np.asarray(a, float)
    return a[:, None] if a.ndim == 1 else a


def smse(real, predicted) -> float:
    """Eq. 3.34: mean squared residual over the variance of the test outputs, averaged over dimensions."""
    real, predicted = _cols(real), _cols(predicted)
    if real.shape != predicted.shape:
        raise ValueError(f"smse: shapes differ, {real.shape} vs {predicted.shape}")
    var = np.var(real, axis=0)
    if np.any(var <= 0):
        raise ValueError("smse: a test output is constant (zero variance)")
    return float(np.mean(np.mean((predicted - real) ** 2, axis=0) / var))


def neg_log_prob(real, mean, var) -> np.ndarray:
    """Eq. 3.36 per sample: -log N(real | mean, var)."""
    var = np.asarray(var, float)
    if np.any(var <= 0):
        raise ValueError("neg_log_prob: predictive variances must be > 0")
    return 0.5 * np.log(2 * np.pi * var) + (np.asarray(real) - np.asarray(mean)) ** 2 / (2 * var)


def msll(real, mean, var, train) -> float:
    """Eqs. 3.35-3.36: mean standardised log loss against the training outputs ``train`` (h_train, n)."""
    real, mean, var, train = _cols(real), _cols(mean), _cols(var), _cols(train)
    if not real.shape == mean.shape == var.shape or train.shape[1] != real.shape[1]:
        raise ValueError("msll: real, mean and var must have one shape and train as many columns")
    trivial = neg_log_prob(real, np.mean(train, axis=0), np.var(train, axis=0))
    return float(np.mean(np.mean(neg_log_prob(real, mean, var) - trivial, axis=0)))
