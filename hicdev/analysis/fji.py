"""Feedback jerk isolation (section 4.3.1, Fig. 4.1) and the arm kinematics it needs.

Data model
----------
A session is a sequence of :class:`Trial`, one per trial, each sampled uniformly (1 kHz
on the rig) in the shoulder-centred Cartesian frame of the thesis (x1 lateral, x2
sagittal; ``ArmGeometry.shoulder`` shifts a rig frame onto it):

- ``t`` (n,) s, ``x`` (n, 2) m: handle position;
- ``perturbed`` and ``onset``: sample index of the perturbation onset (required when
  perturbed; for unperturbed trials it is optional and unused);
- ``u_pert`` (n, 2) N: the perturbation force commanded to the admittance (zeros if None);
- ``u_int`` (n, 2) N: the force the hand applies to the handle as the force sensor
  measures it (the admittance input, eq. 3.40); needed only when the external force is
  taken from the sensor (open loop, static task);
- ``twin``: optional ground-truth unperturbed twin of a perturbed trial (same samples),
  recorded by an emulator, never by a real rig;
- ``group``: posture index of the static task (five positions).

Velocity, acceleration and jerk are Savitzky-Golay derivatives of ``x`` (7th order,
50 Hz; :mod:`hicdev.analysis.filters`).

External force
--------------
``Interaction`` computes the force of the rig on the hand, u_ext. Closed loop
(admittance on, dynamic task) by eq. (4.12) with u_adm of eq. (3.40)::

    u_ext = u_pert - (M_adm x'' + D_adm x') - M_handle x''

Open loop (admittance off, static task) from the sensor: the hand pushes the handle
with u_int + M_handle x'' (the handle sits above the sensor), so u_ext = -u_int -
M_handle x''. Both agree when the admittance renders eq. (3.40) exactly.

Feedback jerk isolation
-----------------------
1. ESDs (eq. 4.11) of the jerks of every trial; averaged over unperturbed trials
   (psi_UP) and perturbed trials (psi_P); psi_FB = psi_P - psi_UP;
2. per axis the cut-off f_c,HP where psi_FB rises above psi_UP (:func:`esd_cutoffs`);
3. the 10th-order Butterworth high-pass, forward and backward, of the perturbed jerk
   gives the variational jerk; integrating it from the onset with zero initial
   conditions (the trials are identical up to the onset) gives the variational
   acceleration, velocity and position (:func:`variational_from_highpass`: the
   integrals as the high-passed SG derivatives, from half an SG window before the
   onset); unperturbed = perturbed - variational;
4. unperturbed external force: eq. (4.12) with the unperturbed kinematics and
   u_pert = 0 (closed loop), or the sensor force held at its onset value (open loop);
5. joint space: inverse kinematics (2.24)-(2.25) with the participant's arm lengths,
   q' = J^-1 x', q'' = J^-1 (x'' - J' q'), torques tau_ext = J^T u_ext (2.26).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import fft as sfft

from .filters import SG_CUTOFF_HZ, SG_ORDER, highpass_zero_phase, savgol_kinematics, savgol_window

ForceSource = Literal["admittance", "measured", "sensor"]


# ----------------------------------------------------------------------------- arm kinematics


@dataclass(frozen=True)
class ArmGeometry:
    """Upper-arm and forearm lengths [m] and the shoulder position in the data frame [m]."""

    l1: float
    l2: float
    shoulder: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not (self.l1 > 0 and self.l2 > 0):
            raise ValueError(f"ArmGeometry: arm lengths must be positive, got l1={self.l1!r}, l2={self.l2!r}")
        object.__setattr__(self, "shoulder", tuple(float(v) for v in self.shoulder))


def as_arm(arm: ArmGeometry | Sequence[float]) -> ArmGeometry:
    """An ArmGeometry from itself or from (l1, l2)."""
    if isinstance(arm, ArmGeometry):
        return arm
    values = tuple(float(v) for v in arm)
    if len(values) != 2:
        raise ValueError(f"arm lengths must be (l1, l2), got {arm!r}")
    return ArmGeometry(*values)


def forward_kinematics(q: np.ndarray, arm: ArmGeometry) -> np.ndarray:
    """Hand position (..., 2) in the data frame for joint angles q (..., 2)."""
    q = np.asarray(q, dtype=float)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    x1 = arm.l1 * np.cos(q1) + arm.l2 * np.cos(q12) + arm.shoulder[0]
    x2 = arm.l1 * np.sin(q1) + arm.l2 * np.sin(q12) + arm.shoulder[1]
    return np.stack([x1, x2], axis=-1)


def inverse_kinematics(x: np.ndarray, arm: ArmGeometry) -> np.ndarray:
    """Joint angles (..., 2) by eqs. (2.24)-(2.25) (elbow angle q2 in [0, pi])."""
    x = np.asarray(x, dtype=float)
    x1, x2 = x[..., 0] - arm.shoulder[0], x[..., 1] - arm.shoulder[1]
    c2 = (x1**2 + x2**2 - arm.l1**2 - arm.l2**2) / (2.0 * arm.l1 * arm.l2)
    bad = np.abs(c2) > 1.0 + 1e-9
    if np.any(bad):
        where = np.argwhere(bad)[0]
        raise ValueError(
            f"inverse_kinematics: position {x[tuple(where)]} is out of reach of an arm with "
            f"l1={arm.l1}, l2={arm.l2} from the shoulder at {arm.shoulder}"
        )
    q2 = np.arccos(np.clip(c2, -1.0, 1.0))
    q1 = np.arctan2(x2, x1) - np.arctan2(arm.l2 * np.sin(q2), arm.l1 + arm.l2 * np.cos(q2))
    return np.stack([q1, q2], axis=-1)


def jacobian(q: np.ndarray, arm: ArmGeometry) -> np.ndarray:
    """Hand Jacobian J_x(q) = dx/dq, (..., 2, 2)."""
    q = np.asarray(q, dtype=float)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    s1, c1, s12, c12 = np.sin(q1), np.cos(q1), np.sin(q12), np.cos(q12)
    j = np.empty(q.shape[:-1] + (2, 2))
    j[..., 0, 0] = -arm.l1 * s1 - arm.l2 * s12
    j[..., 0, 1] = -arm.l2 * s12
    j[..., 1, 0] = arm.l1 * c1 + arm.l2 * c12
    j[..., 1, 1] = arm.l2 * c12
    return j


def jacobian_dot(q: np.ndarray, qd: np.ndarray, arm: ArmGeometry) -> np.ndarray:
    """Time derivative of the Jacobian, (..., 2, 2)."""
    q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    w1, w12 = qd[..., 0], qd[..., 0] + qd[..., 1]
    s1, c1, s12, c12 = np.sin(q1), np.cos(q1), np.sin(q12), np.cos(q12)
    jd = np.empty(q.shape[:-1] + (2, 2))
    jd[..., 0, 0] = -arm.l1 * c1 * w1 - arm.l2 * c12 * w12
    jd[..., 0, 1] = -arm.l2 * c12 * w12
    jd[..., 1, 0] = -arm.l1 * s1 * w1 - arm.l2 * s12 * w12
    jd[..., 1, 1] = -arm.l2 * s12 * w12
    return jd


def joint_kinematics(
    x: np.ndarray, xd: np.ndarray, xdd: np.ndarray, arm: ArmGeometry
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint angles, velocities and accelerations from Cartesian kinematics (..., 2)."""
    q = inverse_kinematics(x, arm)
    j = jacobian(q, arm)
    qd = np.linalg.solve(j, np.asarray(xd, dtype=float)[..., None])[..., 0]
    rhs = np.asarray(xdd, dtype=float) - (jacobian_dot(q, qd, arm) @ qd[..., None])[..., 0]
    qdd = np.linalg.solve(j, rhs[..., None])[..., 0]
    return q, qd, qdd


