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


class WristHandleParticipant(Protocol):
    """The participant at one handle of the dual wrist rig (chapter 5), as its emulator sees it.

    Angles in rad, torques in N m, flexion positive. The rig calls :meth:`step`
    once per control period (1 ms) and applies the returned torque to the
    handle beside its own coupling torque. See docs/wrist-model.md.
    """

    def reset(self, t: float, angle: float) -> None:
        """Called once before the first step with the handle angle."""

    def step(self, t: float, dt: float, angle: float, velocity: float, coupling_torque: float,
             target: float | None) -> float:
        """Wrist torque on the handle over [t, t + dt]: the handle angle/velocity now, the
        coupling torque the rig's virtual spring puts on this handle now, and the target angle
        the participant's display shows now (None: no target shown)."""

    def instruct(self, instruction: dict) -> None:
        """Trial events from the protocol (trial start with scenario and coupling, trial end, cue)."""

    def ground_truth(self) -> dict:
        """JSON-able model state (k_w, the estimate and its SD, tau_RA, tau_CA, activations)."""
