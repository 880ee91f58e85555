"""Impedance estimation of chapter 4 (section 4.4) and the session analyses built on it.

Estimation model (4.10), per sample of the interval [0, T_est] after the onset::

    dtau_ext = dY pi + D_q dq' + K_q dq,     dY = Y(q, q', q'') - Y(q*, q'*, q''*)  (4.9)

Linear least squares (4.15)-(4.23): p = [pi1..3, D11, D12, D21, D22, K11, K12, K21, K22]
(row-major matrices); each sample contributes the two rows X = d(...)/dp (4.19) of the
regression matrix A and two entries dtau_ext of the output vector r (4.17)-(4.18);
p = (A^T A)^-1 A^T r (4.20) (solved by lstsq). With pi estimated beforehand, the dynamic
problem keeps the 8 impedance parameters and r = dtau_ext - dY pi (4.21)-(4.23).

Non-linear least squares (4.24)-(4.27): K = L L^T with L = [[L11, 0], [L21, L22]] (the
thesis' "L12" is this off-diagonal element), which makes K symmetric and, with L11, L22
bounded away from zero, positive definite; solved by ``scipy.optimize.least_squares``
(trust region reflective, analytic Jacobian) from the linear solution projected onto
the positive definite matrices.

Many trials are pooled through their normal equations (G = A^T A, b = A^T r, c = r^T r),
summed over the trials of a data set; the non-linear problem is then solved on a square
root of G, ||A theta - r||^2 = ||R theta - z||^2 + const, the same minimiser as stacking
every sample (:func:`nonlinear_least_squares` does that, for reference) at a fraction
of the cost.

Sessions
--------
:func:`analyze_static` (section 4.5.2, static task): pi (and one D_q, K_q, optionally one
per posture) from all trials, T_est = 400 ms. :func:`analyze_dynamic` (dynamic task):
cut-offs from the jerk ESDs, then D_q and K_q with pi fixed, T_est = 115 ms, for every
window of 20 consecutive perturbed trials moved trial by trial (41 windows for 60
perturbed trials); the estimate is the mean over windows. Each analysis runs FJI and the
baselines GOM and ERD; given ground truth (twins, true pi/D/K) it adds the NRMSEs of the
variational dynamics averaged over [0, T_est] (Remark 4.7), the NAEs of the estimates
and the RSS/AIC/BIC of the variational torques (eqs. 4.28-4.31).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from . import metrics
from .baselines import erd_unperturbed, gom_unperturbed
from .filters import SG_CUTOFF_HZ, SG_ORDER
from .fji import (
    ArmGeometry,
    CartesianSegment,
    Interaction,
    JerkESD,
    Trial,
    TrialSignals,
    Variational,
    as_arm,
    esd_cutoffs,
    fji_unperturbed,
    jerk_esd,
    sample_rate,
    segment,
    sg_lead,
    trial_signals,
    variational_dynamics,
)
from .regressor import base_regressor

N_PARAMS = 11  # eq. (4.15)
METHODS = ("FJI", "GOM", "ERD")
NRMSE_KEYS = {"dx": "dx", "dv": "dxd", "da": "dxdd", "du": "du_ext"}
_L_DIAG_MIN = 1e-9  # lower bound of L11, L22: keeps K = L L^T strictly positive definite


# ----------------------------------------------------------------------------- regression


def design_matrix(var: Variational) -> np.ndarray:
    """Independent variable matrices X (4.19) of every sample, shape (h, 2, 11)."""
    dy = base_regressor(var.q, var.qd, var.qdd) - base_regressor(var.q_star, var.qd_star, var.qdd_star)
    h = dy.shape[0]
    x = np.zeros((h, 2, N_PARAMS))
    x[:, :, 0:3] = dy
    for i in range(2):  # row i of D dq' and K dq: D_ij multiplies dq'_j
        x[:, i, 3 + 2 * i : 5 + 2 * i] = var.dqd
        x[:, i, 7 + 2 * i : 9 + 2 * i] = var.dq
    return x


def regression_problem(variationals: Sequence[Variational]) -> tuple[np.ndarray, np.ndarray]:
    """Regression matrix A (4.17) and output vector r (4.18) stacked over trials and samples."""
    if len(variationals) == 0:
        raise ValueError("regression_problem: no trials given")
    a = np.concatenate([design_matrix(v).reshape(-1, N_PARAMS) for v in variationals])
    r = np.concatenate([v.dtau_ext.reshape(-1) for v in variationals])
    return a, r


def linear_least_squares(a: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Least-squares solution of A p = r (eq. 4.20)."""
    return np.linalg.lstsq(a, r, rcond=None)[0]


