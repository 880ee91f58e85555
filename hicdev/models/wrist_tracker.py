"""What goes on in the tracking person: Kalman estimate, LQR, stiffness modulation (chapter 5).

A :class:`Tracker` is ``n`` people in the same situation (same visual noise,
same partner noise) at once, one per column: the filterpy Kalman filter holds
the estimates as a (2, n) matrix, since its predict and update are matrix
products. The rig's participant is a tracker with n = 1
(:mod:`hicdev.models.wrist_participant`); the model-only dyad steps two
trackers of n trials each (:mod:`hicdev.models.wrist_dyad`).

One :meth:`Tracker.step` is one model sample kappa (200 Hz):

1. predict (eq. 5.13-5.14) with the previous sample's total torque
   tau_RA + tau_CA + tau_VC (skipped at the trial's first sample);
2. observe z_v (eq. 5.19) and, coupled, z_h (eq. 5.22) and update (eq. 5.10-5.12);
3. k_w from the previous sample's rate (eq. 5.26, lower bound of 5.5.1);
4. tau_RA = -lambda chi_hat (eq. 5.16), tau_CA = k_w e_hat (eq. 5.18);
5. the rate dk_w/dt for the next sample (eq. 5.27-5.34).

The haptic observation z_h is the thesis' own shortcut (Remark 5.3): it is
made here from the true target and the partner's visual noise SD, which a
person could not know. This is the only place that does so.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter

from hicdev.models import wrist
from hicdev.models.wrist import WristParams


class Tracker:
    """``n`` tracking wrists with visual noise SD ``sigma_v`` (rad).

    ``partner_sigma_v`` None: solo (eq. 5.21, 5.29); else coupled to a partner
    of that visual noise SD, with haptic noise eq. 5.24 from ``sigma_vc``
    (eq. 5.25, 5.30). ``rng`` draws the observation noise: one (2, n)
    standard-normal block per sample, solo or not, so streams stay aligned.

    The filter starts at its stationary covariance, where eq. 5.11-5.14 keep
    it; ``steady_state`` (n = 1 only) then uses filterpy's steady-state
    predict/update with that fixed gain: the same estimate, a fifth of the
    cost, for the rig's participant. :meth:`step1` is that step for the one
    person at a rig's handle in scalar floats (numpy on one column costs
    about 70 us per sample, two people at 1 kHz a third of the rig's cycle).
    """

    def __init__(self, p: WristParams, n: int, sigma_v: float, rng: np.random.Generator,
                 partner_sigma_v: float | None = None, sigma_vc: float = 0.0, steady_state: bool = False) -> None:
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n must be an int >= 1, got {n!r}")
        if not (np.isfinite(sigma_v) and sigma_v > 0):
            # sigma_v = 0 makes the filter trust vision fully (deadbeat); against the 1 kHz plant
            # the loop then runs away (docs/wrist-model.md)
            raise ValueError(f"sigma_v must be a finite SD > 0 rad, got {sigma_v!r}")
        if partner_sigma_v is not None and not (np.isfinite(partner_sigma_v) and partner_sigma_v >= 0):
            raise ValueError(f"partner_sigma_v must be a finite SD >= 0 rad or None, got {partner_sigma_v!r}")
        self.p, self.n, self.rng = p, n, rng
        self.coupled = partner_sigma_v is not None
        self.sigma_v = float(sigma_v)
        self.sigma_h = wrist.haptic_noise_sd(partner_sigma_v, sigma_vc) if self.coupled else None
        if self.coupled and not self.sigma_h > 0:
            raise ValueError("a coupled trial needs haptic noise: partner_sigma_v or sigma_vc must be > 0")
        self.sigma_e = wrist.error_estimate_sd(self.sigma_v, self.sigma_h)  # eq. 5.29 / 5.30
        self.gain = wrist.lqr_gain(p)
        self._h, noise = wrist.observation_model(self.sigma_v, self.sigma_h)
        self._sd = np.sqrt(np.diag(noise))[:, None]
        kf = KalmanFilter(dim_x=2, dim_z=self._h.shape[0], dim_u=1)
        kf.F = wrist.transition_matrix(p.ts)
        kf.Q = wrist.process_covariance(p.sigma_omega2, p.ts)
        kf.B = wrist.input_vector(p.ts, p.inertia)
        kf.H, kf.R = self._h, noise
        kf.x = np.zeros((2, n))
        kf.P = wrist.stationary_covariance(p, self._h, noise)
        if steady_state:
            if n != 1:
                raise ValueError("steady_state works on one column (n = 1); filterpy's steady-state update "
                                 "takes a single measurement vector")
            kf.K = kf.P @ self._h.T @ np.linalg.inv(self._h @ kf.P @ self._h.T + noise)
            kf.P = (np.eye(2) - kf.K @ self._h) @ kf.P  # the stationary posterior, for estimate_sd
        self.steady_state = steady_state
        self.kf = kf
        self._scalar = None  # step1's constants, made at its first call
        self._noise_blk: list[float] = []
        self._noise_i = 0
        self.k_w = np.full(n, p.k_w_start)
        self._rate = np.zeros(n)
        self._u = np.zeros((1, n))
        self._first = True
        self.e_hat = np.zeros(n)
        self.tau_ra = np.zeros(n)
        self.tau_ca = np.zeros(n)

    def step(self, theta_w: np.ndarray, theta_t: np.ndarray, tau_vc: np.ndarray,
             gap: np.ndarray) -> np.ndarray:
        """One model sample: the muscle torque tau_RA + tau_CA (n,) to hold until the next.

        ``theta_w`` wrist angle, ``theta_t`` the true target shown, ``tau_vc``
        the coupling torque now (eq. 5.15; zero solo), ``gap`` = |theta~_w - theta_w|.
        """
        p, kf = self.p, self.kf
        if self._first:
            self._first = False
        else:
            if self.steady_state:
                kf.predict_steadystate(u=self._u)
            else:
                kf.predict(u=self._u)
            self.k_w = wrist.stiffness_step(self.k_w, self._rate, p)
        noise = self.rng.standard_normal((2, self.n))
        z = (theta_w - theta_t) + self._sd * noise[: self._h.shape[0]]
        if self.steady_state:
            kf.update_steadystate(z)
        else:
            kf.update(z, H=self._h)
        chi = kf.x
        self.e_hat = -chi[0]
        self.tau_ra = -(self.gain @ chi)[0]
        self.tau_ca = self.k_w * self.e_hat
        self._rate = wrist.stiffness_rate(self.e_hat, self.sigma_e, gap, self.sigma_v, p)
        torque = self.tau_ra + self.tau_ca
        self._u = (torque + tau_vc)[None, :]
        return torque

    def step1(self, theta_w: float, theta_t: float, tau_vc: float, gap: float) -> float:
        """:meth:`step` for one person (steady_state, n = 1) in scalar floats; the torque (N m).

        The same equations in the same order, so the same estimate to rounding
        (tests/test_wrist_model.py); the state (``kf.x``, ``k_w``, ``e_hat``,
        ``tau_ra``, ``tau_ca``) is kept in the same arrays for the ground truth.
        The noise is drawn 512 samples at a time: the same stream as one (2, 1)
        block per sample.
        """
        c = self._scalar
        if c is None:
            c = self._scalar = self._scalar_constants()
        (f00, f01, f10, f11, b0, b1, k00, k01, k10, k11, sd0, sd1, g0, g1, two_obs, ts, k_w_min,
         beta_sd, alpha_err, int_gain, alpha_meta) = c
        x = self.kf.x
        x0, x1 = float(x[0, 0]), float(x[1, 0])
        k_w = float(self.k_w[0])
        if self._first:
            self._first = False
        else:
            u = self._u1
            x0, x1 = f00 * x0 + f01 * x1 + b0 * u, f10 * x0 + f11 * x1 + b1 * u  # x = F x + B u
            k_w = k_w + self._rate1 * ts
            if k_w < k_w_min:
                k_w = k_w_min
        i = self._noise_i
        blk = self._noise_blk
        if i + 2 > len(blk):
            blk = self._noise_blk = self.rng.standard_normal(1024).tolist()
            i = 0
        self._noise_i = i + 2
        e = theta_w - theta_t
        y0 = (e + sd0 * blk[i]) - x0  # y = z - H x
        if two_obs:
            y1 = (e + sd1 * blk[i + 1]) - x0
            x0, x1 = x0 + (k00 * y0 + k01 * y1), x1 + (k10 * y0 + k11 * y1)  # x = x + K y
        else:
            x0, x1 = x0 + k00 * y0, x1 + k10 * y0
        e_hat = -x0
        tau_ra = -(g0 * x0 + g1 * x1)
        tau_ca = k_w * e_hat
        excess = abs(e_hat) - beta_sd
        self._rate1 = ((alpha_err * excess if excess >= 0.0 else 0.0) + int_gain * abs(gap)) - alpha_meta
        torque = tau_ra + tau_ca
        self._u1 = torque + tau_vc
        x[0, 0], x[1, 0] = x0, x1
        self.k_w[0], self.e_hat[0], self.tau_ra[0], self.tau_ca[0] = k_w, e_hat, tau_ra, tau_ca
        return torque

    def _scalar_constants(self) -> tuple:
        if not (self.steady_state and self.n == 1):
            raise ValueError("step1 is the one-person steady-state step: make the Tracker with n = 1, "
                             "steady_state=True")
        p, kf = self.p, self.kf
        f, b, k, g = kf.F.tolist(), kf.B[:, 0].tolist(), kf.K.tolist(), self.gain[0].tolist()
        two_obs = self._h.shape[0] == 2
        sd = self._sd[:, 0].tolist() + [0.0]
        int_gain = {"1": 0.0, "2a": p.alpha_int_2a, "2b": -p.alpha_int_2b,
                    "3": -p.alpha_int_3 * self.sigma_v + p.beta_int_3}[p.interaction]  # eq. 5.31-5.34
        self._rate1, self._u1 = float(self._rate[0]), float(self._u[0, 0])
        return (f[0][0], f[0][1], f[1][0], f[1][1], b[0], b[1], k[0][0], k[0][1] if two_obs else 0.0,
                k[1][0], k[1][1] if two_obs else 0.0, sd[0], sd[1], g[0], g[1], two_obs, p.ts, p.k_w_min,
                p.beta_err * self.sigma_e, p.alpha_err, int_gain, p.alpha_meta)

    @property
    def estimate_sd(self) -> float:
        """SD of the filter's estimate of chi_1 after the last update (sqrt P_11)."""
        return math.sqrt(self.kf.P[0, 0])  # math: numpy on one value costs microseconds

    def activations1(self) -> tuple[float, float, float, float]:
        """(a_FCR, a_ECRL, a_RA, a_CA) of the one person (n = 1) in floats: :meth:`activations` and
        eq. 5.37-5.38 as :func:`~hicdev.models.wrist.muscle_activations`, without numpy on scalars."""
        tau_net = float(self.tau_ra[0]) + float(self.tau_ca[0])
        a_ca = float(self.k_w[0]) * self.p.coactivation_per_stiffness
        a_fcr = (tau_net if tau_net > 0.0 else 0.0) + a_ca
        a_ecrl = (tau_net if tau_net < 0.0 else 0.0) - a_ca
        return a_fcr, a_ecrl, a_fcr + a_ecrl, min(abs(a_fcr), abs(a_ecrl))

    def activations(self) -> tuple[np.ndarray, np.ndarray]:
        """(a_FCR, a_ECRL) behind the last torque: the net muscle torque tau_RA + tau_CA and k_w."""
        return wrist.muscle_activations(self.tau_ra + self.tau_ca, self.k_w, self.p)
