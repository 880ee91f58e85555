"""The naive GP prior u_int ~ GP(0, kappa_SE) with ML-II hyperparameters (Algorithm 3.1 steps 1-3).

scikit-learn's GaussianProcessRegressor maximises the log marginal likelihood of
ConstantKernel * RBF (one length scale per input dimension) + WhiteKernel, zero prior mean
(normalize_y off, as the thesis' GP(0, .)). The likelihood is multi-modal (a white-noise
explanation with tiny length scales competes with the smooth one), so the fit starts from
length scales of 2 %, 10 % and 50 % of each input's spread, with seeded restarts each, and
keeps the highest log marginal likelihood. Its RBF is
exp(-r^2 / (2 l^2)), the convention of :mod:`.kernels`, so the trained {variance, length
scales} are copied unchanged to the estimated-force prior (eq. 3.10, step 3), and so is the
trained white-noise level (a hyperparameter of the naive prior too): without it the Bayesian
model, whose own noise is only sigma_v^2 = 1e-4 N^2, interpolates what the naive GP had
found to be noise.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from .kernels import SE

RESTARTS = 2
START_FRACTIONS = (0.02, 0.1, 0.5)


@dataclass
class NaiveGP:
    """One axis' trained naive GP: its SE hyperparameters, the trained noise, the regressor."""

    se: SE
    noise: float
    gpr: GaussianProcessRegressor

    def predict(self, xibar) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of the observed force (trained noise included)."""
        mean, sd = self.gpr.predict(np.asarray(xibar, float), return_std=True)
        return mean, sd ** 2


def train_naive(xibar, u, seed: int = 0) -> NaiveGP:
    """ML-II fit of the naive GP on inputs ``xibar`` (h, n) and forces ``u`` (h,)."""
    X = np.asarray(xibar, float)
    X = X[:, None] if X.ndim == 1 else X
    y = np.asarray(u, float).reshape(-1)
    spread = np.std(X, axis=0)
    spread = np.where(spread > 0, spread, 1.0)
    var = float(np.var(y)) or 1.0
    best = None
    for frac in START_FRACTIONS:
        kernel = (ConstantKernel(var, (1e-4 * var, 1e4 * var))
                  * RBF(frac * spread, [(1e-3 * s, 1e3 * s) for s in spread])
                  + WhiteKernel(1e-2 * var, (1e-8 * var, var)))
        gpr = GaussianProcessRegressor(kernel, normalize_y=False, n_restarts_optimizer=RESTARTS,
                                       random_state=seed)
        with warnings.catch_warnings():  # a hyperparameter at its bound is not fatal
            warnings.simplefilter("ignore", ConvergenceWarning)
            gpr.fit(X, y)
        if best is None or gpr.log_marginal_likelihood_value_ > best.log_marginal_likelihood_value_:
            best = gpr
    gpr = best
    k = gpr.kernel_
    se_part, white = k.k1, k.k2
    ls = np.atleast_1d(se_part.k2.length_scale).astype(float)
    return NaiveGP(SE(float(se_part.k1.constant_value), tuple(ls.tolist())), float(white.noise_level), gpr)
