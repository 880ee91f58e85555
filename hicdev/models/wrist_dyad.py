"""Model-only trials of chapter 5: solo wrists and dyads on a virtual spring, no rig.

The fast path of the simulation study (section 5.5): ``n`` trials at once
(numpy columns), each wrist the plant of eq. 5.5 stepped at the model rate
(200 Hz), the two wrists of a dyad coupled by tau_VC of eq. 5.15 with no rig
between them. The people are :class:`~hicdev.models.wrist_tracker.Tracker`
batches, the same code the rig's participant runs.

Conditions (5.4.4, 5.5.3): a dyad "clean-noisy" gives its first member CN and
its second NC; in CC and NN both members are in the condition and both are
kept. Solo: SC (clean) and SN (noisy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hicdev.models import wrist
from hicdev.models.wrist import WristParams
from hicdev.models.wrist_tracker import Tracker

TRIAL_DURATION = 20.0  # s (5.4.3, 5.5.2)
STEADY_FROM = 10.0     # s: means over t > 10 s (5.4.4)
#: dyads simulated for the interaction conditions: (first member, second member)
PLANTS = ("physics", "eq5.5")
PHYSICS_SUBSTEPS = 5   # 1 kHz physics under the 200 Hz model, as on the rig (5.4.1)
DYADS = {"CC": ("clean", "clean"), "CN": ("clean", "noisy"), "NN": ("noisy", "noisy")}


@dataclass
class Trials:
    """Per-sample results of a batch, arrays (n_trials, n_samples) per member."""

    t: np.ndarray
    error: list[np.ndarray]     # e_theta = theta_t - theta_w
    k_w: list[np.ndarray]
    tau_ra: list[np.ndarray]
    tau_ca: list[np.ndarray]
    theta_w: list[np.ndarray]
    t0: np.ndarray              # target start time of each trial


def _seeds(seed: int, label: str, members: int) -> tuple[np.random.Generator, list[np.random.Generator]]:
    root = np.random.SeedSequence([seed, *label.encode()])
    children = root.spawn(1 + members)
    return np.random.default_rng(children[0]), [np.random.default_rng(c) for c in children[1:]]


def simulate(p: WristParams, n: int, sigma_v: tuple[float, ...], seed: int, label: str = "",
             sigma_vc: float = 0.0, duration: float = TRIAL_DURATION,
             t0: np.ndarray | None = None, plant: str = "physics", substeps: int = PHYSICS_SUBSTEPS,
             noise_rngs: list[np.random.Generator] | None = None) -> Trials:
    """Run n trials of one wrist (solo, len(sigma_v) == 1) or of a dyad (len 2).

    ``label`` separates the random streams of conditions that share a seed;
    ``t0`` fixes the target start times (else drawn, eq. 5.35); ``noise_rngs``
    the members' observation noise generators (else from ``seed``). ``plant``:
    "physics" integrates iota theta'' = tau_m + tau_VC at ``substeps`` per
    model sample (semi-implicit Euler, the spring at every substep, the muscle
    torque held over the sample, as the 1 kHz rig will); "eq5.5" steps the
    wrists by eq. 5.5 itself, once per sample (explicit: with the spring it is
    unstable once k_w passes about 20 Nm/rad, docs/wrist-model.md).
    """
    if plant not in PLANTS:
        raise ValueError(f"plant must be one of {PLANTS}, got {plant!r}")
    if not (isinstance(substeps, int) and substeps >= 1):
        raise ValueError(f"substeps must be an int >= 1, got {substeps!r}")
    if len(sigma_v) not in (1, 2):
        raise ValueError(f"sigma_v takes one SD (solo) or two (dyad), got {sigma_v!r}")
    if not duration > 0:
        raise ValueError(f"duration must be > 0 s, got {duration!r}")
    members = len(sigma_v)
    target_rng, own_rngs = _seeds(seed, label, members)
    if noise_rngs is None:
        noise_rngs = own_rngs
    elif len(noise_rngs) != members:
        raise ValueError(f"need {members} noise generators, got {len(noise_rngs)}")
    start = wrist.draw_target_start(target_rng, n) if t0 is None else np.broadcast_to(t0, (n,)).astype(float)
    coupled = members == 2
    trackers = [Tracker(p, n, sigma_v[i], noise_rngs[i],
                        partner_sigma_v=sigma_v[1 - i] if coupled else None, sigma_vc=sigma_vc)
                for i in range(members)]
    steps = int(round(duration / p.ts))
    t = np.arange(steps) * p.ts
    out = {key: [np.empty((n, steps)) for _ in range(members)]
           for key in ("error", "k_w", "tau_ra", "tau_ca", "theta_w")}
    theta = [np.zeros(n) for _ in range(members)]  # wrists start at theta_t(t0) = 0, at rest
    dtheta = [np.zeros(n) for _ in range(members)]
    muscle = [np.zeros(n) for _ in range(members)]
    for k in range(steps):
        target = wrist.multisine_target(start + t[k])
        if coupled:
            tau_vc = wrist.coupling_torque(theta[1], theta[0], p.k_vc)
            vcs, gap = [tau_vc, -tau_vc], np.abs(theta[1] - theta[0])
        else:
            vcs, gap = [np.zeros(n)], np.zeros(n)
        for i, tracker in enumerate(trackers):
            torque = tracker.step(theta[i], target, vcs[i], gap)
            out["error"][i][:, k] = target - theta[i]
            out["k_w"][i][:, k] = tracker.k_w
            out["tau_ra"][i][:, k] = tracker.tau_ra
            out["tau_ca"][i][:, k] = tracker.tau_ca
            out["theta_w"][i][:, k] = theta[i]
            muscle[i] = torque
        if plant == "eq5.5":
            for i in range(members):
                theta[i], dtheta[i] = wrist.wrist_step(theta[i], dtheta[i], muscle[i] + vcs[i], p)
        else:
            _physics(theta, dtheta, muscle, p, coupled, substeps)
    return Trials(t=t, t0=np.asarray(start), **out)


def _physics(theta: list, dtheta: list, muscle: list, p: WristParams, coupled: bool, substeps: int) -> None:
    """Advance the wrists one model sample in place: iota theta'' = tau_m + tau_VC, semi-implicit Euler."""
    h = p.ts / substeps
    gain = h / p.inertia
    for _ in range(substeps):
        if coupled:
            tau_vc = wrist.coupling_torque(theta[1], theta[0], p.k_vc)
            dtheta[0] = dtheta[0] + gain * (muscle[0] + tau_vc)
            dtheta[1] = dtheta[1] + gain * (muscle[1] - tau_vc)
        else:
            dtheta[0] = dtheta[0] + gain * muscle[0]
        for i in range(len(theta)):
            theta[i] = theta[i] + h * dtheta[i]


def rmse(error: np.ndarray) -> np.ndarray:
    """Eq. 5.36 per trial (rad)."""
    return np.sqrt(np.mean(error**2, axis=-1))


@dataclass
class Condition:
    """One participant-specific condition: n trials of |e_theta| and k_w over time."""

    abs_error: np.ndarray  # (n, samples) rad
    k_w: np.ndarray        # (n, samples) Nm/rad
    t: np.ndarray

    def summary(self, steady_from: float = STEADY_FROM) -> dict:
        """Means over t > ``steady_from`` and over trials; the maximum of the temporal mean of k_w."""
        late = self.t > steady_from
        if not late.any():
            raise ValueError(f"no samples after t = {steady_from} s in trials of {self.t[-1] + self.t[1]:.3g} s")
        return {"abs_error_deg": float(np.degrees(self.abs_error[:, late].mean())),
                "k_w_mean": float(self.k_w[:, late].mean()),
                "k_w_max": float(self.k_w.mean(axis=0).max()),
                "trials": int(self.abs_error.shape[0])}


def chapter5_conditions(p: WristParams, seed: int, sigma_clean: float, sigma_noisy: float, sigma_vc: float,
                        n: int = 50, duration: float = TRIAL_DURATION, plant: str = "physics",
                        solo: bool = True) -> dict[str, Condition]:
    """The simulation design of 5.5.2: n trials per dyad and per solo scenario.

    Returns CC, CN, NC, NN (interaction, k_VC = p.k_vc) and, with ``solo``, SC, SN.
    """
    sd = {"clean": sigma_clean, "noisy": sigma_noisy}
    out: dict[str, Condition] = {}
    for name, (first, second) in DYADS.items():
        tr = simulate(p, n, (sd[first], sd[second]), seed, label=name, sigma_vc=sigma_vc, duration=duration, plant=plant)
        members = [0, 1] if first == second else [0]
        out[name] = Condition(np.abs(np.concatenate([tr.error[i] for i in members])),
                              np.concatenate([tr.k_w[i] for i in members]), tr.t)
        if first != second:
            out["NC"] = Condition(np.abs(tr.error[1]), tr.k_w[1], tr.t)
    for name, scenario in (("SC", "clean"), ("SN", "noisy")) if solo else ():
        tr = simulate(p, n, (sd[scenario],), seed, label=name, duration=duration, plant=plant)
        out[name] = Condition(np.abs(tr.error[0]), tr.k_w[0], tr.t)
    return {key: out[key] for key in ("CC", "CN", "NC", "NN", "SC", "SN") if key in out}


def pool(runs: list[dict[str, Condition]]) -> dict[str, Condition]:
    """The trials of several runs (seeds) of :func:`chapter5_conditions`, condition by condition."""
    return {key: Condition(np.concatenate([r[key].abs_error for r in runs]),
                           np.concatenate([r[key].k_w for r in runs]), runs[0][key].t)
            for key in runs[0]}
