"""Impedance estimation (section 4.4) and the session analyses on synthetic sessions.

The synthetic sessions come from a small simulation written here (also used by
bench/bench_analysis.py): a two-link arm with known base inertial parameters, joint
damping and stiffness holding the handle of an admittance-controlled cart.

- Dynamic task: the arm tracks a minimum-jerk reach from [0, 0.30] to [0, 0.55] m with
  feedforward torques from the inverse dynamics of arm + cart and impedance feedback
  -D_q (q' - q'_d) - K_q (q - q_d) plus smooth neural-noise torques; trial-to-trial
  variability in duration and goal. A perturbed trial gets the 40 N force perturbation
  of eqs. (4.13)-(4.14) once x2 reaches 0.40 m; its twin, with the same noise, is not
  perturbed. Batch RK4 at 1 kHz in numpy. Because the feedback is linear in the
  deviation from the desired trajectory, perturbed minus twin obeys eq. (4.10) exactly.
- Static task: the cart moves the hand open loop along the 8 mm position perturbation
  (T_rho1 = 160 ms, T_pert = 400 ms); the arm holds its posture with impedance about it;
  the force sensor reads the hand's force plus noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from hicdev.analysis import metrics
from hicdev.analysis.fji import (
    ArmGeometry,
    Trial,
    Variational,
    forward_kinematics,
    inverse_kinematics,
    jacobian,
    jacobian_dot,
    joint_kinematics,
)
from hicdev.analysis.impedance import (
    NormalEquations,
    analyze_dynamic,
    analyze_static,
    design_matrix,
    fit_grouped,
    fit_impedance,
    linear_least_squares,
    nonlinear_least_squares,
    regression_problem,
    report_dict,
)
from hicdev.analysis.regressor import base_parameters, base_regressor, coriolis_matrix, inertia_matrix

FS = 1000.0
ARM = ArmGeometry(0.30, 0.33)
PI = np.array([0.1945, 0.0737, 0.0838])  # pi_sim of section 4.6.4
D_Q = np.array([[2.42, 1.20], [1.20, 1.42]])  # D_q,sim
K_Q = np.array([[29.05, 14.37], [14.37, 17.08]])  # K_q,sim
M_ADM, D_ADM, M_HANDLE = 5.0, 20.0, 0.3
ANGLES = np.array([np.pi / 12 * k for k in range(1, 25) if k % 6 != 0])  # Phi_pert, 20 angles
STATIC_POSITIONS = np.array([[0, 0.35], [-0.10, 0.45], [0, 0.55], [0.10, 0.45], [0, 0.45]])


# ----------------------------------------------------------------------------- perturbation profile


def _rho(tau: np.ndarray, alpha: float, period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Acceleration, velocity and position of one profile rho of eq. (4.13), zero outside [0, T]."""
    w = 4 * np.pi / period
    tau = np.clip(tau, 0.0, period)
    first = tau <= period / 2
    s = tau - period / 2
    cos_term = (np.cos(w * tau) - 1) / w**2
    a = np.where(first, 1, -1) * 0.5 * alpha * (1 - np.cos(w * tau))
    v1 = 0.5 * alpha * (tau - np.sin(w * tau) / w)
    v = np.where(first, v1, alpha * period / 4 - 0.5 * alpha * (s - np.sin(w * tau) / w))
    x1 = 0.5 * alpha * (tau**2 / 2 + cos_term)
    x = np.where(first, x1, alpha * period**2 / 16 + alpha * period / 4 * s - 0.5 * alpha * (s**2 / 2 + cos_term))
    a = np.where(tau >= period, 0.0, a)
    return a, v, x


def perturbation_kinematics(tau: np.ndarray, t_rho1: float, alpha1: float = 1.0):
    """rho_1 then rho_2 (T_rho2 = 1.5 T_rho1, alpha_2 scaled so everything ends at zero)."""
    t_rho2 = 1.5 * t_rho1
    alpha2 = -alpha1 * (t_rho1 / t_rho2) ** 2
    a1, v1, x1 = _rho(tau, alpha1, t_rho1)
    a2, v2, x2 = _rho(tau - t_rho1, alpha2, t_rho2)
    inside = (tau >= 0) & (tau <= t_rho1 + t_rho2)
    return tuple(np.where(inside, p + q, 0.0) for p, q in ((a1, a2), (v1, v2), (x1, x2)))


