"""The analyses of thesis 3.5.3-3.5.4 (simulation study, intention inference) and 3.6.4 (experiment).

All on :class:`~.sessions.TrackingSession` data, both Cartesian axes (n = 2 in eqs. 3.34-3.35),
the equilibrium definition of the desired trajectory (eq. 3.26) throughout.

Simulation (3.5.3 gamma = x, 3.5.4 gamma = t): training samples at 0.2 Hz (gamma = x) or 3 Hz
(gamma = t), validation at 10 Hz less the training samples, over all repetitions of the session; the naive GP trained
per axis by ML-II on the training samples (:mod:`.naive`), its SE copied to the estimated-force
prior (SE and white noise level, Algorithm 3.1 step 3); mu_m = 3 kg, deterministic m, d, k; x_d {1e-6, (0.2 0.2)} (x) or {1e-6, (0.3)} (t);
sigma_v^2 = 1e-4; SMSE and MSLL over a grid of mu_d x mu_k.

Intention (Figs. 3.6, 3.8): the session at 25 Hz as training set (the naive GP trained on
``NAIVE_POOL`` of its samples spread uniformly), x_d inferred at the same samples with the low (mu_k 100, mu_d 5) and high (mu_k 800, mu_d 40) EMV sets; RMS of
inferred minus true x_d against RMS of measured x minus true x_d.

Experiment (3.6.4, gamma = [x, x'], jerk terms zero): training candidates from repetitions 6-10,
200 validation points per repetition 11-15, all spread uniformly in time over their
repetitions; for each validation repetition and each of ``repeats`` random orders of the
candidates, the first h = 2..50 are the training set. Identical regions: all quadrants;
different regions: training from quadrant 2 (x1 < c1, x2 > c2 about the reference's centre),
validation from quadrant 4 (x1 > c1, x2 < c2). The estimated-force prior is trained once per
scenario on (up to ``NAIVE_POOL``) candidates; with the priors fixed, the kernel matrices of
candidates and validation points are computed once and each training set takes its rows; the
random orders of one validation repetition are solved as one batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import metrics
from .kernels import SE
from .model import JITTER, BayesianImpedanceModel, Priors, interaction_kernel, inputs, white
from .naive import NaiveGP, train_naive
from .sessions import TrackingSession, downsample

MU_M_SIM = 3.0
NOISE = 1e-4
SIM = {  # gamma: (training rate Hz, x_d hyperparameters)
    "x": (0.2, SE(1e-6, (0.2, 0.2))),
    "t": (3.0, SE(1e-6, (0.3,))),
}
VALIDATION_HZ = 10.0
INTENTION_HZ = 25.0
EMV_SETS = {"low": (5.0, 100.0), "high": (40.0, 800.0)}  # (mu_d, mu_k)
GRID_D = tuple(np.linspace(5.0, 50.0, 10).round(6).tolist())
GRID_K = tuple(np.linspace(100.0, 1000.0, 10).round(6).tolist())
# section 3.6.2
EXP_MU = (2.0, 20.0, 100.0)  # mu_m, mu_d, mu_k
EXP_XD = SE(1e-4, (0.4, 0.4, 0.2, 0.2))
EXP_D = SE(5.0**2, (0.2, 0.2, 0.1, 0.1))
EXP_K = SE(50.0**2, (0.2, 0.2, 0.1, 0.1))
EXP_TRAIN_REPS = (6, 7, 8, 9, 10)
EXP_VALID_REPS = (11, 12, 13, 14, 15)
EXP_VALIDATION_POINTS = 200
EXP_H = tuple(range(2, 51))
EXP_ADMITTANCE = (5.0, 15.0)  # M, D of eq. 3.40 (section 3.6.1): the rig's law, a reference only
NAIVE_POOL = 100


def _inputs(s: TrackingSession, idx: np.ndarray, axis: int, gamma: str):
    return inputs(s.t[idx], s.x[idx], s.dx[idx], s.ddx[idx], axis, gamma)


def _naive(s: TrackingSession, idx: np.ndarray, gamma: str, seed: int) -> list[NaiveGP]:
    return [train_naive(_inputs(s, idx, axis, gamma).xibar, s.u[idx, axis], seed) for axis in (0, 1)]


# ----------------------------------------------------------------------------- simulation


def simulation_split(s: TrackingSession, idx: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Training samples at ``rate``, validation samples at VALIDATION_HZ that are not training samples.

    Both grids start at the first sample, so every third 3 Hz and every 0.2 Hz training sample is
    also a 10 Hz sample: predicting a training target measures no generalisation, and there an
    ML-II fit whose noise collapsed (interpolating) scores a log loss its noise level buys, not
    its prediction (an MSLL advantage of 0.08 for the naive GP on one axis of seed 2, uniform
    over the EMV grid).
    """
    tr = downsample(s.t, idx, rate)
    va = downsample(s.t, idx, VALIDATION_HZ)
    return tr, np.setdiff1d(va, tr, assume_unique=True)