@dataclass(frozen=True, eq=False)
class NormalEquations:
    """G = A^T A, b = A^T r, c = r^T r and the number of rows of a data set."""

    G: np.ndarray
    b: np.ndarray
    c: float
    n_rows: int

    @classmethod
    def from_problem(cls, a: np.ndarray, r: np.ndarray) -> NormalEquations:
        return cls(a.T @ a, a.T @ r, float(r @ r), a.shape[0])

    @classmethod
    def from_variational(cls, var: Variational) -> NormalEquations:
        return cls.from_problem(design_matrix(var).reshape(-1, N_PARAMS), var.dtau_ext.reshape(-1))

    @classmethod
    def total(cls, parts: Sequence[NormalEquations]) -> NormalEquations:
        if len(parts) == 0:
            raise ValueError("NormalEquations.total: no data sets given")
        return cls(
            sum(p.G for p in parts), sum(p.b for p in parts), float(sum(p.c for p in parts)), sum(p.n_rows for p in parts)
        )

    def with_pi(self, pi: np.ndarray) -> NormalEquations:
        """The 8-parameter problem of D and K with pi fixed (4.21)-(4.23)."""
        pi = _vector3(pi, "pi")
        g_pp, g_pk = self.G[:3, :3], self.G[:3, 3:]
        return NormalEquations(
            self.G[3:, 3:], self.b[3:] - g_pk.T @ pi, float(self.c - 2 * pi @ self.b[:3] + pi @ g_pp @ pi), self.n_rows
        )

    def residual_ss(self, theta: np.ndarray) -> float:
        """Sum of squared residuals ||A theta - r||^2."""
        return float(max(theta @ self.G @ theta - 2.0 * theta @ self.b + self.c, 0.0))


def _square_root(ne: NormalEquations) -> tuple[np.ndarray, np.ndarray]:
    """R, z with ||A theta - r||^2 = ||R theta - z||^2 + const, from column-scaled G."""
    scale = np.sqrt(np.diag(ne.G))
    scale[scale == 0] = 1.0
    w, v = np.linalg.eigh(ne.G / np.outer(scale, scale))
    keep = w > 1e-13 * w.max()
    root = np.sqrt(w[keep])
    r_mat = (root[:, None] * v[:, keep].T) * scale[None, :]
    z = (v[:, keep].T @ (ne.b / scale)) / root
    return r_mat, z


# ----------------------------------------------------------------------------- fits


@dataclass(frozen=True, eq=False)
class ImpedanceFit:
    """Estimated base inertial parameters pi (3,), damping D and stiffness K.

    D and K are (2, 2), or (n_groups, 2, 2) when the static fit has one pair per posture.
    ``ssr`` is the sum of squared torque residuals over ``n_rows`` rows (2 per sample).
    """

    pi: np.ndarray
    D: np.ndarray
    K: np.ndarray
    ssr: float
    n_rows: int
    n_params: int
    method: str