def _force_profile(t_rho1: float):
    """Normalised perturbation force M_adm a + D_adm v with first peak 1 (eq. 4.14)."""
    grid = np.linspace(0, 2.5 * t_rho1, 20001)
    a, v, _ = perturbation_kinematics(grid, t_rho1)
    f = M_ADM * a + D_ADM * v
    peak = f[: np.argmax(f < 0) or None].max()

    def force(tau: np.ndarray) -> np.ndarray:
        a, v, _ = perturbation_kinematics(tau, t_rho1)
        return (M_ADM * a + D_ADM * v) / peak

    return force


# ----------------------------------------------------------------------------- dynamic session


def _min_jerk(t: np.ndarray, start: np.ndarray, goal: np.ndarray, duration: np.ndarray):
    s = np.clip(t / duration, 0, 1)[..., None]
    moving = ((t > 0) & (t < duration))[..., None]
    d = goal - start
    x = start + d * (10 * s**3 - 15 * s**4 + 6 * s**5)
    xd = moving * d * (30 * s**2 - 60 * s**3 + 30 * s**4) / duration[..., None]
    xdd = moving * d * (60 * s - 180 * s**2 + 120 * s**3) / duration[..., None] ** 2
    return x, xd, xdd


def _coupled_mass(q: np.ndarray) -> np.ndarray:
    j = jacobian(q, ARM)
    return inertia_matrix(q, PI) + (M_ADM + M_HANDLE) * np.swapaxes(j, -1, -2) @ j