def joint_torques(q: np.ndarray, u: np.ndarray, arm: ArmGeometry) -> np.ndarray:
    """tau = J_x(q)^T u (eq. 2.26), (..., 2)."""
    return (np.swapaxes(jacobian(q, arm), -1, -2) @ np.asarray(u, dtype=float)[..., None])[..., 0]


def cartesian_matrix(matrix_q: np.ndarray, q: np.ndarray, arm: ArmGeometry) -> np.ndarray:
    """J^-T A_q J^-1 (eqs. 2.29-2.31): joint-space inertia/damping/stiffness at the hand."""
    j_inv = np.linalg.inv(jacobian(q, arm))
    return np.swapaxes(j_inv, -1, -2) @ np.asarray(matrix_q, dtype=float) @ j_inv


# ----------------------------------------------------------------------------- external force


def as_matrix(value: float | Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    """A 2x2 matrix from a scalar (isotropic), a diagonal of 2, or a 2x2."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        return float(a) * np.eye(2)
    if a.shape == (2,):
        return np.diag(a)
    if a.shape == (2, 2):
        return a
    raise ValueError(f"{name} must be a scalar, a diagonal of 2 or a 2x2 matrix, got shape {a.shape}")


@dataclass(frozen=True, eq=False)
class Interaction:
    """How the rig's force on the hand, u_ext, follows from the recording.

    ``source="admittance"``: eq. (4.12) with eq. (3.40) (needs ``M_adm``, ``D_adm``);
    ``source="measured"``: u_ext = -u_int - M_handle x'' from the force sensor, the
    unperturbed force held at its value at the segment's start (open loop, static task);
    ``source="sensor"``: u_ext from the sensor as "measured", the unperturbed force its
    value at the start plus the increments of the rendered admittance M_adm x*'' + D_adm x*'
    (closed loop, dynamic task; needs ``M_adm``, ``D_adm``). This is what
    :func:`hicdev.analysis.report.analyze_sessions` uses for the dynamic task: a real loop
    renders the admittance a few ms behind the force (sensor filter, one cycle, the
    drives), and eq. (4.12) on the measured kinematics turns that lag of a 40 N
    perturbation rising at ~3.6 N/ms into errors of several newtons; the increments of
    the slow unperturbed force over 115 ms hardly feel it.
    ``force_lag_s``: how long the sensor's samples lag the positions (its filter's time
    constant, for instance); the force is read that much later, interpolated.
    Matrices may be given as scalars, diagonals or 2x2 (kg, N s/m).
    """

    M_handle: np.ndarray | float
    M_adm: np.ndarray | float | None = None
    D_adm: np.ndarray | float | None = None
    source: ForceSource = "admittance"
    force_lag_s: float = 0.0

    def __post_init__(self) -> None:
        if self.source not in ("admittance", "measured", "sensor"):
            raise ValueError(f"Interaction.source must be 'admittance', 'measured' or 'sensor', got {self.source!r}")
        if not (0.0 <= self.force_lag_s < 0.1):
            raise ValueError(f"Interaction.force_lag_s must be in [0, 0.1) s, got {self.force_lag_s!r}")
        object.__setattr__(self, "M_handle", as_matrix(self.M_handle, "M_handle"))
        if self.source in ("admittance", "sensor"):
            if self.M_adm is None or self.D_adm is None:
                raise ValueError(f"Interaction: source {self.source!r} needs M_adm and D_adm")
        for name in ("M_adm", "D_adm"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, as_matrix(value, name))

    def external_force(
        self, xd: np.ndarray, xdd: np.ndarray, u_pert: np.ndarray | None, u_int: np.ndarray | None
    ) -> np.ndarray:
        """u_ext (n, 2) of a recorded trial."""
        handle = xdd @ self.M_handle.T
        if self.source == "admittance":
            u_adm = xdd @ self.M_adm.T + xd @ self.D_adm.T  # eq. (3.40)
            pert = np.zeros_like(xd) if u_pert is None else u_pert
            return pert - u_adm - handle  # eq. (4.12)
        if u_int is None:
            raise ValueError(f"Interaction: source {self.source!r} needs the measured interaction force u_int "
                             "of every trial")
        return -u_int - handle

    def unperturbed_force(self, xd_star: np.ndarray, xdd_star: np.ndarray, u_int_segment: np.ndarray | None) -> np.ndarray:
        """Estimated unperturbed u_ext* over a segment that starts where the trials still coincide.

        (The onset, or half an SG window before it: :func:`fji_unperturbed`.)
        """
        if self.source == "admittance":
            return self.external_force(xd_star, xdd_star, None, None)
        if u_int_segment is None:
            raise ValueError(f"Interaction: source {self.source!r} needs the measured interaction force u_int")
        if self.source == "measured":
            # Open loop there is no model of the hand's force: it is held at its start value.
            return -u_int_segment[:1] - xdd_star @ self.M_handle.T
        at_start = -u_int_segment[:1] - xdd_star[:1] @ self.M_handle.T
        rendered = xdd_star @ self.M_adm.T + xd_star @ self.D_adm.T
        return at_start - (rendered - rendered[:1])

    def aligned_force(self, t: np.ndarray, u_int: np.ndarray) -> np.ndarray:
        """The sensor force moved ``force_lag_s`` earlier, onto the positions' time base."""
        if self.force_lag_s == 0.0:
            return u_int
        ts = t + self.force_lag_s
        return np.column_stack([np.interp(ts, t, u_int[:, i]) for i in range(u_int.shape[1])])


