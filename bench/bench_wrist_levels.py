"""How high can k_w go with the thesis' parameters? (issue 11: the NC maximum below 10 Nm/rad)

    .venv/bin/python bench/bench_wrist_levels.py [--seeds 1 2 3] [--trials 50] [--json FILE]

Two sweeps on the model-only fast path (hicdev/models/wrist_dyad.py), plant
"physics", interaction model 3, everything else as stored:

1. solo trials over sigma_v from 0.005 to 0.14 rad: the maximum of the temporal
   mean of k_w (the thesis' "maximum values of the temporal mean results",
   5.6) and the mean over t > 10 s. Solo trials have no interaction function,
   so this is eq. 5.26-5.29 alone; the thesis reports SC 20.13 and SN 17.19.
2. NC (noisy subject, clean partner) over the noisy sigma_v just above the sign
   change of eta_int,3 (0.0917 rad) up to the stored 0.109 rad: the NC maximum
   (thesis 14.24) where the interaction function is least negative.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from hicdev.models.wrist import WristParams, eta_int_3_sign_change
from hicdev.models.wrist_dyad import Condition, simulate
from hicdev.models.wrist_fit import load_scenarios

SOLO_SIGMAS = (0.005, 0.01, 0.02, 0.0331, 0.05, 0.07, 0.09, 0.109, 0.14)


def solo_levels(p: WristParams, sigma_v: float, seeds, trials: int) -> dict:
    runs = [simulate(p, trials, (sigma_v,), seed, label="levels-solo") for seed in seeds]
    c = Condition(np.abs(np.concatenate([r.error[0] for r in runs])), np.concatenate([r.k_w[0] for r in runs]),
                  runs[0].t)
    return c.summary()


def nc_levels(p: WristParams, noisy: float, scen: dict, seeds, trials: int) -> dict:
    runs = [simulate(p, trials, (scen["clean"], noisy), seed, label="CN", sigma_vc=scen["sigma_vc"]) for seed in seeds]
    out = {}
    for i, name in enumerate(("CN", "NC")):
        k_w = np.concatenate([r.k_w[i] for r in runs])
        c = Condition(np.abs(np.concatenate([r.error[i] for r in runs])), k_w, runs[0].t).summary()
        c["at_lower_bound"] = float(np.mean(k_w <= p.k_w_min + 1e-12))
        out[name] = c
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    p, scen = WristParams(interaction="3"), load_scenarios()
    change = eta_int_3_sign_change(p)
    t0 = time.perf_counter()
    print(f"# seeds {args.seeds}, {args.trials} trials each, model 3, plant physics; sign change {change:.4f} rad")
    print("\n| solo sigma_v (rad) | max of temporal mean k_w | mean k_w, t > 10 s | mean abs e (deg) |")
    print("|---|---|---|---|")
    solo = {}
    for s in SOLO_SIGMAS:
        r = solo[s] = solo_levels(p, s, args.seeds, args.trials)
        print(f"| {s:.4f} | {r['k_w_max']:.2f} | {r['k_w_mean']:.2f} | {r['abs_error_deg']:.3f} |", flush=True)
    print("\n| noisy sigma_v (rad) | NC max | NC mean | NC at k_w = 2 | CN max | CN mean |")
    print("|---|---|---|---|---|---|")
    nc = {}
    for s in (change + 0.0005, 0.095, 0.100, scen["noisy"]):
        r = nc[s] = nc_levels(p, s, scen, args.seeds, args.trials)
        print(f"| {s:.4f} | {r['NC']['k_w_max']:.2f} | {r['NC']['k_w_mean']:.2f} | {100 * r['NC']['at_lower_bound']:.1f} % "
              f"| {r['CN']['k_w_max']:.2f} | {r['CN']['k_w_mean']:.2f} |", flush=True)
    print(f"\n# {time.perf_counter() - t0:.0f} s wall")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"seeds": args.seeds, "trials": args.trials, "solo": {str(k): v for k, v in solo.items()},
                       "nc": {str(k): v for k, v in nc.items()}}, fh, indent=1)


if __name__ == "__main__":
    main()