def _coupled_bias(q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """C q' + J^T (M_t J' q' + D_adm J q'): everything but M q'' of arm plus cart."""
    j, jd = jacobian(q, ARM), jacobian_dot(q, qd, ARM)
    cart = (M_ADM + M_HANDLE) * (jd @ qd[..., None]) + D_ADM * (j @ qd[..., None])
    return (coriolis_matrix(q, qd, PI) @ qd[..., None] + np.swapaxes(j, -1, -2) @ cart)[..., 0]


def _arm_acceleration(q: np.ndarray, qd: np.ndarray, tau_hu: np.ndarray, u_pert: np.ndarray) -> np.ndarray:
    """q'' of arm plus cart (batch, scalar-array arithmetic: the hot loop of the simulation)."""
    l1, l2, m_t = ARM.l1, ARM.l2, M_ADM + M_HANDLE
    w1, w2 = qd[:, 0], qd[:, 1]
    w12 = w1 + w2
    s1, c1 = np.sin(q[:, 0]), np.cos(q[:, 0])
    s12, c12 = np.sin(q[:, 0] + q[:, 1]), np.cos(q[:, 0] + q[:, 1])
    s2, c2 = np.sin(q[:, 1]), np.cos(q[:, 1])
    j11, j12, j21, j22 = -l1 * s1 - l2 * s12, -l2 * s12, l1 * c1 + l2 * c12, l2 * c12
    v1, v2 = j11 * w1 + j12 * w2, j21 * w1 + j22 * w2  # hand velocity
    b1 = -l1 * c1 * w1**2 - l2 * c12 * w12**2  # J' q'
    b2 = -l1 * s1 * w1**2 - l2 * s12 * w12**2
    f1 = m_t * b1 + D_ADM * v1 - u_pert[:, 0]  # cart force the hand must supply, less q'' terms
    f2 = m_t * b2 + D_ADM * v2 - u_pert[:, 1]
    h = PI[2] * s2
    r1 = tau_hu[:, 0] + h * (2 * w1 * w2 + w2**2) - (j11 * f1 + j21 * f2)
    r2 = tau_hu[:, 1] - h * w1**2 - (j12 * f1 + j22 * f2)
    m11 = PI[0] + PI[1] + 2 * PI[2] * c2 + m_t * (j11**2 + j21**2)
    m12 = PI[1] + PI[2] * c2 + m_t * (j11 * j12 + j21 * j22)
    m22 = PI[1] + m_t * (j12**2 + j22**2)
    det = m11 * m22 - m12**2
    return np.stack([(m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det], axis=1)


@dataclass
class DynamicSession:
    trials: list[Trial]
    n_perturbed: int


def simulate_dynamic_session(n_trials: int = 90, n_perturbed: int = 30, seed: int = 1, duration_s: float = 3.3,
                             noise_nm: float = 0.25) -> DynamicSession:
    """A dynamic reaching session in random order; perturbed trials carry their twins."""
    rng = np.random.default_rng(seed)
    n_up = n_trials - n_perturbed
    n_arms = n_up + 2 * n_perturbed  # unperturbed, perturbed, twins
    n = int(round(duration_s * FS))
    dt = 1.0 / FS
    t0 = 0.3
    t_mov = rng.uniform(1.8, 2.2, size=n_arms)
    goal = np.stack([rng.normal(0, 0.01, n_arms), rng.normal(0.55, 0.005, n_arms)], axis=1)
    t_mov[n_up + n_perturbed :] = t_mov[n_up : n_up + n_perturbed]
    goal[n_up + n_perturbed :] = goal[n_up : n_up + n_perturbed]
    start = np.array([0.0, 0.30])
    # Smooth neural noise: a few sinusoids per joint, shared by a perturbed trial and its twin.
    freqs = rng.uniform(0.5, 3.0, size=(n_arms, 2, 4))
    phases = rng.uniform(0, 2 * np.pi, size=(n_arms, 2, 4))
    amps = noise_nm * rng.uniform(0.3, 1.0, size=(n_arms, 2, 4)) / 2
    for arr in (freqs, phases, amps):
        arr[n_up + n_perturbed :] = arr[n_up : n_up + n_perturbed]
    angles = np.tile(ANGLES, n_perturbed // len(ANGLES) + 1)[:n_perturbed]
    rng.shuffle(angles)
    direction = np.zeros((n_arms, 2))
    direction[n_up : n_up + n_perturbed] = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    force = _force_profile(0.070)

    # Desired joint trajectory, feedforward and noise torques on the grid of RK4 half steps.
    grid = np.arange(2 * n + 1) * dt / 2
    x_d, xd_d, xdd_d = _min_jerk(grid[:, None] - t0, start, goal, t_mov)
    q_d, qd_d, qdd_d = joint_kinematics(x_d, xd_d, xdd_d, ARM)
    tau_ff = (_coupled_mass(q_d) @ qdd_d[..., None])[..., 0] + _coupled_bias(q_d, qd_d)
    tau_ff += np.sum(amps * np.sin(2 * np.pi * freqs * grid[:, None, None, None] + phases), axis=3)
    # The perturbation force on the half-step grid from the onset (onsets fall on samples).
    force_table = 40.0 * force(np.arange(int(0.2 * FS) * 2 + 2) * dt / 2)
    t_on_half = np.full(n_arms, 10**9)

    def u_pert(g: int) -> np.ndarray:
        lag = g - t_on_half
        live = (lag >= 0) & (lag < force_table.size)
        return np.where(live, force_table[np.clip(lag, 0, force_table.size - 1)], 0.0)[:, None] * direction

    def rhs(state: np.ndarray, g: int) -> np.ndarray:
        q, qd = state[:, :2], state[:, 2:]
        tau_hu = tau_ff[g] - (qd - qd_d[g]) @ D_Q.T - (q - q_d[g]) @ K_Q.T
        return np.concatenate([qd, _arm_acceleration(q, qd, tau_hu, u_pert(g))], axis=1)

    q0 = inverse_kinematics(start, ARM)
    state = np.concatenate([np.broadcast_to(q0, (n_arms, 2)), np.zeros((n_arms, 2))], axis=1).copy()
    xs = np.empty((n, n_arms, 2))
    u_rec = np.zeros((n, n_arms, 2))
    onset = np.full(n_arms, -1)
    perturbed_rows = np.arange(n_up, n_up + n_perturbed)
    for k in range(n):
        xs[k] = forward_kinematics(state[:, :2], ARM)
        trigger = perturbed_rows[(onset[perturbed_rows] < 0) & (xs[k, perturbed_rows, 1] >= 0.40)]
        onset[trigger], t_on_half[trigger] = k, 2 * k
        onset[trigger + n_perturbed] = k  # the twins' would-be onset
        u_rec[k] = u_pert(2 * k)
        k1 = rhs(state, 2 * k)
        k2 = rhs(state + dt / 2 * k1, 2 * k + 1)
        k3 = rhs(state + dt / 2 * k2, 2 * k + 1)
        k4 = rhs(state + dt * k3, 2 * k + 2)
        state = state + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    xs = np.round(xs * 1e6) / 1e6  # 1 um encoders
    t_axis = np.arange(n) * dt

    def make(i: int, perturbed: bool, twin: Trial | None = None) -> Trial:
        return Trial(t_axis, xs[:, i], perturbed, int(onset[i]) if perturbed else None, u_rec[:, i], twin=twin,
                     name=f"sim trial {i}")

    up_trials = [make(i, False) for i in range(n_up)]
    p_trials = [make(n_up + j, True, make(n_up + n_perturbed + j, False)) for j in range(n_perturbed)]
    order = rng.permutation(n_trials)
    pool = up_trials + p_trials
    return DynamicSession([pool[i] for i in order], n_perturbed)


# ----------------------------------------------------------------------------- static session


def simulate_static_session(seed: int = 2, force_noise_n: float = 0.05, noise_nm: float = 0.0) -> list[Trial]:
    """100 open-loop position perturbations: 20 angles at each of the 5 postures."""
    rng = np.random.default_rng(seed)
    n_pre, n_post = 1000, 600
    n = n_pre + n_post
    t_axis = np.arange(n) / FS
    tau = t_axis - n_pre / FS
    t_rho1 = 0.160
    alpha = 0.008 * 8 / t_rho1**2  # peak displacement alpha T^2 / 8 = 8 mm
    a, v, d = perturbation_kinematics(tau, t_rho1, alpha)
    trials = []
    for g, x0 in enumerate(STATIC_POSITIONS):
        q0 = inverse_kinematics(x0, ARM)
        tau0 = rng.normal(0, 0.3, size=2)  # posture-holding torque
        for phi in rng.permutation(ANGLES):
            e = np.array([np.cos(phi), np.sin(phi)])
            x, xd, xdd = x0 + d[:, None] * e, v[:, None] * e, a[:, None] * e
            q, qd, qdd = joint_kinematics(x, xd, xdd, ARM)
            slow = noise_nm * np.sin(2 * np.pi * rng.uniform(0.3, 1.5) * t_axis + rng.uniform(0, 6))[:, None]
            tau_hu = tau0 - qd @ D_Q.T - (q - q0) @ K_Q.T + slow
            tau_ext = (inertia_matrix(q, PI) @ qdd[..., None])[..., 0] + (coriolis_matrix(q, qd, PI) @ qd[..., None])[..., 0] - tau_hu
            u_ext = np.linalg.solve(np.swapaxes(jacobian(q, ARM), -1, -2), tau_ext[..., None])[..., 0]
            u_int = -u_ext - M_HANDLE * xdd + rng.normal(0, force_noise_n, size=(n, 2))
            trials.append(Trial(t_axis, np.round(x * 1e6) / 1e6, True, n_pre, None, u_int, group=g,
                                name=f"static {g}/{phi:.2f}"))
    return trials


# ----------------------------------------------------------------------------- regressor


def test_base_regressor_reproduces_the_rigid_body_dynamics_for_random_states():
    rng = np.random.default_rng(0)
    m1, m2, lc1, lc2, iota1, iota2, l1 = 2.1, 1.6, 0.14, 0.17, 0.025, 0.03, 0.30
    pi = base_parameters(m1, m2, lc1, lc2, iota1, iota2, l1)
    q, qd, qdd = (rng.uniform(-3, 3, size=(500, 2)) for _ in range(3))
    # Eqs. (4.1)-(4.3) in the physical parameters, written out independently.
    ib1, ib2 = iota1 + m1 * lc1**2, iota2 + m2 * lc2**2
    c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    m = np.empty((500, 2, 2))
    m[:, 0, 0] = ib1 + ib2 + 2 * l1 * c2 * m2 * lc2 + l1**2 * m2
    m[:, 0, 1] = m[:, 1, 0] = ib2 + l1 * c2 * m2 * lc2
    m[:, 1, 1] = ib2
    c = np.zeros((500, 2, 2))
    c[:, 0, 0] = -qd[:, 1] * l1 * s2 * m2 * lc2
    c[:, 0, 1] = -(qd[:, 0] + qd[:, 1]) * l1 * s2 * m2 * lc2
    c[:, 1, 0] = qd[:, 0] * l1 * s2 * m2 * lc2
    tau = (m @ qdd[..., None] + c @ qd[..., None])[..., 0]
    assert np.allclose(base_regressor(q, qd, qdd) @ pi, tau, rtol=1e-12, atol=1e-12)
    assert np.allclose(inertia_matrix(q, pi), m, atol=1e-14)
    assert np.allclose(coriolis_matrix(q, qd, pi), c, atol=1e-14)


# ----------------------------------------------------------------------------- least squares


def _random_variational(rng: np.random.Generator, h: int, pi, d, k, noise: float = 0.0) -> Variational:
    """Variational dynamics of a made-up deviation with dtau_ext from eq. (4.10)."""
    t = np.arange(h)[:, None] / FS
    q_star = np.array([0.4, 1.5]) + rng.normal(0, 0.2, 2) + 0.5 * t * rng.normal(0, 1, 2)
    qd_star = np.broadcast_to(0.5 * rng.normal(0, 1, 2), (h, 2)).copy()
    qdd_star = np.zeros((h, 2))
    freq = rng.uniform(3, 9, 2)
    dq = 0.01 * np.sin(2 * np.pi * freq * t) * rng.choice([-1, 1], 2)
    dqd = np.gradient(dq, 1 / FS, axis=0)
    dqdd = np.gradient(dqd, 1 / FS, axis=0)
    q, qd, qdd = q_star + dq, qd_star + dqd, qdd_star + dqdd
    dy = base_regressor(q, qd, qdd) - base_regressor(q_star, qd_star, qdd_star)
    dtau = dy @ pi + dqd @ np.asarray(d).T + dq @ np.asarray(k).T
    dtau = dtau + noise * np.abs(dtau).max() * rng.normal(size=dtau.shape)
    zeros = np.zeros((h, 2))
    return Variational(zeros, zeros, zeros, zeros, q, qd, qdd, q_star, qd_star, qdd_star, dtau)


def _relative_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(estimate) - truth) / np.abs(truth)))


