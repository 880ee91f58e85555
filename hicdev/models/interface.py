"""The participant at the handle, as the emulated rig sees it.

A participant is a model of whoever holds the handle: a passive hand
(:mod:`hicdev.models.hand`) or the neuromechanical arm
(:mod:`hicdev.models.participant`). The rig calls :meth:`step` once per control
period with the handle state in rig coordinates and applies the returned force
to the carts; the JR3 emulator measures it.
"""

from __future__ import annotations

from typing import Protocol


class Participant(Protocol):
    def reset(self, t: float, handle_pos: tuple[float, float]) -> None:
        """Called once before the first step; handle position in rig coordinates (m)."""

    def step(self, t: float, dt: float, handle_pos: tuple[float, float],
             handle_vel: tuple[float, float]) -> tuple[float, float]:
        """Force (N) the hand applies to the handle along rig x1, x2 over [t, t + dt]."""

    def instruct(self, instruction: dict) -> None:
        """What a protocol tells the participant (task, targets, cues)."""

    def ground_truth(self) -> dict:
        """JSON-able intrinsic state (impedance, desired trajectory); {} if none."""
