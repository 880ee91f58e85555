"""The trial state machine: timed phases, cues, perturbation onsets, one trial at a time.

The engine calls :meth:`TrialMachine.begin` with a plan entry and then
:meth:`TrialMachine.step` once per control cycle with the cart's measured
state (rig coordinates) until ``done``. Each cycle the machine leaves either
``admittance = True`` with a perturbation force ``(u1, u2)`` for the
admittance, or ``admittance = False`` with a position set-point
``(sp1, sp2)`` for the drives. Phase changes, cues and onsets go out through
``emit(t, kind, fields)`` and what the participant hears through
``instruct(dict)``; both happen only at transitions, never per cycle.

Static trial:  move_to_start -> wait (T_random) -> perturbation -> hold.
Dynamic trial: move_to_start -> [admittance on] wait -> [go cue] movement
(beep, onset at the x2 threshold, goal reached or timeout) -> [admittance off]
hold -> return.
Tracking trial (one repetition of the reference trajectory): the first, or one after a
timeout: move_to_start -> [admittance on] wait -> [go cue, told to follow the reference]
tracking; the others start tracking at once (no pause, admittance stays on). A repetition
ends when the cart has come round the path (:class:`~hicdev.experiment.tracking.PathProgress`)
or after ``repetition_timeout``; after the last one (or a timeout) [admittance off] hold.

A phase of duration d ends at the first cycle with t >= t0 + d - period/2, so
durations are exact to the cycle. Positions in events and instructions are
arm coordinates (arm = rig + origin); the machine works in rig coordinates.
"""

from __future__ import annotations

import math
from typing import Callable, Protocol

from hicdev.experiment.plan import Trial
from hicdev.experiment.schema import ProtocolFile
from hicdev.experiment.tracking import PathProgress

Emit = Callable[[float, str, dict], None]
Instruct = Callable[[dict], None]

COMPLETED = "completed"
INCOMPLETE = "incomplete"


class Cart(Protocol):
    """What the machine switches: the engine's admittance."""

    def admittance_on(self, t: float) -> None:
        """Start the admittance from the current set-point."""

    def admittance_off(self, t: float) -> tuple[float, float]:
        """Stop the admittance; returns its last set-point (rig coordinates) to hold."""


def move_duration(distance: float, speed: float, min_duration: float, skip_below: float) -> float:
    """Duration of an automatic minimum-jerk move; 0 when the move is too short to make."""
    if distance < skip_below:
        return 0.0
    return max(min_duration, distance / speed)


class _MinJerk:
    """A minimum-jerk set-point move in scalars (no per-cycle allocation)."""

    __slots__ = ("a1", "a2", "d1", "d2", "t0", "T")

    def __init__(self, p0: tuple[float, float], p1: tuple[float, float], t0: float, duration: float):
        self.a1, self.a2 = p0
        self.d1, self.d2 = p1[0] - p0[0], p1[1] - p0[1]
        self.t0, self.T = t0, duration

    def fraction(self, t: float) -> float:
        if self.T <= 0.0:
            return 1.0
        s = (t - self.t0) / self.T
        if s >= 1.0:
            return 1.0
        if s <= 0.0:
            return 0.0
        return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