# ----------------------------------------------------------------------------- trials


def _as_samples(value: np.ndarray | None, n: int, name: str, trial_name: str) -> np.ndarray | None:
    if value is None:
        return None
    a = np.asarray(value, dtype=float)
    if a.shape != (n, 2):
        raise ValueError(f"{trial_name}: {name} must have shape ({n}, 2) like x, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{trial_name}: {name} contains NaN or infinite values")
    return a


@dataclass(frozen=True, eq=False)
class Trial:
    """One recorded trial (see the module docstring for units and frames)."""

    t: np.ndarray
    x: np.ndarray
    perturbed: bool
    onset: int | None = None
    u_pert: np.ndarray | None = None
    u_int: np.ndarray | None = None
    twin: Trial | None = None
    group: int = 0
    name: str = "trial"
    context: int = 0

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"{self.name}: t must be a 1-D array of at least 2 samples, got shape {t.shape}")
        n = t.size
        if not (isinstance(self.context, int) and 0 <= 2 * self.context < n - 1):
            raise ValueError(f"{self.name}: context {self.context!r} must be an int >= 0 leaving samples between")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "x", _as_samples(self.x, n, "x", self.name))
        object.__setattr__(self, "u_pert", _as_samples(self.u_pert, n, "u_pert", self.name))
        object.__setattr__(self, "u_int", _as_samples(self.u_int, n, "u_int", self.name))
        if self.perturbed and self.onset is None:
            raise ValueError(f"{self.name}: a perturbed trial needs the onset sample index")
        if self.onset is not None and not self.context <= int(self.onset) < n - self.context:
            raise ValueError(f"{self.name}: onset {self.onset} lies outside the trial's samples "
                             f"[{self.context}, {n - self.context})")
        if self.twin is not None and self.twin.x.shape != self.x.shape:
            raise ValueError(f"{self.name}: the unperturbed twin has {self.twin.x.shape[0]} samples, the trial {n}")

    @property
    def n(self) -> int:
        return self.t.size

    @property
    def core(self) -> slice:
        """The trial proper: without the ``context`` samples at either end."""
        return slice(self.context, self.t.size - self.context)


