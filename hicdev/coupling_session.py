"""A virtual-coupling session on the dual wrist rig, built from :class:`hicdev.session.Session`'s pieces.

The Session brings the recording (its '.partial' until the first cycle,
metadata, the background writer), the clocks, the control loop and the
controller's heartbeat; this module gives it the wrist rig
(:class:`~hicdev.wrist_rig.WristDyadRig`) and its supervisor
(:class:`~hicdev.controllers.wrist_safety.WristSafety`), and the app that
renders the coupling (:class:`~hicdev.controllers.coupling_app.CouplingApp`).
"""

from __future__ import annotations

import math
import sys

from hicdev.config import ConfigError, WristDyadConfig
from hicdev.controllers.coupling_app import CouplingApp
from hicdev.controllers.virtual_coupling import VirtualCoupling
from hicdev.controllers.wrist_safety import WristSafety
from hicdev.session import Session, run_session
from hicdev.wrist_rig import HANDLES, WristDyadRig


def wrist_safety(rig: WristDyadRig, on_event) -> WristSafety:
    lim = rig.config.limits
    return WristSafety(rig.actuators, lim.angle_range, lim.max_measured_torque, on_event=on_event, names=HANDLES)


def coupling_session(config: WristDyadConfig, *, lockstep: bool = True, seed: int | None = None, out=None,
                     command: str = "", participants=None, fifo_priority: int = 0, recorder=None) -> Session:
    """A Session on the wrist rig (not yet brought up)."""
    return Session(config, lockstep=lockstep, seed=seed, out=out, participant=participants, command=command,
                   fifo_priority=fifo_priority, recorder=recorder, rig_factory=WristDyadRig,
                   safety_factory=wrist_safety)


def truth_of(sess: Session):
    """The emulator's ground-truth row for :data:`~hicdev.controllers.coupling_app.TRUTH_CHANNEL`, or None.

    Only an emulator in this process stepped by the controller's own SYNC (lockstep) has a state that
    belongs to the cycle being recorded.
    """
    emu = sess.rig.emulator
    if emu is None or not emu.in_step or not sess.config.emulator.ground_truth:
        return None
    h1, h2 = emu.handles

    def row() -> tuple:
        return (h1.handle.angle, h2.handle.angle, h1.handle.hand_torque, h2.handle.hand_torque,
                h1.amplifier.current, h2.amplifier.current)

    return row


def coupling_app(sess: Session, stiffness: float | None = None) -> CouplingApp:
    cfg = sess.config
    c = cfg.coupling
    k = c.stiffness if stiffness is None else stiffness
    damping = c.damping
    if stiffness is not None and damping is not None and c.stiffness > 0:
        damping *= k / c.stiffness  # a rig file's damper keeps its ratio to the spring
    coupling = VirtualCoupling(k, cfg.limits.torque_limit, coupled=c.coupled, period=cfg.period, damping=damping)
    return CouplingApp(sess.rig.encoders, sess.rig.actuators, coupling, sess.recorder, truth=truth_of(sess))


def bring_up(sess: Session) -> None:
    sess.rig.bring_up()
    sess.event("rig.enabled", handles=",".join(HANDLES))


def run_coupling(config: WristDyadConfig, duration: float, *, lockstep: bool = True, seed: int | None = None,
                 out=None, stiffness: float | None = None, command: str = "", participants=None,
                 fifo_priority: int = 0, stop_after_safety: float = 0.1, on_session=None, status=None,
                 recorder=None) -> Session:
    """Bring up, render the coupling ``duration`` s (or until a safety stop, plus ``stop_after_safety``), close.

    ``stiffness`` overrides the rig file's k_VC; a rig-file damping then scales with it (the default
    damping is k_VC times the delay whatever k_VC). Returns the closed session (``sess.loop.stats``).
    """
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ConfigError(f"--duration: must be a finite number of seconds > 0, got {duration!r}")
    if stiffness is not None and not (math.isfinite(stiffness) and stiffness >= 0):
        raise ConfigError(f"--stiffness: must be a finite number of N m/rad >= 0, got {stiffness!r}")
    sess = coupling_session(config, lockstep=lockstep, seed=seed, out=out, command=command or " ".join(sys.argv),
                            participants=participants, fifo_priority=fifo_priority, recorder=recorder)
    return run_session(sess, lambda s: coupling_app(s, stiffness), duration, bring_up=bring_up,
                       stop_after_safety=stop_after_safety, on_session=on_session, status=status)
