"""The coactivation statistics on emulated dyads of the wrist model (issue 12 item 6, a preview on the model).

    .venv/bin/python bench/bench_coactivation.py [--dyads 12] [--seed 1] [--model 3] [--out DIR] [--json]

Until wrist-rig recordings exist, this builds one trial table per dyadic session
from the model-only fast path (hicdev/models/wrist_dyad.py): the thesis'
procedure (5.4.3) without the rig, i.e. 5 solo clean trials, the four blocks of
10 coupled trials (left/right clean/noisy), 5 solo clean trials per dyad. Each
trial's means over t > 10 s of abs(a_RA), a_CA (eq. 5.37-5.38 on the model's
activations, docs/wrist-model.md) and abs(e_theta) go into DIR/dyadNN.csv. It then
runs ``hicdev analyze coactivation DIR/*.csv`` (hicdev/analysis/coactivation.py)
and checks issue 12's acceptance: CN > CC > NC in a_CA, NC and NN within 15 %, a
main effect of the subject's noise with p < 0.01.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from hicdev.analysis.coactivation import analyze_tables
from hicdev.analysis.anova import format_anova
from hicdev.models import wrist
from hicdev.models.wrist import WristParams
from hicdev.models.wrist_dyad import STEADY_FROM, simulate
from hicdev.models.wrist_fit import load_scenarios

BLOCKS = {"CC": ("clean", "clean"), "CN": ("clean", "noisy"), "NC": ("noisy", "clean"), "NN": ("noisy", "noisy")}
TRIALS_PER_BLOCK, SOLO_TRIALS = 10, 5


def trial_means(tr, member: int, p: WristParams) -> pd.DataFrame:
    late = tr.t > STEADY_FROM
    a_fcr, a_ecrl = wrist.muscle_activations(tr.tau_ra[member] + tr.tau_ca[member], tr.k_w[member], p)
    return pd.DataFrame({"abs_a_ra": np.abs(wrist.reciprocal_activation(a_fcr, a_ecrl))[:, late].mean(axis=1),
                         "a_ca": wrist.coactivation(a_fcr, a_ecrl)[:, late].mean(axis=1),
                         "abs_error_deg": np.degrees(np.abs(tr.error[member])[:, late].mean(axis=1))})


def sessions(p: WristParams, dyads: int, seed: int, out: Path) -> list[Path]:
    """One trial table per dyad; the block order is not randomised (the model does not learn or tire)."""
    scen = load_scenarios()
    sd = {"clean": scen["clean"], "noisy": scen["noisy"]}
    per_dyad: list[list[pd.DataFrame]] = [[] for _ in range(dyads)]
    solo = simulate(p, dyads * 2 * 2 * SOLO_TRIALS, (sd["clean"],), seed, label="bench-solo")
    solo_means = trial_means(solo, 0, p)
    for d in range(dyads):
        for m, who in enumerate(("left", "right")):
            base = (d * 2 + m) * 2 * SOLO_TRIALS
            for cond, rows, offset in (("S1", range(base, base + SOLO_TRIALS), 0),
                                       ("S2", range(base + SOLO_TRIALS, base + 2 * SOLO_TRIALS), 45)):
                block = solo_means.iloc[list(rows)].reset_index(drop=True)
                block.insert(0, "trial", np.arange(SOLO_TRIALS) + offset)
                block.insert(0, "condition", cond)
                block.insert(0, "participant", who)
                per_dyad[d].append(block)
    for b, (name, (left, right)) in enumerate(BLOCKS.items()):
        tr = simulate(p, dyads * TRIALS_PER_BLOCK, (sd[left], sd[right]), seed, label=f"bench-{name}",
                      sigma_vc=scen["sigma_vc"])
        for m, (who, cond) in enumerate((("left", name), ("right", name[::-1]))):
            means = trial_means(tr, m, p)
            for d in range(dyads):
                block = means.iloc[d * TRIALS_PER_BLOCK:(d + 1) * TRIALS_PER_BLOCK].reset_index(drop=True)
                block.insert(0, "trial", SOLO_TRIALS + b * TRIALS_PER_BLOCK + np.arange(TRIALS_PER_BLOCK))
                block.insert(0, "condition", cond)
                block.insert(0, "participant", who)
                per_dyad[d].append(block)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for d, blocks in enumerate(per_dyad):
        path = out / f"dyad{d:02d}.csv"
        pd.concat(blocks, ignore_index=True).sort_values(["participant", "trial"]).to_csv(path, index=False)
        paths.append(path)
    return paths


def acceptance(res: dict) -> dict:
    a = {k: v["a_ca"] for k, v in res["conditions"].items()}
    return {"a_CA CN > CC > NC": a["CN"] > a["CC"] > a["NC"],
            "a_CA NC, NN within 15 %": abs(a["NC"] - a["NN"]) <= 0.15 * min(a["NC"], a["NN"]),
            "subject main effect p < 0.01": res["anova"]["a_ca"]["subject"]["p"] < 0.01}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dyads", type=int, default=12)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--model", default="3", choices=wrist.INTERACTION_MODELS)
    ap.add_argument("--out", default=None, help="folder for the trial tables (default: a temporary one)")
    ap.add_argument("--json", action="store_true", help="print the analysis JSON too")
    args = ap.parse_args()
    p = WristParams(interaction=args.model)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        paths = sessions(p, args.dyads, args.seed, Path(args.out or tmp))
        res = analyze_tables(paths)
    wall = time.perf_counter() - t0
    print(f"# model {args.model}, {args.dyads} dyads, seed {args.seed}: {res['participants']} participants, "
          f"{wall:.0f} s wall")
    print("| condition | a_CA,n | abs a_RA,n | abs e (deg) |\n|---|---|---|---|")
    for c, v in res["conditions"].items():
        print(f"| {c} | {v['a_ca']:.3f} +- {v['a_ca_sem']:.3f} | {v['a_ra']:.3f} +- {v['a_ra_sem']:.3f} | "
              f"{v['abs_error_deg']:.3f} +- {v['abs_error_deg_sem']:.3f} |")
    for name, a in res["anova"].items():
        print(format_anova(name, a))
    for name, ok in acceptance(res).items():
        print(f"- {name}: {'holds' if ok else 'does NOT hold'}")
    if args.json:
        print(json.dumps(res))


if __name__ == "__main__":
    main()
