"""Perturbation profiles of chapter 4 (thesis section 4.3.2, eqs. 4.13-4.14).

The acceleration profile is two concatenated sinusoid pairs (eq. 4.13): the
first (amplitude alpha_1, duration T_rho1) pushes the hand away, the second
(T_rho2 = 1.5 T_rho1) brings it back. A pair of duration T and amplitude a
moves the hand by a T^2 / 8 and ends at rest, so alpha_2 = -alpha_1 (T_rho1 /
T_rho2)^2 makes every profile end at zero position, velocity and acceleration.

- :class:`ForcePerturbation`: combined with the admittance's M and D into
  u = M x'' + D x', normalised so its first peak is alpha_pert, along
  [cos phi, sin phi] (eq. 4.14). Dynamic task: 40 N, T_rho1 = 70 ms, T_pert = 175 ms.
- :class:`PositionPerturbation`: the open-loop position offset of the static
  task, peak 8 mm, T_rho1 = 160 ms, T_pert = 400 ms.
"""

from __future__ import annotations

import math

import numpy as np

# Phi_pert = {(pi/12) k | k = 1..24} without the axis-aligned k = 6, 12, 18, 24: 20 angles.
PERTURBATION_ANGLES = tuple(math.pi / 12 * k for k in range(1, 25) if k % 6 != 0)


def _pair(t: np.ndarray, T: float, a: float) -> np.ndarray:
    """Eq. 4.13: a positive then a negative raised-sine bump of acceleration over [0, T]."""
    s = 0.5 * a * (np.sin(4 * np.pi * t / T + 1.5 * np.pi) + 1.0)
    return np.where(t <= T / 2, s, -s) * ((t >= 0) & (t <= T))


def acceleration_profile(t: np.ndarray, T1: float, T2: float | None = None) -> np.ndarray:
    """Normalised (alpha_1 = 1) acceleration of the whole perturbation at times ``t`` since onset."""
    T2 = 1.5 * T1 if T2 is None else T2
    a2 = -(T1 / T2) ** 2
    return _pair(t, T1, 1.0) + _pair(t - T1, T2, a2)


def kinematic_profiles(T1: float, T2: float | None, dt: float, substeps: int = 20):
    """Acceleration, velocity and position at ``dt`` steps from onset to the end (alpha_1 = 1)."""
    T2 = 1.5 * T1 if T2 is None else T2
    n = int(round((T1 + T2) / dt)) + 1
    h = dt / substeps
    tf = np.arange((n - 1) * substeps + 1) * h
    acc = acceleration_profile(tf, T1, T2)
    # Trapezoidal integration on a fine grid, sampled every dt.
    vel = np.concatenate([[0.0], np.cumsum((acc[1:] + acc[:-1]) * 0.5 * h)])
    pos = np.concatenate([[0.0], np.cumsum((vel[1:] + vel[:-1]) * 0.5 * h)])
    return acc[::substeps], vel[::substeps], pos[::substeps]


def _check(T1: float, Tpert: float) -> float:
    if T1 <= 0 or Tpert <= T1:
        raise ValueError(f"need 0 < T_rho1 < T_pert, got T_rho1 = {T1}, T_pert = {Tpert}")
    return Tpert - T1


class _Profile:
    """A 2-D profile sampled at the control period; call with time since onset."""

    values: np.ndarray  # (n, 2)
    dt: float

    def __call__(self, t_since_onset: float) -> tuple[float, float]:
        k = int(round(t_since_onset / self.dt))
        if k < 0 or k >= len(self.values):
            return (0.0, 0.0)
        v = self.values[k]
        return (float(v[0]), float(v[1]))

    @property
    def duration(self) -> float:
        return (len(self.values) - 1) * self.dt


class ForcePerturbation(_Profile):
    def __init__(self, alpha: float, T1: float, Tpert: float, mass: float, damping: float,
                 angle: float, dt: float):
        T2 = _check(T1, Tpert)
        acc, vel, _ = kinematic_profiles(T1, T2, dt)
        u = mass * acc + damping * vel
        first = u[: int(round(T1 / dt)) + 1]
        peak = first[np.argmax(np.abs(first))]
        self.normalised = u / peak
        self.alpha, self.angle, self.dt = alpha, angle, dt
        self.values = alpha * np.outer(self.normalised, [math.cos(angle), math.sin(angle)])


class PositionPerturbation(_Profile):
    def __init__(self, amplitude: float, T1: float, Tpert: float, angle: float, dt: float):
        T2 = _check(T1, Tpert)
        _, _, pos = kinematic_profiles(T1, T2, dt)
        self.normalised = pos / np.max(np.abs(pos))
        self.amplitude, self.angle, self.dt = amplitude, angle, dt
        self.values = amplitude * np.outer(self.normalised, [math.cos(angle), math.sin(angle)])
