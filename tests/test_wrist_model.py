"""The equations of the chapter-5 wrist model (hicdev/models/wrist.py, wrist_tracker.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from hicdev.models import wrist
from hicdev.models.wrist import WristParams
from hicdev.models.wrist_tracker import Tracker

P = WristParams()


# ---- target, eq. 5.1-5.4 and 5.35 -------------------------------------------

def test_target_model_matrices_are_eq_5_3_and_5_4():
    ts = 0.005
    assert np.array_equal(wrist.transition_matrix(ts), [[1.0, 0.005], [0.0, 1.0]])
    omega = wrist.process_covariance(10.0, ts)
    assert omega == pytest.approx(10.0 * np.array([[ts**4 / 4, ts**3 / 2], [ts**3 / 2, ts**2]]), rel=1e-15)
    assert np.array_equal(wrist.input_vector(ts, 0.005), [[0.0], [1.0]])  # b = [0, ts / iota]


def test_target_process_increments_have_the_variance_of_omega():
    path = wrist.sample_target_process(np.random.default_rng(3), 20000, P)
    dv = np.diff(path[:, 1])  # velocity increments: N(0, sigma_omega^2 ts^2)
    assert dv.var() == pytest.approx(P.sigma_omega2 * P.ts**2, rel=0.05)
    # position follows velocity by A: theta_k+1 - theta_k - ts dtheta_k has variance sigma^2 ts^4 / 4
    dp = path[1:, 0] - path[:-1, 0] - P.ts * path[:-1, 1]
    assert dp.var() == pytest.approx(P.sigma_omega2 * P.ts**4 / 4, rel=0.05)


def test_multisine_target_is_eq_5_35():
    t = 1.234
    assert wrist.multisine_target(t) == pytest.approx(
        0.3229 * math.sin(0.6464 * math.pi * t) * math.sin(0.3478 * math.pi * t), rel=1e-14)
    h = 1e-6
    numeric = (wrist.multisine_target(t + h) - wrist.multisine_target(t - h)) / (2 * h)
    assert wrist.multisine_target_velocity(t) == pytest.approx(numeric, rel=1e-7)


def test_target_starts_are_all_the_zeros_in_0_20_s():
    starts = wrist.target_start_times()
    assert starts[0] == 0.0 and starts[-1] <= 20.0 and np.all(np.diff(starts) > 0)
    assert np.abs(wrist.multisine_target(starts)).max() < 1e-12
    # every sign change of theta_t on a fine grid lies next to one start (and 0 itself is one)
    grid = np.linspace(1e-9, 20.0, 2_000_001)
    changes = grid[:-1][np.sign(wrist.multisine_target(grid[:-1])) != np.sign(wrist.multisine_target(grid[1:]))]
    assert len(changes) == len(starts) - 1 == 18
    assert np.abs(changes - starts[1:]).max() < 1e-4


def test_target_start_draw_is_uniform_over_the_zeros():
    draws = wrist.draw_target_start(np.random.default_rng(0), 19000)
    values, counts = np.unique(draws, return_counts=True)
    assert np.array_equal(values, wrist.target_start_times())
    assert counts.min() > 850 and counts.max() < 1150  # 1000 expected each


# ---- wrist dynamics, eq. 5.5-5.6 and 5.15 --------------------------------------

def test_wrist_step_is_eq_5_5():
    theta, dtheta = wrist.wrist_step(np.array([0.1]), np.array([2.0]), np.array([0.3]), P)
    assert theta[0] == pytest.approx(0.1 + 0.005 * 2.0)
    assert dtheta[0] == pytest.approx(2.0 + 0.005 / 0.005 * 0.3)
    assert wrist.coupling_torque(0.2, 0.1, 17.2) == pytest.approx(1.72)


# ---- LQR, eq. 5.16-5.17 ---------------------------------------------------------

def test_lqr_gain_against_solve_discrete_are_with_literal_parameters():
    a = np.array([[1.0, 0.005], [0.0, 1.0]])
    b = np.array([[0.0], [0.005 / 0.005]])
    q, r = np.diag([1.0, 1.0]), np.array([[10.0]])
    s = solve_discrete_are(a, b, q, r)
    expected = np.linalg.inv(r + b.T @ s @ b) @ b.T @ s @ a
    gain = wrist.lqr_gain(P)
    assert gain.shape == (1, 2)
    assert gain == pytest.approx(expected, rel=1e-12)
    # the same gain from the Riccati recursion of eq. 5.17 iterated to convergence
    x = q.copy()
    for _ in range(20000):
        k = np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)
        x = q + a.T @ x @ (a - b @ k)
    assert gain == pytest.approx(k, rel=1e-8)
    assert np.abs(np.linalg.eigvals(a - b @ gain)).max() < 1.0


# ---- observations and Kalman filter, eq. 5.8-5.14, 5.19-5.25 ---------------------

def test_observation_models_are_eq_5_21_and_5_25():
    h, n = wrist.observation_model(0.03)
    assert np.array_equal(h, [[1.0, 0.0]]) and n == pytest.approx(np.array([[0.0009]]))
    h, n = wrist.observation_model(0.03, 0.05)
    assert np.array_equal(h, [[1.0, 0.0], [1.0, 0.0]]) and n == pytest.approx(np.array([[0.0009, 0.0], [0.0, 0.0025]]))
    assert wrist.haptic_noise_sd(0.03, 0.04) == pytest.approx(0.05)  # eq. 5.24


def test_error_estimate_sd_is_eq_5_29_and_5_30():
    assert wrist.error_estimate_sd(0.03) == 0.03
    assert wrist.error_estimate_sd(0.03, 0.04) == pytest.approx(0.024)  # sqrt(9e-4 16e-4 / 25e-4)


def test_kalman_shapes_and_covariance_behaviour():
    rng = np.random.default_rng(1)
    solo = Tracker(P, 7, 0.05, rng)
    dyad = Tracker(P, 7, 0.05, rng, partner_sigma_v=0.05, sigma_vc=0.01)
    assert solo.kf.x.shape == (2, 7) and solo.kf.H.shape == (1, 2) and dyad.kf.H.shape == (2, 2)
    zeros = np.zeros(7)
    prior = solo.kf.P.copy()
    torque = solo.step(zeros, zeros, zeros, zeros)
    assert torque.shape == (7,) and solo.kf.x.shape == (2, 7)
    assert solo.kf.P[0, 0] < prior[0, 0]  # an update shrinks the position variance
    assert np.all(np.linalg.eigvalsh(solo.kf.P) > 0)
    dyad.step(zeros, zeros, zeros, zeros)
    assert dyad.kf.P[0, 0] < solo.kf.P[0, 0]  # a second observation helps
    for _ in range(5):  # the filter starts at its stationary covariance and stays there
        solo.step(zeros, zeros, zeros, zeros)
    after_update = solo.kf.P.copy()
    solo.step(zeros, zeros, zeros, zeros)
    assert solo.kf.P == pytest.approx(after_update, rel=1e-9)
    noisier = Tracker(P, 1, 0.10, rng)
    noisier.step(zeros[:1], zeros[:1], zeros[:1], zeros[:1])
    assert noisier.kf.P[0, 0] > solo.kf.P[0, 0]


def test_stationary_covariance_is_a_fixed_point_of_eq_5_11_5_12_5_14():
    h, n = wrist.observation_model(0.05)
    prior = wrist.stationary_covariance(P, h, n)
    a, omega = wrist.transition_matrix(P.ts), wrist.process_covariance(P.sigma_omega2, P.ts)
    g = prior @ h.T @ np.linalg.inv(h @ prior @ h.T + n)
    assert a @ ((np.eye(2) - g @ h) @ prior) @ a.T + omega == pytest.approx(prior, rel=1e-10)
    # and the filter iterated from Omega converges to it
    it = omega.copy()
    for _ in range(5000):
        g = it @ h.T @ np.linalg.inv(h @ it @ h.T + n)
        it = a @ ((np.eye(2) - g @ h) @ it) @ a.T + omega
    assert it == pytest.approx(prior, rel=1e-8)
    h2, n2 = wrist.observation_model(0.03, 0.05)  # the dyadic H has two equal rows
    prior2 = wrist.stationary_covariance(P, h2, n2)
    g2 = prior2 @ h2.T @ np.linalg.inv(h2 @ prior2 @ h2.T + n2)
    assert a @ ((np.eye(2) - g2 @ h2) @ prior2) @ a.T + omega == pytest.approx(prior2, rel=1e-10)


def test_tracker_step_is_lqr_plus_stiffness():
    tr = Tracker(P, 3, 0.05, np.random.default_rng(2))
    theta_w = np.array([0.01, -0.02, 0.0])
    theta_t = np.array([0.0, 0.0, 0.03])
    torque = tr.step(theta_w, theta_t, np.zeros(3), np.zeros(3))
    chi = tr.kf.x
    assert tr.tau_ra == pytest.approx(-(wrist.lqr_gain(P) @ chi)[0])        # eq. 5.16
    assert tr.tau_ca == pytest.approx(P.k_w_start * -chi[0])                 # eq. 5.18, e = -chi_1
    assert torque == pytest.approx(tr.tau_ra + tr.tau_ca)
    assert np.all(np.sign(tr.e_hat) == np.sign(theta_t - theta_w))           # the estimate follows z


@pytest.mark.parametrize("partner", [None, 0.11])
def test_steady_state_filter_gives_the_full_filters_estimates(partner):
    full = Tracker(P, 1, 0.04, np.random.default_rng(9), partner_sigma_v=partner, sigma_vc=0.012)
    steady = Tracker(P, 1, 0.04, np.random.default_rng(9), partner_sigma_v=partner, sigma_vc=0.012,
                     steady_state=True)
    theta = dtheta = 0.0
    for k in range(1000):
        target = np.array([wrist.multisine_target(1.547 + k * P.ts)])
        a = full.step(np.array([theta]), target, np.zeros(1), np.zeros(1))
        b = steady.step(np.array([theta]), target, np.zeros(1), np.zeros(1))
        assert b == pytest.approx(a, rel=1e-9, abs=1e-12)
        theta, dtheta = theta + P.ts * dtheta, dtheta + P.ts / P.inertia * a[0]
    assert steady.kf.x == pytest.approx(full.kf.x, rel=1e-9, abs=1e-12)
    assert steady.estimate_sd == pytest.approx(full.estimate_sd, rel=1e-9)
    assert np.abs(steady.k_w - P.k_w_start).max() > 1.0  # the run modulated k_w
    with pytest.raises(ValueError, match="steady_state works on one column"):
        Tracker(P, 2, 0.04, np.random.default_rng(9), steady_state=True)


def test_tracker_refuses_a_noise_free_view():
    with pytest.raises(ValueError, match="sigma_v must be a finite SD > 0"):
        Tracker(P, 1, 0.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="needs haptic noise"):
        Tracker(P, 1, 0.03, np.random.default_rng(0), partner_sigma_v=0.0, sigma_vc=0.0)


# ---- stiffness modulation, eq. 5.26-5.34 ------------------------------------------

def test_eta_err_at_hand_computed_points():
    sd = 0.02  # dead zone beta_err * sd = 0.004 rad
    assert wrist.eta_err(np.array([0.01]), sd, P)[0] == pytest.approx(2500 * 0.006)
    assert wrist.eta_err(np.array([-0.01]), sd, P)[0] == pytest.approx(15.0)
    assert wrist.eta_err(np.array([0.003]), sd, P)[0] == 0.0
    assert wrist.eta_err(np.array([0.004]), sd, P)[0] == 0.0


@pytest.mark.parametrize("model,sigma_v,expected", [
    ("1", 0.05, 0.0),
    ("2a", 0.05, 100 * 0.01),
    ("2b", 0.05, -500 * 0.01),
    ("3", 0.05, (-12e3 * 0.05 + 1.1e3) * 0.01),   # +5.0
    ("3", 0.12, (-12e3 * 0.12 + 1.1e3) * 0.01),   # -3.4
])
def test_interaction_functions_at_hand_computed_points(model, sigma_v, expected):
    p = WristParams(interaction=model)
    assert wrist.eta_int(np.array([0.01]), sigma_v, p)[0] == pytest.approx(expected)
    assert wrist.eta_int(np.array([-0.01]), sigma_v, p)[0] == pytest.approx(expected)  # |gap|
    # the rate of eq. 5.27 with an error inside the dead zone: eta_int - alpha_meta
    assert wrist.stiffness_rate(np.array([0.0]), 0.02, np.array([0.01]), sigma_v, p)[0] == pytest.approx(
        expected - 3.0)


def test_eta_int_3_changes_sign_at_beta_over_alpha():
    edge = wrist.eta_int_3_sign_change(P)
    assert edge == pytest.approx(1.1e3 / 12e3) and 0.0916 < edge < 0.0917
    assert wrist.eta_int(np.array([0.01]), edge - 1e-3, P)[0] > 0 > wrist.eta_int(np.array([0.01]), edge + 1e-3, P)[0]


def test_stiffness_step_is_eq_5_26_with_the_lower_bound():
    assert wrist.stiffness_step(np.array([10.0]), np.array([20.0]), P)[0] == pytest.approx(10.1)
    assert wrist.stiffness_step(np.array([2.0]), np.array([-100.0]), P)[0] == 2.0
    assert wrist.stiffness_step(np.array([2.2]), np.array([-100.0]), P)[0] == 2.0


def test_unknown_interaction_function_is_refused():
    with pytest.raises(ValueError, match="interaction must be one of"):
        WristParams(interaction="4")


# ---- activations, eq. 5.37-5.38 -----------------------------------------------------

def test_activations_satisfy_eq_5_37_and_5_38():
    rng = np.random.default_rng(5)
    tau = rng.normal(0.0, 1.0, 1000)
    k_w = rng.uniform(2.0, 40.0, 1000)
    a_fcr, a_ecrl = wrist.muscle_activations(tau, k_w, P)
    assert np.all(a_fcr >= 0) and np.all(a_ecrl <= 0)  # FCR flexes, ECRL extends
    assert wrist.reciprocal_activation(a_fcr, a_ecrl) == pytest.approx(tau, abs=1e-12)
    assert wrist.coactivation(a_fcr, a_ecrl) == pytest.approx(k_w * P.coactivation_per_stiffness, rel=1e-12)


@pytest.mark.parametrize("interaction", ["1", "2a", "2b", "3"])
@pytest.mark.parametrize("partner", [None, 0.11])
def test_scalar_step1_gives_the_steady_state_filters_torques(interaction, partner):
    # step1 is the rig participant's step in floats; the numpy step on one column is the reference
    p = dataclasses.replace(P, interaction=interaction)
    ref = Tracker(p, 1, 0.04, np.random.default_rng(9), partner_sigma_v=partner, sigma_vc=0.012, steady_state=True)
    fast = Tracker(p, 1, 0.04, np.random.default_rng(9), partner_sigma_v=partner, sigma_vc=0.012, steady_state=True)
    theta = dtheta = 0.0
    for k in range(1000):
        target = wrist.multisine_target(1.547 + k * p.ts)
        vc = 0.05 * np.sin(0.02 * k) if partner else 0.0  # a coupling torque: the model's input and its gap
        a = float(ref.step(np.array([theta]), np.array([target]), np.array([vc]), np.array([abs(vc) / p.k_vc]))[0])
        b = fast.step1(theta, float(target), vc, abs(vc) / p.k_vc)
        assert b == pytest.approx(a, rel=1e-9, abs=1e-12)
        theta, dtheta = theta + p.ts * dtheta, dtheta + p.ts / p.inertia * a
    for name in ("k_w", "e_hat", "tau_ra", "tau_ca"):
        assert getattr(fast, name) == pytest.approx(getattr(ref, name), rel=1e-9, abs=1e-12), name
    assert fast.kf.x == pytest.approx(ref.kf.x, rel=1e-9, abs=1e-12)
    assert np.abs(fast.k_w - p.k_w_start).max() > 1.0 or interaction == "2b"  # the run modulated k_w
    a_fcr, a_ecrl = ref.activations()  # eq. 5.37-5.38 in floats, as the numpy functions give them
    assert fast.activations1() == pytest.approx((a_fcr[0], a_ecrl[0], wrist.reciprocal_activation(a_fcr, a_ecrl)[0],
                                                 wrist.coactivation(a_fcr, a_ecrl)[0]), rel=1e-9, abs=1e-12)
    with pytest.raises(ValueError, match="step1 is the one-person steady-state step"):
        Tracker(p, 1, 0.04, np.random.default_rng(9)).step1(0.0, 0.0, 0.0, 0.0)
