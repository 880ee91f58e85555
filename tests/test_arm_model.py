"""The arm model room: rigid body, muscles, noise, tasks, and the thesis ground truth (issue 3)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import signal

from hicdev.models import arm as A
from hicdev.models import ground_truth as G
from hicdev.models import muscles as Mu
from hicdev.models import tasks as T

PI_SIM = [0.1945, 0.0737, 0.0838]
D_Q_SIM = [[2.42, 1.20], [1.20, 1.42]]
K_Q_SIM = [[29.05, 14.37], [14.37, 17.08]]
TABLE_3_2_HIGH = {"D_x": [48.07, 60.29], "K_x": [576.8, 723.5]}


# ---- rigid body -------------------------------------------------------------

def test_base_inertial_parameters_within_1_percent_of_pi_sim():
    bip = A.ArmParams().bip()
    assert np.allclose(bip, PI_SIM, rtol=0.01, atol=0), bip


def test_inverse_kinematics_inverts_forward_kinematics():
    p = A.ArmParams()
    for x in [*T.POSTURES_CH4, T.REACH_START, T.REACH_GOAL]:
        q = A.inverse_kinematics(p, *x)
        assert q[1] > 0  # elbow flexed, the posture of eq. 2.25
        assert np.allclose(A.forward_kinematics(p, *q), x, atol=1e-12)


def test_out_of_reach_position_is_a_clear_error():
    with pytest.raises(ValueError, match="out of reach"):
        A.inverse_kinematics(A.ArmParams(), 0.0, 0.9)
    with pytest.raises(ValueError, match="l2 must be > 0"):
        A.ArmParams(l2=0.0)


def test_jacobian_matches_finite_differences_of_forward_kinematics():
    p, q, eps = A.ArmParams(), (0.6, 1.4), 1e-7
    j = np.array(A.jacobian(p, *q)).reshape(2, 2)
    for k in range(2):
        dq = np.zeros(2)
        dq[k] = eps
        col = (np.array(A.forward_kinematics(p, *(q + dq))) - np.array(A.forward_kinematics(p, *(q - dq)))) / (2 * eps)
        assert np.allclose(j[:, k], col, atol=1e-7)


def test_mass_matrix_is_symmetric_positive_definite_and_coriolis_passive():
    bip = A.ArmParams().bip()
    for q2 in np.linspace(0.1, 2.8, 7):
        m = A.mass_matrix_np(bip, q2)
        assert np.all(np.linalg.eigvalsh(m) > 0)
        # dM/dt - 2 C is skew-symmetric for eqs. 4.1-4.2
        dq1, dq2 = 0.7, -1.3
        mdot = np.array([[-2, -1], [-1, 0]]) * bip[2] * math.sin(q2) * dq2
        c = np.array(A.coriolis(bip, q2, dq1, dq2)).reshape(2, 2)
        n = mdot - 2 * c
        assert np.allclose(n, -n.T, atol=1e-12)


def test_inverse_dynamics_matches_scalar_rigid_body():
    p = A.ArmParams()
    bip = p.bip()
    q, dq, ddq = np.array([[0.5, 1.6]]), np.array([[0.4, -0.9]]), np.array([[1.5, 2.0]])
    tau = A.inverse_dynamics(p, q, dq, ddq)[0]
    m = A.mass_matrix_np(bip, 1.6)
    c = np.array(A.coriolis(bip, 1.6, 0.4, -0.9)).reshape(2, 2)
    assert np.allclose(tau, m @ ddq[0] + c @ dq[0])


def test_desired_joint_trajectory_reproduces_hand_kinematics():
    p = A.ArmParams()
    plan = T.reach_plan()
    q, dq, ddq = A.desired_joint_trajectory(p, plan.x, plan.v, plan.a)
    for i in (300, 900, 1500):
        j = np.array(A.jacobian(p, *q[i])).reshape(2, 2)
        assert np.allclose(A.forward_kinematics(p, *q[i]), plan.x[i], atol=1e-12)
        assert np.allclose(j @ dq[i], plan.v[i], atol=1e-12)
        jd = np.array(A.jacobian_dot_qdot(p, *q[i], *dq[i]))
        assert np.allclose(j @ ddq[i] + jd, plan.a[i], atol=1e-10)


# ---- muscles and noise ----------------------------------------------------------

def test_feedforward_distribution_produces_the_torque_with_nonnegative_activations():
    mp = Mu.MuscleParams()
    tau = np.array([[1.2, -0.4], [-0.8, 0.9], [0.0, 0.0]])
    a = Mu.distribute_torque(mp, tau)
    assert np.all(a >= 0)
    assert np.allclose(a @ mp.moment_arm_matrix(), tau)
    # antagonists are never co-active
    assert np.all(a[:, 0::2] * a[:, 1::2] == 0)


def test_joint_impedance_follows_eq_3_39():
    mp = Mu.MuscleParams(alpha_k=1000.0)
    a = np.array([0.0, 10.0, 5.0, 0.0, 20.0, -3.0])
    d, k = Mu.joint_impedance(mp, a)
    r = mp.moment_arm_matrix()
    kl = 1000.0 * (np.eye(6) + 0.035 * np.diag(np.maximum(a, 0)))
    assert np.allclose(k, r.T @ kl @ r)
    assert np.allclose(d, k / 12)


def test_noise_is_butterworth_filtered_deterministic_and_blockwise_exact():
    mp = Mu.MuscleParams()
    n1, n2 = Mu.MuscleNoise(mp, seed=5), Mu.MuscleNoise(mp, seed=5)
    s1 = np.array([n1.next_sample() for _ in range(3000)])
    s2 = np.array([n2.next_sample() for _ in range(3000)])
    assert np.array_equal(s1, s2)
    assert not np.array_equal(s1, np.array([Mu.MuscleNoise(mp, seed=6).next_sample() for _ in range(3000)]))
    # the block recursion equals one sosfilt over the same white noise
    white = mp.noise_gain * np.random.default_rng(5).standard_normal((3000, 6))
    assert np.allclose(s1, signal.sosfilt(Mu.noise_sos(mp), white, axis=0), rtol=0, atol=1e-12)
    sos = Mu.noise_sos(mp)
    assert sos.shape == (3, 6)  # 5th order
    _, h = signal.sosfreqz(sos, worN=[2.0, 10.0], fs=500.0)
    assert abs(abs(h[0]) - 1 / math.sqrt(2)) < 1e-6 and abs(h[1]) < 1e-3


def test_muscle_params_reject_bad_values():
    with pytest.raises(ValueError, match="alpha_k"):
        Mu.MuscleParams(alpha_k=0)
    with pytest.raises(ValueError, match="moment_arms"):
        Mu.MuscleParams(moment_arms=(0.03, 0.02, 0.04))
    with pytest.raises(ValueError, match="noise_cutoff"):
        Mu.MuscleParams(noise_cutoff=300.0)


# ---- tasks --------------------------------------------------------------------

def test_minimum_jerk_reach_profile():
    plan = T.reach_plan()
    assert np.allclose(plan.x[0], T.REACH_START) and np.allclose(plan.x[-1], T.REACH_GOAL)
    assert np.allclose(plan.v[[0, -1]], 0) and abs(plan.duration - 2.0) < 2e-3
    speed = np.hypot(*plan.v.T)
    assert len(signal.find_peaks(speed)[0]) == 1 and abs(np.argmax(speed) * plan.dt - 1.0) < 2e-3


def test_reference_trajectory_geometry_and_rate():
    raw = T.reference_path(center=(0.0, 0.45))
    assert abs(len(raw) * 1e-3 - 8 * math.pi / T.REFERENCE_RATE) < 5e-3  # 360 + 4 x 270 degrees
    r = np.hypot(raw[:, 0], raw[:, 1] - 0.45)
    n_circle = int(round(2 * math.pi / T.REFERENCE_RATE / 1e-3))
    assert np.allclose(r[:n_circle], 0.04)
    assert r.max() == pytest.approx(0.04 * (1 + math.sqrt(2)), rel=1e-3)  # far point of an arc
    plan = T.reference_plan(center=(0.0, 0.45))
    assert plan.periodic and np.abs(plan.x - raw).max() < 0.01
    speed = np.hypot(*plan.v.T)
    assert np.median(speed) == pytest.approx(0.04 * T.REFERENCE_RATE, rel=0.02)


def test_bad_task_input_is_a_clear_error():
    with pytest.raises(ValueError, match="duration"):
        T.reach_plan(duration=0)
    with pytest.raises(ValueError, match="goal"):
        T.reach_plan(goal=[0.0])


def test_perturbation_profile_of_section_4_3_2():
    f = G.perturbation_profile()
    assert len(f) == 175 and f.max() == pytest.approx(40.0)
    # on the admittance alone (5 kg, 20 N s/m) it pushes out and brings the cart back to rest
    x = v = 0.0
    xs = []
    for u in f:
        v += 1e-3 * (u - 20.0 * v) / 5.0
        x += 1e-3 * v
        xs.append(x)
    assert max(xs) > 0.004 and abs(xs[-1]) < 0.01 * max(xs) and abs(v) < 0.01


# ---- ground truth (hicdev model arm --json) ---------------------------------------

@pytest.fixture(scope="module")
def truth():
    return G.arm_ground_truth()


def test_ground_truth_has_exactly_the_issue_keys_and_is_json(truth):
    assert set(truth) == {"bip", "reach", "circle_high"}
    assert set(truth["reach"]) == {"D_q", "K_q"} and set(truth["circle_high"]) == {"D_x", "K_x"}
    assert json.loads(json.dumps(truth)) == truth


def test_reach_impedance_within_15_percent_of_section_4_6_4(truth):
    assert np.allclose(truth["reach"]["D_q"], D_Q_SIM, rtol=0.15, atol=0), truth["reach"]
    assert np.allclose(truth["reach"]["K_q"], K_Q_SIM, rtol=0.15, atol=0), truth["reach"]


def test_reference_trajectory_impedance_within_15_percent_of_table_3_2(truth):
    for key in ("D_x", "K_x"):
        assert np.allclose(truth["circle_high"][key], TABLE_3_2_HIGH[key], rtol=0.15, atol=0), truth


def test_bip_in_ground_truth(truth):
    assert np.allclose(truth["bip"], PI_SIM, rtol=0.01)
