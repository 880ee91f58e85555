"""The wrist tracking model of chapter 5: its equations, one function each.

Sections 5.2-5.3 of the thesis (../shared/seed/000_235e0bd8270516a0.txt),
parameters of 5.5.1-5.5.2. Angles in rad, torques in N m, flexion positive
(assumed: the thesis does not name a direction). The state of the tracking
dynamics is chi = [theta_w - theta_t, dtheta_w - dtheta_t] (eq. 5.7); the
kinematic error is e_theta = theta_t - theta_w = -chi_1 (below eq. 5.18).

Everything here works on numpy arrays of any shape (one value per trial), so
the rig's participant (:mod:`hicdev.models.wrist_participant`) and the
model-only dyad (:mod:`hicdev.models.wrist_dyad`) share the same code.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.linalg import solve_discrete_are

#: interaction functions eq. 5.31-5.34
INTERACTION_MODELS = ("1", "2a", "2b", "3")
#: eq. 5.35: amplitude (rad) and the two angular frequencies (rad/s)
TARGET_AMPLITUDE = 0.3229
TARGET_OMEGAS = (0.6464 * np.pi, 0.3478 * np.pi)
#: eq. 5.35: the start time t_t,0 is drawn from the zeros of theta_t in [0, 20] s
TARGET_START_WINDOW = 20.0


@dataclass(frozen=True)
class WristParams:
    """Parameters of the model; defaults are the thesis' (section in brackets)."""

    ts: float = 0.005                 # sample time, 200 Hz [5.5.1]
    inertia: float = 0.005            # iota, hand and manipulandum (kg m^2) [5.5.1]
    sigma_omega2: float = 10.0        # process noise variance (rad^2/s^4) [5.5.2]
    q_weights: tuple[float, float] = (1.0, 1.0)  # Q = diag(1, 1) [5.5.2]
    r: float = 10.0                   # LQR input weight [5.5.2]
    alpha_err: float = 2.5e3          # Nm/(rad^2 s) [5.5.2]
    beta_err: float = 0.2             # [5.5.2]
    alpha_meta: float = 3.0           # Nm/(rad s) [5.5.2]
    alpha_int_2a: float = 100.0       # Nm/(rad^2 s) [5.5.2]
    alpha_int_2b: float = 500.0       # Nm/(rad^2 s) [5.5.2]
    alpha_int_3: float = 12e3         # Nm/(rad^3 s) [5.5.2]
    beta_int_3: float = 1.1e3         # Nm/(rad^2 s) [5.5.2]
    k_w_min: float = 2.0              # lower bound of k_w, passive wrist stiffness (Nm/rad) [5.5.1]
    k_w_start: float = 2.0            # k_w at a trial's start: assumed, the lower bound (Fig. 5.11a rises from low)
    k_vc: float = 17.2                # virtual spring (Nm/rad) [5.4.2, 5.5.2]
    interaction: str = "3"            # which eta_int (eq. 5.31-5.34)
    #: coactivation torque per unit stiffness: a_CA = k_w * this (N m per Nm/rad = rad); assumed,
    #: about 1 N m of co-contraction per 10 Nm/rad; only a scale (the thesis normalises a_CA, 5.4.4)
    coactivation_per_stiffness: float = 0.1

    def __post_init__(self) -> None:
        if self.interaction not in INTERACTION_MODELS:
            raise ValueError(f"interaction must be one of {INTERACTION_MODELS}, got {self.interaction!r}")
        for name in ("ts", "inertia", "sigma_omega2", "r", "k_vc", "coactivation_per_stiffness"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.k_w_min <= self.k_w_start:
            raise ValueError(f"need 0 <= k_w_min <= k_w_start, got {self.k_w_min!r}, {self.k_w_start!r}")


# ---- target and wrist dynamics (eq. 5.1-5.7) ------------------------------

def transition_matrix(ts: float) -> np.ndarray:
    """A of eq. 5.3."""
    return np.array([[1.0, ts], [0.0, 1.0]])


def process_covariance(sigma_omega2: float, ts: float) -> np.ndarray:
    """Omega of eq. 5.4: white noise in the target's angular acceleration."""
    return sigma_omega2 * np.array([[ts**4 / 4, ts**3 / 2], [ts**3 / 2, ts**2]])


def input_vector(ts: float, inertia: float) -> np.ndarray:
    """b of eq. 5.6 as a column (2, 1)."""
    return np.array([[0.0], [ts / inertia]])


def sample_target_process(rng: np.random.Generator, n: int, p: WristParams) -> np.ndarray:
    """n samples of the target model eq. 5.1-5.2 from rest: rows [theta_t, dtheta_t]."""
    a = transition_matrix(p.ts)
    w = rng.multivariate_normal(np.zeros(2), process_covariance(p.sigma_omega2, p.ts), size=n)
    out = np.zeros((n, 2))
    for k in range(1, n):
        out[k] = a @ out[k - 1] + w[k - 1]
    return out


def wrist_step(theta: np.ndarray, dtheta: np.ndarray, torque: np.ndarray,
               p: WristParams) -> tuple[np.ndarray, np.ndarray]:
    """One step of eq. 5.5: theta += ts dtheta; dtheta += ts / iota * torque (the total torque)."""
    return theta + p.ts * dtheta, dtheta + (p.ts / p.inertia) * torque


def coupling_torque(theta_partner: np.ndarray, theta: np.ndarray, k_vc: float) -> np.ndarray:
    """tau_VC of eq. 5.15 on the wrist at ``theta``."""
    return k_vc * (theta_partner - theta)


def multisine_target(t_t: np.ndarray) -> np.ndarray:
    """theta_t of eq. 5.35 (rad) at target time t_t = t_t,0 + t."""
    w1, w2 = TARGET_OMEGAS
    return TARGET_AMPLITUDE * np.sin(w1 * t_t) * np.sin(w2 * t_t)


def multisine_target_velocity(t_t: np.ndarray) -> np.ndarray:
    """d theta_t / dt of eq. 5.35 (rad/s)."""
    w1, w2 = TARGET_OMEGAS
    return TARGET_AMPLITUDE * (w1 * np.cos(w1 * t_t) * np.sin(w2 * t_t)
                               + w2 * np.sin(w1 * t_t) * np.cos(w2 * t_t))


def target_start_times(window: float = TARGET_START_WINDOW) -> np.ndarray:
    """The set {t_t,0 in [0, window] | theta_t(t_t,0) = 0} of eq. 5.35, sorted (s).

    theta_t is a product of two sines, so its zeros are k pi / omega_i.
    """
    zeros = {0.0}
    for w in TARGET_OMEGAS:
        k = np.arange(1, int(np.floor(window * w / np.pi)) + 1)
        zeros.update((k * np.pi / w).tolist())
    return np.array(sorted(zeros))


def draw_target_start(rng: np.random.Generator, n: int | None = None) -> np.ndarray | float:
    """t_t,0 drawn uniformly from :func:`target_start_times` (the set is finite, so uniform over it)."""
    starts = target_start_times()
    return float(rng.choice(starts)) if n is None else rng.choice(starts, size=n)


# ---- reciprocal activation (eq. 5.16-5.17) ---------------------------------

def lqr_gain(p: WristParams) -> np.ndarray:
    """lambda (1, 2) of eq. 5.16 minimising eq. 5.17 for the state equation 5.7."""
    return _lqr_gain(p.ts, p.inertia, tuple(p.q_weights), p.r).copy()


@lru_cache(maxsize=64)  # a trial start must not wait for a Riccati solve
def _lqr_gain(ts: float, inertia: float, q_weights: tuple[float, float], r_weight: float) -> np.ndarray:
    a, b = transition_matrix(ts), input_vector(ts, inertia)
    q, r = np.diag(q_weights), np.array([[r_weight]])
    s = solve_discrete_are(a, b, q, r)
    return np.linalg.solve(r + b.T @ s @ b, b.T @ s @ a)


# ---- observations (eq. 5.19-5.25) and the error estimate SD (eq. 5.29-5.30) --

def haptic_noise_sd(partner_sigma_v: float, sigma_vc: float) -> float:
    """sigma_nu_h of eq. 5.24: the partner's visual noise plus the virtual spring's."""
    return float(np.sqrt(partner_sigma_v**2 + sigma_vc**2))


def observation_model(sigma_v: float, sigma_h: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H, N): eq. 5.21 alone, eq. 5.25 with a haptic observation of SD ``sigma_h``."""
    if sigma_h is None:
        return np.array([[1.0, 0.0]]), np.array([[sigma_v**2]])
    return np.array([[1.0, 0.0], [1.0, 0.0]]), np.diag([sigma_v**2, sigma_h**2])


def error_estimate_sd(sigma_v: float, sigma_h: float | None = None) -> float:
    """sigma_e_hat: eq. 5.29 alone, eq. 5.30 coupled."""
    if sigma_h is None:
        return float(sigma_v)
    den = sigma_v**2 + sigma_h**2
    return float(np.sqrt(sigma_v**2 * sigma_h**2 / den)) if den > 0 else 0.0


def stationary_covariance(p: WristParams, h: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The a-priori P the filter converges to: the fixed point of eq. 5.11, 5.12 and 5.14.

    A trial's filter starts here: the noise is "known from experience" (5.2.1).
    The filter's Riccati equation is the dual of the LQR's: solved by
    ``solve_discrete_are(A^T, H^T, Omega, N)``; N must be positive definite.
    """
    key = (p.ts, p.sigma_omega2, tuple(map(tuple, np.asarray(h, float))), tuple(map(tuple, np.asarray(n, float))))
    return _stationary_covariance(*key).copy()


@lru_cache(maxsize=256)
def _stationary_covariance(ts: float, sigma_omega2: float, h: tuple, n: tuple) -> np.ndarray:
    a, omega = transition_matrix(ts), process_covariance(sigma_omega2, ts)
    return solve_discrete_are(a.T, np.array(h).T, omega, np.array(n))


# ---- stiffness modulation (eq. 5.26-5.34) ----------------------------------

def eta_err(e_hat: np.ndarray, sd: float, p: WristParams) -> np.ndarray:
    """Kinematic error function eq. 5.28."""
    excess = np.abs(e_hat) - p.beta_err * sd
    return np.where(excess >= 0.0, p.alpha_err * excess, 0.0)


def eta_int(gap: np.ndarray, sigma_v: float, p: WristParams) -> np.ndarray:
    """Interaction function eq. 5.31-5.34 of ``p.interaction``; gap = |theta~_w - theta_w| (rad)."""
    gap = np.abs(gap)
    if p.interaction == "1":
        return np.zeros_like(gap)
    if p.interaction == "2a":
        return p.alpha_int_2a * gap
    if p.interaction == "2b":
        return -p.alpha_int_2b * gap
    return (-p.alpha_int_3 * sigma_v + p.beta_int_3) * gap


def stiffness_rate(e_hat: np.ndarray, sd: float, gap: np.ndarray, sigma_v: float, p: WristParams) -> np.ndarray:
    """dk_w/dt of eq. 5.27 (Nm/(rad s))."""
    return eta_err(e_hat, sd, p) + eta_int(gap, sigma_v, p) - p.alpha_meta


def stiffness_step(k_w: np.ndarray, rate: np.ndarray, p: WristParams) -> np.ndarray:
    """Eq. 5.26 with the lower bound of 5.5.1."""
    return np.maximum(k_w + rate * p.ts, p.k_w_min)


def eta_int_3_sign_change(p: WristParams) -> float:
    """sigma_v (rad) where eta_int,3 changes sign: beta_int,3 / alpha_int,3."""
    return p.beta_int_3 / p.alpha_int_3


# ---- muscle activations behind the torques (eq. 5.37-5.38) -----------------

def muscle_activations(tau_net: np.ndarray, k_w: np.ndarray,
                       p: WristParams) -> tuple[np.ndarray, np.ndarray]:
    """Torque-calibrated (a_FCR, a_ECRL) in N m for a net muscle torque and a wrist stiffness.

    Signed as the torques they make: FCR flexes (a_FCR >= 0), ECRL extends
    (a_ECRL <= 0); eq. 5.37 sums them to the net torque and eq. 5.38 takes the
    smaller magnitude as the co-contracted part. The net torque goes to the
    muscle that makes it; both carry the coactivation a_CA = k_w * gain.
    """
    a_ca = np.asarray(k_w) * p.coactivation_per_stiffness
    tau_net = np.asarray(tau_net)
    return np.maximum(tau_net, 0.0) + a_ca, np.minimum(tau_net, 0.0) - a_ca


def reciprocal_activation(a_fcr: np.ndarray, a_ecrl: np.ndarray) -> np.ndarray:
    """a_RA of eq. 5.37."""
    return a_fcr + a_ecrl


def coactivation(a_fcr: np.ndarray, a_ecrl: np.ndarray) -> np.ndarray:
    """a_CA of eq. 5.38."""
    return np.minimum(np.abs(a_fcr), np.abs(a_ecrl))