def test_design_matrix_is_the_derivative_of_the_model_in_p():
    var = _random_variational(np.random.default_rng(1), 50, PI, D_Q, K_Q)
    theta = np.concatenate([PI, D_Q.ravel(), K_Q.ravel()])
    assert np.allclose(design_matrix(var) @ theta, var.dtau_ext, atol=1e-12)


def test_linear_least_squares_recovers_pi_d_k_from_noise_free_data():
    rng = np.random.default_rng(2)
    d_asym = D_Q + np.array([[0, 0.3], [-0.2, 0]])  # the linear model does not assume symmetry
    k_asym = K_Q + np.array([[0, 2.0], [-1.0, 0]])
    vars_ = [_random_variational(rng, 116, PI, d_asym, k_asym) for _ in range(20)]
    theta = np.concatenate([PI, d_asym.ravel(), k_asym.ravel()])
    a, r = regression_problem(vars_)
    assert a.shape == (20 * 116 * 2, 11)
    assert _relative_error(linear_least_squares(a, r), theta) < 1e-6
    fit = fit_impedance(NormalEquations.total([NormalEquations.from_variational(v) for v in vars_]), nonlinear=False)
    assert _relative_error(fit.pi, PI) < 1e-6
    assert _relative_error(fit.D, d_asym) < 1e-6 and _relative_error(fit.K, k_asym) < 1e-6
    assert fit.ssr < 1e-12 * r @ r and fit.n_params == 11
    # Dynamic form: pi given, 8 parameters (4.21)-(4.23).
    fixed = fit_impedance(NormalEquations.total([NormalEquations.from_variational(v) for v in vars_]), PI, False)
    assert _relative_error(fixed.D, d_asym) < 1e-6 and _relative_error(fixed.K, k_asym) < 1e-6
    assert fixed.n_params == 8


