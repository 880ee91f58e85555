"""The wrist tracking model of chapter 5 as the participant at one handle of the wrist rig.

:class:`WristParticipant` implements
:class:`~hicdev.models.interface.WristHandleParticipant` (reset / step /
instruct / ground_truth). The rig steps it at its control period (1 ms); the
model runs at 200 Hz inside (5.5.1): every fifth call is a model sample of a
:class:`~hicdev.models.wrist_tracker.Tracker` with n = 1, and the muscle
torque tau_RA + tau_CA is held in between.

What it perceives: the handle angle (in the visual observation, eq. 5.19: the
display shows the cursor and the target, the participant adds its own noise
of its scenario's sigma_v, so a drawn dot cloud is never counted twice), the
coupling torque through the handle (eq. 5.15; the model takes
|theta~_w - theta_w| = |tau_VC| / k_VC for eq. 5.32-5.34 and tau_VC for its
prediction eq. 5.13), and the trial events. What it is told beyond that is
the thesis' oracle (Remark 5.3): the partner's scenario, from which the
haptic observation z_h (eq. 5.22-5.24) is made with the true target. The
handle velocity is not observed by the model (5.2.1 has vision only).

Trial events (:meth:`instruct`):

- ``{"event": "trial_start", "scenario": "clean"|"noisy", "coupled": bool,
  "partner_scenario": "clean"|"noisy"}``; optional ``"sigma_v"`` and
  ``"partner_sigma_v"`` (rad) instead of the scenarios, ``"k_vc"`` (Nm/rad);
- ``{"event": "trial_end"}``: the wrist relaxes (torque 0) until the next start;
- ``{"cue": str}``, alone or with an event: kept in the ground truth;
- ``{"event": "isometric", "torque": float | None}``: the isometric mode of the EMG
  calibration (5.4.2): the handle is held, the participant produces the shown
  torque (N m, flexion positive; None: rest) through FCR and ECRL, reaching it
  on a first-order lag of :data:`ISOMETRIC_TAU_S`, its stiffness at rest
  (``k_w_start``) setting the coactivation both muscles carry (eq. 5.37-5.38);
  ``{"event": "isometric_end"}`` leaves the mode (so does a trial start).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from hicdev.models import wrist
from hicdev.models.wrist import WristParams
from hicdev.models.wrist_fit import load_scenarios
from hicdev.models.wrist_tracker import Tracker

SCENARIOS = ("clean", "noisy")
#: how fast a held torque reaches the shown one (s); assumed (a visually guided isometric contraction)
ISOMETRIC_TAU_S = 0.15
_START_KEYS = {"event", "scenario", "coupled", "partner_scenario", "sigma_v", "partner_sigma_v", "k_vc", "cue"}


class WristParticipant:
    """One person at a wrist handle: Kalman estimate, LQR, stiffness modulation.

    ``params`` the model's parameters (interaction function included),
    ``seed`` of its observation noise (trial i draws from SeedSequence([seed, i])),
    ``control_period`` the rig's dt (s; must divide the model's 5 ms),
    ``scenarios`` {"clean": sigma_v, "noisy": sigma_v, "sigma_vc": sigma_VC} in rad
    (default: the stored fit, hicdev/data/wrist_fit.json).
    """

    def __init__(self, params: WristParams | None = None, seed: int = 0, control_period: float = 1e-3,
                 scenarios: dict | None = None) -> None:
        self.p = params or WristParams()
        if not isinstance(seed, int):
            raise ValueError(f"seed must be an int, got {seed!r}")
        ratio = self.p.ts / control_period if control_period > 0 else math.nan
        if not (control_period > 0 and abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1):
            raise ValueError(f"control_period {control_period!r} s must divide the model period {self.p.ts} s")
        self.seed = seed
        self.control_period = float(control_period)
        self._per_sample = int(round(ratio))
        self.scenarios = dict(scenarios) if scenarios is not None else load_scenarios()
        for key in ("clean", "noisy", "sigma_vc"):
            if not (key in self.scenarios and self.scenarios[key] > 0):
                raise ValueError(f"scenarios need a positive {key!r} SD (rad), got {self.scenarios!r}")
        self._ready = False
        self._trials = 0
        self._tracker: Tracker | None = None
        self._trial: dict = {}
        self._torque = 0.0
        self._tick = 0
        self._isometric: float | None = None  # the shown torque in the isometric mode (0 at rest), else None
        self.t = 0.0
        self.cue = ""

    # ---- interface -------------------------------------------------------

    def reset(self, t: float, angle: float) -> None:
        """Before the first step: relaxed, no trial."""
        self.t = float(t)
        self._tracker, self._trial, self._torque, self._tick = None, {}, 0.0, 0
        self._isometric = None
        self._ready = True

    def instruct(self, instruction: dict) -> None:
        """Trial start / end and cues; a refused instruction changes nothing."""
        ins = self.validate(instruction, self.scenarios)
        if "cue" in ins:
            self.cue = ins["cue"]
        event = ins.get("event")
        if event == "trial_start":
            self._start_trial(ins)
        elif event == "trial_end":
            self._tracker, self._trial, self._torque = None, {}, 0.0
        elif event == "isometric":
            self._tracker, self._trial = None, {}
            self._isometric = 0.0 if ins.get("torque") is None else float(ins["torque"])
        elif event == "isometric_end":
            self._isometric, self._torque = None, 0.0

    @staticmethod
    def validate(instruction: dict, scenarios: dict | None = None) -> dict:
        """The instruction if :meth:`instruct` would take it, else ValueError (one line)."""
        if not isinstance(instruction, dict):
            raise ValueError(f"an instruction must be a dict, got {type(instruction).__name__}")
        if "cue" in instruction and not isinstance(instruction["cue"], str):
            raise ValueError(f"a cue must be a string, got {instruction['cue']!r}")
        event = instruction.get("event")
        if event is None:
            extra = set(instruction) - {"cue"}
            if extra:
                raise ValueError(f"instruction keys {sorted(extra)} need an 'event' (trial_start or trial_end)")
            return instruction
        if event == "isometric":
            extra = set(instruction) - {"event", "torque", "cue"}
            torque = instruction.get("torque")
            if extra:
                raise ValueError(f"isometric takes only torque (and cue), not {sorted(extra)}")
            if torque is not None and (isinstance(torque, bool) or not isinstance(torque, (int, float))
                                       or not math.isfinite(torque)):
                raise ValueError(f"isometric torque must be a finite N m or None (rest), got {torque!r}")
            return instruction
        if event in ("trial_end", "isometric_end"):
            extra = set(instruction) - {"event", "cue"}
            if extra:
                raise ValueError(f"trial_end takes no {sorted(extra)}")
            return instruction
        if event != "trial_start":
            raise ValueError(f"unknown event {event!r}; known: trial_start, trial_end, isometric, isometric_end")
        extra = set(instruction) - _START_KEYS
        if extra:
            raise ValueError(f"trial_start does not take {sorted(extra)}; it takes {sorted(_START_KEYS)}")
        coupled = instruction.get("coupled", False)
        if not isinstance(coupled, bool):
            raise ValueError(f"coupled must be true or false, got {coupled!r}")
        for who, scen_key, sd_key in (("own", "scenario", "sigma_v"), ("partner", "partner_scenario",
                                                                       "partner_sigma_v")):
            if who == "partner" and not coupled:
                if scen_key in instruction or sd_key in instruction:
                    raise ValueError(f"{scen_key}/{sd_key} only with coupled = true")
                continue
            if sd_key in instruction:
                value = instruction[sd_key]
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                        math.isfinite(value) and value > 0):
                    raise ValueError(f"{sd_key} must be an SD > 0 rad, got {value!r}")
            elif instruction.get(scen_key) not in SCENARIOS:
                raise ValueError(f"trial_start needs {scen_key} (one of {SCENARIOS}) or {sd_key}, "
                                 f"got {instruction.get(scen_key)!r}")
        if "k_vc" in instruction:
            k = instruction["k_vc"]
            if isinstance(k, bool) or not isinstance(k, (int, float)) or not (math.isfinite(k) and k > 0):
                raise ValueError(f"k_vc must be a stiffness > 0 Nm/rad, got {k!r}")
        return instruction

    def step(self, t: float, dt: float, angle: float, velocity: float, coupling_torque: float,
             target: float | None) -> float:
        """The wrist torque (N m) on the handle over [t, t + dt]; 0 outside trials."""
        if not self._ready:
            raise RuntimeError("WristParticipant.step() before reset()")
        if abs(dt - self.control_period) > 1e-12:
            raise ValueError(f"step dt = {dt!r} s differs from the participant's control_period "
                             f"{self.control_period!r} s")
        self.t = t + dt
        if self._isometric is not None:
            if self._tick % self._per_sample == 0:
                self._torque += (self._isometric - self._torque) * -math.expm1(-self.p.ts / ISOMETRIC_TAU_S)
            self._tick += 1
            return self._torque
        tracker = self._tracker
        if tracker is None:
            return 0.0
        if self._tick % self._per_sample == 0:
            if target is None:
                raise ValueError("a trial is running but the display shows no target")
            k_vc = self._trial["k_vc"]
            gap = abs(coupling_torque) / k_vc if tracker.coupled else 0.0
            vc = coupling_torque if tracker.coupled else 0.0
            self._torque = tracker.step1(angle, target, vc, gap)
        self._tick += 1
        return self._torque

    def ground_truth(self) -> dict:
        """Model state now; the trial's SDs and the oracle's inputs included."""
        tr = self._tracker
        if self._isometric is not None:
            a_fcr, a_ecrl = wrist.muscle_activations(np.array([self._torque]), np.array([self.p.k_w_start]), self.p)
            return {"t": self.t, "trial": False, "isometric": True, "torque_target": self._isometric,
                    "torque": self._torque, "k_w": self.p.k_w_start, "cue": self.cue,
                    "a_fcr": float(a_fcr[0]), "a_ecrl": float(a_ecrl[0])}
        if tr is None:
            return {"t": self.t, "trial": False, "torque": 0.0, "cue": self.cue}
        a_fcr, a_ecrl, a_ra, a_ca = tr.activations1()  # floats: numpy on one value costs microseconds
        return {
            "t": self.t, "trial": True, "trial_index": self._trials - 1, "cue": self.cue,
            "interaction": self.p.interaction, "coupled": tr.coupled,
            "k_w": float(tr.k_w[0]),
            "chi_hat": tr.kf.x[:, 0].tolist(),
            "e_hat": float(tr.e_hat[0]),
            "e_hat_sd": tr.sigma_e,                 # eq. 5.29 / 5.30, used by eq. 5.28
            "estimate_sd": tr.estimate_sd,          # the filter's sqrt(P_11)
            "tau_ra": float(tr.tau_ra[0]), "tau_ca": float(tr.tau_ca[0]), "torque": self._torque,
            "a_fcr": a_fcr, "a_ecrl": a_ecrl, "a_ra": a_ra, "a_ca": a_ca,
            "sigma_v": tr.sigma_v, "sigma_h": tr.sigma_h,
        }

    # ---- trials ------------------------------------------------------------

    def _start_trial(self, ins: dict) -> None:
        sigma_v = float(ins.get("sigma_v", self.scenarios.get(ins.get("scenario"), 0.0)))
        partner = None
        if ins.get("coupled", False):
            partner = float(ins.get("partner_sigma_v", self.scenarios.get(ins.get("partner_scenario"), 0.0)))
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self._trials]))
        params = self.p
        if "k_vc" in ins:
            params = dataclasses.replace(params, k_vc=float(ins["k_vc"]))
        self._isometric = None
        self._tracker = Tracker(params, 1, sigma_v, rng, partner_sigma_v=partner,
                                sigma_vc=self.scenarios["sigma_vc"], steady_state=True)
        self._trial = {"k_vc": params.k_vc}
        self._trials += 1
        self._tick = 0
        self._torque = 0.0
