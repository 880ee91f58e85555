"""Rigid-body dynamics of the two-link arm in the horizontal plane (section 4.2).

Base inertial parameters (eq. 4.7)::

    pi = [iota_bar_1 + m2 l1^2,  iota_bar_2,  m2 lc2 l1],   iota_bar_i = iota_i + m_i lc_i^2 (4.3)

so that the inertia (4.1) and Coriolis/centrifugal (4.2) matrices read::

    M_q = [[pi1 + pi2 + 2 pi3 cos q2,  pi2 + pi3 cos q2],
           [pi2 + pi3 cos q2,          pi2            ]]
    C_q = pi3 sin q2 [[-qd2, -(qd1 + qd2)],
                      [ qd1,  0          ]]

and M_q qdd + C_q qd = Y(q, qd, qdd) pi with the base regressor Y of eq. (4.8).
All functions broadcast over leading axes: q, qd, qdd are (..., 2).
"""

from __future__ import annotations

import numpy as np

N_PI = 3


def base_parameters(
    m1: float, m2: float, lc1: float, lc2: float, iota1: float, iota2: float, l1: float
) -> np.ndarray:
    """Base inertial parameter vector pi (eq. 4.7) from masses [kg], centre-of-mass
    distances from the joints [m], centroidal moments of inertia [kg m^2] and the
    upper-arm length [m]."""
    iota_bar_1 = iota1 + m1 * lc1**2  # parallel axis theorem (4.3)
    iota_bar_2 = iota2 + m2 * lc2**2
    return np.array([iota_bar_1 + m2 * l1**2, iota_bar_2, m2 * lc2 * l1])


def base_regressor(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """Base regressor Y(q, qd, qdd) of eq. (4.8), shape (..., 2, 3)."""
    q, qd, qdd = (np.asarray(a, dtype=float) for a in (q, qd, qdd))
    c2, s2 = np.cos(q[..., 1]), np.sin(q[..., 1])
    qd1, qd2 = qd[..., 0], qd[..., 1]
    qdd1, qdd2 = qdd[..., 0], qdd[..., 1]
    y = np.zeros(np.broadcast_shapes(q.shape, qd.shape, qdd.shape)[:-1] + (2, 3))
    y[..., 0, 0] = qdd1
    y[..., 0, 1] = qdd1 + qdd2
    y[..., 0, 2] = (2.0 * qdd1 + qdd2) * c2 - (2.0 * qd1 * qd2 + qd2**2) * s2
    y[..., 1, 1] = qdd1 + qdd2
    y[..., 1, 2] = qdd1 * c2 + qd1**2 * s2
    return y


def inertia_matrix(q: np.ndarray, pi: np.ndarray) -> np.ndarray:
    """Joint-space inertia M_q(q) of eq. (4.1) written in the base parameters, (..., 2, 2)."""
    pi = _check_pi(pi)
    c2 = np.cos(np.asarray(q, dtype=float)[..., 1])
    m = np.empty(c2.shape + (2, 2))
    m[..., 0, 0] = pi[0] + pi[1] + 2.0 * pi[2] * c2
    m[..., 0, 1] = m[..., 1, 0] = pi[1] + pi[2] * c2
    m[..., 1, 1] = pi[1]
    return m


def coriolis_matrix(q: np.ndarray, qd: np.ndarray, pi: np.ndarray) -> np.ndarray:
    """Coriolis/centrifugal matrix C_q(q, qd) of eq. (4.2) in the base parameters, (..., 2, 2)."""
    pi = _check_pi(pi)
    q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
    h = pi[2] * np.sin(q[..., 1])
    c = np.zeros(np.broadcast_shapes(q.shape, qd.shape)[:-1] + (2, 2))
    c[..., 0, 0] = -h * qd[..., 1]
    c[..., 0, 1] = -h * (qd[..., 0] + qd[..., 1])
    c[..., 1, 0] = h * qd[..., 0]
    return c


def _check_pi(pi: np.ndarray) -> np.ndarray:
    pi = np.asarray(pi, dtype=float)
    if pi.shape != (N_PI,):
        raise ValueError(f"base inertial parameters must be a vector of 3 (eq. 4.7), got shape {pi.shape}")
    return pi