def simulation_grid(s: TrackingSession, gamma: str, grid_d=GRID_D, grid_k=GRID_K, seed: int = 0) -> dict:
    """SMSE and MSLL of the Bayesian model over the EMV grid, and of the naive GP (Figs. 3.5, 3.7)."""
    rate, xd = SIM[gamma]
    all_idx = s.select(s.repetitions)
    tr, va = simulation_split(s, all_idx, rate)
    naive = _naive(s, tr, gamma, seed)
    u_tr, u_va = s.u[tr], s.u[va]
    nm, nv = zip(*(n.predict(_inputs(s, va, axis, gamma).xibar) for axis, n in enumerate(naive)))
    nm, nv = np.stack(nm, 1), np.stack(nv, 1)
    tri = [_inputs(s, tr, axis, gamma) for axis in (0, 1)]
    vai = [_inputs(s, va, axis, gamma) for axis in (0, 1)]
    smse = np.zeros((len(grid_d), len(grid_k)))
    msll = np.zeros_like(smse)
    for i, mu_d in enumerate(grid_d):
        for j, mu_k in enumerate(grid_k):
            mean, var = [], []
            for axis in (0, 1):
                pri = Priors(MU_M_SIM, mu_d, mu_k, xd, NOISE, u_eps=naive[axis].se, u_eps_white=naive[axis].noise)
                model = BayesianImpedanceModel(pri).fit(tri[axis], u_tr[:, axis])
                m, v = model.predict_force(vai[axis])
                mean.append(m)
                var.append(v)
            mean, var = np.stack(mean, 1), np.stack(var, 1)
            smse[i, j] = metrics.smse(u_va, mean)
            msll[i, j] = metrics.msll(u_va, mean, var, u_tr)
    out = {"mu_d": list(grid_d), "mu_k": list(grid_k), "smse": smse.tolist(), "msll": msll.tolist(),
           "naive_smse": metrics.smse(u_va, nm), "naive_msll": metrics.msll(u_va, nm, nv, u_tr),
           "training_points": int(tr.size), "validation_points": int(va.size),
           "naive_hyperparameters": [{"variance": n.se.variance, "lengthscales": list(n.se.lengthscales),
                                      "noise": n.noise} for n in naive]}
    if s.true_d is not None:
        out["true_d"] = float(np.mean(s.true_d[all_idx, 0]))
        out["true_k"] = float(np.mean(s.true_k[all_idx, 0]))
    return out


def near_truth(grid: dict, tol: float = 0.3) -> dict:
    """The grid cells whose EMVs lie within ``tol`` of the true x1 damping and stiffness, and how they fare."""
    d, k = np.array(grid["mu_d"]), np.array(grid["mu_k"])
    sel_d = np.abs(d - grid["true_d"]) <= tol * grid["true_d"]
    sel_k = np.abs(k - grid["true_k"]) <= tol * grid["true_k"]
    cells = np.ix_(sel_d, sel_k)
    sm, ml = np.array(grid["smse"])[cells], np.array(grid["msll"])[cells]
    return {"cells": int(sm.size),
            "smse_max": float(sm.max()) if sm.size else None, "msll_max": float(ml.max()) if ml.size else None,
            "smse_below_naive": bool(sm.size and np.all(sm < grid["naive_smse"])),
            "msll_below_naive": bool(ml.size and np.all(ml < grid["naive_msll"]))}


