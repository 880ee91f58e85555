"""The noisy target of chapter 5: a cloud of red dots around the target (thesis, section 5.4.2).

Each dot has three parameters drawn from independent Gaussians: its radial
distance to the target position eta_1 (SD 0.015 m on the screen), its angular
distance eta_2 (SD 0.080 rad) and its angular velocity eta_3 (SD 0.070 rad/s).
Every 100 ms one of the eight dots is replaced by a new one, so each lives
800 ms. A dot born at t_b is drawn at radius R + eta_1 and at angle
theta_t(t) + eta_2 + eta_3 (t - t_b): it follows the target and drifts from
it at its own angular velocity (our reading of "angular velocity").

At a trial's start the cloud is full, its dots of ages 0, 100, ..., 700 ms
(assumed: the thesis does not say how a trial's first cloud forms), and the
oldest dot is the next replaced.

The cloud is for people. An emulated participant does not see it: its
visual noise is the model's own (eq. 5.19 with its scenario's sigma_v), so
the noise is never counted twice (docs/display.md).
"""

from __future__ import annotations

import numpy as np

from hicdev.config import DisplayConfig


class DotCloud:
    """The eight dots of the noisy scenario, replaced one by one on a fixed schedule from ``t0``."""

    def __init__(self, cfg: DisplayConfig, rng: np.random.Generator, t0: float) -> None:
        self.cfg, self.rng, self.t0 = cfg, rng, float(t0)
        n = cfg.cloud_dots
        self.eta = np.empty((n, 3))       # eta_1 (m), eta_2 (rad), eta_3 (rad/s) per slot
        self.born = np.empty(n)           # birth time per slot
        self.ids = np.empty(n, dtype=np.int64)
        self._next_id = 0
        self._replacements = 0            # replacements made so far
        for slot in range(n):             # slot 0 the oldest: age (n - 1) x 100 ms
            self._draw(slot, self.t0 - (n - 1 - slot) * cfg.cloud_replace_s)

    def _draw(self, slot: int, born: float) -> None:
        c = self.cfg
        self.eta[slot] = self.rng.normal(0.0, (c.cloud_sigma_eta1_m, c.cloud_sigma_eta2_rad, c.cloud_sigma_eta3_rad_s))
        self.born[slot] = born
        self.ids[slot] = self._next_id
        self._next_id += 1

    def advance(self, t: float) -> None:
        """Make the replacements due at times t0 + k x 100 ms <= t (k >= 1), the oldest dot each time."""
        if t < self.t0:
            raise ValueError(f"the cloud started at t = {self.t0} s, cannot draw t = {t} s")
        due = int(np.floor((t - self.t0) / self.cfg.cloud_replace_s + 1e-9))
        while self._replacements < due:
            self._replacements += 1
            slot = (self._replacements - 1) % self.cfg.cloud_dots
            self._draw(slot, self.t0 + self._replacements * self.cfg.cloud_replace_s)

    def polar(self, t: float, target_angle: float) -> tuple[np.ndarray, np.ndarray]:
        """(radius m, angle rad) of every dot at time t, after the replacements due by then."""
        self.advance(t)
        radius = self.cfg.arc_radius_m + self.eta[:, 0]
        angle = target_angle + self.eta[:, 1] + self.eta[:, 2] * (t - self.born)
        return radius, angle
