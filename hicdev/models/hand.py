"""A passive hand: a point mass gripping the handle through a spring-damper.

The hand mass may be tied to its rest position (a relaxed arm) and may push
with a force profile. With ``mass = 0`` the hand is a pure force source: the
handle feels exactly the applied force.
"""

from __future__ import annotations

import math


class PassiveHand:
    def __init__(self, mass: float = 1.0, grip_stiffness: float = 2000.0, grip_damping: float = 40.0,
                 anchor_stiffness: float = 0.0, anchor_damping: float = 0.0,
                 push: tuple[float, float] = (0.0, 0.0), push_start: float = 0.0,
                 push_duration: float = math.inf):
        self.mass = mass
        self.kg, self.bg = grip_stiffness, grip_damping
        self.ka, self.ba = anchor_stiffness, anchor_damping
        self.push = tuple(push)
        self.push_start = push_start
        self.push_end = push_start + push_duration
        self.pos = [0.0, 0.0]
        self.vel = [0.0, 0.0]
        self.rest = [0.0, 0.0]
        self.instructions: list[dict] = []

    @classmethod
    def from_config(cls, cfg) -> "PassiveHand":
        return cls(cfg.mass, cfg.grip_stiffness, cfg.grip_damping, cfg.anchor_stiffness,
                   cfg.anchor_damping, cfg.push, cfg.push_start, cfg.push_duration)

    def reset(self, t: float, handle_pos: tuple[float, float]) -> None:
        self.pos = [handle_pos[0], handle_pos[1]]
        self.rest = [handle_pos[0], handle_pos[1]]
        self.vel = [0.0, 0.0]

    def applied(self, t: float) -> tuple[float, float]:
        if self.push_start <= t < self.push_end:
            return self.push
        return (0.0, 0.0)

    def step(self, t, dt, handle_pos, handle_vel):
        fa = self.applied(t)
        if self.mass == 0.0:
            return fa
        out = [0.0, 0.0]
        m, kg, bg, ka, ba = self.mass, self.kg, self.bg, self.ka, self.ba
        # Substeps keep the stiff grip stable whatever the control period.
        n = max(1, int(math.ceil(dt * math.sqrt(kg / m) / 0.2)))
        h = dt / n
        for i in range(2):
            x, v = self.pos[i], self.vel[i]
            xc, vc = handle_pos[i], handle_vel[i]
            grip = 0.0
            for _ in range(n):
                grip = kg * (x - xc) + bg * (v - vc)       # hand on handle
                f = fa[i] - grip - ka * (x - self.rest[i]) - ba * v
                v += h * f / m
                x += h * v
                xc += h * vc
            self.pos[i], self.vel[i] = x, v
            out[i] = grip
        return (out[0], out[1])

    def instruct(self, instruction: dict) -> None:
        self.instructions.append(dict(instruction))
        if "push" in instruction:
            self.push = tuple(instruction["push"])
            self.push_start = instruction.get("start", 0.0)
            self.push_end = self.push_start + instruction.get("duration", math.inf)

    def ground_truth(self) -> dict:
        return {}
