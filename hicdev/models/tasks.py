"""Desired hand trajectories of the thesis tasks, sampled on a fixed grid (arm coordinates, m).

- postures of the static task (section 4.5.2),
- the minimum-jerk point-to-point reach of the dynamic task (section 4.5.2),
- the reference trajectory of section 3.5.2 (circle with four 270-degree arcs).

A :class:`CartesianPlan` is position, velocity and acceleration on a grid of
``dt``; it holds its last sample after its end, or wraps if periodic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: the five postures of the static task, section 4.5.2 (the text prints -10/10 for -0.10/0.10 m)
POSTURES_CH4: tuple[tuple[float, float], ...] = (
    (0.0, 0.35), (-0.10, 0.45), (0.0, 0.55), (0.10, 0.45), (0.0, 0.45))
#: dynamic task, section 4.5.2
REACH_START = (0.0, 0.30)
REACH_GOAL = (0.0, 0.55)
REACH_DURATION = 2.0
#: reference trajectory, section 3.5.2
REFERENCE_RADIUS = 0.04
REFERENCE_RATE = 2.618  # rad/s along every arc
REFERENCE_SMOOTH_HZ = 2.0  # corner rounding, see reference_plan()


@dataclass
class CartesianPlan:
    """A sampled desired hand trajectory: x, v, a are (N, 2) arrays on a grid of ``dt`` seconds."""

    x: np.ndarray
    v: np.ndarray
    a: np.ndarray
    dt: float
    periodic: bool = False

    def __post_init__(self) -> None:
        if self.x.ndim != 2 or self.x.shape[1] != 2 or len(self.x) < 1:
            raise ValueError(f"plan positions must be an (N, 2) array, got shape {self.x.shape}")
        if self.v.shape != self.x.shape or self.a.shape != self.x.shape:
            raise ValueError("plan x, v and a must have the same shape")

    @property
    def duration(self) -> float:
        return len(self.x) * self.dt


def check_point(name: str, p) -> tuple[float, float]:
    try:
        x1, x2 = (float(v) for v in p)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be two numbers [x1, x2] in m, got {p!r}") from None
    if not (math.isfinite(x1) and math.isfinite(x2)):
        raise ValueError(f"{name} must be finite, got {p!r}")
    return (x1, x2)


def hold_plan(target, dt: float = 1e-3) -> CartesianPlan:
    """Hold a posture: one sample, held for ever."""
    x = np.array([check_point("target", target)])
    return CartesianPlan(x, np.zeros_like(x), np.zeros_like(x), dt)


def min_jerk(start, goal, duration: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimum-jerk position, velocity, acceleration at times ``t`` (clamped to [0, duration])."""
    if not duration > 0:
        raise ValueError(f"reach duration must be > 0 s, got {duration!r}")
    s0, g = np.array(check_point("start", start)), np.array(check_point("goal", goal))
    tau = np.clip(np.asarray(t, float) / duration, 0.0, 1.0)[:, None]
    d = g - s0
    pos = s0 + d * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    vel = d * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
    acc = d * (60 * tau - 180 * tau**2 + 120 * tau**3) / duration**2
    return pos, vel, acc


def reach_plan(start=REACH_START, goal=REACH_GOAL, duration: float = REACH_DURATION,
               dt: float = 1e-3) -> CartesianPlan:
    """Minimum-jerk point-to-point movement; holds the goal afterwards."""
    t = np.arange(int(round(duration / dt)) + 1) * dt
    return CartesianPlan(*min_jerk(start, goal, duration, t), dt)


