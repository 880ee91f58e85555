"""Ground truth of the arm model as the thesis reports it (behind ``hicdev model arm --json``).

- ``bip``: base inertial parameters (eq. 4.7), compare pi_sim (section 4.6.4);
- ``reach``: mean D_q, K_q over the first 115 ms after a perturbation triggered
  at x2 = 0.40 m in the chapter-4 reaching task (delta_sim = 115 ms), compare
  D_q,sim and K_q,sim (section 4.6.4);
- ``circle_high``: mean diagonal Cartesian D_x, K_x over the reference
  trajectory with alpha_K = 16800, compare Table 3.2 (high stiffness).
"""

from __future__ import annotations

import math

import numpy as np

from hicdev.models import tasks
from hicdev.models.arm import ArmParams
from hicdev.models.muscles import DAMPING_RATIO, MuscleParams
from hicdev.models.participant import ArmParticipant, k_q_from_sums, simulate

#: alpha_K of the chapter-4 variant (not stated in the thesis; chosen so that the
#: reach reproduces K_q,sim, see docs/arm-model.md)
ALPHA_K_CH4 = 3868.0
#: alpha_K of the two stiffness profiles of section 3.5.2
ALPHA_K_LOW = 3360.0
ALPHA_K_HIGH = 16800.0
DELAY_CH3 = 0.060
DELAY_CH4 = 0.115
#: admittance of the apparatus: chapter 4 (section 4.5.2) and chapter 3 (section 3.6.1)
ADMITTANCE_CH4 = (5.0, 20.0)
ADMITTANCE_CH3 = (5.0, 15.0)
#: perturbation of the dynamic task, remark 4.2
PERT_AMPLITUDE = 40.0
PERT_T1 = 0.070
PERT_TRIGGER_X2 = 0.40
ESTIMATION_WINDOW = 0.115
#: perturbation angles Phi_pert = {(pi/12) k | k = 1..24 without 6, 12, 18, 24}
PERT_ANGLES = tuple(math.pi / 12 * k for k in range(1, 25) if k % 6)


def chapter4_muscles(**overrides) -> MuscleParams:
    """Muscle parameters of the chapter-4 variant (delta_sim = 115 ms)."""
    return MuscleParams(**{"alpha_k": ALPHA_K_CH4, "delay": DELAY_CH4, **overrides})


def chapter3_muscles(alpha_k: float = ALPHA_K_HIGH, **overrides) -> MuscleParams:
    """Muscle parameters of section 3.5.1 (delta_sim = 60 ms) with a stiffness profile."""
    return MuscleParams(**{"alpha_k": alpha_k, "delay": DELAY_CH3, **overrides})


