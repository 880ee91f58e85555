"""The visual noise SDs of chapter 5 from a polynomial fit to simulated solo trials (section 5.5.1).

50 solo trials with sigma_v uniform in [0, 0.14] rad give (RMSE, sigma_v)
pairs (eq. 5.36); a second-order polynomial sigma_v(RMSE) is fitted to them.
The fit at 0.00763 rad gives sigma_VC (the input of [49]); the fit at the
experiment's solo RMSEs gives the clean and noisy sigma_v. The thesis shows
those RMSEs only in figures that our text copy lacks: the two inputs below
are ours, chosen on either side of the sign change of eta_int,3 and written
down in docs/wrist-model.md.

:func:`compute_fit` makes the fit, :func:`save_fit` stores it
(hicdev/data/wrist_fit.json, package data), :func:`load_scenarios` reads the
stored SDs for the participant.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hicdev.models import wrist
from hicdev.models.wrist import WristParams
from hicdev.models.wrist_dyad import TRIAL_DURATION, rmse, simulate

FIT_FILE = Path(__file__).resolve().parents[1] / "data" / "wrist_fit.json"
FIT_TRIALS = 50
SIGMA_V_RANGE = (0.0, 0.14)       # rad (5.5.1)
SIGMA_VC_INPUT = 0.00763          # rad, 0.4372 deg (5.5.1, 5.6)
#: solo RMSE inputs (rad) of the two scenarios: assumed, see docs/wrist-model.md
CLEAN_RMSE_INPUT = float(np.radians(1.0))
NOISY_RMSE_INPUT = float(np.radians(3.0))
FIT_SEED = 2024


def solo_trials(p: WristParams, seed: int, n: int = FIT_TRIALS,
                duration: float = TRIAL_DURATION) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_v, RMSE) of n solo trials, sigma_v uniform in SIGMA_V_RANGE (rad)."""
    rng = np.random.default_rng([seed, 55])
    sigmas = rng.uniform(*SIGMA_V_RANGE, size=n)
    out = np.empty(n)
    for i, sigma in enumerate(sigmas):  # one batch per trial: each has its own filter covariance
        out[i] = rmse(simulate(p, 1, (float(sigma),), seed, label=f"fit{i}", duration=duration).error[0])[0]
    return sigmas, out


def compute_fit(p: WristParams | None = None, seed: int = FIT_SEED, n: int = FIT_TRIALS,
                duration: float = TRIAL_DURATION, clean_rmse: float = CLEAN_RMSE_INPUT,
                noisy_rmse: float = NOISY_RMSE_INPUT) -> dict:
    """The fit sigma_v = c0 + c1 RMSE + c2 RMSE^2 and the SDs it gives, as a JSON-able dict."""
    p = p or WristParams()
    sigmas, errors = solo_trials(p, seed, n, duration)
    coeffs = np.polynomial.polynomial.polyfit(errors, sigmas, 2)
    fit = np.polynomial.Polynomial(coeffs)
    resid = sigmas - fit(errors)
    out = {
        "model": "sigma_v = c[0] + c[1] * rmse + c[2] * rmse**2 (rad), section 5.5.1",
        "coefficients": coeffs.tolist(),
        "seed": seed, "trials": n, "duration_s": duration,
        "sigma_v_range": list(SIGMA_V_RANGE),
        "residual_sd": float(resid.std(ddof=3)),
        "inputs": {"sigma_vc": SIGMA_VC_INPUT, "clean": clean_rmse, "noisy": noisy_rmse},
        "sigma_vc": float(fit(SIGMA_VC_INPUT)),
        "sigma_v": {"clean": float(fit(clean_rmse)), "noisy": float(fit(noisy_rmse))},
        "eta_int3_sign_change": wrist.eta_int_3_sign_change(p),
        "samples": {"sigma_v": sigmas.tolist(), "rmse": errors.tolist()},
    }
    check_scenarios(out)
    return out


def check_scenarios(fit: dict) -> None:
    """Refuse SDs that are not positive or not on either side of eta_int,3's sign change."""
    clean, noisy, vc = fit["sigma_v"]["clean"], fit["sigma_v"]["noisy"], fit["sigma_vc"]
    edge = fit["eta_int3_sign_change"]
    if not (0 < clean < edge < noisy and vc > 0):
        raise ValueError(f"the fit gives sigma_v clean {clean:.4f}, noisy {noisy:.4f}, sigma_VC {vc:.4f} rad; "
                         f"need 0 < clean < {edge:.4f} < noisy and sigma_VC > 0")


def save_fit(fit: dict, path: str | Path = FIT_FILE) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(fit, indent=1) + "\n")
    return path


def load_scenarios(path: str | Path = FIT_FILE) -> dict:
    """{"clean": sigma_v, "noisy": sigma_v, "sigma_vc": sigma_VC} (rad) from a stored fit."""
    path = Path(path)
    try:
        fit = json.loads(path.read_text())
        out = {"clean": float(fit["sigma_v"]["clean"]), "noisy": float(fit["sigma_v"]["noisy"]),
               "sigma_vc": float(fit["sigma_vc"])}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a wrist fit ({exc}); make one with `hicdev model wrist-fit`") from None
    check_scenarios({"sigma_v": out, "sigma_vc": out["sigma_vc"],
                     "eta_int3_sign_change": wrist.eta_int_3_sign_change(WristParams())})
    return out