def test_nonlinear_least_squares_recovers_symmetric_stiffness_and_matches_stacking():
    rng = np.random.default_rng(3)
    vars_ = [_random_variational(rng, 116, PI, D_Q, K_Q) for _ in range(20)]
    ne = NormalEquations.total([NormalEquations.from_variational(v) for v in vars_])
    static = fit_impedance(ne)
    assert _relative_error(static.pi, PI) < 1e-6
    assert _relative_error(static.D, D_Q) < 1e-6 and _relative_error(static.K, K_Q) < 1e-6
    assert static.n_params == 10
    dynamic = fit_impedance(ne, PI)
    assert _relative_error(dynamic.D, D_Q) < 1e-6 and _relative_error(dynamic.K, K_Q) < 1e-6
    assert dynamic.n_params == 7
    # With noise, the pooled normal equations and the stacked samples give one minimiser.
    noisy = [_random_variational(rng, 116, PI, D_Q, K_Q, noise=0.05) for _ in range(20)]
    a, r = regression_problem(noisy)
    stacked = nonlinear_least_squares(a, r, PI)
    pooled = fit_impedance(NormalEquations.from_problem(a, r), PI)
    assert np.allclose(stacked.K, pooled.K, rtol=1e-6) and np.allclose(stacked.D, pooled.D, rtol=1e-6)
    assert stacked.ssr == pytest.approx(pooled.ssr, rel=1e-8)