# ----------------------------------------------------------------------------- intention


def intention(s: TrackingSession, gamma: str, seed: int = 0) -> dict:
    """Inferred desired trajectory (eq. 3.33) with its SD for the low and high EMV sets (Figs. 3.6, 3.8)."""
    idx = downsample(s.t, s.select(s.repetitions), INTENTION_HZ)
    xd = SIM[gamma][1]
    naive = _naive(s, _uniform(idx, NAIVE_POOL), gamma, seed)
    out = {"samples": int(idx.size), "t": s.t[idx].tolist(), "x": s.x[idx].tolist()}
    if s.xd is not None:
        out["true_xd"] = s.xd[idx].tolist()
        out["rms_x_error_m"] = _rms(s.x[idx] - s.xd[idx])
    for name, (mu_d, mu_k) in EMV_SETS.items():
        mean, sd = [], []
        for axis in (0, 1):
            inp = _inputs(s, idx, axis, gamma)
            pri = Priors(MU_M_SIM, mu_d, mu_k, xd, NOISE, u_eps=naive[axis].se, u_eps_white=naive[axis].noise)
            m, v = BayesianImpedanceModel(pri).fit(inp, s.u[idx, axis]).infer_desired(inp)
            mean.append(m)
            sd.append(np.sqrt(v))
        mean, sd = np.stack(mean, 1), np.stack(sd, 1)
        res = {"mu_d": mu_d, "mu_k": mu_k, "xd": mean.tolist(), "sd": sd.tolist(),
               "mean_sd_m": float(np.mean(sd))}
        if s.xd is not None:
            res["rms_xd_error_m"] = _rms(mean - s.xd[idx])
        out[name] = res
    return out


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


# ----------------------------------------------------------------------------- experiment


def quadrant(x: np.ndarray, center) -> np.ndarray:
    """1-4 counter-clockwise from x1 > c1, x2 > c2 (quadrant 2: x1 < c1, x2 > c2)."""
    right, up = x[:, 0] >= center[0], x[:, 1] >= center[1]
    return np.where(up, np.where(right, 1, 2), np.where(right, 4, 3))


def _uniform(idx: np.ndarray, n: int) -> np.ndarray:
    """``n`` of ``idx`` spread uniformly over it (all if fewer)."""
    if idx.size <= n:
        return idx
    return idx[np.unique(np.round(np.linspace(0, idx.size - 1, n)).astype(int))]


@dataclass
class _Fixed:
    """One scenario's priors and kernel matrices of all candidates and validation points, per axis."""

    K: list[np.ndarray]      # candidates x candidates (noise included)
    Ks: list[np.ndarray]     # candidates x validation
    kss: list[np.ndarray]    # validation diagonal (noise included)


def _fixed(s: TrackingSession, cand: np.ndarray, valid: np.ndarray, naive: list[NaiveGP]) -> _Fixed:
    K, Ks, kss = [], [], []
    for axis in (0, 1):
        pri = Priors(*EXP_MU, EXP_XD, NOISE, d=EXP_D, k=EXP_K, u_eps=naive[axis].se,
                     u_eps_white=naive[axis].noise)
        ci, vi = _inputs(s, cand, axis, "xv"), _inputs(s, valid, axis, "xv")
        k = interaction_kernel(pri, ci, ci)
        k[np.diag_indices_from(k)] += white(pri)
        K.append(k)
        Ks.append(interaction_kernel(pri, ci, vi))
        kss.append(interaction_kernel(pri, vi, vi, diag=True) + white(pri))
    return _Fixed(K, Ks, kss)


