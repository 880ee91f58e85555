"""The neuromechanical arm as the participant that holds the handle of a rig.

:class:`ArmParticipant` implements the participant interface the rig calls
(reset / step / instruct / ground_truth): the two-link six-muscle arm of
:mod:`hicdev.models.arm` and :mod:`hicdev.models.muscles`, coupled to the
handle through a stiff damped grip. Handle states and forces are in RIG
coordinates (origin at the workspace centre); the arm works in ARM
coordinates (shoulder at the origin); ``handle_origin`` is the rig origin in
arm coordinates. Instruction targets are in arm coordinates.

The hot path (:meth:`ArmParticipant.step`) is plain Python on scalars, with
the desired trajectory and its feedforward activations precomputed per task.

:func:`simulate` runs the arm standalone against an admittance-rendered cart
(the simulated manipulandum of section 4.5.2) with an external force profile.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hicdev.models import tasks
from hicdev.models.arm import (ArmParams, desired_joint_trajectory, forward_kinematics, inverse_dynamics,
                               inverse_kinematics, jacobian_dot_qdot, jacobian_np, mass_matrix_np, to_cartesian)
from hicdev.models.arm import coriolis as arm_coriolis
from hicdev.models.arm import jacobian as arm_jacobian
from hicdev.models.arm import mass_matrix as arm_mass_matrix
from hicdev.models.muscles import (DAMPING_RATIO, STIFFNESS_ACTIVATION_GAIN, MuscleNoise,
                                   MuscleParams, distribute_torque)

#: grid of the precomputed desired trajectories (s)
PLAN_DT = 1e-3
_TASK_KEYS = {
    "hold": {"target", "move_time"},  # no target: hold where the hand is
    "reach": {"start", "goal", "duration"},
    "track_reference": {"center", "radius", "rate", "lead_in"},
    "relax": set(),
}


class _JointPlan:
    """Immutable tables of one task: desired q, dq, hand x, dx and feedforward activations.

    Shared (not copied) between a participant and its twins.
    """

    __slots__ = ("q1", "q2", "dq1", "dq2", "x1", "x2", "dx1", "dx2", "aff", "n", "periodic", "lead")

    def __init__(self, arm: ArmParams, muscles: MuscleParams, plan: tasks.CartesianPlan,
                 env_mass: float, env_damping: float, lead: int = 0) -> None:
        q, dq, ddq = desired_joint_trajectory(arm, plan.x, plan.v, plan.a)
        hand_force = env_mass * plan.a + env_damping * plan.v  # internal model of the handle
        aff = distribute_torque(muscles, inverse_dynamics(arm, q, dq, ddq, hand_force))
        self.q1, self.q2 = q[:, 0].tolist(), q[:, 1].tolist()
        self.dq1, self.dq2 = dq[:, 0].tolist(), dq[:, 1].tolist()
        self.x1, self.x2 = plan.x[:, 0].tolist(), plan.x[:, 1].tolist()
        self.dx1, self.dx2 = plan.v[:, 0].tolist(), plan.v[:, 1].tolist()
        self.aff = [tuple(row) for row in aff.tolist()]
        self.n = len(self.q1)
        self.periodic = plan.periodic
        self.lead = lead  # samples of lead-in before the periodic part

    def index(self, k: int) -> int:
        if k < self.n:
            return k if k >= 0 else 0
        if self.periodic:
            return k % self.n
        if self.lead:  # lead-in then periodic part
            return self.lead + (k - self.lead) % (self.n - self.lead)
        return self.n - 1

    def __deepcopy__(self, memo) -> "_JointPlan":
        return self


@dataclass(frozen=True)
class GripParams:
    """The hand on the handle: a stiff, damped spring (N/m, N s/m), or ``rigid``.

    Rigid, the hand moves with the handle (the thesis' simulated manipulandum, 4.5.2):
    the arm is then no body of its own but the endpoint inertia and active force it
    adds to the carts (:meth:`ArmParticipant.step`, :meth:`ArmParticipant.follow`).
    """

    stiffness: float = 4000.0
    damping: float = 40.0
    rigid: bool = False

    def __post_init__(self) -> None:
        if not self.stiffness > 0 or self.damping < 0:
            raise ValueError(f"grip stiffness must be > 0 and damping >= 0, got {self!r}")


class ArmParticipant:
    """Two-link six-muscle arm holding the handle (the rig's participant).

    Parameters: ``arm`` segment parameters, ``muscles`` muscle parameters
    (alpha_K, delta_sim, noise, ...), ``seed`` of the neural noise,
    ``handle_origin`` the rig origin in arm coordinates (m), ``grip`` the hand
    on the handle, ``env_mass``/``env_damping`` the internal model of the
    handle used for the feedforward (the thesis' admittance, 5 kg and
    20 N s/m), ``control_period`` the dt the rig steps with, ``substeps`` arm
    integration steps per control period, ``reach_duration_cv`` and
    ``reach_path_sd`` (m) the trial-to-trial spread of a reach's duration and of
    its sideways bow (0: every reach is the instructed minimum-jerk one).
    """

    def __init__(self, arm: ArmParams | None = None, muscles: MuscleParams | None = None, seed: int = 0,
                 handle_origin: tuple[float, float] = (0.0, 0.45), grip: GripParams | None = None,
                 env_mass: float = 5.0, env_damping: float = 20.0, control_period: float = 1e-3,
                 substeps: int = 1, initial_task: dict | None = None, reach_duration_cv: float = 0.0,
                 reach_path_sd: float = 0.0) -> None:
        self.arm = arm or ArmParams()
        self.muscles = muscles or MuscleParams()
        self.grip = grip or GripParams()
        if not isinstance(seed, int):
            raise ValueError(f"seed must be an int, got {seed!r}")
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be an int >= 1, got {substeps!r}")
        if not control_period > 0:
            raise ValueError(f"control_period must be > 0 s, got {control_period!r}")
        if env_mass < 0 or env_damping < 0:
            raise ValueError("env_mass and env_damping must be >= 0")
        self.seed = seed
        if not (0.0 <= reach_duration_cv <= 0.2 and 0.0 <= reach_path_sd <= 0.05):
            raise ValueError(f"reach_duration_cv must lie in [0, 0.2] and reach_path_sd in [0, 0.05] m, "
                             f"got {reach_duration_cv!r}, {reach_path_sd!r}")
        # Human reaches differ from trial to trial (the thesis drives its arm with 50 recorded
        # reaches, Remark 4.6): each reach may draw its duration and a sideways bow.
        self.reach_duration_cv, self.reach_path_sd = float(reach_duration_cv), float(reach_path_sd)
        self._reach_rng = np.random.default_rng([seed, 4])
        self.handle_origin = (float(handle_origin[0]), float(handle_origin[1]))
        self.env_mass, self.env_damping = float(env_mass), float(env_damping)
        self.control_period = float(control_period)
        self.substeps = substeps
        self._h = self.control_period / substeps
        self._bip = self.arm.bip()
        self._delay_len = max(1, int(round(self.muscles.delay / self._h)))
        self._noise_every = max(1, int(round(1.0 / (self.muscles.noise_rate * self._h))))
        p, m = self.arm, self.muscles
        self._const = (p.l1, p.l2, *self._bip, *m.moment_arms, m.alpha_k,
                       STIFFNESS_ACTIVATION_GAIN * m.alpha_k, DAMPING_RATIO, m.feedback_kp, m.feedback_kd,
                       self.grip.stiffness, self.grip.damping, *self.handle_origin,
                       self._h, self._delay_len, self._noise_every, substeps)
        self._ready = False
        self._plan: _JointPlan | None = None
        self._plan_t0: float | None = None
        self._relaxed = False
        self.voluntary_feedback = True
        self._q = [0.0, 0.0, 0.0, 0.0]
        self._task_name = "hold"
        self._initial_task = dict(initial_task) if initial_task else None
        if self._initial_task is not None:  # validate now, apply at reset()
            self._validate(self._initial_task)

    @classmethod
    def from_config(cls, cfg, seed: int = 0) -> "ArmParticipant":
        """Build from a rig file's [emulator.participant] section (model = "arm")."""
        muscles = MuscleParams(alpha_k=cfg.alpha_k, delay=cfg.delay, noise_gain=cfg.alpha_v,
                               noise_cutoff=cfg.noise_cutoff_hz)
        grip = GripParams(getattr(cfg, "grip_stiffness", GripParams.stiffness),
                          getattr(cfg, "grip_damping", GripParams.damping),
                          rigid=getattr(cfg, "grip", "spring") == "rigid")
        return cls(muscles=muscles, seed=seed, handle_origin=tuple(cfg.handle_origin), grip=grip,
                   env_mass=getattr(cfg, "env_mass", 5.0), env_damping=getattr(cfg, "env_damping", 20.0),
                   initial_task=getattr(cfg, "task", None),
                   reach_duration_cv=getattr(cfg, "reach_duration_cv", 0.0),
                   reach_path_sd=getattr(cfg, "reach_path_sd", 0.0))

    # ---- interface -------------------------------------------------------

    def reset(self, t: float, handle_pos: tuple[float, float]) -> None:
        """Put the hand on the handle at rest; hold there unless a task was instructed."""
        hx, hy = handle_pos[0] + self.handle_origin[0], handle_pos[1] + self.handle_origin[1]
        q1, q2 = inverse_kinematics(self.arm, hx, hy)
        self._q = [q1, q2, 0.0, 0.0]
        self.t = float(t)
        n = self._delay_len
        self._ring = [[0.0] * 4 for _ in range(n)]
        self._ring_i = 0
        self._noise = MuscleNoise(self.muscles, self.seed)
        self._v = [0.0] * 6
        self._sub = 0
        self._ksum = (0.0, 0.0, 0.0)
        self._force = (0.0, 0.0)
        self._active = (0.0, 0.0)
        self.endpoint_inertia = (0.0, 0.0, 0.0)
        if self._plan is None or self._initial_task is not None:
            self._set_plan(tasks.hold_plan((hx, hy)))
        self._ready = True
        if self._initial_task is not None:
            self.instruct(self._initial_task)
            self._initial_task = None
        self._update_ksum_static()

    def instruct(self, instruction: dict) -> None:
        """Change task and/or feedback; targets in arm coordinates (m). Tasks start at the next step."""
        self._validate(instruction)
        if "voluntary_feedback" in instruction:
            self.voluntary_feedback = instruction["voluntary_feedback"]
        if "task" in instruction:
            self._initial_task = None  # an explicit instruction replaces the configured one
            getattr(self, f"_task_{instruction['task']}")(instruction)

    @staticmethod
    def validate(instruction: dict) -> None:
        """Raise ValueError if :meth:`instruct` would refuse ``instruction``; touches no participant.

        The keys, and the values of the points and times a task takes. An emulator
        in another process checks an instruction with this before it acknowledges
        it (hicdev/wire/participant_link.py), so a refusal reaches the controller.
        """
        ArmParticipant._validate(instruction)
        if instruction.get("task") == "reach" and "goal" not in instruction:
            raise ValueError("task 'reach' needs a 'goal' [x1, x2] in arm coordinates (m)")
        for key in ("target", "start", "goal", "center"):
            if key in instruction:
                tasks.check_point(key, instruction[key])
        for key in ("move_time", "duration", "radius", "rate", "lead_in"):
            if key in instruction:
                try:
                    value = float(instruction[key])
                except (TypeError, ValueError):
                    value = math.nan
                if not math.isfinite(value):
                    raise ValueError(f"{key} must be a finite number, got {instruction[key]!r}")

    @staticmethod
    def _validate(instruction: dict) -> None:
        if not isinstance(instruction, dict):
            raise ValueError(f"an instruction must be a dict, got {type(instruction).__name__}")
        keys = set(instruction) - {"voluntary_feedback", "cue"}
        cue = instruction.get("cue", "")
        if not isinstance(cue, str):
            raise ValueError(f"a cue must be a string such as 'go' or 'beep', got {cue!r}")
        vf = instruction.get("voluntary_feedback", False)
        if not isinstance(vf, bool):
            raise ValueError(f"voluntary_feedback must be true or false, got {vf!r}")
        if "task" not in instruction:
            if keys:
                raise ValueError(f"instruction keys {sorted(keys)} need a 'task' (one of {sorted(_TASK_KEYS)})")
            return
        task = instruction["task"]
        if task not in _TASK_KEYS:
            raise ValueError(f"unknown task {task!r}; known tasks: {sorted(_TASK_KEYS)}")
        extra = keys - {"task"} - _TASK_KEYS[task]
        if extra:
            raise ValueError(f"task {task!r} does not take {sorted(extra)}; it takes {sorted(_TASK_KEYS[task])}")

    def step(self, t: float, dt: float, handle_pos: tuple[float, float],
             handle_vel: tuple[float, float]) -> tuple[float, float]:
        """Advance the arm over [t, t+dt]; return the force (N) the hand applies to the handle (rig axes)."""
        if not self._ready:
            raise RuntimeError("ArmParticipant.step() before reset()")
        if abs(dt - self.control_period) > 1e-9:
            raise ValueError(f"step dt = {dt!r} s differs from the participant's control_period "
                             f"{self.control_period!r} s (delay buffers are sized for it)")
        if self._plan_t0 is None:
            self._plan_t0 = t
        (l1, l2, p1, p2, p3, rs, re, rb1, rb2, alpha, cact, dr, kp, kd, kg, dg, ox, oy,
         h, nring, noise_every, nsub) = self._const
        plan = self._plan
        relaxed = self._relaxed
        fb_on = self.voluntary_feedback and not relaxed
        ring = self._ring
        noise = self._noise
        hx = handle_pos[0] + ox
        hy = handle_pos[1] + oy
        hvx, hvy = handle_vel[0], handle_vel[1]
        q1, q2, dq1, dq2 = self._q
        v = self._v
        cos, sin = math.cos, math.sin
        fsx = fsy = 0.0
        rigid = self.grip.rigid
        tau1s = tau2s = 0.0
        if rigid:  # torques at mid-substep, where the substep's mean acceleration belongs
            q1 += 0.5 * h * dq1
            q2 += 0.5 * h * dq2
        k0 = int(round((t - self._plan_t0) / PLAN_DT))
        kS = kE = kB = 0.0
        ring_i, sub = self._ring_i, self._sub
        for s in range(nsub):
            ts = s * h
            if relaxed:
                qd1, qd2, dqd1, dqd2 = q1, q2, 0.0, 0.0
                a0 = a1 = a2 = a3 = a4 = a5 = 0.0
            else:
                i = k0 + int(ts / PLAN_DT)
                if i >= plan.n or i < 0:
                    i = plan.index(i)
                qd1, qd2, dqd1, dqd2 = plan.q1[i], plan.q2[i], plan.dq1[i], plan.dq2[i]
                a0, a1, a2, a3, a4, a5 = plan.aff[i]
            e1, e2, de1, de2 = qd1 - q1, qd2 - q2, dqd1 - dq1, dqd2 - dq2
            # delayed PD feedback at muscle level, one signed value per antagonist pair
            old = ring[ring_i]
            if fb_on:
                f1, f2, g1, g2 = old
                us = kp * rs * f1 + kd * rs * g1
                ue = kp * re * f2 + kd * re * g2
                ub = kp * (rb1 * f1 + rb2 * f2) + kd * (rb1 * g1 + rb2 * g2)
                a0 += us; a1 -= us; a2 += ue; a3 -= ue; a4 += ub; a5 -= ub
            old[0], old[1], old[2], old[3] = e1, e2, de1, de2
            ring_i += 1
            if ring_i == nring:
                ring_i = 0
            if sub % noise_every == 0:
                v = noise.next_sample()
            sub += 1
            a0 += v[0]; a1 += v[1]; a2 += v[2]; a3 += v[3]; a4 += v[4]; a5 += v[5]
            # muscle stiffness (eq. 3.39) and tensions chi = a + K (e + e'/12) (eqs. 3.37-3.38)
            k_0 = alpha + cact * a0 if a0 > 0.0 else alpha
            k_1 = alpha + cact * a1 if a1 > 0.0 else alpha
            k_2 = alpha + cact * a2 if a2 > 0.0 else alpha
            k_3 = alpha + cact * a3 if a3 > 0.0 else alpha
            k_4 = alpha + cact * a4 if a4 > 0.0 else alpha
            k_5 = alpha + cact * a5 if a5 > 0.0 else alpha
            ss = rs * (e1 + dr * de1)
            se = re * (e2 + dr * de2)
            sb = rb1 * (e1 + dr * de1) + rb2 * (e2 + dr * de2)
            dS = (a0 - a1) + (k_0 + k_1) * ss  # flexor minus extensor tension
            dE = (a2 - a3) + (k_2 + k_3) * se
            dB = (a4 - a5) + (k_4 + k_5) * sb
            tau1 = rs * dS + rb1 * dB
            tau2 = re * dE + rb2 * dB
            if rigid:  # the handle moves the arm: joints extrapolated over the substeps
                tau1s += tau1
                tau2s += tau2
                q1 += h * dq1
                q2 += h * dq2
                kS, kE, kB = k_0 + k_1, k_2 + k_3, k_4 + k_5
                continue
            # hand, grip force on the hand, torques
            c1, s1 = cos(q1), sin(q1)
            c12, s12 = cos(q1 + q2), sin(q1 + q2)
            j11, j12 = -l1 * s1 - l2 * s12, -l2 * s12
            j21, j22 = l1 * c1 + l2 * c12, l2 * c12
            vx, vy = j11 * dq1 + j12 * dq2, j21 * dq1 + j22 * dq2
            fx = kg * (hx + hvx * ts - l1 * c1 - l2 * c12) + dg * (hvx - vx)
            fy = kg * (hy + hvy * ts - l1 * s1 - l2 * s12) + dg * (hvy - vy)
            fsx += fx
            fsy += fy
            # rigid body, eqs. 2.1, 4.1, 4.2: M ddq = tau_hu + J^T f - C dq
            c2, s2 = cos(q2), sin(q2)
            m11, m12 = p1 + p2 + 2.0 * p3 * c2, p2 + p3 * c2
            hh = p3 * s2
            r1 = tau1 + j11 * fx + j21 * fy + hh * (dq2 * dq1 + (dq1 + dq2) * dq2)
            r2 = tau2 + j12 * fx + j22 * fy - hh * dq1 * dq1
            det = m11 * p2 - m12 * m12
            dq1 += h * (p2 * r1 - m12 * r2) / det
            dq2 += h * (m11 * r2 - m12 * r1) / det
            q1 += h * dq1
            q2 += h * dq2
            kS, kE, kB = k_0 + k_1, k_2 + k_3, k_4 + k_5
        self._v = v
        self._ring_i, self._sub = ring_i, sub
        self._ksum = (kS, kE, kB)
        self.t = t + dt
        if rigid:
            self._active = self._endpoint_dynamics(tau1s / nsub, tau2s / nsub)
            return self._active
        self._q = [q1, q2, dq1, dq2]
        self._force = (-fsx / nsub, -fsy / nsub)
        return self._force

    # ---- rigid grip -------------------------------------------------------

    def _endpoint_dynamics(self, tau1: float, tau2: float) -> tuple[float, float]:
        """Active endpoint force for the joint torques at the state of the step's start.

        With the hand fixed to the handle, x'' = J q'' + J' q' and M q'' = tau - C q' +
        J^T f (f: the handle's force on the hand) give the hand's force on the handle
        -f = F_act - Lambda x'', Lambda = J^-T M J^-1 the endpoint inertia (kept in
        ``endpoint_inertia``) and F_act = J^-T (tau - C q') + Lambda J' q'.
        """
        q1, q2, dq1, dq2 = self._q
        j11, j12, j21, j22 = arm_jacobian(self.arm, q1, q2)
        det_j = j11 * j22 - j12 * j21
        # J^-1 = [[i11, i12], [i21, i22]]
        i11, i12, i21, i22 = j22 / det_j, -j12 / det_j, -j21 / det_j, j11 / det_j
        m11, m12, m22 = arm_mass_matrix(self._bip, q2)
        c11, c12, c21, _ = arm_coriolis(self._bip, q2, dq1, dq2)
        n1 = tau1 - c11 * dq1 - c12 * dq2  # tau - C q'
        n2 = tau2 - c21 * dq1
        # M J^-1 and Lambda = J^-T (M J^-1)
        a11, a12 = m11 * i11 + m12 * i21, m11 * i12 + m12 * i22
        a21, a22 = m12 * i11 + m22 * i21, m12 * i12 + m22 * i22
        lam11, lam12 = i11 * a11 + i21 * a21, i11 * a12 + i21 * a22
        lam22 = i12 * a12 + i22 * a22
        jd1, jd2 = jacobian_dot_qdot(self.arm, q1, q2, dq1, dq2)
        f1 = i11 * n1 + i21 * n2 + lam11 * jd1 + lam12 * jd2
        f2 = i12 * n1 + i22 * n2 + lam12 * jd1 + lam22 * jd2
        self.endpoint_inertia = (lam11, lam12, lam22)
        return (f1, f2)

    def follow(self, handle_pos: tuple[float, float], handle_vel: tuple[float, float],
               handle_acc: tuple[float, float]) -> tuple[float, float]:
        """Rigid grip: put the arm where the handle went; returns the hand's force on the handle (N).

        The rig calls this after the carts moved under the step's active force and
        endpoint inertia: joints from the handle (eqs. 2.24-2.25, q' = J^-1 x'), force
        F_act - Lambda x'' with the handle's acceleration over the step.
        """
        hx, hy = handle_pos[0] + self.handle_origin[0], handle_pos[1] + self.handle_origin[1]
        q1, q2 = inverse_kinematics(self.arm, hx, hy)
        j11, j12, j21, j22 = arm_jacobian(self.arm, q1, q2)
        det_j = j11 * j22 - j12 * j21
        vx, vy = handle_vel
        self._q = [q1, q2, (j22 * vx - j12 * vy) / det_j, (j11 * vy - j21 * vx) / det_j]
        lam11, lam12, lam22 = self.endpoint_inertia
        a1, a2 = handle_acc
        f1, f2 = self._active
        self._force = (f1 - lam11 * a1 - lam12 * a2, f2 - lam12 * a1 - lam22 * a2)
        return self._force

    def ground_truth(self) -> dict:
        """Intrinsic states now: M_q, D_q, K_q and Cartesian M_x, D_x, K_x, desired point, BIPs."""
        if not self._ready:
            raise RuntimeError("ArmParticipant.ground_truth() before reset()")
        q1, q2, dq1, dq2 = self._q
        mq = mass_matrix_np(self._bip, q2)
        dq_, kq = self.impedance_q()
        jac = jacobian_np(self.arm, q1, q2)
        xd = self.desired_point()
        hand = forward_kinematics(self.arm, q1, q2)
        return {
            "t": self.t,
            "q": [q1, q2], "dq": [dq1, dq2], "hand": list(hand),
            "M_q": mq.tolist(), "D_q": dq_.tolist(), "K_q": kq.tolist(),
            "M_x": to_cartesian(mq, jac).tolist(), "D_x": to_cartesian(dq_, jac).tolist(),
            "K_x": to_cartesian(kq, jac).tolist(),
            "desired": xd,
            "bip": list(self._bip),
            "task": self.task_name,
            "voluntary_feedback": self.voluntary_feedback,
            "hand_force_on_handle": list(self._force),
        }

    # ---- ground-truth helpers (cheap; usable per step) -------------------

    def impedance_sums(self) -> tuple[float, float, float]:
        """Summed muscle stiffness of the shoulder, elbow and biarticular pairs at the last step."""
        return self._ksum

    def impedance_q(self) -> tuple[np.ndarray, np.ndarray]:
        """(D_q, K_q) of eqs. 2.14-2.15 at the last step."""
        kq = np.array(k_q_from_sums(self.muscles, self._ksum)).reshape(2, 2)
        return kq * DAMPING_RATIO, kq

    def desired_point(self) -> dict:
        """Desired hand position/velocity (arm coordinates) and joint angles at the current time."""
        if self._relaxed:
            q1, q2 = self._q[0], self._q[1]
            x = forward_kinematics(self.arm, q1, q2)
            return {"x": list(x), "dx": [0.0, 0.0], "q": [q1, q2], "dq": [0.0, 0.0]}
        plan = self._plan
        t0 = self.t if self._plan_t0 is None else self._plan_t0
        i = plan.index(int(round((self.t - t0) / PLAN_DT)))
        return {"x": [plan.x1[i], plan.x2[i]], "dx": [plan.dx1[i], plan.dx2[i]],
                "q": [plan.q1[i], plan.q2[i]], "dq": [plan.dq1[i], plan.dq2[i]]}

    def hand_position(self) -> tuple[float, float]:
        """Hand position in arm coordinates (m)."""
        return forward_kinematics(self.arm, self._q[0], self._q[1])

    def hand_position_rig(self) -> tuple[float, float]:
        x, y = self.hand_position()
        return (x - self.handle_origin[0], y - self.handle_origin[1])

    @property
    def task_name(self) -> str:
        return self._task_name

    # ---- unperturbed twin ------------------------------------------------

    def snapshot(self) -> dict:
        """Full state (arm, delay buffer, noise generator and filter, task) for :meth:`restore`."""
        return copy.deepcopy(self.__dict__)

    def restore(self, snap: dict) -> None:
        self.__dict__.update(copy.deepcopy(snap))

    def twin(self) -> "ArmParticipant":
        """An independent copy in the same state: same future noise, same task."""
        return copy.deepcopy(self)

    # ---- tasks -----------------------------------------------------------

    def _current_desired_x(self) -> tuple[float, float]:
        if not self._ready:
            return self.handle_origin if self._plan is None else (self._plan.x1[0], self._plan.x2[0])
        if self._relaxed:
            return self.hand_position()
        d = self.desired_point()["x"]
        return (d[0], d[1])

    def _set_plan(self, plan: tasks.CartesianPlan, lead: int = 0, name: str = "hold") -> None:
        self._plan = _JointPlan(self.arm, self.muscles, plan, self.env_mass, self.env_damping, lead)
        self._plan_t0 = None  # starts at the next step
        self._relaxed = False
        self._task_name = name

    def _task_hold(self, ins: dict) -> None:
        start = self._current_desired_x()
        target = tasks.check_point("target", ins["target"]) if "target" in ins else start
        move_time = float(ins.get("move_time", 1.0))
        if move_time > 0 and math.dist(start, target) > 1e-3:
            self._set_plan(tasks.transition_plan(start, target, move_time), name="hold")
        else:
            self._set_plan(tasks.hold_plan(target), name="hold")

    def _task_reach(self, ins: dict) -> None:
        if "goal" not in ins:
            raise ValueError("task 'reach' needs a 'goal' [x1, x2] in arm coordinates (m)")
        start = ins.get("start", self._current_desired_x())
        duration = float(ins.get("duration", tasks.REACH_DURATION))
        deviation = 0.0
        if self.reach_duration_cv or self.reach_path_sd:  # this reach's own duration and path
            n_t, n_p = self._reach_rng.standard_normal(2)
            duration *= min(1.3, max(0.7, 1.0 + self.reach_duration_cv * n_t))
            deviation = self.reach_path_sd * n_p
        self._set_plan(tasks.curved_reach_plan(start, ins["goal"], duration, deviation), name="reach")

    def _task_track_reference(self, ins: dict) -> None:
        ref = tasks.reference_plan(ins.get("center", self.handle_origin),
                                   float(ins.get("radius", tasks.REFERENCE_RADIUS)),
                                   float(ins.get("rate", tasks.REFERENCE_RATE)))
        lead_in = float(ins.get("lead_in", 1.0))
        start = self._current_desired_x()
        if lead_in > 0:
            lead = tasks.transition_plan(start, ref.x[0], lead_in)
            lead = tasks.CartesianPlan(lead.x[:-1], lead.v[:-1], lead.a[:-1], lead.dt)
            self._set_plan(tasks.concatenate(lead, ref), lead=len(lead.x), name="track_reference")
        else:
            self._set_plan(ref, name="track_reference")

    def _task_relax(self, ins: dict) -> None:
        self._relaxed = True
        self._task_name = "relax"

    def _update_ksum_static(self) -> None:
        a = self._plan.aff[0] if self._plan is not None else (0.0,) * 6
        k = [self.muscles.alpha_k * (1 + STIFFNESS_ACTIVATION_GAIN * max(ai, 0.0)) for ai in a]
        self._ksum = (k[0] + k[1], k[2] + k[3], k[4] + k[5])


def k_q_from_sums(muscles: MuscleParams, ksum: tuple[float, float, float]) -> tuple[float, float, float, float]:
    """K_q = R^T K_lambda R from the summed stiffness of each antagonist pair, as (K11, K12, K21, K22)."""
    rs, re, rb1, rb2 = muscles.moment_arms
    kS, kE, kB = ksum
    k11 = rs * rs * kS + rb1 * rb1 * kB
    k12 = rb1 * rb2 * kB
    k22 = re * re * kE + rb2 * rb2 * kB
    return (k11, k12, k12, k22)


# ---- standalone simulation ----------------------------------------------

ForceProfile = Callable[[float, tuple[float, float]], tuple[float, float]]


def simulate(participant: ArmParticipant, duration: float, instructions: list[tuple[float, dict]] = (),
             force: ForceProfile | None = None, cart_mass: float = 5.0, cart_damping: float = 20.0,
             start: tuple[float, float] | None = None, t0: float = 0.0) -> dict[str, np.ndarray]:
    """Run the arm holding an admittance-rendered cart (M_adm, D_adm) for ``duration`` s.

    ``instructions`` are (time, instruction) pairs given when the simulated
    time reaches them; ``force(t, hand_arm_xy)`` is an external force (N) on
    the cart (e.g. a perturbation). ``start`` is the initial handle position
    in arm coordinates (default: the rig origin). Returns arrays: t, cart
    (arm coordinates, before the step), force (of the hand on the cart), ksum (summed pair
    stiffness after each step, see :func:`k_q_from_sums`), q (joint angles
    after each step) and desired (desired hand position at each step).
    """
    if not duration > 0 or not cart_mass > 0 or cart_damping < 0:
        raise ValueError("duration and cart_mass must be > 0, cart_damping >= 0")
    dt = participant.control_period
    ox, oy = participant.handle_origin
    sx, sy = start if start is not None else (ox, oy)
    px, py, vx, vy = sx - ox, sy - oy, 0.0, 0.0
    pending = sorted(instructions, key=lambda it: it[0])
    n = int(round(duration / dt))
    out_t = [0.0] * n
    out_x = [None] * n
    out_f = [None] * n
    out_k = [None] * n
    out_d = [None] * n
    out_q = [None] * n
    participant.reset(t0, (px, py))
    j = 0
    step = participant.step
    rigid = participant.grip.rigid
    next_ins = pending[0][0] if pending else math.inf
    for i in range(n):
        t = t0 + i * dt
        if t + 1e-12 >= next_ins:
            while j < len(pending) and pending[j][0] <= t + 1e-12:
                participant.instruct(pending[j][1])
                j += 1
            next_ins = pending[j][0] if j < len(pending) else math.inf
        before = (px + ox, py + oy)
        fx, fy = step(t, dt, (px, py), (vx, vy))
        if rigid:  # (M + Lambda) x'' = F_act + force - D x'
            l11, l12, l22 = participant.endpoint_inertia
            ex, ey = force(t, (px + ox, py + oy)) if force is not None else (0.0, 0.0)
            r1, r2 = fx + ex - cart_damping * vx, fy + ey - cart_damping * vy
            m11, m22 = cart_mass + l11, cart_mass + l22
            det = m11 * m22 - l12 * l12
            ax, ay = (m22 * r1 - l12 * r2) / det, (m11 * r2 - l12 * r1) / det
            vx += dt * ax
            vy += dt * ay
            px += dt * vx
            py += dt * vy
            fx, fy = participant.follow((px, py), (vx, vy), (ax, ay))
        out_t[i] = t
        out_x[i] = before
        out_f[i] = (fx, fy)
        out_k[i] = participant._ksum
        out_q[i] = participant._q
        out_d[i] = (participant._plan, participant._plan_t0, participant._relaxed)
        if rigid:
            continue
        if force is not None:
            ex, ey = force(t, (px + ox, py + oy))
            fx += ex
            fy += ey
        vx += dt * (fx - cart_damping * vx) / cart_mass
        vy += dt * (fy - cart_damping * vy) / cart_mass
        px += dt * vx
        py += dt * vy
    desired = np.full((n, 2), np.nan)
    for i, (plan, pt0, relaxed) in enumerate(out_d):
        if not relaxed:
            k = plan.index(int(round((out_t[i] - pt0) / PLAN_DT)))
            desired[i] = (plan.x1[k], plan.x2[k])
    out_q = [(q[0], q[1]) for q in out_q]
    return {"t": np.array(out_t), "cart": np.array(out_x), "force": np.array(out_f),
            "ksum": np.array(out_k), "q": np.array(out_q), "desired": desired}
