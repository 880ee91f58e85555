"""The whole dyadic protocol (protocols/dyadic_tracking.toml: 50 trials of 20 s) in lockstep with recording.

Per (interaction function, seed): one session on rigs/wrist-dyad.toml with the emulated
WristParticipants, recorded to DIR; the wall time and x real time of the control loop
(control time / wall time, the loop's own stats) and of the whole run (bring-up and the
recording's close included). Then ``hicdev analyze tracking`` on each recording, the
conditions pooled over the seeds per interaction function, and the acceptance checks of
issue 11 (docs/dyadic.md).

    .venv/bin/python bench/bench_dyadic.py --seeds 1 2 3 --models 3 --dir bench-dyadic
    .venv/bin/python bench/bench_dyadic.py --seeds 1 --models 1 2a 2b --dir bench-dyadic
    .venv/bin/python bench/bench_dyadic.py --seeds 1 2 3 --models 1 2a 2b 3 --dir bench-dyadic --analyze-only

A recording already in DIR is reused (only analysed) with --analyze-only. ``--compare N`` measures
instead what the protocol adds to the rig's own lockstep path: N alternating rounds of one dyadic
trial (2 s rest + 20 s, participants, displays, model channels) and of ``hicdev run coupling``
for the same 22 s (passive hands), both recorded; the ratio of their loop wall times.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hicdev.analysis.tracking import CONDITIONS, analyze_paths  # noqa: E402
from hicdev.config import load_wrist_rig  # noqa: E402
from hicdev.experiment.dyadic import run_dyadic  # noqa: E402

RIG = ROOT / "rigs" / "wrist-dyad.toml"
PROTOCOL = ROOT / "protocols" / "dyadic_tracking.toml"


def run_one(model: str, seed: int, out: Path) -> dict:
    w0 = time.perf_counter()
    run = run_dyadic(PROTOCOL, load_wrist_rig(RIG), lockstep=True, seed=seed, out=out, interaction=model,
                     command=f"bench_dyadic --models {model} --seeds {seed}")
    wall = time.perf_counter() - w0
    st = run.session.loop.stats
    return {"model": model, "seed": seed, "completed": run.completed, "control_s": st.sim_s,
            "loop_wall_s": st.wall_s, "loop_x_real_time": st.realtime_factor, "run_wall_s": wall,
            "run_x_real_time": st.sim_s / wall}


def compare(rounds: int, folder: Path) -> None:
    from hicdev.coupling_session import run_coupling

    cfg = load_wrist_rig(RIG)
    walls = {"dyadic": [], "coupling": []}
    for k in range(rounds):
        for what in ("dyadic", "coupling"):
            out = folder / f"compare-{what}-{k}.mcap"
            out.unlink(missing_ok=True)
            if what == "dyadic":
                st = run_dyadic(PROTOCOL, cfg, lockstep=True, seed=1, out=out, max_trials=1).session.loop.stats
            else:
                st = run_coupling(cfg, 22.0, lockstep=True, seed=1, out=out).loop.stats
            walls[what].append(st.wall_s)
            print(f"round {k + 1} {what}: {st.sim_s:.0f} s control time in {st.wall_s:.2f} s wall "
                  f"({st.realtime_factor:.1f}x real time)", flush=True)
            out.unlink()
    d, c = min(walls["dyadic"]), min(walls["coupling"])
    print(f"RESULT best of {rounds}: dyadic trial {22 / d:.1f}x, coupling alone {22 / c:.1f}x real time; "
          f"the protocol costs {d / c:.2f}x the rig's own lockstep path")


def checks(c: dict) -> dict:
    e = {k: c[k]["abs_error_deg"] for k in ("CC", "CN", "NC", "NN")}
    kw = {k: c[k]["k_w_mean"] for k in ("CC", "CN", "NC", "NN")}
    mx = {k: c[k]["k_w_max"] for k in ("CN", "NC")}
    return {"abs_error CC < CN < NC < NN": e["CC"] < e["CN"] < e["NC"] < e["NN"],
            "k_w mean CN > CC > NC": kw["CN"] > kw["CC"] > kw["NC"],
            "k_w mean NC, NN within 15 %": abs(kw["NC"] - kw["NN"]) / max(kw["NC"], kw["NN"]) <= 0.15,
            "k_w max CN in [10, 35]": 10 <= mx["CN"] <= 35, "k_w max NC in [10, 35]": 10 <= mx["NC"] <= 35,
            "k_w max CN > NC": mx["CN"] > mx["NC"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--models", nargs="+", default=["3"])
    ap.add_argument("--dir", type=Path, default=Path("bench-dyadic"))
    ap.add_argument("--analyze-only", action="store_true", help="analyse the recordings already in --dir")
    ap.add_argument("--json", type=Path, default=None, help="write everything measured here")
    ap.add_argument("--compare", type=int, default=0, metavar="N",
                    help="only compare one dyadic trial with the coupling alone, N alternating rounds")
    args = ap.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    if args.compare:
        compare(args.compare, args.dir)
        return
    runs, pooled = [], {}
    for model in args.models:
        paths = []
        for seed in args.seeds:
            out = args.dir / f"dyadic-model{model}-seed{seed}.mcap"
            if not args.analyze_only:
                out.unlink(missing_ok=True)
                r = run_one(model, seed, out)
                runs.append(r)
                print(f"model {model} seed {seed}: {r['control_s']:.0f} s control time, loop {r['loop_wall_s']:.1f} s "
                      f"wall ({r['loop_x_real_time']:.1f}x real time), whole run {r['run_wall_s']:.1f} s "
                      f"({r['run_x_real_time']:.1f}x), completed {r['completed']}", flush=True)
            paths.append(out)
        res = analyze_paths(paths)
        pooled[model] = res
        c = res["conditions"]
        print(f"model {model}, seeds {args.seeds} pooled ({len(paths)} sessions):")
        for k in CONDITIONS:
            v = c.get(k)
            if v:
                print(f"  {k}: |e| {v['abs_error_deg']:.3f} deg, k_w mean {v['k_w_mean']:.2f}, "
                      f"max {v['k_w_max']:.2f} Nm/rad ({v['trials']} member-trials)")
        for name, ok in checks(c).items():
            print(f"  {name}: {'holds' if ok else 'NO'}")
    if args.json is not None:
        args.json.write_text(json.dumps({"runs": runs, "pooled": pooled,
                                         "checks": {m: checks(r["conditions"]) for m, r in pooled.items()}},
                                        indent=1))


if __name__ == "__main__":
    main()
