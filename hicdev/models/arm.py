"""Rigid body of the two-link planar arm (thesis eqs. 2.1, 2.24-2.26, 4.1-4.3, 4.7).

Shoulder at the origin, horizontal plane, no gravity. ``q1`` is the shoulder
angle from the x axis, ``q2`` the elbow angle relative to the upper arm (both
counter-clockwise positive). The scalar functions return plain tuples: they
run on the per-step hot path, where numpy on 2x2 matrices is 13-17x slower.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ArmParams:
    """Segment parameters. Defaults reproduce the thesis' pi_sim (section 4.6.4).

    Masses, centre-of-mass distances and inertias are the classic two-link arm
    values (m1 = 1.93, m2 = 1.52 kg, lc1 = 0.165, lc2 = 0.19 m, I1 = 0.0141,
    I2 = 0.0188 kg m^2) with an upper arm of l1 = 0.29 m: this gives
    pi = [0.1945, 0.0737, 0.0838] kg m^2 to four digits. The forearm length
    l2 (to the hand) does not enter pi; see docs/arm-model.md.
    """

    l1: float = 0.29
    l2: float = 0.36
    m1: float = 1.93
    m2: float = 1.52
    lc1: float = 0.165
    lc2: float = 0.19
    I1: float = 0.0141
    I2: float = 0.0188

    def __post_init__(self) -> None:
        for name in ("l1", "l2", "m1", "m2", "lc1", "lc2", "I1", "I2"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"ArmParams.{name} must be > 0, got {getattr(self, name)!r}")

    def bip(self) -> tuple[float, float, float]:
        """Base inertial parameters of eq. 4.7: [i1bar + m2 l1^2, i2bar, m2 lc2 l1]."""
        i1bar = self.I1 + self.m1 * self.lc1**2  # eq. 4.3
        i2bar = self.I2 + self.m2 * self.lc2**2
        return (i1bar + self.m2 * self.l1**2, i2bar, self.m2 * self.lc2 * self.l1)


def mass_matrix(bip: tuple[float, float, float], q2: float) -> tuple[float, float, float]:
    """M_q of eq. 4.1 written with the BIPs, as (M11, M12, M22)."""
    p1, p2, p3 = bip
    h = p3 * math.cos(q2)
    return (p1 + p2 + 2.0 * h, p2 + h, p2)


def coriolis(bip: tuple[float, float, float], q2: float, dq1: float, dq2: float
             ) -> tuple[float, float, float, float]:
    """C_q of eq. 4.2 as (C11, C12, C21, C22)."""
    h = bip[2] * math.sin(q2)
    return (-h * dq2, -h * (dq1 + dq2), h * dq1, 0.0)


def forward_kinematics(p: ArmParams, q1: float, q2: float) -> tuple[float, float]:
    """Hand position (m) for joint angles (rad)."""
    q12 = q1 + q2
    return (p.l1 * math.cos(q1) + p.l2 * math.cos(q12), p.l1 * math.sin(q1) + p.l2 * math.sin(q12))


def inverse_kinematics(p: ArmParams, x1: float, x2: float) -> tuple[float, float]:
    """Joint angles (rad) for a hand position (m), eqs. 2.24-2.25 (elbow angle >= 0)."""
    c2 = (x1 * x1 + x2 * x2 - p.l1**2 - p.l2**2) / (2.0 * p.l1 * p.l2)
    if not -1.0 <= c2 <= 1.0:
        raise ValueError(
            f"hand position ({x1:.4f}, {x2:.4f}) m is out of reach of an arm with "
            f"l1 = {p.l1} m, l2 = {p.l2} m (distance must lie in "
            f"[{abs(p.l1 - p.l2):.3f}, {p.l1 + p.l2:.3f}] m)")
    q2 = math.acos(c2)
    q1 = math.atan2(x2, x1) - math.atan2(p.l2 * math.sin(q2), p.l1 + p.l2 * math.cos(q2))
    return (q1, q2)


def jacobian(p: ArmParams, q1: float, q2: float) -> tuple[float, float, float, float]:
    """J_x = dx/dq as (J11, J12, J21, J22)."""
    q12 = q1 + q2
    s12, c12 = p.l2 * math.sin(q12), p.l2 * math.cos(q12)
    return (-p.l1 * math.sin(q1) - s12, -s12, p.l1 * math.cos(q1) + c12, c12)


def jacobian_dot_qdot(p: ArmParams, q1: float, q2: float, dq1: float, dq2: float
                      ) -> tuple[float, float]:
    """dJ/dt * dq (the velocity-product part of the hand acceleration)."""
    q12, w12 = q1 + q2, dq1 + dq2
    return (-p.l1 * math.cos(q1) * dq1 * dq1 - p.l2 * math.cos(q12) * w12 * w12,
            -p.l1 * math.sin(q1) * dq1 * dq1 - p.l2 * math.sin(q12) * w12 * w12)


# ---- numpy helpers (off the hot path: ground truth, analysis) -------------

def mass_matrix_np(bip: tuple[float, float, float], q2: float) -> np.ndarray:
    m11, m12, m22 = mass_matrix(bip, q2)
    return np.array([[m11, m12], [m12, m22]])


def jacobian_np(p: ArmParams, q1: float, q2: float) -> np.ndarray:
    return np.array(jacobian(p, q1, q2)).reshape(2, 2)


def to_cartesian(matrix_q: np.ndarray, jac: np.ndarray) -> np.ndarray:
    """J^-T A J^-1: joint-space inertia/damping/stiffness to Cartesian (eqs. 2.29-2.31)."""
    jinv = np.linalg.inv(jac)
    return jinv.T @ matrix_q @ jinv


def desired_joint_trajectory(p: ArmParams, x: np.ndarray, xd: np.ndarray, xdd: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse kinematics of a sampled hand trajectory (N x 2 arrays) to q, dq, ddq."""
    x = np.asarray(x, float)
    r2 = x[:, 0] ** 2 + x[:, 1] ** 2
    c2 = (r2 - p.l1**2 - p.l2**2) / (2.0 * p.l1 * p.l2)
    if np.any(np.abs(c2) > 1.0):
        bad = x[np.argmax(np.abs(c2))]
        raise ValueError(f"trajectory goes out of reach of the arm at ({bad[0]:.4f}, {bad[1]:.4f}) m")
    q2 = np.arccos(c2)
    q1 = np.arctan2(x[:, 1], x[:, 0]) - np.arctan2(p.l2 * np.sin(q2), p.l1 + p.l2 * np.cos(q2))
    s1, c1, s12, c12 = np.sin(q1), np.cos(q1), np.sin(q1 + q2), np.cos(q1 + q2)
    j11, j12 = -p.l1 * s1 - p.l2 * s12, -p.l2 * s12
    j21, j22 = p.l1 * c1 + p.l2 * c12, p.l2 * c12
    det = j11 * j22 - j12 * j21
    dq1 = (j22 * xd[:, 0] - j12 * xd[:, 1]) / det
    dq2 = (-j21 * xd[:, 0] + j11 * xd[:, 1]) / det
    w12 = dq1 + dq2
    b1 = xdd[:, 0] + p.l1 * c1 * dq1**2 + p.l2 * c12 * w12**2
    b2 = xdd[:, 1] + p.l1 * s1 * dq1**2 + p.l2 * s12 * w12**2
    ddq1 = (j22 * b1 - j12 * b2) / det
    ddq2 = (-j21 * b1 + j11 * b2) / det
    return (np.stack([q1, q2], 1), np.stack([dq1, dq2], 1), np.stack([ddq1, ddq2], 1))


