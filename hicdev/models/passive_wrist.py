"""A passive hand at a wrist handle: the hand's inertia moves with the handle, a spring-damper wrist.

    torque on the handle = -k (angle - rest) - b velocity + push(t)

The hand holds the handle rigidly, so its inertia (0.0037 kg m^2, so that hand
and manipulandum make the 0.005 kg m^2 of thesis section 5.5.1 with the
manipulandum's 0.0013 of Remark 5.11) is added to the handle's by the rig
(:attr:`PassiveWrist.inertia`), not simulated here. Passive wrist stiffness
2.0 Nm/rad (thesis 5.5.1); damping 0.02 Nm s/rad (assumed: about 0.1 of
critical for 0.005 kg m^2 and 2 Nm/rad, 2 sqrt(k J) = 0.2). The optional push
is a constant torque over [push_start, push_start + push_duration).
Implements :class:`~hicdev.models.interface.WristHandleParticipant`.
"""

from __future__ import annotations

import math

HAND_INERTIA = 0.0037       # kg m^2 (0.005 total, thesis 5.5.1, minus the manipulandum's 0.0013)
WRIST_STIFFNESS = 2.0       # N m/rad, passive wrist (thesis 5.5.1)
WRIST_DAMPING = 0.02        # N m s/rad (assumed)


class PassiveWrist:
    def __init__(self, stiffness: float = WRIST_STIFFNESS, damping: float = WRIST_DAMPING,
                 inertia: float = HAND_INERTIA, push: float = 0.0, push_start: float = 0.0,
                 push_duration: float = math.inf):
        if not (stiffness >= 0 and damping >= 0 and inertia >= 0):
            raise ValueError("wrist stiffness, damping and hand inertia must be >= 0")
        if not math.isfinite(push) or not push_duration >= 0:
            raise ValueError(f"push {push!r} N m must be finite and its duration >= 0 s")
        self.stiffness, self.damping, self.inertia = float(stiffness), float(damping), float(inertia)
        self.push, self.push_start, self.push_end = float(push), float(push_start), push_start + push_duration
        self.rest = 0.0
        self.instructions: list[dict] = []
        self.last_torque = 0.0

    def reset(self, t: float, angle: float) -> None:
        self.rest = float(angle)

    def applied(self, t: float) -> float:
        return self.push if self.push_start <= t < self.push_end else 0.0

    def step(self, t: float, dt: float, angle: float, velocity: float, coupling_torque: float,
             target: float | None) -> float:
        self.last_torque = self.applied(t) - self.stiffness * (angle - self.rest) - self.damping * velocity
        return self.last_torque

    def instruct(self, instruction: dict) -> None:
        self.instructions.append(dict(instruction))

    def ground_truth(self) -> dict:
        return {"stiffness": self.stiffness, "damping": self.damping, "inertia": self.inertia,
                "rest": self.rest, "torque": self.last_torque}