def _theta_from_nl(p: np.ndarray, has_pi: bool, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear parameters theta and d theta / d p for p = [pi?, (D(4), L11, L21, L22) per group]."""
    n_pi = 3 if has_pi else 0
    theta = np.empty(n_pi + 8 * n_groups)
    jac = np.zeros((theta.size, p.size))
    theta[:n_pi] = p[:n_pi]
    jac[:n_pi, :n_pi] = np.eye(n_pi)
    for g in range(n_groups):
        pg, tg = n_pi + 7 * g, n_pi + 8 * g
        l11, l21, l22 = p[pg + 4 : pg + 7]
        theta[tg : tg + 4] = p[pg : pg + 4]
        jac[tg : tg + 4, pg : pg + 4] = np.eye(4)
        theta[tg + 4 : tg + 8] = [l11 * l11, l11 * l21, l11 * l21, l21 * l21 + l22 * l22]
        jac[tg + 4 : tg + 8, pg + 4 : pg + 7] = [
            [2 * l11, 0.0, 0.0],
            [l21, l11, 0.0],
            [l21, l11, 0.0],
            [0.0, 2 * l21, 2 * l22],
        ]
    return theta, jac


def _nl_start(theta_lin: np.ndarray, has_pi: bool, n_groups: int) -> np.ndarray:
    """Non-linear parameters from a linear solution: K symmetrised and made positive definite."""
    n_pi = 3 if has_pi else 0
    p = list(theta_lin[:n_pi])
    for g in range(n_groups):
        tg = n_pi + 8 * g
        k = theta_lin[tg + 4 : tg + 8].reshape(2, 2)
        w, v = np.linalg.eigh(0.5 * (k + k.T))
        w = np.maximum(w, max(1e-6 * np.abs(w).max(), 1e-6))
        chol = np.linalg.cholesky((v * w) @ v.T)
        p += list(theta_lin[tg : tg + 4]) + [chol[0, 0], chol[1, 0], chol[1, 1]]
    return np.array(p)


def _solve_nl(r_mat: np.ndarray, z: np.ndarray, has_pi: bool, n_groups: int) -> np.ndarray:
    """argmin_p ||R theta(p) - z||^2 with K = L L^T per group; returns theta."""
    theta_lin = np.linalg.lstsq(r_mat, z, rcond=None)[0]
    p0 = _nl_start(theta_lin, has_pi, n_groups)
    lower = np.full(p0.size, -np.inf)
    n_pi = 3 if has_pi else 0
    for g in range(n_groups):
        lower[n_pi + 7 * g + 4] = lower[n_pi + 7 * g + 6] = _L_DIAG_MIN
    p0 = np.maximum(p0, lower + 1e-12)

    def residual(p: np.ndarray) -> np.ndarray:
        return r_mat @ _theta_from_nl(p, has_pi, n_groups)[0] - z

    def jacobian(p: np.ndarray) -> np.ndarray:
        return r_mat @ _theta_from_nl(p, has_pi, n_groups)[1]

    sol = optimize.least_squares(
        residual, p0, jac=jacobian, bounds=(lower, np.inf), method="trf", x_scale="jac",
        ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=500,
    )
    return _theta_from_nl(sol.x, has_pi, n_groups)[0]


def _fit_from_theta(
    theta: np.ndarray, pi: np.ndarray | None, n_groups: int, ne: NormalEquations, nonlinear: bool
) -> ImpedanceFit:
    n_pi = 0 if pi is not None else 3
    est_pi = pi if pi is not None else theta[:3]
    dk = theta[n_pi:].reshape(n_groups, 8)
    d, k = dk[:, :4].reshape(-1, 2, 2), dk[:, 4:].reshape(-1, 2, 2)
    if n_groups == 1:
        d, k = d[0], k[0]
    n_params = n_pi + (7 if nonlinear else 8) * n_groups
    return ImpedanceFit(np.array(est_pi, dtype=float), d, k, ne.residual_ss(theta), ne.n_rows, n_params,
                        "nonlinear" if nonlinear else "linear")


def fit_impedance(ne: NormalEquations, pi: np.ndarray | None = None, nonlinear: bool = True) -> ImpedanceFit:
    """Fit pi, D, K (static, pi None) or D, K with pi fixed (dynamic) to pooled normal equations.

    ``nonlinear`` selects eqs. (4.24)-(4.27) (K = L L^T) over eqs. (4.15)-(4.23).
    """
    if pi is not None:
        pi = _vector3(pi, "pi")
        ne = ne.with_pi(pi)
    r_mat, z = _square_root(ne)
    if nonlinear:
        theta = _solve_nl(r_mat, z, pi is None, 1)
    else:
        theta = np.linalg.lstsq(r_mat, z, rcond=None)[0]
    return _fit_from_theta(theta, pi, 1, ne, nonlinear)


def nonlinear_least_squares(a: np.ndarray, r: np.ndarray, pi: np.ndarray | None = None) -> ImpedanceFit:
    """Eqs. (4.26)/(4.27) on the stacked samples themselves (reference for :func:`fit_impedance`)."""
    ne = NormalEquations.from_problem(a, r)
    if pi is not None:
        pi = _vector3(pi, "pi")
        r, a = r - a[:, :3] @ pi, a[:, 3:]
        ne = ne.with_pi(pi)
    theta = _solve_nl(a, r, pi is None, 1)
    return _fit_from_theta(theta, pi, 1, ne, True)


def _grouped(parts: Sequence[NormalEquations], groups: Sequence[int]) -> tuple[NormalEquations, int]:
    """Normal equations with shared pi and one (D, K) per group label."""
    labels = sorted(set(groups))
    size = 3 + 8 * len(labels)
    g_all, b_all, c_all, rows = np.zeros((size, size)), np.zeros(size), 0.0, 0
    for part, label in zip(parts, groups):
        g = labels.index(label)
        idx = np.r_[0:3, 3 + 8 * g : 11 + 8 * g]
        g_all[np.ix_(idx, idx)] += part.G
        b_all[idx] += part.b
        c_all += part.c
        rows += part.n_rows
    return NormalEquations(g_all, b_all, c_all, rows), len(labels)


def fit_grouped(
    parts: Sequence[NormalEquations], groups: Sequence[int], nonlinear: bool = True
) -> ImpedanceFit:
    """Static fit with pi shared by all trials and one D, K per group (e.g. posture)."""
    ne, n_groups = _grouped(parts, groups)
    r_mat, z = _square_root(ne)
    theta = _solve_nl(r_mat, z, True, n_groups) if nonlinear else np.linalg.lstsq(r_mat, z, rcond=None)[0]
    return _fit_from_theta(theta, None, n_groups, ne, nonlinear)


# ----------------------------------------------------------------------------- sessions


@dataclass(frozen=True, eq=False)
class MethodResult:
    """Results of one way of estimating the unperturbed dynamics (FJI, GOM or ERD).

    ``fits``: one fit (static) or one per window (dynamic); ``D_q``, ``K_q``: their mean,
    ``D_sd``, ``K_sd``: the SD over windows (zero for a single fit). With ground truth:
    ``nrmse_percent`` {dx, dv, da, du: (mean, sd) over trials of the NRMSE averaged over
    [0, T_est]}, ``nae_percent`` {pi: (3,), D: (mean 2x2, sd 2x2), K: ...}, ``rss``,
    ``aic``, ``bic`` of the variational torques (means over windows).
    """

    name: str
    fits: list[ImpedanceFit]
    pi: np.ndarray
    D_q: np.ndarray
    K_q: np.ndarray
    D_sd: np.ndarray
    K_sd: np.ndarray
    variational: list[Variational]
    nrmse_percent: dict[str, tuple[float, float]] | None = None
    nae_percent: dict[str, object] | None = None
    rss: float | None = None
    aic: float | None = None
    bic: float | None = None


@dataclass(frozen=True, eq=False)
class SessionResult:
    """One analysed session: cut-offs [Hz] (per axis), the jerk ESDs and a result per method."""

    cutoff_hz: np.ndarray | None
    esd: JerkESD | None
    methods: dict[str, MethodResult]
    T_est: float
    fs: float
    n_trials: int
    n_perturbed: int
    arm: ArmGeometry
    #: true variational dynamics per perturbed trial (perturbed minus twin), when there are twins
    truth: list[Variational] | None = None

    @property
    def primary(self) -> MethodResult:
        return self.methods["FJI"] if "FJI" in self.methods else next(iter(self.methods.values()))


class StaticResult(SessionResult):
    """Static task: ``pi`` is the primary (FJI) estimate to pass to :func:`analyze_dynamic`."""

    @property
    def pi(self) -> np.ndarray:
        return self.primary.pi

    def pi_by_method(self) -> dict[str, np.ndarray]:
        return {name: m.pi for name, m in self.methods.items()}


class DynamicResult(SessionResult):
    """Dynamic task: ``D_q``, ``K_q`` are the primary (FJI) means over windows."""

    @property
    def D_q(self) -> np.ndarray:
        return self.primary.D_q

    @property
    def K_q(self) -> np.ndarray:
        return self.primary.K_q


@dataclass(frozen=True)
class _Context:
    fs: float
    n_samples: int
    interaction: Interaction
    arm: ArmGeometry
    cutoff_hz: np.ndarray | None
    lead: int = 0  # FJI integrates from this many samples before the onset (fji.sg_lead)


def _check_methods(methods: Sequence[str]) -> tuple[str, ...]:
    methods = tuple(methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ValueError(f"methods must be a non-empty subset of {METHODS}, got {methods}")
    return methods


def _prepare(
    trials: Sequence[Trial], interaction: Interaction, sg_cutoff_hz: float, sg_order: int
) -> tuple[float, list[TrialSignals]]:
    fs = sample_rate(trials)
    return fs, [trial_signals(t, fs, interaction, sg_cutoff_hz, sg_order) for t in trials]


def _n_samples(T_est: float, fs: float) -> int:
    if not T_est > 0:
        raise ValueError(f"T_est must be positive, got {T_est!r} s")
    return int(round(T_est * fs)) + 1  # the closed interval [0, T_est]


def _variationals(
    method: str, perturbed: Sequence[Trial], signals: Sequence[TrialSignals], ctx: _Context
) -> list[Variational]:
    measured = [segment(s, t.onset, ctx.n_samples) for t, s in zip(perturbed, signals)]
    if method == "FJI":
        if ctx.cutoff_hz is None:
            raise ValueError("FJI needs high-pass cut-offs: give cutoff_hz or trials to compute them from")
        stars = [
            fji_unperturbed(s, t.onset, ctx.n_samples, ctx.cutoff_hz, ctx.fs, ctx.interaction, ctx.lead)
            for t, s in zip(perturbed, signals)
        ]
    elif method == "GOM":
        stars = gom_unperturbed(measured)
    else:
        stars = [erd_unperturbed(m) for m in measured]
    return [variational_dynamics(m, s, ctx.arm) for m, s in zip(measured, stars)]


def _truth_variationals(
    perturbed: Sequence[Trial], signals: Sequence[TrialSignals], ctx: _Context, sg_cutoff_hz: float, sg_order: int
) -> list[Variational] | None:
    if not all(t.twin is not None for t in perturbed):
        return None
    out = []
    for trial, sig in zip(perturbed, signals):
        twin_sig = trial_signals(trial.twin, ctx.fs, ctx.interaction, sg_cutoff_hz, sg_order)
        star: CartesianSegment = segment(twin_sig, trial.onset, ctx.n_samples)
        out.append(variational_dynamics(segment(sig, trial.onset, ctx.n_samples), star, ctx.arm))
    return out


def _nrmse_percent(estimated: Sequence[Variational], truth: Sequence[Variational]) -> dict[str, tuple[float, float]]:
    out = {}
    for key, attr in NRMSE_KEYS.items():
        values = 100.0 * np.array([metrics.mean_nrmse(getattr(t, attr), getattr(e, attr)) for e, t in zip(estimated, truth)])
        out[key] = (float(values.mean()), float(values.std()))
    return out


def _truth_matrices(value: np.ndarray | None, n_perturbed: int, name: str) -> np.ndarray | None:
    if value is None:
        return None
    a = np.asarray(value, dtype=float)
    if a.shape == (2, 2):
        return np.broadcast_to(a, (n_perturbed, 2, 2))
    if a.shape == (n_perturbed, 2, 2):
        return a
    raise ValueError(f"{name}: the true matrix must be 2x2 or one 2x2 per perturbed trial ({n_perturbed}), got {a.shape}")


def _sessions_common(
    trials: Sequence[Trial],
    arm_lengths: ArmGeometry | Sequence[float],
    interaction: Interaction,
    T_est: float,
    sg_cutoff_hz: float,
    sg_order: int,
) -> tuple[float, list[TrialSignals], list[int], ArmGeometry, int]:
    if len(trials) == 0:
        raise ValueError("no trials given")
    perturbed_idx = [i for i, t in enumerate(trials) if t.perturbed]
    if not perturbed_idx:
        raise ValueError("the session has no perturbed trials")
    fs, signals = _prepare(trials, interaction, sg_cutoff_hz, sg_order)
    return fs, signals, perturbed_idx, as_arm(arm_lengths), _n_samples(T_est, fs)


def analyze_static(
    trials: Sequence[Trial],
    arm_lengths: ArmGeometry | Sequence[float],
    M_handle: float | np.ndarray,
    *,
    M_adm: float | np.ndarray | None = None,
    D_adm: float | np.ndarray | None = None,
    force_source: str = "measured",
    force_lag_s: float = 0.0,
    T_est: float = 0.400,
    methods: Sequence[str] = METHODS,
    cutoff_hz: Sequence[float] | None = None,
    f_min_hz: float = 0.2,
    nonlinear: bool = True,
    impedance_per_group: bool = False,
    true_pi: np.ndarray | None = None,
    sg_cutoff_hz: float = SG_CUTOFF_HZ,
    sg_order: int = SG_ORDER,
) -> StaticResult:
    """Static posture task: estimate pi (and D_q, K_q) from all perturbed trials.

    The admittance is off in this task, so u_ext comes from the force sensor by default
    (``force_source="measured"``; ``"admittance"`` uses eq. 4.12 and needs M_adm, D_adm).
    FJI needs cut-offs: pass the dynamic session's (:func:`session_cutoffs`) or leave
    ``cutoff_hz`` None to take them from the ESDs of equal stretches before (unperturbed,
    the held posture) and after each onset (perturbed). ``impedance_per_group`` fits one
    D, K per ``Trial.group`` (posture) with a shared pi; the thesis fits one for all.
    """
    methods = _check_methods(methods)
    interaction = Interaction(M_handle, M_adm, D_adm, force_source, force_lag_s)
    fs, signals, p_idx, arm, h = _sessions_common(trials, arm_lengths, interaction, T_est, sg_cutoff_hz, sg_order)
    perturbed = [trials[i] for i in p_idx]
    p_signals = [signals[i] for i in p_idx]
    esd = None
    if cutoff_hz is None and "FJI" in methods:
        esd = _static_esd(perturbed, p_signals, fs)
        cutoffs = esd_cutoffs(esd, f_min_hz)
    else:
        cutoffs = None if cutoff_hz is None else _cutoff_pair(cutoff_hz)
    ctx = _Context(fs, h, interaction, arm, cutoffs, sg_lead(fs, sg_cutoff_hz, sg_order))
    truth = _truth_variationals(perturbed, p_signals, ctx, sg_cutoff_hz, sg_order)
    results = {}
    for method in methods:
        variational = _variationals(method, perturbed, p_signals, ctx)
        parts = [NormalEquations.from_variational(v) for v in variational]
        if impedance_per_group:
            fit = fit_grouped(parts, [t.group for t in perturbed], nonlinear)
        else:
            fit = fit_impedance(NormalEquations.total(parts), None, nonlinear)
        nae = None
        if true_pi is not None:
            nae = {"pi": 100.0 * metrics.nae(_vector3(true_pi, "true_pi"), fit.pi)}
        zeros = np.zeros_like(fit.D)
        results[method] = MethodResult(
            method, [fit], fit.pi, fit.D, fit.K, zeros, zeros.copy(), variational,
            nrmse_percent=None if truth is None else _nrmse_percent(variational, truth), nae_percent=nae,
        )
    return StaticResult(cutoffs, esd, results, T_est, fs, len(trials), len(perturbed), arm)


def _static_esd(perturbed: Sequence[Trial], signals: Sequence[TrialSignals], fs: float) -> JerkESD:
    span = min(min(t.onset - t.context, t.n - t.context - t.onset) for t in perturbed)
    if span < int(0.5 * fs):
        raise ValueError(
            f"analyze_static: only {span / fs:.3f} s of data on one side of an onset; FJI needs cutoff_hz "
            "(e.g. the dynamic session's) or at least 0.5 s before and after every onset"
        )
    before = [s.jerk[t.onset - span : t.onset] for t, s in zip(perturbed, signals)]
    after = [s.jerk[t.onset : t.onset + span] for t, s in zip(perturbed, signals)]
    return jerk_esd(before, after, fs)


def session_cutoffs(
    trials: Sequence[Trial],
    M_handle: float | np.ndarray = 0.0,
    *,
    f_min_hz: float = 0.2,
    sg_cutoff_hz: float = SG_CUTOFF_HZ,
    sg_order: int = SG_ORDER,
) -> tuple[np.ndarray, JerkESD]:
    """High-pass cut-offs [Hz] per axis and the averaged jerk ESDs of a dynamic session."""
    fs, signals = _prepare(trials, Interaction(M_handle, 0.0, 0.0), sg_cutoff_hz, sg_order)
    return _session_cutoffs(trials, signals, fs, f_min_hz)


def _session_cutoffs(
    trials: Sequence[Trial], signals: Sequence[TrialSignals], fs: float, f_min_hz: float
) -> tuple[np.ndarray, JerkESD]:
    up = [s.jerk[t.core] for t, s in zip(trials, signals) if not t.perturbed]
    p = [s.jerk[t.core] for t, s in zip(trials, signals) if t.perturbed]
    esd = jerk_esd(up, p, fs)
    return esd_cutoffs(esd, f_min_hz), esd


def analyze_dynamic(
    trials: Sequence[Trial],
    pi: np.ndarray | Mapping[str, np.ndarray],
    arm_lengths: ArmGeometry | Sequence[float],
    M_adm: float | np.ndarray,
    D_adm: float | np.ndarray,
    M_handle: float | np.ndarray,
    *,
    force_source: str = "admittance",
    force_lag_s: float = 0.0,
    T_est: float = 0.115,
    window: int = 20,
    methods: Sequence[str] = METHODS,
    cutoff_hz: Sequence[float] | None = None,
    f_min_hz: float = 0.2,
    nonlinear: bool = True,
    true_D: np.ndarray | None = None,
    true_K: np.ndarray | None = None,
    sg_cutoff_hz: float = SG_CUTOFF_HZ,
    sg_order: int = SG_ORDER,
) -> DynamicResult:
    """Dynamic reaching task: D_q and K_q per window of ``window`` perturbed trials.

    ``trials`` are all trials of the session in order (unperturbed ones feed psi_UP);
    ``pi`` is the static estimate, one vector or one per method (e.g.
    ``static.pi_by_method()``). ``true_D``/``true_K``: 2x2 or one 2x2 per perturbed trial
    (each the average over its [0, T_est]); a window's truth is the mean of its trials and
    the NAEs are normalised by the largest magnitude of any element among them (metrics.window_nae).
    ``force_source``/``force_lag_s``: how u_ext is obtained (:class:`~hicdev.analysis.fji.Interaction`):
    eq. (4.12) by default, ``"sensor"`` from the force sensor with the admittance's increments.
    """
    methods = _check_methods(methods)
    interaction = Interaction(M_handle, M_adm, D_adm, force_source, force_lag_s)
    fs, signals, p_idx, arm, h = _sessions_common(trials, arm_lengths, interaction, T_est, sg_cutoff_hz, sg_order)
    n_p = len(p_idx)
    if not 1 <= window <= n_p:
        raise ValueError(f"analyze_dynamic: window of {window} perturbed trials, the session has {n_p}")
    esd = None
    if cutoff_hz is None:
        cutoffs, esd = _session_cutoffs(trials, signals, fs, f_min_hz)
    else:
        cutoffs = _cutoff_pair(cutoff_hz)
    perturbed = [trials[i] for i in p_idx]
    p_signals = [signals[i] for i in p_idx]
    ctx = _Context(fs, h, interaction, arm, cutoffs, sg_lead(fs, sg_cutoff_hz, sg_order))
    truth = _truth_variationals(perturbed, p_signals, ctx, sg_cutoff_hz, sg_order)
    truth_ne = None if truth is None else [NormalEquations.from_variational(v) for v in truth]
    d_true = _truth_matrices(true_D, n_p, "true_D")
    k_true = _truth_matrices(true_K, n_p, "true_K")
    results = {}
    for method in methods:
        method_pi = _vector3(pi[method] if isinstance(pi, Mapping) else pi, f"pi[{method}]")
        variational = _variationals(method, perturbed, p_signals, ctx)
        parts = [NormalEquations.from_variational(v) for v in variational]
        fits = [
            fit_impedance(NormalEquations.total(parts[w : w + window]), method_pi, nonlinear)
            for w in range(n_p - window + 1)
        ]
        results[method] = _dynamic_method_result(
            method, method_pi, fits, variational, truth, truth_ne, d_true, k_true, window
        )
    return DynamicResult(cutoffs, esd, results, T_est, fs, len(trials), n_p, arm, truth)


def _dynamic_method_result(
    method: str,
    pi: np.ndarray,
    fits: list[ImpedanceFit],
    variational: list[Variational],
    truth: list[Variational] | None,
    truth_ne: list[NormalEquations] | None,
    d_true: np.ndarray | None,
    k_true: np.ndarray | None,
    window: int,
) -> MethodResult:
    d_all = np.array([f.D for f in fits])
    k_all = np.array([f.K for f in fits])
    nae: dict[str, object] | None = None
    if d_true is not None or k_true is not None:
        nae = {}
        for key, est, real in (("D", d_all, d_true), ("K", k_all, k_true)):
            if real is None:
                continue
            per_window = np.array([
                100.0 * metrics.window_nae(real[w : w + window], est[w])
                for w in range(len(fits))
            ])
            nae[key] = (per_window.mean(axis=0), per_window.std(axis=0))
    rss = aic = bic = None
    if truth_ne is not None:
        scores = []
        for w, fit in enumerate(fits):
            ne = NormalEquations.total(truth_ne[w : w + window])
            theta = np.concatenate([pi, fit.D.ravel(), fit.K.ravel()])
            value = ne.residual_ss(theta) / 2.0  # eq. (4.31): averaged over the n = 2 joints
            h = ne.n_rows // 2
            scores.append((value, metrics.aic(value, fit.n_params, h), metrics.bic(value, fit.n_params, h)))
        rss, aic, bic = (float(v) for v in np.mean(scores, axis=0))
    return MethodResult(
        method, fits, pi, d_all.mean(axis=0), k_all.mean(axis=0), d_all.std(axis=0), k_all.std(axis=0), variational,
        nrmse_percent=None if truth is None else _nrmse_percent(variational, truth),
        nae_percent=nae, rss=rss, aic=aic, bic=bic,
    )


def report_dict(static: StaticResult | None, dynamic: DynamicResult) -> dict[str, object]:
    """The ``hicdev analyze impedance --json`` object of issue 4 (values None without ground truth)."""
    nrmse = {name: (None if m.nrmse_percent is None else {k: v[0] for k, v in m.nrmse_percent.items()})
             for name, m in dynamic.methods.items()}
    nae: dict[str, dict[str, object]] = {}
    for name, m in dynamic.methods.items():
        entry: dict[str, object] = {"pi": None, "D": None, "K": None}
        if static is not None and name in static.methods and static.methods[name].nae_percent:
            entry["pi"] = [float(v) for v in static.methods[name].nae_percent["pi"]]
        for key in ("D", "K"):
            if m.nae_percent and key in m.nae_percent:
                entry[key] = [float(v) for v in np.asarray(m.nae_percent[key][0]).ravel()]
        nae[name] = entry
    return {
        "cutoff_hz": None if dynamic.cutoff_hz is None else [float(v) for v in dynamic.cutoff_hz],
        "nrmse_percent": nrmse,
        "nae_percent": nae,
        "estimates": {
            "pi": [float(v) for v in (static.pi if static is not None else dynamic.primary.pi)],
            "D_q": dynamic.D_q.tolist(),
            "K_q": dynamic.K_q.tolist(),
        },
    }


def _cutoff_pair(cutoff_hz: Sequence[float]) -> np.ndarray:
    c = np.broadcast_to(np.asarray(cutoff_hz, dtype=float), (2,)).copy()
    if not np.all(c > 0):
        raise ValueError(f"cutoff_hz must be positive, got {c}")
    return c


def _vector3(value: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite base inertial parameters (eq. 4.7), got {value!r}")
    return v
