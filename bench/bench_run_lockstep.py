"""Benchmark: `hicdev run admittance --lockstep` with recording on, as a lab runs it, best of 3.

    .venv/bin/python bench/bench_run_lockstep.py [--seconds 60] [--rig linear-axes] [--repeat 3] [--seed 1]

Runs ``hicdev run admittance --lockstep --duration SECONDS --seed SEED --out X.mcap``
REPEAT times, each in its own process, the same recording file each time. Prints
for each run the control loop's wall time as the CLI reports it (bring-up and
closing the recording excluded) and the whole process's wall and CPU time
(interpreter start, bring-up, the recorder process and closing included), and
the x real time of each; the result is the best run. The recordings of one
seed must be byte-for-byte the same: each run's SHA-256 is compared with the
first and a difference fails the benchmark. Goal (issue 17 item 5): >= 30x.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_RAN = re.compile(r"ran (\d+) cycles \(([\d.]+) s of control time\) in ([\d.]+) s wall")


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_once(rig: str, seconds: float, seed: int, out: Path) -> tuple[float, float, float, float, str]:
    """(control time, loop wall, process wall, process CPU with the recorder's, recording SHA-256)."""
    hicdev = Path(sys.executable).with_name("hicdev")
    cmd = [str(hicdev), "run", "admittance", "--rig", rig, "--lockstep", "--duration", str(seconds),
           "--seed", str(seed), "--out", str(out)]
    out.unlink(missing_ok=True)  # not --overwrite: older checkouts (bench_ab.py) do not have it
    t0, c0 = time.perf_counter(), _children_cpu()
    res = subprocess.run(cmd, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
    if res.returncode != 0:
        raise SystemExit(f"hicdev run failed ({res.returncode}): {res.stderr.strip().splitlines()[-1:]}")
    m = _RAN.search(res.stderr)
    if m is None:
        raise SystemExit(f"no 'ran N cycles' line in the output of {' '.join(cmd)}")
    return float(m.group(2)), float(m.group(3)), wall, cpu, hashlib.sha256(out.read_bytes()).hexdigest()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rig", default="linear-axes")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    out = Path(tempfile.mkdtemp()) / "bench.mcap"
    loops, procs, digests = [], [], []
    for i in range(args.repeat):
        sim, loop_wall, wall, cpu, digest = run_once(args.rig, args.seconds, args.seed, out)
        loops.append(sim / loop_wall)
        procs.append(sim / wall)
        digests.append(digest)
        print(f"run {i + 1}: {sim:.0f} s simulated; loop {loop_wall:.2f} s wall = {loops[-1]:.1f}x real time; "
              f"process {wall:.2f} s wall = {procs[-1]:.1f}x, CPU {cpu:.2f} s (with the recorder's); "
              f"recording sha256 {digest[:16]}", flush=True)
    same = len(set(digests)) == 1
    print(f"RESULT hicdev run admittance --lockstep, {args.seconds:.0f} s with recording: best {max(loops):.1f}x real "
          f"time (loop), {max(procs):.1f}x (whole process); goal >= 30x; recordings "
          f"{'bit-identical' if same else 'DIFFER'} over {args.repeat} runs of seed {args.seed}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
