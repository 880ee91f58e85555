"""The chapter-5 simulation study on the model-only fast path (issue 11, item 1).

    .venv/bin/python bench/bench_wrist_model.py [--seeds 1 2 3] [--trials 50] [--models 1 2a 2b 3]
                                                [--plant physics|eq5.5] [--json FILE] [--step-cost]
                                                [--clean-rmse-deg D] [--noisy-rmse-deg D]

For each interaction function: 50 dyad trials per condition (CC, CN/NC, NN) and
50 solo trials per scenario (SC, SN) per seed (section 5.5.2), with the scenario
SDs of the stored fit (hicdev/data/wrist_fit.json); the per-condition results
pooled over the seeds: mean |e_theta| (deg) and mean k_w for t > 10 s, the
maximum of the temporal mean of k_w; then the qualitative checks of the thesis
(5.4.4, Fig. 5.15b, 5.6). ``--step-cost`` also times WristParticipant.step() at
the rig's 1 kHz (the budget the rig emulator will spend on each person).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from hicdev.models.wrist import INTERACTION_MODELS, WristParams
from hicdev.models.wrist_dyad import chapter5_conditions, pool
from hicdev.models.wrist_fit import FIT_FILE, load_scenarios


def checks(summary: dict) -> dict:
    """The thesis' qualitative results for interaction model 3, as booleans."""
    e = {k: v["abs_error_deg"] for k, v in summary.items()}
    m = {k: v["k_w_mean"] for k, v in summary.items()}
    x = {k: v["k_w_max"] for k, v in summary.items()}
    return {
        "error CC < CN < NC < NN": e["CC"] < e["CN"] < e["NC"] < e["NN"],
        "k_w mean CN > CC > NC": m["CN"] > m["CC"] > m["NC"],
        "k_w mean NC, NN within 15 %": abs(m["NC"] - m["NN"]) <= 0.15 * min(m["NC"], m["NN"]),
        "k_w max CN in [10, 35]": 10.0 <= x["CN"] <= 35.0,
        "k_w max NC in [10, 35]": 10.0 <= x["NC"] <= 35.0,
        "k_w max CN > NC": x["CN"] > x["NC"],
    }


def study(model: str, seeds: list[int], trials: int, plant: str, scen: dict) -> dict:
    p = WristParams(interaction=model)
    runs = [chapter5_conditions(p, s, scen["clean"], scen["noisy"], scen["sigma_vc"], n=trials, plant=plant)
            for s in seeds]
    return {k: c.summary() for k, c in pool(runs).items()}


def step_cost(steps: int = 20000) -> float:
    """Seconds per WristParticipant.step() with a coupled trial, the handle a free inertia under it."""
    from hicdev.models.wrist import multisine_target
    from hicdev.models.wrist_participant import WristParticipant

    part = WristParticipant(seed=1)
    part.reset(0.0, 0.0)
    part.instruct({"event": "trial_start", "scenario": "clean", "coupled": True, "partner_scenario": "noisy"})
    theta = dtheta = 0.0
    targets = [float(multisine_target(i * 1e-3)) for i in range(steps)]
    t0 = time.perf_counter()
    for i in range(steps):
        torque = part.step(i * 1e-3, 1e-3, theta, dtheta, 0.0, targets[i])
        dtheta += 1e-3 / 0.005 * torque
        theta += 1e-3 * dtheta
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--models", nargs="+", default=list(INTERACTION_MODELS), choices=INTERACTION_MODELS)
    ap.add_argument("--plant", default="physics", choices=["physics", "eq5.5"])
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--step-cost", action="store_true")
    ap.add_argument("--clean-rmse-deg", type=float, default=None,
                    help="solo RMSE input of the clean scenario instead of the stored fit's (sensitivity)")
    ap.add_argument("--noisy-rmse-deg", type=float, default=None, help="the same for the noisy scenario")
    args = ap.parse_args()
    scen = load_scenarios()
    fit = np.polynomial.Polynomial(json.loads(FIT_FILE.read_text())["coefficients"])
    for key, value in (("clean", args.clean_rmse_deg), ("noisy", args.noisy_rmse_deg)):
        if value is not None:
            scen[key] = float(fit(np.radians(value)))
    print(f"# sigma_v clean {scen['clean']:.4f} rad, noisy {scen['noisy']:.4f} rad, sigma_VC {scen['sigma_vc']:.4f}"
          f" rad; seeds {args.seeds}; {args.trials} trials per condition and seed; plant {args.plant}; "
          f"cpus {os.cpu_count()}")
    results = {}
    for model in args.models:
        t0 = time.perf_counter()
        res = study(model, args.seeds, args.trials, args.plant, scen)
        wall = time.perf_counter() - t0
        results[model] = {"conditions": res, "checks": checks(res), "wall_s": wall}
        simulated = len(args.seeds) * args.trials * 5 * 20.0  # 3 dyads + 2 solo batches of 20 s trials
        print(f"\n## interaction model {model}  ({wall:.1f} s wall, {simulated / wall:.0f}x real time per trial)")
        print("| condition | mean abs e (deg), t > 10 s | mean k_w (Nm/rad), t > 10 s | max of temporal mean k_w |")
        print("|---|---|---|---|")
        for k, v in res.items():
            print(f"| {k} | {v['abs_error_deg']:.3f} | {v['k_w_mean']:.2f} | {v['k_w_max']:.2f} |")
        for name, ok in results[model]["checks"].items():
            print(f"- {name}: {'holds' if ok else 'does NOT hold'}")
    if args.step_cost:
        cost = step_cost()
        print(f"\nWristParticipant.step(): {cost * 1e6:.1f} us per 1 ms rig period (model sample every 5th)")
        results["step_cost_us"] = cost * 1e6
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"seeds": args.seeds, "trials": args.trials, "plant": args.plant, "scenarios": scen,
                       "results": results}, fh, indent=1)


if __name__ == "__main__":
    main()