def sample_rate(trials: Sequence[Trial]) -> float:
    """The common uniform sample rate [Hz] of the trials; refuses jittered or mixed rates."""
    if len(trials) == 0:
        raise ValueError("no trials given")
    rate = None
    for trial in trials:
        dt = np.diff(trial.t)
        step = float(np.median(dt))
        if step <= 0 or np.max(np.abs(dt - step)) > 1e-3 * step:
            raise ValueError(f"{trial.name}: samples are not uniformly spaced (resample to a fixed rate first)")
        if rate is None:
            rate = 1.0 / step
        elif abs(1.0 / step - rate) > 1e-6 * rate:
            raise ValueError(f"{trial.name}: sample rate {1.0 / step:.6g} Hz differs from the session's {rate:.6g} Hz")
    return rate


@dataclass(frozen=True, eq=False)
class TrialSignals:
    """Savitzky-Golay kinematics and the external force of one trial, (n, 2) each."""

    x: np.ndarray
    xd: np.ndarray
    xdd: np.ndarray
    jerk: np.ndarray
    u_ext: np.ndarray
    u_int: np.ndarray | None
    core: slice = field(default_factory=lambda: slice(None))  # Trial.core; outside it SG context only


def trial_signals(
    trial: Trial,
    fs: float,
    interaction: Interaction,
    sg_cutoff_hz: float = SG_CUTOFF_HZ,
    sg_order: int = SG_ORDER,
) -> TrialSignals:
    """Filtered kinematics (x, x', x'', x''') and u_ext of a trial."""
    if interaction.source == "measured" and trial.u_int is None:
        raise ValueError(f"{trial.name}: the external force from the sensor needs u_int (the measured force)")
    x, xd, xdd, jerk = savgol_kinematics(trial.x, fs, sg_cutoff_hz, sg_order)
    # Forces pass the same filter as the kinematics so that eq. (4.12) combines
    # signals of one bandwidth.
    raw_int = None if trial.u_int is None else interaction.aligned_force(trial.t, trial.u_int)
    u_int, u_pert = (
        None if f is None else savgol_kinematics(f, fs, sg_cutoff_hz, sg_order, n_derivatives=0)[0]
        for f in (raw_int, trial.u_pert)
    )
    u_ext = interaction.external_force(xd, xdd, u_pert, u_int)
    return TrialSignals(x, xd, xdd, jerk, u_ext, u_int, trial.core)