def test_noisy_data_give_estimates_within_tolerance():
    rng = np.random.default_rng(4)
    vars_ = [_random_variational(rng, 116, PI, D_Q, K_Q, noise=0.02) for _ in range(20)]
    fit = fit_impedance(NormalEquations.total([NormalEquations.from_variational(v) for v in vars_]))
    assert _relative_error(fit.pi, PI) < 0.02
    assert _relative_error(fit.D, D_Q) < 0.05
    assert _relative_error(fit.K, K_Q) < 0.10


def test_nonlinear_fit_returns_positive_definite_stiffness_where_the_linear_one_does_not():
    rng = np.random.default_rng(5)
    k_soft = np.array([[4.0, 3.9], [3.9, 3.85]])  # eigenvalues ~7.8 and ~0.01: nearly singular
    vars_ = [_random_variational(rng, 116, PI, D_Q, k_soft, noise=0.05) for _ in range(20)]
    ne = NormalEquations.total([NormalEquations.from_variational(v) for v in vars_])
    linear = fit_impedance(ne, PI, nonlinear=False)
    assert np.linalg.eigvals(linear.K).real.min() < 0 or not np.allclose(linear.K, linear.K.T)
    fit = fit_impedance(ne, PI)
    assert np.allclose(fit.K, fit.K.T)
    assert np.linalg.eigvalsh(fit.K).min() > 0


def test_grouped_fit_shares_pi_and_separates_impedance_per_posture():
    rng = np.random.default_rng(6)
    truth = [(D_Q, K_Q), (0.5 * D_Q, 2.0 * K_Q)]
    parts, groups = [], []
    for g, (d, k) in enumerate(truth):
        for _ in range(10):
            parts.append(NormalEquations.from_variational(_random_variational(rng, 200, PI, d, k)))
            groups.append(g)
    fit = fit_grouped(parts, groups)
    assert _relative_error(fit.pi, PI) < 1e-6
    assert fit.D.shape == (2, 2, 2)
    for g, (d, k) in enumerate(truth):
        assert _relative_error(fit.D[g], d) < 1e-6 and _relative_error(fit.K[g], k) < 1e-6