def _smse_curves(fx: _Fixed, u_c: np.ndarray, u_v: np.ndarray, orders: np.ndarray, hs) -> np.ndarray:
    """SMSE (repeats, len(hs)): for every random order at once, the first h candidates as training set.

    The systems of all orders are solved as one batch (numpy's batched LAPACK solve of the
    symmetric positive definite K_uint + sigma_v^2 I, jitter as in the model): no inverse.
    """
    out = np.empty((len(orders), len(hs)))
    var_v = np.var(u_v, axis=0)
    for j, h in enumerate(hs):
        sel = orders[:, :h]  # (repeats, h)
        err = np.zeros(len(orders))
        for axis in (0, 1):
            K = fx.K[axis][sel[:, :, None], sel[:, None, :]]  # (repeats, h, h)
            K += JITTER * np.mean(np.diagonal(K, axis1=1, axis2=2), axis=1)[:, None, None] * np.eye(h)
            alpha = np.linalg.solve(K, u_c[sel, axis][:, :, None])[:, :, 0]
            pred = np.einsum("rh,rhv->rv", alpha, fx.Ks[axis][sel])  # equilibrium: zero prior mean
            err += np.mean((pred - u_v[None, :, axis]) ** 2, axis=1) / var_v[axis]
        out[:, j] = err / 2
    return out


def experiment(s: TrackingSession, repeats: int = 100, hs=EXP_H, seed: int = 0, naive_pool: int = NAIVE_POOL) -> dict:
    """Mean and SD of the SMSE over h for identical and different workspace regions (Fig. 3.11)."""
    missing = [r for r in (*EXP_TRAIN_REPS, *EXP_VALID_REPS) if r not in s.repetitions]
    if missing:
        raise ValueError(f"{s.path}: the experiment analysis needs repetitions 6-15; missing {missing}")
    quad = quadrant(s.x, s.center)
    train_all = downsample(s.t, s.select(EXP_TRAIN_REPS), VALIDATION_HZ)
    rng = np.random.default_rng(seed)
    out = {"h": list(hs), "repeats": repeats}
    for scenario, (q_train, q_valid) in {"identical": (None, None), "different": (2, 4)}.items():
        cand = train_all if q_train is None else train_all[quad[train_all] == q_train]
        if cand.size < max(hs):
            raise ValueError(f"{s.path}: {scenario} regions: only {cand.size} training candidates "
                             f"(need {max(hs)})")
        naive = _naive(s, _uniform(cand, naive_pool), "xv", seed)
        curves, refs = [], []
        for rep in EXP_VALID_REPS:
            rep_idx = s.select([rep])
            if q_valid is not None:
                rep_idx = rep_idx[quad[rep_idx] == q_valid]
            valid = _uniform(rep_idx, EXP_VALIDATION_POINTS)
            fx = _fixed(s, cand, valid, naive)
            orders = np.array([rng.permutation(cand.size) for _ in range(repeats)])
            curves.append(_smse_curves(fx, s.u[cand], s.u[valid], orders, hs))
            refs.append(_references(s, cand, valid, fx, naive))
        c = np.concatenate(curves)
        out[scenario] = {"mean": c.mean(0).tolist(), "sd": c.std(0).tolist(), "candidates": int(cand.size),
                         "references": {k: float(np.mean([r[k] for r in refs])) for k in refs[0]}}
    return out


def _references(s: TrackingSession, cand: np.ndarray, valid: np.ndarray, fx: _Fixed, naive: list[NaiveGP]) -> dict:
    """What the data of one validation repetition support, beside the curve (docs/chapter3.md).

    ``smse_all_candidates``: the Bayesian model trained on every candidate (h = all);
    ``smse_naive``: the estimated-force prior's naive GP (ML-II on up to NAIVE_POOL candidates);
    ``smse_admittance``: the rig's own law u = M x'' + D x' (eq. 3.40): the force is a function
    of the state, so what the curve misses is information the training region lacks, not noise.
    """
    u_v = s.u[valid]
    all_orders = np.arange(cand.size)[None, :]
    naive_mean = np.stack([n.predict(_inputs(s, valid, a, "xv").xibar)[0] for a, n in enumerate(naive)], 1)
    m, d = EXP_ADMITTANCE
    return {"smse_all_candidates": float(_smse_curves(fx, s.u[cand], u_v, all_orders, [cand.size])[0, 0]),
            "smse_naive": metrics.smse(u_v, naive_mean),
            "smse_admittance": metrics.smse(u_v, m * s.ddx[valid] + d * s.dx[valid])}