def perturbation_profile(amplitude: float = PERT_AMPLITUDE, t1: float = PERT_T1,
                         mass: float = ADMITTANCE_CH4[0], damping: float = ADMITTANCE_CH4[1],
                         dt: float = 1e-3) -> np.ndarray:
    """Force magnitude samples of the perturbation of section 4.3.2 (eq. 4.13 with eq. 3.40).

    Two concatenated double-bump acceleration profiles: rho_1 (duration T1)
    pushes, rho_2 (T2 = 1.5 T1, amplitude scaled by -(T1/T2)^2 so that
    position, velocity and acceleration all end at zero) brings the hand back.
    The force M_adm x'' + D_adm x' is scaled so that its first peak equals
    ``amplitude``.
    """
    if not amplitude > 0 or not t1 > 0:
        raise ValueError("perturbation amplitude and duration must be > 0")
    t2 = 1.5 * t1

    def rho(t: np.ndarray, T: float, alpha: float) -> np.ndarray:
        bump = 0.5 * alpha * (np.sin(4 * np.pi * t / T + 1.5 * np.pi) + 1.0)
        return np.where(t < T / 2, bump, -bump)

    ta = np.arange(int(round(t1 / dt))) * dt
    tb = np.arange(int(round(t2 / dt))) * dt
    acc = np.concatenate([rho(ta, t1, 1.0), rho(tb, t2, -(t1 / t2) ** 2)])
    vel = np.cumsum(acc) * dt
    force = mass * acc + damping * vel
    first_peak = force[: len(ta) // 2 + 1].max()
    return force * (amplitude / first_peak)


class TriggeredPerturbation:
    """An external force along ``angle`` that starts when the hand's x2 first reaches ``trigger_x2``."""

    def __init__(self, angle: float, trigger_x2: float = PERT_TRIGGER_X2,
                 profile: np.ndarray | None = None, dt: float = 1e-3) -> None:
        self.cx, self.cy = math.cos(angle), math.sin(angle)
        self.trigger_x2 = trigger_x2
        self.profile = (perturbation_profile(dt=dt) if profile is None else np.asarray(profile)).tolist()
        self.dt = dt
        self.onset: float | None = None

    def __call__(self, t: float, hand: tuple[float, float]) -> tuple[float, float]:
        if self.onset is None:
            if hand[1] < self.trigger_x2:
                return (0.0, 0.0)
            self.onset = t
        k = int(round((t - self.onset) / self.dt))
        if k >= len(self.profile):
            return (0.0, 0.0)
        f = self.profile[k]
        return (f * self.cx, f * self.cy)


def reach_trial(seed: int, angle: float | None, arm: ArmParams | None = None,
                muscles: MuscleParams | None = None, duration: float = 3.0) -> dict:
    """One chapter-4 reach (perturbed at ``angle``, or unperturbed if None) on the admittance cart."""
    participant = ArmParticipant(arm=arm, muscles=muscles or chapter4_muscles(), seed=seed,
                                 env_mass=ADMITTANCE_CH4[0], env_damping=ADMITTANCE_CH4[1])
    pert = TriggeredPerturbation(angle) if angle is not None else None
    reach = {"task": "reach", "start": list(tasks.REACH_START), "goal": list(tasks.REACH_GOAL),
             "duration": tasks.REACH_DURATION}
    rec = simulate(participant, duration, [(0.0, reach)], force=pert, cart_mass=ADMITTANCE_CH4[0],
                   cart_damping=ADMITTANCE_CH4[1], start=tasks.REACH_START)
    rec["onset"] = None if pert is None else pert.onset
    rec["muscles"] = participant.muscles
    return rec


def reach_impedance(seeds=range(3), angles=PERT_ANGLES) -> tuple[np.ndarray, np.ndarray]:
    """Mean (D_q, K_q) over the first 115 ms after the perturbation onset, over trials."""
    ks = []
    for i, angle in enumerate(angles):
        rec = reach_trial(seed=list(seeds)[i % len(seeds)], angle=angle)
        if rec["onset"] is None:
            raise RuntimeError("the reach never reached the perturbation trigger x2 = 0.40 m")
        i0 = int(round((rec["onset"] - rec["t"][0]) / 1e-3))
        n = int(round(ESTIMATION_WINDOW / 1e-3))
        k = np.array([k_q_from_sums(rec["muscles"], s) for s in rec["ksum"][i0:i0 + n]])
        ks.append(k.mean(0))
    kq = np.mean(ks, 0).reshape(2, 2)
    return kq * DAMPING_RATIO, kq


def reference_impedance(alpha_k: float = ALPHA_K_HIGH, seed: int = 0, repetitions: int = 3,
                        arm: ArmParams | None = None) -> dict:
    """Mean and SD of the diagonal Cartesian D_x, K_x over the reference-trajectory task."""
    participant = ArmParticipant(arm=arm, muscles=chapter3_muscles(alpha_k), seed=seed,
                                 env_mass=ADMITTANCE_CH3[0], env_damping=ADMITTANCE_CH3[1])
    lead_in = 1.0
    period = tasks.reference_plan(participant.handle_origin).duration
    rec = simulate(participant, lead_in + repetitions * period,
                   [(0.0, {"task": "track_reference", "lead_in": lead_in})],
                   cart_mass=ADMITTANCE_CH3[0], cart_damping=ADMITTANCE_CH3[1])
    sel = rec["t"] >= lead_in
    kd = cartesian_stiffness_diagonal(participant, rec["q"][sel], rec["ksum"][sel])
    return {"K_x": kd.mean(0), "K_x_sd": kd.std(0), "D_x": kd.mean(0) * DAMPING_RATIO,
            "D_x_sd": kd.std(0) * DAMPING_RATIO, "hand": rec["cart"][sel], "desired": rec["desired"][sel]}


def cartesian_stiffness_diagonal(participant: ArmParticipant, q: np.ndarray, ksum: np.ndarray) -> np.ndarray:
    """Diagonal of K_x = J^-T K_q J^-1 (eq. 2.31) for N samples of q and pair stiffness sums."""
    p = participant.arm
    q1, q2 = q[:, 0], q[:, 1]
    j11 = -p.l1 * np.sin(q1) - p.l2 * np.sin(q1 + q2)
    j12 = -p.l2 * np.sin(q1 + q2)
    j21 = p.l1 * np.cos(q1) + p.l2 * np.cos(q1 + q2)
    j22 = p.l2 * np.cos(q1 + q2)
    jac = np.stack([np.stack([j11, j12], -1), np.stack([j21, j22], -1)], -2)
    kq = np.array([k_q_from_sums(participant.muscles, tuple(s)) for s in ksum]).reshape(-1, 2, 2)
    jinv = np.linalg.inv(jac)
    kx = np.einsum("nji,njk,nkl->nil", jinv, kq, jinv)
    return np.stack([kx[:, 0, 0], kx[:, 1, 1]], 1)


def arm_ground_truth() -> dict:
    """The JSON object of ``hicdev model arm --json`` (keys as in issue 3)."""
    dq, kq = reach_impedance()
    circle = reference_impedance()
    return {
        "bip": [round(v, 6) for v in ArmParams().bip()],
        "reach": {"D_q": np.round(dq, 4).tolist(), "K_q": np.round(kq, 3).tolist()},
        "circle_high": {"D_x": np.round(circle["D_x"], 3).tolist(), "K_x": np.round(circle["K_x"], 2).tolist()},
    }
