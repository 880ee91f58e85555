"""Six-muscle model of the arm (thesis eqs. 2.2-2.3, 2.14-2.15, 3.37-3.39, section 3.5.1).

Muscles, in this order: single-joint shoulder flexor and extensor, single-joint
elbow flexor and extensor, biarticular flexor and extensor. "Flexor" is the
muscle whose tension gives positive (counter-clockwise) joint torque.

Sign convention: the moment-arm matrix R (6 x 2) maps muscle tensions to
joint torques, tau = R^T chi (eq. 2.2 with J_lambda^T = R^T), and the muscle
tracking error is the stretch relative to the desired length,
e_lambda = R (q_d - q): a muscle longer than desired pulls harder, so that
chi_imp = D e_lambda' + K e_lambda (eq. 3.38) restores the desired posture.
Then K_q = R^T K_lambda R and D_q = R^T D_lambda R (eqs. 2.14-2.15 in the
window before the delayed feedback acts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

N_MUSCLES = 6
MUSCLE_NAMES = ("shoulder_flexor", "shoulder_extensor", "elbow_flexor", "elbow_extensor",
                "biarticular_flexor", "biarticular_extensor")
#: activation-dependence of the muscle stiffness, eq. 3.39
STIFFNESS_ACTIVATION_GAIN = 0.035
#: D_lambda = K_lambda / 12, eq. 3.39
DAMPING_RATIO = 1.0 / 12.0


@dataclass(frozen=True)
class MuscleParams:
    """Muscle-level parameters; defaults are the thesis values and the choices of docs/arm-model.md.

    moment_arms: (r_s, r_e, r_b1, r_b2) in m: shoulder pair, elbow pair, and the
      biarticular pair at shoulder and elbow; antagonists have equal and opposite arms.
    alpha_k: intrinsic stiffness parameter alpha_K of eq. 3.39 (N/m).
    delay: simulated feedback delay delta_sim (s), 60 ms (section 3.5.1) or 115 ms (4.5.1).
    feedback_kp, feedback_kd: PD gains of the delayed muscle-level feedback (N/m, N s/m).
    noise_gain: alpha_v of section 3.5.1; noise_cutoff: f_c,v (Hz); noise_rate: rate (Hz)
      at which the noise is generated (the thesis' simulation rate, 500 Hz).
    """

    moment_arms: tuple[float, float, float, float] = (0.0317, 0.0220, 0.0429, 0.0339)
    alpha_k: float = 16800.0
    delay: float = 0.060
    feedback_kp: float = 3000.0
    feedback_kd: float = 250.0
    noise_gain: float = 12.5
    noise_cutoff: float = 2.0
    noise_order: int = 5
    noise_rate: float = 500.0

    def __post_init__(self) -> None:
        if len(self.moment_arms) != 4 or not all(r > 0 for r in self.moment_arms):
            raise ValueError(f"moment_arms must be four positive lengths (m), got {self.moment_arms!r}")
        if not self.alpha_k > 0:
            raise ValueError(f"alpha_k must be > 0 N/m, got {self.alpha_k!r}")
        if not self.delay >= 0:
            raise ValueError(f"feedback delay must be >= 0 s, got {self.delay!r}")
        if self.feedback_kp < 0 or self.feedback_kd < 0:
            raise ValueError("feedback gains must be >= 0")
        if self.noise_gain < 0:
            raise ValueError(f"noise_gain must be >= 0, got {self.noise_gain!r}")
        if not 0 < self.noise_cutoff < self.noise_rate / 2:
            raise ValueError(f"noise_cutoff must lie in (0, {self.noise_rate / 2}) Hz, got {self.noise_cutoff!r}")

    def moment_arm_matrix(self) -> np.ndarray:
        """R (6 x 2): joint torques tau = R^T chi."""
        rs, re, rb1, rb2 = self.moment_arms
        return np.array([[rs, 0.0], [-rs, 0.0], [0.0, re], [0.0, -re], [rb1, rb2], [-rb1, -rb2]])


def distribute_torque(params: MuscleParams, tau: np.ndarray) -> np.ndarray:
    """Feedforward activations (N x 6, >= 0) that produce joint torques ``tau`` (N x 2).

    Minimum sum of squared activations: antagonists are never co-active, so the
    problem reduces to one signed tension per pair, u = B^T (B B^T)^-1 tau
    with B the 2 x 3 matrix of pair moment arms; the flexor takes u+ and the
    extensor u-.
    """
    rs, re, rb1, rb2 = params.moment_arms
    b = np.array([[rs, 0.0, rb1], [0.0, re, rb2]])
    u = np.asarray(tau, float) @ np.linalg.solve(b @ b.T, b)  # (N,2) @ (2,3)
    a = np.empty((len(u), N_MUSCLES))
    a[:, 0::2] = np.maximum(u, 0.0)
    a[:, 1::2] = np.maximum(-u, 0.0)
    return a


def muscle_stiffness(alpha_k: float, a) -> np.ndarray:
    """Diagonal of K_lambda = alpha_K (I + 0.035 diag(a)) (eq. 3.39); a muscle is never
    less stiff than relaxed, so negative net activation counts as zero."""
    return alpha_k * (1.0 + STIFFNESS_ACTIVATION_GAIN * np.maximum(np.asarray(a, float), 0.0))


def joint_impedance(params: MuscleParams, a) -> tuple[np.ndarray, np.ndarray]:
    """(D_q, K_q) for activations ``a`` (6,) or (N, 6): R^T D_lambda R and R^T K_lambda R."""
    r = params.moment_arm_matrix()
    k = muscle_stiffness(params.alpha_k, a)
    kq = np.einsum("...i,ij,ik->...jk", k, r, r)
    return kq * DAMPING_RATIO, kq


def noise_sos(params: MuscleParams) -> np.ndarray:
    """Second-order sections of the noise low pass (Butterworth, f_c,v at the noise rate)."""
    return signal.butter(params.noise_order, params.noise_cutoff, fs=params.noise_rate, output="sos")


@dataclass
class MuscleNoise:
    """Signal-dependent noise v_lambda of section 3.5.1 for the six muscles.

    Gaussian samples amplified by alpha_v and low-pass filtered, generated at
    ``noise_rate`` in blocks (numpy draws, ``sosfilt`` with its state carried
    from block to block: the same sequence as a sample-by-sample recursion)
    and held between samples. Deterministic for a seed; the whole state
    (generator, filter state, current block) is copyable for a twin.
    """

    params: MuscleParams
    seed: int
    block: int = 500
    _rng: np.random.Generator = field(init=False, repr=False)
    _sos: np.ndarray = field(init=False, repr=False)
    _zi: np.ndarray = field(init=False, repr=False)
    _buf: list = field(init=False, repr=False)
    _pos: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._sos = noise_sos(self.params)
        self._zi = np.zeros((self._sos.shape[0], 2, N_MUSCLES))
        self._buf = []
        self._pos = 0

    @property
    def period(self) -> float:
        return 1.0 / self.params.noise_rate

    def next_sample(self) -> list[float]:
        """The next noise vector (6 floats), one per noise period."""
        if self._pos >= len(self._buf):
            self._refill()
        v = self._buf[self._pos]
        self._pos += 1
        return v

    def _refill(self) -> None:
        white = self.params.noise_gain * self._rng.standard_normal((self.block, N_MUSCLES))
        out, self._zi = signal.sosfilt(self._sos, white, axis=0, zi=self._zi)
        self._buf = out.tolist()
        self._pos = 0


def filtered_noise_std(params: MuscleParams) -> float:
    """Stationary standard deviation of one noise channel (for docs and checks)."""
    _, h = signal.sosfreqz(noise_sos(params), worN=1 << 14)
    return params.noise_gain * math.sqrt(float(np.mean(np.abs(h) ** 2)))