# ----------------------------------------------------------------------------- ESD and cut-offs


def energy_spectral_density(jerk: np.ndarray, fs: float, n_fft: int) -> np.ndarray:
    """psi(f) = |integral exp(-2 pi i f t) jerk(t) dt|^2 (eq. 4.11) at rfft bins, (n_fft//2+1, 2)."""
    spectrum = sfft.rfft(np.asarray(jerk, dtype=float), n=n_fft, axis=0) / fs
    return np.abs(spectrum) ** 2


@dataclass(frozen=True, eq=False)
class JerkESD:
    """Averaged ESDs of the jerks: frequencies (m,), psi_up and psi_p (m, 2)."""

    freqs: np.ndarray
    psi_up: np.ndarray
    psi_p: np.ndarray

    @property
    def psi_fb(self) -> np.ndarray:
        """ESD of the feedback behaviour, psi_P - psi_UP."""
        return self.psi_p - self.psi_up


def jerk_esd(
    unperturbed: Sequence[np.ndarray], perturbed: Sequence[np.ndarray], fs: float, df_hz: float = 0.05
) -> JerkESD:
    """Average ESDs of unperturbed and perturbed jerks, all zero-padded to one length.

    Padding to at least fs/df_hz samples puts the bins ``df_hz`` apart, fine enough to
    place a ~2 Hz cut-off although one trial lasts only a few seconds.
    """
    if len(unperturbed) == 0 or len(perturbed) == 0:
        raise ValueError(
            f"jerk_esd: needs unperturbed and perturbed trials, got {len(unperturbed)} and {len(perturbed)}"
        )
    longest = max(j.shape[0] for j in (*unperturbed, *perturbed))
    n_fft = sfft.next_fast_len(max(longest, int(np.ceil(fs / df_hz))), real=True)
    psi_up = np.mean([energy_spectral_density(j, fs, n_fft) for j in unperturbed], axis=0)
    psi_p = np.mean([energy_spectral_density(j, fs, n_fft) for j in perturbed], axis=0)
    return JerkESD(sfft.rfftfreq(n_fft, 1.0 / fs), psi_up, psi_p)