# ----------------------------------------------------------------------------- metrics


def test_metrics_on_hand_computed_examples():
    real = np.array([[1.0, -2.0], [2.0, 4.0]])
    est = np.array([[1.5, -2.0], [2.0, 3.0]])
    # max |real| per dimension: 2 and 4; errors/max: [0.25, 0] and [0, 0.25]
    assert np.allclose(metrics.nrmse(real, est), [np.sqrt(0.25**2 / 2), np.sqrt(0.25**2 / 2)])
    assert metrics.mean_nrmse(real, est) == pytest.approx(0.25 / np.sqrt(2))
    assert np.allclose(metrics.nae(np.array([2.0, -4.0]), np.array([2.5, -3.0])), [0.25, 0.25])
    assert np.allclose(metrics.nae(np.array([2.0, 0.0]), np.array([2.5, 1.0]), np.array([2.0, 4.0])), [0.25, 0.25])
    assert metrics.rss(real, est) == pytest.approx((0.25 + 1.0) / 2)
    assert metrics.aic(2.0, 3, 10) == pytest.approx(6 + 10 * np.log(2.0))
    assert metrics.bic(2.0, 3, 10) == pytest.approx(np.log(10) * 3 + 10 * np.log(2.0))
    with pytest.raises(ValueError, match="differ in shape"):
        metrics.nrmse(real, est[:1])
    with pytest.raises(ValueError, match="RSS must be positive"):
        metrics.aic(0.0, 3, 10)


# ----------------------------------------------------------------------------- sessions


def test_static_session_recovers_the_base_inertial_parameters():
    trials = simulate_static_session(noise_nm=0.02)
    result = analyze_static(trials, ARM, M_HANDLE, true_pi=PI)
    assert set(result.methods) == {"FJI", "GOM", "ERD"}
    for method in result.methods.values():
        assert np.all(method.nae_percent["pi"] < 3.0), (method.name, method.nae_percent)
        assert _relative_error(method.D_q, D_Q) < 0.15 and _relative_error(method.K_q, K_Q) < 0.15
        assert np.linalg.eigvalsh(method.K_q).min() > 0
    assert result.n_trials == 100 and result.cutoff_hz.shape == (2,)
    grouped = analyze_static(trials, ARM, M_HANDLE, true_pi=PI, methods=("ERD",), impedance_per_group=True)
    assert grouped.primary.D_q.shape == (5, 2, 2)
    assert np.all(grouped.primary.nae_percent["pi"] < 3.0)


@pytest.fixture(scope="module")
def dynamic_session() -> DynamicSession:
    return simulate_dynamic_session(90, 30, seed=3, noise_nm=0.05)


def test_dynamic_session_isolates_feedback_and_estimates_damping(dynamic_session):
    result = analyze_dynamic(dynamic_session.trials, PI, ARM, M_ADM, D_ADM, M_HANDLE, true_D=D_Q, true_K=K_Q)
    assert np.all((result.cutoff_hz > 1.0) & (result.cutoff_hz < 3.5))
    assert result.n_perturbed == 30
    fji, gom, erd = (result.methods[m] for m in ("FJI", "GOM", "ERD"))
    assert len(fji.fits) == 30 - 20 + 1
    # FJI isolates the feedback: small NRMSEs, far below GOM and ERD on positions.
    assert fji.nrmse_percent["dx"][0] < 3.0 and fji.nrmse_percent["da"][0] < 2.0
    assert fji.nrmse_percent["dx"][0] < gom.nrmse_percent["dx"][0] < erd.nrmse_percent["dx"][0]
    assert fji.nrmse_percent["dv"][0] < gom.nrmse_percent["dv"][0] < erd.nrmse_percent["dv"][0]
    assert np.all(fji.nae_percent["D"][0] < 10.0)
    for fit in fji.fits + gom.fits:
        assert np.allclose(fit.K, fit.K.T) and np.linalg.eigvalsh(fit.K).min() > 0
    assert fji.rss > 0 and np.isfinite(fji.aic) and np.isfinite(fji.bic)
    report = report_dict(None, result)
    assert set(report) == {"cutoff_hz", "nrmse_percent", "nae_percent", "estimates"}
    assert set(report["nrmse_percent"]["FJI"]) == {"dx", "dv", "da", "du"}
    assert len(report["nae_percent"]["FJI"]["K"]) == 4
    assert np.array(report["estimates"]["K_q"]).shape == (2, 2)
    import json

    json.dumps(report)