def inverse_dynamics(p: ArmParams, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
                     hand_force: np.ndarray | None = None) -> np.ndarray:
    """Joint torques M ddq + C dq + J^T f for N samples; ``hand_force`` is the force the hand must exert."""
    p1, p2, p3 = p.bip()
    c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    m11, m12 = p1 + p2 + 2 * p3 * c2, p2 + p3 * c2
    h = p3 * s2
    tau1 = m11 * ddq[:, 0] + m12 * ddq[:, 1] - h * dq[:, 1] * dq[:, 0] - h * (dq[:, 0] + dq[:, 1]) * dq[:, 1]
    tau2 = m12 * ddq[:, 0] + p2 * ddq[:, 1] + h * dq[:, 0] ** 2
    tau = np.stack([tau1, tau2], 1)
    if hand_force is not None:
        q1, q2 = q[:, 0], q[:, 1]
        s1, c1, s12, c12 = np.sin(q1), np.cos(q1), np.sin(q1 + q2), np.cos(q1 + q2)
        j11, j12 = -p.l1 * s1 - p.l2 * s12, -p.l2 * s12
        j21, j22 = p.l1 * c1 + p.l2 * c12, p.l2 * c12
        f = np.asarray(hand_force, float)
        tau = tau + np.stack([j11 * f[:, 0] + j21 * f[:, 1], j12 * f[:, 0] + j22 * f[:, 1]], 1)
    return tau