class TrialMachine:
    def __init__(self, proto: ProtocolFile, origin: tuple[float, float], profiles: dict[float, list],
                 period: float, emit: Emit, instruct: Instruct, cart: Cart):
        self.proto = proto
        self.task = proto.task
        self.pert = proto.perturbation
        self.moves = proto.moves
        self.o1, self.o2 = float(origin[0]), float(origin[1])
        self.profiles = profiles
        self.dt = period
        self._eps = 0.5 * period
        self.emit = emit
        self.instruct = instruct
        self.cart = cart
        self.dynamic = self.task.kind == "dynamic"
        self.tracking = self.task.kind == "tracking"
        self._path = PathProgress(self.to_rig(self.task.center), self.task.radius) if self.tracking else None
        self._tracking_on = False  # the participant is following the reference, admittance on
        # per-cycle outputs
        self.admittance = False
        self.sp1 = self.sp2 = 0.0
        self.u1 = self.u2 = 0.0
        self.done = True
        self.phase = "idle"
        self.trial: Trial | None = None
        self.goal_reached = False
        self._step: Callable = self._idle
        self._tags: dict = {}
        self._beep_pending = False
        self._beep_at = math.inf

    @property
    def onset_setpoint(self) -> tuple[float, float]:
        """The set-point held when the static perturbation started (rig coordinates)."""
        return getattr(self, "_base", (self.sp1, self.sp2))

    # -- coordinates -------------------------------------------------------
    def to_rig(self, p) -> tuple[float, float]:
        return (p[0] - self.o1, p[1] - self.o2)

    def to_arm(self, x1: float, x2: float) -> list[float]:
        return [round(x1 + self.o1, 6), round(x2 + self.o2, 6)]

    # -- life cycle --------------------------------------------------------
    def begin(self, trial: Trial, t: float, sp: tuple[float, float]) -> None:
        """Start ``trial`` now from the set-point ``sp`` (rig coordinates) the cart holds."""
        self.trial = trial
        self.done = False
        self.goal_reached = False
        self.admittance = False
        self.sp1, self.sp2 = sp
        self.u1 = self.u2 = 0.0
        self._beep_pending = False
        angle = trial.angle_deg
        self._tags = {"trial": trial.trial, "block": trial.block, "block_trial": trial.block_trial,
                      "condition": trial.condition, "angle_deg": angle,
                      "angle": None if angle is None else math.radians(angle)}
        self._profile = self.profiles[angle] if angle is not None else None
        self.start_rig = self.to_rig(trial.start)
        self.goal_rig = self.to_rig(trial.goal) if trial.goal is not None else None
        self._event(t, "trial.start", wait=trial.wait, start=list(trial.start),
                    goal=None if trial.goal is None else list(trial.goal))
        if self.tracking and self._tracking_on:  # the next repetition, without pause
            self.admittance = True
            self._track(t)
            return
        self._begin_move(t, "move_to_start", self.start_rig, self._after_move_to_start)

    def step(self, t: float, x1: float, x2: float, v1: float, v2: float) -> None:
        self._step(t, x1, x2, v1, v2)

    def abort(self, t: float, reason: str) -> None:
        """End the trial in progress as incomplete (safety stop, Ctrl-C)."""
        if self.done:
            return
        self._end_perturbation_outputs()
        self._event(t, "trial.end", outcome=INCOMPLETE, reason=reason, phase=self.phase)
        self._finish()

    # -- helpers -----------------------------------------------------------
    def _event(self, t: float, kind: str, **fields) -> None:
        self.emit(t, kind, {**self._tags, **fields})

    def _enter(self, t: float, phase: str, step: Callable, **fields) -> None:
        self.phase = phase
        self._step = step
        self._event(t, f"phase.{phase}", **fields)

    def _finish(self) -> None:
        self.done = True
        self.phase = "idle"
        self._step = self._idle

    def _idle(self, t, x1, x2, v1, v2) -> None:
        pass

    def _end_perturbation_outputs(self) -> None:
        self.u1 = self.u2 = 0.0

    # -- automatic moves (admittance off) -----------------------------------
    def _begin_move(self, t: float, phase: str, target: tuple[float, float], then: Callable) -> None:
        m = self.moves
        p0 = (self.sp1, self.sp2)
        dist = math.hypot(target[0] - p0[0], target[1] - p0[1])
        d = move_duration(dist, m.speed, m.min_duration, m.skip_below)
        self._move = _MinJerk(p0, target, t, d)
        self._move_end = t + d + (m.settle if d > 0 else 0.0) - self._eps
        self._move_target = target
        self._then = then
        self._enter(t, phase, self._moving, duration=round(d, 6), target=self.to_arm(*target),
                    distance=round(dist, 6))
        if d > 0:  # the participant is carried along: told to go to the target with the cart
            self.instruct({"task": "hold", "target": self.to_arm(*target), "move_time": d})

    def _moving(self, t, x1, x2, v1, v2) -> None:
        if self._beep_pending and t >= self._beep_at:  # the beep keeps its time when the goal came early
            self._beep(t)
        mv = self._move
        f = mv.fraction(t)
        self.sp1 = mv.a1 + mv.d1 * f
        self.sp2 = mv.a2 + mv.d2 * f
        if t >= self._move_end:
            self.sp1, self.sp2 = self._move_target
            self._then(t)

    def _after_move_to_start(self, t: float) -> None:
        if self._move.T <= 0.0:  # no move made: (re)state the hold; the engine drops repeats
            self.instruct({"task": "hold", "target": list(self.trial.start)})
        if self.dynamic or self.tracking:
            self.cart.admittance_on(t)
            self.admittance = True
            self._event(t, "admittance.on")
        self._wait_end = t + self.trial.wait - self._eps
        self._enter(t, "wait", self._waiting, duration=self.trial.wait)

    def _waiting(self, t, x1, x2, v1, v2) -> None:
        if t >= self._wait_end:
            if self.tracking:
                self._track_go(t)
            elif self.dynamic:
                self._go(t)
            else:
                self._static_onset(t)

    def _hold(self, t: float, duration: float, then: Callable) -> None:
        self._hold_end = t + duration - self._eps
        self._then = then
        self._enter(t, "hold", self._holding, duration=duration)

    def _holding(self, t, x1, x2, v1, v2) -> None:
        if self._beep_pending and t >= self._beep_at:
            self._beep(t)
        if t >= self._hold_end:
            self._then(t)

    def _complete(self, t: float) -> None:
        fields = {"outcome": COMPLETED}
        if self.tracking:
            fields["repetition_complete"] = self.goal_reached
        if self.dynamic:
            fields["goal_reached"] = self.goal_reached
        self._event(t, "trial.end", **fields)
        self._finish()

    # -- static: open-loop position perturbation ------------------------------
    def _static_onset(self, t: float) -> None:
        self._base = (self.sp1, self.sp2)
        d1, d2 = self._profile[0]  # sample k of the profile goes out k cycles after the onset
        self.sp1, self.sp2 = self._base[0] + d1, self._base[1] + d2
        self._k = 1
        self._event(t, "perturbation.onset", profile="position", amplitude=self.pert.amplitude,
                    T_rho1=self.pert.T_rho1, T_pert=self.pert.T_pert, position=self.to_arm(*self._base))
        self._event(t, "feedback.visual", on=False)
        self._enter(t, "perturbation", self._perturbing, duration=self.pert.T_pert)

    def _perturbing(self, t, x1, x2, v1, v2) -> None:
        prof = self._profile
        k = self._k
        if k < len(prof):
            d1, d2 = prof[k]
            self.sp1 = self._base[0] + d1
            self.sp2 = self._base[1] + d2
            self._k = k + 1
            return
        self.sp1, self.sp2 = self._base
        self._event(t, "perturbation.end")
        self._event(t, "feedback.visual", on=True)
        self._hold(t, self.task.after, self._complete)

    # -- dynamic: reach under admittance -----------------------------------
    def _go(self, t: float) -> None:
        task = self.task
        self._t_go = t
        self._beep_at = t + task.beep_at - self._eps
        self._timeout_at = t + task.movement_timeout - self._eps
        self._beep_pending = True
        self._triggered = False
        self._k = -1  # no force perturbation running
        g1, g2 = self.goal_rig
        s2 = self.start_rig[1]
        self._dir = 1.0 if g2 > s2 else -1.0
        self._onset_rig = self.pert.onset_x2 - self.o2
        self._tol2 = task.goal_tolerance ** 2
        self._vtol2 = task.goal_speed ** 2
        self._event(t, "cue.go")
        self.instruct({"cue": "go"})
        self.instruct({"task": "reach", "start": list(self.trial.start), "goal": list(self.trial.goal),
                       "duration": task.movement_duration})
        self._enter(t, "movement", self._moving_free, duration=task.movement_duration)

    def _moving_free(self, t, x1, x2, v1, v2) -> None:
        if self._beep_pending and t >= self._beep_at:
            self._beep(t)
        k = self._k
        if k >= 0:  # a force perturbation is running
            prof = self._profile
            if k < len(prof):
                self.u1, self.u2 = prof[k]
                self._k = k + 1
                return
            self._k = -1
            self.u1 = self.u2 = 0.0
            self._event(t, "perturbation.end")
            self._event(t, "feedback.visual", on=True)
        if not self._triggered and self._dir * (x2 - self._onset_rig) >= 0.0:
            self._threshold(t, x1, x2)
            if self._k >= 0:
                return
        g1, g2 = self.goal_rig
        e1, e2 = x1 - g1, x2 - g2
        if e1 * e1 + e2 * e2 < self._tol2 and v1 * v1 + v2 * v2 < self._vtol2:
            self.goal_reached = True
            self._event(t, "trial.goal_reached", movement_time=round(t - self._t_go, 6))
            self._stop_admittance(t)
        elif t >= self._timeout_at:
            self._event(t, "trial.timeout", position=self.to_arm(x1, x2))
            self._stop_admittance(t)

    def _beep(self, t: float) -> None:
        self._beep_pending = False
        self._event(t, "cue.beep")
        self.instruct({"cue": "beep"})

    def _threshold(self, t: float, x1: float, x2: float) -> None:
        self._triggered = True
        at = self.to_arm(x1, x2)
        if self._profile is None:
            self._event(t, "trial.threshold", position=at)
            return
        self._event(t, "perturbation.onset", profile="force", amplitude=self.pert.amplitude,
                    T_rho1=self.pert.T_rho1, T_pert=self.pert.T_pert, position=at)
        self._event(t, "feedback.visual", on=False)
        self.u1, self.u2 = self._profile[0]  # sample k goes out k cycles after the onset
        self._k = 1

    def _stop_admittance(self, t: float) -> None:
        self.sp1, self.sp2 = self.cart.admittance_off(t)
        self.admittance = False
        self.u1 = self.u2 = 0.0
        self._event(t, "admittance.off")
        # at the goal: stay there; after a timeout: stay where the hand is
        self.instruct({"task": "hold", "target": list(self.trial.goal)} if self.goal_reached else {"task": "hold"})
        self._hold(t, self.task.hold_at_goal, self._return)

    def _return(self, t: float) -> None:
        self._begin_move(t, "return", self.start_rig, self._complete)

    # -- tracking: the reference trajectory under admittance ------------------------
    def _track_go(self, t: float) -> None:
        task = self.task
        self._event(t, "cue.go")
        self.instruct({"cue": "go"})
        self.instruct({"task": "track_reference", "center": list(task.center), "radius": task.radius,
                       "lead_in": task.lead_in})
        self._tracking_on = True
        self._track(t)

    def _track(self, t: float) -> None:
        self._path.restart()
        self._t_rep = t
        self._timeout_at = t + self.task.repetition_timeout - self._eps
        self._enter(t, "tracking", self._tracking, repetition=self.trial.block_trial)

    def _tracking(self, t, x1, x2, v1, v2) -> None:
        if self._path.update(x1, x2):
            self.goal_reached = True
            self._event(t, "trial.repetition_end", movement_time=round(t - self._t_rep, 6))
            if self.trial.block_trial < self.task.repetitions:
                self._complete(t)  # the next repetition starts in this cycle
                return
            self._end_tracking(t)
        elif t >= self._timeout_at:
            self._event(t, "trial.timeout", position=self.to_arm(x1, x2),
                        progress=round(self._path.fraction, 4))
            self._end_tracking(t)

    def _end_tracking(self, t: float) -> None:
        self._tracking_on = False
        self.sp1, self.sp2 = self.cart.admittance_off(t)
        self.admittance = False
        self._event(t, "admittance.off")
        self.instruct({"task": "hold"})
        self._hold(t, self.task.hold_at_end, self._complete)
