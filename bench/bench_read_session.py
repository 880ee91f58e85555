"""Benchmark: reading a static and a dynamic protocol session's MCAP for the analysis (issue 4).

Times ``read_session`` of both files (what ``hicdev analyze impedance`` reads before it
analyses), three runs, and prints the best and the median in one RESULT line; the goal is
<= 3 s for the example sessions (100 static and 180 dynamic trials), so the whole analysis
fits its 10 s. With --walk it also times the per-record walk (the old reader) once.

    .venv/bin/python bench/bench_read_session.py [STATIC.mcap DYNAMIC.mcap] [--runs 3] [--walk]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from hicdev.analysis import recordings
from hicdev.analysis.recordings import read_session
from hicdev.recording import reader

DEFAULT = (Path("/tmp/c4/runs/static-seed1.mcap"), Path("/tmp/c4/runs/dynamic-seed1.mcap"))
GOAL_S = 3.0


def time_both(paths: tuple[Path, Path]) -> float:
    t0 = time.perf_counter()
    for p in paths:
        read_session(p)
    return time.perf_counter() - t0


def time_walk(paths: tuple[Path, Path]) -> float:
    t0 = time.perf_counter()
    for p in paths:
        rec = reader.read_channels_walk(p, (*recordings.TOPICS, "/events"))
        assert rec.channels
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", type=Path, default=list(DEFAULT))
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--walk", action="store_true", help="also time the per-record walk once")
    args = ap.parse_args()
    if len(args.paths) != 2:
        ap.error("give a static and a dynamic recording")
    paths = (args.paths[0], args.paths[1])
    mb = sum(p.stat().st_size for p in paths) / 1e6
    times = [time_both(paths) for _ in range(args.runs)]
    extra = f"; per-record walk of the same topics {time_walk(paths):.2f} s" if args.walk else ""
    print(f"RESULT read_session_both_s {min(times):.2f} (median {statistics.median(times):.2f} of {args.runs}; "
          f"{mb:.0f} MB; goal <= {GOAL_S:.0f} s{extra})")


if __name__ == "__main__":
    main()