def curved_reach_plan(start, goal, duration: float, deviation: float, dt: float = 1e-3) -> CartesianPlan:
    """A minimum-jerk reach whose path bows ``deviation`` metres sideways at mid-movement.

    The bow 64 s^3 (1 - s)^3 (s = t / duration) has zero value, slope and curvature at
    both ends, so the reach still starts and ends at rest with zero acceleration.
    """
    plan = reach_plan(start, goal, duration, dt)
    if deviation == 0.0:
        return plan
    d = np.asarray(check_point("goal", goal)) - np.asarray(check_point("start", start))
    length = float(np.hypot(*d))
    if length == 0.0:
        return plan
    side = np.array([-d[1], d[0]]) / length  # left of the movement direction
    s = np.clip(np.arange(len(plan.x)) * dt / duration, 0.0, 1.0)[:, None]
    bow = 64.0 * (s**3 - 3 * s**4 + 3 * s**5 - s**6)
    bow_v = 64.0 * (3 * s**2 - 12 * s**3 + 15 * s**4 - 6 * s**5) / duration
    bow_a = 64.0 * (6 * s - 36 * s**2 + 60 * s**3 - 30 * s**4) / duration**2
    return CartesianPlan(plan.x + deviation * bow * side, plan.v + deviation * bow_v * side,
                         plan.a + deviation * bow_a * side, dt)


def reference_path(center=(0.0, 0.45), radius: float = REFERENCE_RADIUS,
                   rate: float = REFERENCE_RATE, dt: float = 1e-3) -> np.ndarray:
    """One period of the raw reference path of Fig. 3.4 (N x 2), constant angular rate.

    Interpretation (the figure itself is not in the text): the central circle
    of radius r, then four arcs of radius r centred at c + r(+-1, +-1). Such an
    arc meets the central circle at two neighbouring compass points and lies
    outside it over exactly 270 degrees. Order: circle counter-clockwise from
    the east point (the start dot), then the NE, NW, SW, SE arcs.
    """
    if not radius > 0 or not rate > 0:
        raise ValueError(f"reference radius and rate must be > 0, got {radius!r}, {rate!r}")
    cx, cy = check_point("center", center)
    pieces = [((cx, cy), 0.0, 2 * math.pi)]  # (centre, start angle, sweep)
    for k, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        # the arc starts at compass point k*90deg of the central circle, i.e. at
        # angle (k*90 - 90) deg about its own centre, and sweeps 270 deg ccw
        pieces.append(((cx + sx * radius, cy + sy * radius), (k - 1) * math.pi / 2, 1.5 * math.pi))
    pts = []
    for (ox, oy), a0, sweep in pieces:
        n = int(round(sweep / rate / dt))
        ang = a0 + rate * dt * np.arange(n)
        pts.append(np.stack([ox + radius * np.cos(ang), oy + radius * np.sin(ang)], 1))
    return np.concatenate(pts)


def reference_plan(center=(0.0, 0.45), radius: float = REFERENCE_RADIUS, rate: float = REFERENCE_RATE,
                   smooth_hz: float = REFERENCE_SMOOTH_HZ, dt: float = 1e-3) -> CartesianPlan:
    """The periodic reference trajectory with rounded corners and its exact derivatives.

    The raw path has corners where arcs meet; a desired trajectory must be
    twice differentiable (section 2.3), so the periodic path is passed through a
    zero-phase low pass (|H|^2 of a 2nd-order Butterworth at ``smooth_hz``) and
    differentiated spectrally. The circle itself (0.42 Hz) passes unchanged.
    """
    raw = reference_path(center, radius, rate, dt)
    n = len(raw)
    f = np.fft.rfftfreq(n, dt)
    gain = 1.0 / (1.0 + (f / smooth_hz) ** 4)
    spec = np.fft.rfft(raw, axis=0) * gain[:, None]
    jw = (2j * np.pi * f)[:, None]
    x = np.fft.irfft(spec, n, axis=0)
    v = np.fft.irfft(spec * jw, n, axis=0)
    a = np.fft.irfft(spec * jw * jw, n, axis=0)
    return CartesianPlan(x, v, a, dt, periodic=True)


def transition_plan(start, goal, duration: float, dt: float = 1e-3) -> CartesianPlan:
    """A minimum-jerk move between two points (used to bring the hand to a new task)."""
    return reach_plan(start, goal, duration, dt)


def concatenate(first: CartesianPlan, second: CartesianPlan) -> CartesianPlan:
    """``first`` then ``second``; periodicity of ``second`` is not kept (it is unrolled once)."""
    if abs(first.dt - second.dt) > 1e-12:
        raise ValueError("plans on different grids cannot be joined")
    return CartesianPlan(np.concatenate([first.x, second.x]), np.concatenate([first.v, second.v]),
                         np.concatenate([first.a, second.a]), first.dt)
