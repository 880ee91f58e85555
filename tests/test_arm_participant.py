"""ArmParticipant through the participant interface, on a stiff position-controlled test cart.

The cart here is this test's own: an admittance law (5 kg, 20 N s/m, as the
thesis apparatus) produces a reference that a stiff PD loop makes a 3 kg cart
follow; the arm feels the cart only through reset/step, as on the rig.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import signal

from hicdev.models import tasks as T
from hicdev.models.arm import jacobian_np, to_cartesian
from hicdev.models.ground_truth import chapter3_muscles, chapter4_muscles
from hicdev.models.participant import ArmParticipant, simulate

DT = 1e-3
ORIGIN = (0.0, 0.45)


class StiffCart:
    """Two decoupled axes: admittance reference (M_adm, D_adm) tracked by a stiff PD position loop."""

    def __init__(self, pos, m_adm=5.0, d_adm=20.0, mass=3.0, kp=3.0e4, kd=600.0):
        self.x, self.v = list(pos), [0.0, 0.0]
        self.xr, self.vr = list(pos), [0.0, 0.0]
        self.m_adm, self.d_adm, self.mass, self.kp, self.kd = m_adm, d_adm, mass, kp, kd

    def advance(self, hand_force, extra=(0.0, 0.0)):
        for k in range(2):
            f = hand_force[k] + extra[k]
            self.vr[k] += DT * (f - self.d_adm * self.vr[k]) / self.m_adm
            self.xr[k] += DT * self.vr[k]
            u = self.kp * (self.xr[k] - self.x[k]) + self.kd * (self.vr[k] - self.v[k])
            self.v[k] += DT * (u + hand_force[k]) / self.mass
            self.x[k] += DT * self.v[k]


def run_on_cart(participant, duration, instructions=(), start_arm=ORIGIN, push=None):
    """Drive ``participant`` through the interface; returns cart positions (arm coords) and forces."""
    cart = StiffCart((start_arm[0] - ORIGIN[0], start_arm[1] - ORIGIN[1]))
    participant.reset(0.0, tuple(cart.x))
    for ins in instructions:
        participant.instruct(ins)
    n = int(round(duration / DT))
    xs, fs = np.empty((n, 2)), np.empty((n, 2))
    for i in range(n):
        t = i * DT
        f = participant.step(t, DT, (cart.x[0], cart.x[1]), (cart.v[0], cart.v[1]))
        cart.advance(f, push(t) if push else (0.0, 0.0))
        xs[i] = (cart.x[0] + ORIGIN[0], cart.x[1] + ORIGIN[1])
        fs[i] = f
    return xs, fs


REACH = {"task": "reach", "start": [0.0, 0.30], "goal": [0.0, 0.55], "duration": 2.0}


@pytest.fixture(scope="module")
def reach_run():
    p = ArmParticipant(muscles=chapter4_muscles(), seed=11)
    xs, fs = run_on_cart(p, 3.5, [REACH], start_arm=(0.0, 0.30))
    return p, xs, fs


def test_minimum_jerk_reach_on_the_cart_ends_at_goal_lasts_2s_single_peak(reach_run):
    _, xs, _ = reach_run
    assert math.dist(xs[-1], T.REACH_GOAL) < 0.01
    speed = np.hypot(*np.gradient(xs, DT, axis=0).T)
    speed = np.convolve(speed, np.ones(20) / 20, mode="same")  # 20 ms moving average
    # onset: last sample below 2 % of peak speed before the peak; end: first one after it
    peak, slow = int(np.argmax(speed)), speed < 0.02 * speed.max()
    onset = np.flatnonzero(slow[:peak])[-1]
    end = peak + np.flatnonzero(slow[peak:])[0]
    duration = (end - onset) * DT
    assert 1.8 <= duration <= 2.2, duration
    peaks, _ = signal.find_peaks(speed[onset:end + 1], prominence=0.05 * speed.max())
    assert len(peaks) == 1, peaks


@pytest.mark.parametrize("posture", T.POSTURES_CH4)
def test_posture_holding_without_perturbation_stays_within_5_mm(posture):
    p = ArmParticipant(muscles=chapter4_muscles(), seed=3)
    xs, _ = run_on_cart(p, 4.0, [{"task": "hold", "target": list(posture), "voluntary_feedback": False}],
                       start_arm=posture)
    assert np.hypot(*(xs - posture).T).max() < 0.005


def test_same_seed_is_bit_identical_and_different_seeds_differ():
    def forces(seed):
        return run_on_cart(ArmParticipant(seed=seed), 1.0, [REACH], start_arm=(0.0, 0.30))[1]
    a, b, c = forces(4), forces(4), forces(5)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_twin_is_the_unperturbed_movement_with_the_same_noise():
    mp = chapter4_muscles()
    orig = ArmParticipant(muscles=mp, seed=8)
    head = simulate(orig, 0.5, [(0.0, REACH)], start=(0.0, 0.30))
    twin = orig.twin()
    snap = orig.snapshot()
    pos0 = (head["cart"][-1][0] - ORIGIN[0], head["cart"][-1][1] - ORIGIN[1])

    def cont(p, perturbed):
        out, x, v = [], list(pos0), [0.0, 0.0]
        for i in range(1000):
            t = 0.5 + i * DT
            f = p.step(t, DT, tuple(x), tuple(v))
            e = 30.0 if perturbed and 0.8 <= t < 0.9 else 0.0
            for k in range(2):
                v[k] += DT * (f[k] + (e if k == 0 else 0.0) - 20.0 * v[k]) / 5.0
                x[k] += DT * v[k]
            out.append(f)
        return np.array(out)

    f_orig = cont(orig, perturbed=True)
    f_twin = cont(twin, perturbed=False)
    assert np.array_equal(f_twin[:300], f_orig[:300])  # identical until the perturbation at 0.8 s
    assert not np.array_equal(f_twin[300:], f_orig[300:])
    orig.restore(snap)  # back to the fork: the same unperturbed inputs give the twin's forces
    assert np.array_equal(cont(orig, perturbed=False), f_twin)


def test_ground_truth_is_json_and_consistent():
    p = ArmParticipant(muscles=chapter3_muscles(), seed=1)
    run_on_cart(p, 0.5, [{"task": "track_reference"}])
    gt = p.ground_truth()
    json.dumps(gt)
    for key in ("M_q", "D_q", "K_q", "M_x", "D_x", "K_x", "desired", "bip"):
        assert key in gt
    kq, dq, mq = (np.array(gt[k]) for k in ("K_q", "D_q", "M_q"))
    assert np.allclose(dq, kq / 12) and np.allclose(kq, kq.T) and np.all(np.linalg.eigvalsh(kq) > 0)
    jac = jacobian_np(p.arm, *gt["q"])
    assert np.allclose(gt["K_x"], to_cartesian(kq, jac)) and np.allclose(gt["M_x"], to_cartesian(mq, jac))
    assert gt["task"] == "track_reference" and len(gt["desired"]["x"]) == 2


def test_reference_tracking_follows_the_desired_trajectory():
    p = ArmParticipant(muscles=chapter3_muscles(), seed=2, env_damping=20.0)
    xs, _ = run_on_cart(p, 6.0, [{"task": "track_reference", "lead_in": 0.0}], start_arm=(0.04, 0.45))
    plan = T.reference_plan(ORIGIN)
    err = np.hypot(*(xs[50:] - plan.x[50:len(xs)]).T)
    assert np.sqrt(np.mean(err**2)) < 0.005


def test_relaxed_arm_yields_more_than_a_holding_arm():
    def drift(task):
        p = ArmParticipant(seed=1)
        xs, _ = run_on_cart(p, 1.0, [task], push=lambda t: (5.0, 0.0))
        return abs(xs[-1][0] - ORIGIN[0])
    assert drift({"task": "relax"}) > 3 * drift({"task": "hold"})


def test_interface_errors_are_clear():
    p = ArmParticipant()
    with pytest.raises(RuntimeError, match="before reset"):
        p.step(0.0, DT, (0.0, 0.0), (0.0, 0.0))
    p.reset(0.0, (0.0, 0.0))
    with pytest.raises(ValueError, match="control_period"):
        p.step(0.0, 2e-3, (0.0, 0.0), (0.0, 0.0))
    with pytest.raises(ValueError, match="unknown task"):
        p.instruct({"task": "juggle"})
    with pytest.raises(ValueError, match="does not take"):
        p.instruct({"task": "hold", "goal": [0, 0.4]})
    with pytest.raises(ValueError, match="needs a 'goal'"):
        p.instruct({"task": "reach"})
    with pytest.raises(ValueError, match="true or false"):
        p.instruct({"voluntary_feedback": "no"})
    with pytest.raises(ValueError, match="out of reach"):
        p.instruct({"task": "hold", "target": [0.0, 0.9], "move_time": 0})


def test_from_rig_config_and_rig_coordinates():
    from hicdev.config import ArmConfig

    cfg = ArmConfig(model="arm", delay=0.115, alpha_k=3868.0, handle_origin=(0.0, 0.45),
                    task={"task": "hold", "target": [0.0, 0.45]})
    p = ArmParticipant.from_config(cfg, seed=1)
    assert p.muscles.delay == 0.115 and p.muscles.alpha_k == 3868.0
    p.reset(0.0, (0.02, -0.05))  # rig coordinates
    assert np.allclose(p.hand_position(), (0.02, 0.40)) and np.allclose(p.hand_position_rig(), (0.02, -0.05))
    # the hand pulls the handle toward the held posture (0, 0.45) arm = (0, 0) rig
    for i in range(1500):
        f = p.step(i * DT, DT, (0.02, -0.05), (0.0, 0.0))
    assert f[0] < -1.0 and f[1] > 1.0


def test_rigid_grip_force_satisfies_the_arms_joint_space_dynamics():
    """Hand fixed to the handle: the hand's force on the handle is F_act - Lambda x''.

    Checked against the joint-space model (eqs. 2.1, 4.1, 4.2): with q'' = J^-1 (x'' - J' q')
    the muscle torques must equal M q'' + C q' + J^T f (inverse_dynamics with the hand force).
    """
    from hicdev.models.arm import inverse_dynamics, jacobian_dot_qdot, jacobian_np
    from hicdev.models.participant import GripParams

    arm = ArmParticipant(grip=GripParams(rigid=True), seed=3)
    arm.reset(0.0, (0.02, -0.05))
    handle_vel, handle_acc, tau = (0.3, -0.2), (1.5, -4.0), (2.0, -1.2)
    arm.follow((0.02, -0.05), handle_vel, (0.0, 0.0))
    active = arm._endpoint_dynamics(*tau)
    l11, l12, l22 = arm.endpoint_inertia
    force = np.array(active) - np.array([[l11, l12], [l12, l22]]) @ handle_acc
    q1, q2, dq1, dq2 = arm._q
    jac = jacobian_np(arm.arm, q1, q2)
    np.testing.assert_allclose(jac @ [dq1, dq2], handle_vel, atol=1e-12)
    ddq = np.linalg.solve(jac, np.array(handle_acc) - jacobian_dot_qdot(arm.arm, q1, q2, dq1, dq2))
    tau_back = inverse_dynamics(arm.arm, np.array([[q1, q2]]), np.array([[dq1, dq2]]), ddq[None, :], force[None, :])
    np.testing.assert_allclose(tau_back[0], tau, atol=1e-9)


def test_rigid_grip_moves_the_hand_with_the_handle():
    from hicdev.models.participant import GripParams

    arm = ArmParticipant(grip=GripParams(rigid=True), seed=3, initial_task={"task": "reach", "start": [0.0, 0.30],
                                                                          "goal": [0.0, 0.55], "duration": 2.0})
    out = simulate(arm, 2.5, start=(0.0, 0.30))
    from hicdev.models.arm import forward_kinematics

    hand = np.array([forward_kinematics(arm.arm, *q) for q in out["q"]])
    np.testing.assert_allclose(hand[:-1], out["cart"][1:], atol=1e-9)  # after step i = before step i+1
    assert np.hypot(*(out["cart"][-1] - [0.0, 0.55])) < 0.01


def test_curved_reach_bows_sideways_and_stays_consistent():
    plan = T.curved_reach_plan((0.0, 0.30), (0.0, 0.55), 2.0, 0.01)
    straight = T.reach_plan((0.0, 0.30), (0.0, 0.55), 2.0)
    side = plan.x[:, 0] - straight.x[:, 0]       # a sagittal reach bows along x1
    assert side[len(side) // 2] == pytest.approx(-0.01, abs=1e-9)   # left of +x2 is -x1
    np.testing.assert_allclose(plan.x[:, 1], straight.x[:, 1])
    for k in (0, -1):  # at rest, no acceleration, at both ends
        np.testing.assert_allclose([side[k], plan.v[k, 0], plan.a[k, 0]], 0.0, atol=1e-12)
    # v and a are the derivatives of x
    np.testing.assert_allclose(np.gradient(plan.x[:, 0], 1e-3)[5:-5], plan.v[5:-5, 0], atol=1e-6)
    np.testing.assert_allclose(np.gradient(plan.v[:, 0], 1e-3)[5:-5], plan.a[5:-5, 0], atol=1e-5)


def test_reach_variability_draws_each_reach_from_the_seed():
    reach = {"task": "reach", "start": [0.0, 0.30], "goal": [0.0, 0.55], "duration": 2.0}

    def plans(seed, cv, sd):
        arm = ArmParticipant(seed=seed, reach_duration_cv=cv, reach_path_sd=sd)
        arm.reset(0.0, (0.0, -0.15))
        out = []
        for _ in range(3):
            arm.instruct(reach)
            out.append(arm._plan)
        return [(p.n, float(np.max(np.abs(p.x1)))) for p in out]

    assert len(set(plans(1, 0.0, 0.0))) == 1            # off: every reach as instructed
    varied = plans(1, 0.08, 0.01)
    assert len(set(varied)) == 3                         # on: each reach its own
    assert varied == plans(1, 0.08, 0.01)                # the same seed, the same reaches
    assert varied != plans(2, 0.08, 0.01)
    with pytest.raises(ValueError, match="reach_duration_cv"):
        ArmParticipant(reach_duration_cv=0.5)
