"""The Bayesian impedance model of thesis chapter 3 (sections 3.3-3.4), one Cartesian axis i at a time.

Priors (eqs. 3.6-3.10): m ~ N(mu_m, s2_m); d(xi), k(xi) ~ GP(mu_d, kappa_d), GP(mu_k, kappa_k);
x_d(gamma) ~ GP(mu_xd, kappa_xd); u_eps(xibar) ~ GP(0, kappa_ueps). The impedance force
u_imp = m e'' + d e' + k e (e = x_d - x, eq. 3.5) is approximated as a GP (eq. 3.11) with the
mean of eq. 3.12 and the impedance kernel of eq. 3.21 (the PD kernel eq. 3.18 inside it); the
interaction force u_int = u_imp + u_eps + v (eq. 3.4) has the interaction kernel eq. 3.25.
Conditioning on observed forces gives the desired trajectory (eqs. 3.29-3.33) and the
predicted force (eq. 3.24).

Inputs of a sample (:class:`Inputs`): gamma with its time derivatives (gamma = t, x or
[x, x'], :func:`inputs`), the input xi of d and k, the input xibar of u_eps, the axis' state
x, x', x'' and the EMV of the desired trajectory with its time derivatives (default: the
equilibrium definition eq. 3.26, mu_xd = x).

Numerics: one Cholesky factor of K_uint + JITTER * mean(diag) I (scipy cho_factor), solves
with cho_solve; no explicit inverse. JITTER = 1e-10 relative: below the smallest noise the
model is used with (sigma_v^2 = 1e-4 N^2 against force variances of ~1 N^2) and only there
so that a model with every variance zero still factors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular

from .kernels import SE, contractions, contractions_matrix, se, se_matrix, weighted_sum

#: relative jitter added to the diagonal of K_uint before the Cholesky factorisation
JITTER = 1e-10
GAMMAS = ("t", "x", "xv")


@dataclass(frozen=True)
class Priors:
    """Prior parameters of one axis: EMVs, variances and SE hyperparameters (section 3.4.1).

    ``d`` and ``k`` None: deterministic damping and stiffness (sigma_d^2 = sigma_k^2 = 0, as in
    3.5.3-3.5.4). ``u_eps`` None: the estimated-force prior off; ``u_eps_white``: the white part
    of its kernel (the naive GP's trained noise level, copied with its SE in Algorithm 3.1 step
    3). ``noise``: sigma_v^2 (N^2).
    """

    mu_m: float
    mu_d: float
    mu_k: float
    xd: SE
    noise: float
    sigma_m2: float = 0.0
    d: SE | None = None
    k: SE | None = None
    u_eps: SE | None = None
    u_eps_white: float = 0.0

    def __post_init__(self) -> None:
        if self.noise < 0 or self.sigma_m2 < 0 or self.u_eps_white < 0:
            raise ValueError("the noise and inertia variances must be >= 0")


@dataclass
class Inputs:
    """h samples of one axis: gamma (h, n_gamma) and its time derivatives, xi, xibar, state, EMV."""

    gamma: np.ndarray
    dgamma: np.ndarray
    ddgamma: np.ndarray
    xi: np.ndarray
    xibar: np.ndarray
    x: np.ndarray
    dx: np.ndarray
    ddx: np.ndarray
    mu_xd: np.ndarray | None = None  # EMV of x_d and its time derivatives; None: eq. 3.26
    dmu_xd: np.ndarray | None = None
    ddmu_xd: np.ndarray | None = None
    _emv: tuple = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        h = len(self.x)
        for name in ("gamma", "dgamma", "ddgamma", "xi", "xibar"):
            a = np.asarray(getattr(self, name), float)
            if a.ndim == 1:
                a = a[:, None]
            if a.shape[0] != h:
                raise ValueError(f"Inputs.{name} has {a.shape[0]} rows, the state {h}")
            setattr(self, name, a)
        for name in ("x", "dx", "ddx"):
            setattr(self, name, np.asarray(getattr(self, name), float).reshape(h))
        given = [self.mu_xd is None, self.dmu_xd is None, self.ddmu_xd is None]
        if any(given) and not all(given):
            raise ValueError("give the EMV of x_d with both its time derivatives, or none (eq. 3.26)")
        if self.mu_xd is None:
            self._emv = (self.x, self.dx, self.ddx)
        else:
            self._emv = tuple(np.asarray(a, float).reshape(h) for a in (self.mu_xd, self.dmu_xd, self.ddmu_xd))

    def __len__(self) -> int:
        return len(self.x)

    @property
    def emv(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._emv

    def error_means(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """E[e], E[e'], E[e''] (eq. 3.12's brackets)."""
        mu, dmu, ddmu = self.emv
        return mu - self.x, dmu - self.dx, ddmu - self.ddx

    def subset(self, idx) -> "Inputs":
        mu = None if self.mu_xd is None else (self.mu_xd[idx], self.dmu_xd[idx], self.ddmu_xd[idx])
        return Inputs(self.gamma[idx], self.dgamma[idx], self.ddgamma[idx], self.xi[idx], self.xibar[idx],
                      self.x[idx], self.dx[idx], self.ddx[idx], *(mu or (None, None, None)))


def inputs(t, X, dX, ddX, axis: int, gamma: str = "x", mu_xd=None) -> Inputs:
    """The model inputs of one axis from a 2-D trajectory (t (h,), X, dX, ddX (h, 2)).

    gamma = "t": gamma = t (xi = xibar = t); "x": gamma = x = [x1, x2] (xi = xibar = [x, x']);
    "xv": gamma = [x, x'] with the jerk terms set to zero (section 3.6.2: gamma'' = [x'', 0];
    xi = xibar = [x, x']). ``mu_xd``: None (eq. 3.26) or (mu, mu', mu'') of this axis.
    """
    t = np.asarray(t, float)
    X, dX, ddX = (np.asarray(a, float) for a in (X, dX, ddX))
    if gamma not in GAMMAS:
        raise ValueError(f"gamma must be one of {GAMMAS}, got {gamma!r}")
    state = np.hstack([X, dX])
    if gamma == "t":
        g, dg, ddg = t[:, None], np.ones((len(t), 1)), np.zeros((len(t), 1))
        xi = t[:, None]
    elif gamma == "x":
        g, dg, ddg, xi = X, dX, ddX, state
    else:
        g, dg, ddg, xi = state, np.hstack([dX, ddX]), np.hstack([ddX, np.zeros_like(ddX)]), state
    mu = (None, None, None) if mu_xd is None else mu_xd
    return Inputs(g, dg, ddg, xi, xi, X[:, axis], dX[:, axis], ddX[:, axis], *mu)


# ----------------------------------------------------------------------------- kernels


def mean_force(p: Priors, a: Inputs) -> np.ndarray:
    """E[u_imp] = E[u_int], eq. 3.12 (zero under the equilibrium definition 3.26)."""
    e, de, dde = a.error_means()
    return p.mu_m * dde + p.mu_d * de + p.mu_k * e


def _pair(a: Inputs, b: Inputs, diag: bool):
    """Broadcast views of two input sets: outer (nA, nB) or paired (diagonal, len(a) == len(b))."""
    if diag:
        return (lambda x: x), (lambda x: x)
    return (lambda x: x[:, None]), (lambda x: x[None, :])


def _se(a: np.ndarray, b: np.ndarray, kern: SE, diag: bool) -> np.ndarray:
    return se(a, b, kern) if diag else se_matrix(a, b, kern)


def impedance_kernel(p: Priors, a: Inputs, b: Inputs, diag: bool = False) -> np.ndarray:
    """kappa_uimp (eq. 3.21 with the PD kernel eq. 3.18), matrix or (``diag``) paired values."""
    A, B = _pair(a, b, diag)
    p.xd.check_inputs(a.gamma, "gamma")
    contract = contractions if diag else contractions_matrix
    c = contract(a.gamma, a.dgamma, a.ddgamma, b.gamma, b.dgamma, b.ddgamma, p.xd)
    ea, dea, ddea = (A(v) for v in a.error_means())
    eb, deb, ddeb = (B(v) for v in b.error_means())
    md, mk, mm = p.mu_d, p.mu_k, p.mu_m
    kd = _se(a.xi, b.xi, p.d, diag) if p.d is not None else 0.0
    kk = _se(a.xi, b.xi, p.k, diag) if p.k is not None else 0.0
    # eq. 3.21 with eq. 3.18: the x_d-kernel terms, then the terms of the impedance's own variances
    k = weighted_sum(c, mm * mm + p.sigma_m2, mm * md, mm * mk, md * md + kd, md * mk, mk * mk + kk)
    if p.sigma_m2:
        k = k + ddea * ddeb * p.sigma_m2
    if p.d is not None:
        k = k + dea * deb * kd
    if p.k is not None:
        k = k + ea * eb * kk
    return k


def interaction_kernel(p: Priors, a: Inputs, b: Inputs, diag: bool = False) -> np.ndarray:
    """kappa_uint = kappa_uimp + kappa_ueps (eq. 3.25); sigma_v^2 is added where a sample meets itself."""
    k = impedance_kernel(p, a, b, diag)
    if p.u_eps is not None:
        p.u_eps.check_inputs(a.xibar, "xibar")
        k = k + _se(a.xibar, b.xibar, p.u_eps, diag)
    return k


def force_xd_covariance(p: Priors, a: Inputs, star: Inputs) -> np.ndarray:
    """Cov[u_int(xibar_j), x_d(gamma_*)] (h, n_*), eq. 3.31: mu_m D^2 kappa + mu_d D kappa + mu_k kappa."""
    zero = np.zeros_like(star.gamma)
    g, uv, uw, *_ = contractions_matrix(a.gamma, a.dgamma, a.ddgamma, star.gamma, zero, zero, p.xd)
    vv = np.sum(a.dgamma * p.xd.precision * a.dgamma, 1)[:, None]
    # D kappa = -(u.v) kappa, D^2 kappa = ((u.v)^2 - v P v - u.w) kappa (kernels module docstring)
    return (p.mu_m * (uv * uv - vv - uw) - p.mu_d * uv + p.mu_k) * g


# ----------------------------------------------------------------------------- the model


def white(p: Priors) -> float:
    """What a sample adds where it meets itself: sigma_v^2 and the white part of u_eps's kernel."""
    return p.noise + (p.u_eps_white if p.u_eps is not None else 0.0)


class BayesianImpedanceModel:
    """Algorithm 3.1 steps 6-7 for one axis, given the priors (steps 1-5: :mod:`.naive`, the caller).

    ``fit(train, u)`` factors K_uint once; :meth:`predict_force` (eq. 3.24 conditioned) and
    :meth:`infer_desired` (eqs. 3.32-3.33) reuse the factor.
    """

    def __init__(self, priors: Priors):
        self.p = priors

    def fit(self, train: Inputs, u) -> "BayesianImpedanceModel":
        u = np.asarray(u, float).reshape(-1)
        if len(u) != len(train):
            raise ValueError(f"{len(u)} forces for {len(train)} training inputs")
        K = interaction_kernel(self.p, train, train)
        K[np.diag_indices_from(K)] += white(self.p)
        scale = float(np.mean(np.diag(K)))
        K[np.diag_indices_from(K)] += JITTER * (scale if scale > 0 else 1.0)
        try:
            self._chol = cho_factor(K, lower=True, check_finite=True)
        except np.linalg.LinAlgError:
            raise ValueError("the interaction kernel matrix is not positive definite (the priors' variances "
                             "are all zero and sigma_v^2 = 0?)") from None
        self.train = train
        self._alpha = cho_solve(self._chol, u - mean_force(self.p, train))
        return self

    def predict_force(self, test: Inputs) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of the observed interaction force u_int at ``test`` (its white parts included)."""
        Ks = interaction_kernel(self.p, self.train, test)
        mean = mean_force(self.p, test) + Ks.T @ self._alpha
        kss = interaction_kernel(self.p, test, test, diag=True) + white(self.p)
        var = kss - self._quad(Ks)
        return mean, np.maximum(var, 0.0)

    def infer_desired(self, test: Inputs) -> tuple[np.ndarray, np.ndarray]:
        """E[x_d,*] (eq. 3.33) and its variance (eq. 3.32) at the test inputs gamma_*."""
        C = force_xd_covariance(self.p, self.train, test)
        mean = test.emv[0] + C.T @ self._alpha
        var = self.p.xd.variance - self._quad(C)
        return mean, np.maximum(var, 0.0)

    def _quad(self, C: np.ndarray) -> np.ndarray:
        """diag(C^T K^-1 C) = column sums of (L^-1 C)^2: one triangular solve."""
        V = solve_triangular(self._chol[0], C, lower=True, check_finite=False)
        return np.sum(V * V, axis=0)