def esd_cutoffs(esd: JerkESD, f_min_hz: float = 0.2, f_max_hz: float = 100.0) -> np.ndarray:
    """Per axis, the frequency [Hz] where psi_FB rises above psi_UP (section 4.3.1).

    Searched in [f_min_hz, f_max_hz]: the band in which psi_FB > psi_UP that contains the
    peak of psi_FB is followed down to its lower edge, and the crossing is interpolated
    between bins. Following the band down from the feedback peak ignores the isolated
    low-frequency bins where both ESDs are near zero and their difference is noise.
    """
    cutoffs = np.empty(2)
    band = (esd.freqs >= f_min_hz) & (esd.freqs <= f_max_hz)
    idx = np.flatnonzero(band)
    if idx.size < 2:
        raise ValueError(f"esd_cutoffs: fewer than 2 frequency bins in [{f_min_hz}, {f_max_hz}] Hz")
    for axis in range(2):
        margin = esd.psi_fb[idx, axis] - esd.psi_up[idx, axis]
        k = int(np.argmax(esd.psi_fb[idx, axis]))
        if margin[k] <= 0:
            raise ValueError(
                f"esd_cutoffs: on axis x{axis + 1} the feedback ESD never exceeds the unperturbed ESD "
                f"in [{f_min_hz}, {f_max_hz}] Hz; are the perturbed and unperturbed trials swapped?"
            )
        while k > 0 and margin[k - 1] > 0:
            k -= 1
        if k == 0:
            cutoffs[axis] = esd.freqs[idx[0]]
            continue
        f0, f1 = esd.freqs[idx[k - 1]], esd.freqs[idx[k]]
        cutoffs[axis] = f0 + (f1 - f0) * (-margin[k - 1]) / (margin[k] - margin[k - 1])
    return cutoffs


# ----------------------------------------------------------------------------- isolation


def sg_lead(fs: float, sg_cutoff_hz: float = SG_CUTOFF_HZ, sg_order: int = SG_ORDER) -> int:
    """Half the Savitzky-Golay window: how far before the onset filtered trials part."""
    return savgol_window(float(fs), float(sg_cutoff_hz), int(sg_order)) // 2


@dataclass(frozen=True, eq=False)
class CartesianSegment:
    """Kinematics and external force over an interval that starts at the onset, (h, 2) each."""

    x: np.ndarray
    xd: np.ndarray
    xdd: np.ndarray
    u_ext: np.ndarray

    def minus(self, other: CartesianSegment) -> CartesianSegment:
        return CartesianSegment(self.x - other.x, self.xd - other.xd, self.xdd - other.xdd, self.u_ext - other.u_ext)


def segment(signals: TrialSignals, onset: int, n_samples: int) -> CartesianSegment:
    """The measured segment [onset, onset + n_samples) of a trial."""
    if onset + n_samples > signals.x.shape[0]:
        raise ValueError(
            f"segment: the trial has {signals.x.shape[0] - onset} samples after the onset, "
            f"the estimation interval needs {n_samples}"
        )
    sl = slice(onset, onset + n_samples)
    return CartesianSegment(signals.x[sl], signals.xd[sl], signals.xdd[sl], signals.u_ext[sl])


def fji_unperturbed(
    signals: TrialSignals,
    onset: int,
    n_samples: int,
    cutoff_hz: Sequence[float],
    fs: float,
    interaction: Interaction,
    lead: int = 0,
) -> CartesianSegment:
    """Estimated unperturbed kinematics and force of a perturbed trial (Fig. 4.1).

    The variational jerk is the high-passed jerk; its integrals from zero initial
    conditions are taken as the high-passed Savitzky-Golay acceleration and velocity
    (the filter commutes with differentiation), less their values at the start,
    and the position as the integral of that velocity (:func:`variational_from_highpass`).

    ``lead``: the integration starts this many samples before the onset. The
    Savitzky-Golay kinematics are centred windows, so the filtered perturbed and
    unperturbed trials part half a window before the onset, not at it; zero initial
    conditions hold there (:func:`sg_lead`).
    """
    dxdd, dxd, dx = variational_from_highpass(signals, onset, n_samples, cutoff_hz, fs, lead, keep_lead=True)
    lead = dx.shape[0] - n_samples  # as far as the trial proper allows
    # from t0 = onset - lead, where the filtered trials still coincide: the unperturbed
    # force is anchored to the measured one there, not at the onset
    meas = segment(signals, onset - lead, n_samples + lead)
    xd_star, xdd_star = meas.xd - dxd, meas.xdd - dxdd
    u_int_seg = None if signals.u_int is None else signals.u_int[onset - lead : onset + n_samples]
    u_star = interaction.unperturbed_force(xd_star, xdd_star, u_int_seg)
    return CartesianSegment((meas.x - dx)[lead:], xd_star[lead:], xdd_star[lead:], u_star[lead:])