def test_dynamic_analysis_with_the_true_variational_dynamics_recovers_d_and_k(dynamic_session):
    """The simulation obeys eq. (4.10): fitting the twins' variational dynamics recovers D, K."""
    from hicdev.analysis import impedance as imp
    from hicdev.analysis.fji import Interaction, trial_signals

    interaction = Interaction(M_HANDLE, M_ADM, D_ADM)
    perturbed = [t for t in dynamic_session.trials if t.perturbed]
    signals = [trial_signals(t, FS, interaction) for t in perturbed]
    ctx = imp._Context(FS, 116, interaction, ARM, None)
    truth = imp._truth_variationals(perturbed, signals, ctx, 50.0, 7)
    fit = fit_impedance(NormalEquations.total([NormalEquations.from_variational(v) for v in truth]), PI)
    assert _relative_error(fit.D, D_Q) < 0.03 and _relative_error(fit.K, K_Q) < 0.05


def test_session_analyses_refuse_bad_input(dynamic_session):
    with pytest.raises(ValueError, match="window of 40 perturbed trials, the session has 30"):
        analyze_dynamic(dynamic_session.trials, PI, ARM, M_ADM, D_ADM, M_HANDLE, window=40)
    with pytest.raises(ValueError, match="methods must be"):
        analyze_dynamic(dynamic_session.trials, PI, ARM, M_ADM, D_ADM, M_HANDLE, methods=("XYZ",))
    with pytest.raises(ValueError, match="3 finite base inertial parameters"):
        analyze_dynamic(dynamic_session.trials, PI[:2], ARM, M_ADM, D_ADM, M_HANDLE)
    unperturbed = [t for t in dynamic_session.trials if not t.perturbed]
    with pytest.raises(ValueError, match="no perturbed trials"):
        analyze_static(unperturbed, ARM, M_HANDLE)
    with pytest.raises(ValueError, match="sim trial .*: the external force from the sensor needs u_int"):
        analyze_static([t for t in dynamic_session.trials if t.perturbed], ARM, M_HANDLE)
    short = [Trial(t.t, t.x, True, t.n - 50, u_int=np.zeros_like(t.x)) for t in dynamic_session.trials[:3]]
    with pytest.raises(ValueError, match="estimation interval needs 401"):
        analyze_static(short, ARM, M_HANDLE, cutoff_hz=[2.0, 2.0])


def test_report_plots_are_written_as_png(dynamic_session, tmp_path):
    from hicdev.analysis.plots import ellipse_points, write_report_plots

    result = analyze_dynamic(dynamic_session.trials, PI, ARM, M_ADM, D_ADM, M_HANDLE, methods=("FJI",))
    paths = write_report_plots(tmp_path / "report", result.esd, result.cutoff_hz, PI, result.D_q, result.K_q,
                               ARM, STATIC_POSITIONS)
    assert [p.name for p in paths] == ["jerk_esd.png", "endpoint_ellipses.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    # The ellipse of diag(3, 1) reaches 3 along x1 and 1 along x2.
    outline = ellipse_points(np.diag([3.0, 1.0]))
    assert np.abs(outline[:, 0]).max() == pytest.approx(3.0) and np.abs(outline[:, 1]).max() == pytest.approx(1.0, 1e-3)
