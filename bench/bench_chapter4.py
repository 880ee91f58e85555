"""Benchmark of chapter 4 end to end (issue 4): the 180-trial dynamic protocol in lockstep
(goal <= 3 min wall) and the whole impedance analysis of a static plus a dynamic session
(goal <= 10 s), on rigs/linear-axes-arm.toml.

    .venv/bin/python bench/bench_chapter4.py [--seed N] [--out DIR] [--static FILE] [--dynamic FILE]

Records protocols/static_posture.toml and protocols/dynamic_reaching.toml (unless
--static/--dynamic give existing recordings), times them, times the analysis (reading the
MCAPs, all three methods, ground-truth metrics, plots) and prints RESULT lines and the
tables. Run one at a time: it keeps one core busy for a few minutes.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hicdev.analysis.recordings import read_session  # noqa: E402
from hicdev.analysis.report import analyze_sessions, format_tables, report_json  # noqa: E402
from hicdev.config import load_rig  # noqa: E402
from hicdev.experiment.engine import run_protocol  # noqa: E402

RIG = ROOT / "rigs" / "linear-axes-arm.toml"
RUN_LIMIT_S = 180.0
ANALYSIS_LIMIT_S = 10.0


def record(protocol: str, seed: int, out: Path) -> float:
    w0 = time.perf_counter()
    run = run_protocol(ROOT / "protocols" / protocol, load_rig(RIG), lockstep=True, seed=seed, out=out,
                       command=f"bench_chapter4 {protocol} --seed {seed}")
    wall = time.perf_counter() - w0
    if not run.completed:
        raise SystemExit(f"{protocol}: the session did not complete ({run.app.summary()})")
    st = run.session.loop.stats
    print(f"RESULT {Path(protocol).stem}_wall_s {wall:.1f} ({len(run.plan.trials)} trials, "
          f"{st.sim_s:.0f} s of control time, {st.realtime_factor:.1f}x real time)", flush=True)
    return wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="folder for the recordings and the report")
    ap.add_argument("--static", type=Path, default=None, help="an existing static session recording")
    ap.add_argument("--dynamic", type=Path, default=None, help="an existing dynamic session recording")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="chapter4-"))
    out.mkdir(parents=True, exist_ok=True)
    ok = True
    static, dynamic = args.static, args.dynamic
    if dynamic is None:
        dynamic = out / f"dynamic-seed{args.seed}.mcap"
        ok &= record("dynamic_reaching.toml", args.seed, dynamic) <= RUN_LIMIT_S
    if static is None:
        static = out / f"static-seed{args.seed}.mcap"
        record("static_posture.toml", args.seed, static)
    times = []
    for _ in range(3):
        w0 = time.perf_counter()
        rep = analyze_sessions(read_session(static), read_session(dynamic), report_dir=out / "report")
        times.append(time.perf_counter() - w0)
    best = min(times)
    ok &= best <= ANALYSIS_LIMIT_S
    print(f"RESULT analysis_wall_s {best:.2f} (read both MCAPs + static + dynamic + truth + plots; runs "
          f"{', '.join(f'{t:.2f}' for t in times)}; limit {ANALYSIS_LIMIT_S:.0f} s)")
    js = report_json(rep)
    print(f"RESULT cutoff_hz {js['cutoff_hz'][0]:.2f} {js['cutoff_hz'][1]:.2f}")
    for name, v in js["nrmse_percent"].items():
        if v:
            print(f"RESULT nrmse_{name} " + " ".join(f"{k}={x:.2f}" for k, x in v.items()))
    for name, v in js["nae_percent"].items():
        print(f"RESULT nae_{name} " + " ".join(f"{k}=[{', '.join(f'{x:.1f}' for x in vals)}]"
                                               for k, vals in v.items() if vals is not None))
    print()
    print(format_tables(rep))
    print(f"recordings and report in {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