def variational_from_highpass(
    signals: TrialSignals, onset: int, n_samples: int, cutoff_hz: Sequence[float], fs: float, lead: int = 0,
    keep_lead: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Variational (acceleration, velocity, position) over ``n_samples`` from the onset
    (``keep_lead``: from ``lead`` samples before it).

    In continuous time the integral of the high-passed jerk from t0 is HP(x'')(t) -
    HP(x'')(t0), and so on one order down. The Savitzky-Golay derivatives are not exact
    integrals of one another: the trapezoidal integral of the SG jerk misses the SG
    acceleration by ~0.07 m/s^2 during a 40 N perturbation (0.35 N through a 5 kg
    admittance, as much as the stiffness force within 115 ms). So the filter runs on the
    SG acceleration and velocity themselves, anchored to zero at t0 = onset - lead; the
    position integrates that velocity. Without the lead the variational velocity and
    acceleration the centred SG windows already show at the onset are lost (7 % of dx on
    the emulated chapter-4 sessions).
    """
    first, stop, _ = signals.core.indices(signals.x.shape[0])
    lead = min(lead, onset - first)
    t0, end = onset - lead, onset + n_samples
    if end > stop:
        raise ValueError(f"only {stop - onset} samples after the onset, {n_samples} needed")
    # on the trial proper: the Savitzky-Golay edges outside it would ring through the filter
    ha = highpass_zero_phase(signals.xdd[first:stop], cutoff_hz, fs)[t0 - first:end - first]
    hv = highpass_zero_phase(signals.xd[first:stop], cutoff_hz, fs)[t0 - first:end - first]
    tau = (np.arange(end - t0) / fs)[:, None]
    dxdd = ha - ha[:1]
    dxd = hv - hv[:1] - tau * ha[:1]
    dx = np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 / fs * (dxd[1:] + dxd[:-1]), axis=0)])
    if keep_lead:
        return dxdd, dxd, dx
    return dxdd[lead:], dxd[lead:], dx[lead:]


@dataclass(frozen=True, eq=False)
class Variational:
    """Variational dynamics of one perturbed trial over [0, T_est], (h, 2) each.

    Cartesian deviations dx, dxd, dxdd, du_ext; joint states of the perturbed (q, qd, qdd)
    and unperturbed (q_star, qd_star, qdd_star) movements and the variational external
    torque dtau_ext = J(q)^T u_ext - J(q*)^T u_ext*.
    """

    dx: np.ndarray
    dxd: np.ndarray
    dxdd: np.ndarray
    du_ext: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    q_star: np.ndarray
    qd_star: np.ndarray
    qdd_star: np.ndarray
    dtau_ext: np.ndarray

    @property
    def dq(self) -> np.ndarray:
        return self.q - self.q_star

    @property
    def dqd(self) -> np.ndarray:
        return self.qd - self.qd_star


def variational_dynamics(measured: CartesianSegment, unperturbed: CartesianSegment, arm: ArmGeometry) -> Variational:
    """Cartesian and joint-space variational dynamics from a measured and an unperturbed segment."""
    q, qd, qdd = joint_kinematics(measured.x, measured.xd, measured.xdd, arm)
    qs, qds, qdds = joint_kinematics(unperturbed.x, unperturbed.xd, unperturbed.xdd, arm)
    dtau = joint_torques(q, measured.u_ext, arm) - joint_torques(qs, unperturbed.u_ext, arm)
    d = measured.minus(unperturbed)
    return Variational(d.x, d.xd, d.xdd, d.u_ext, q, qd, qdd, qs, qds, qdds, dtau)
