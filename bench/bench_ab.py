"""A/B of a benchmark between two checkouts, alternating in one run (before/after a change).

    git worktree add /tmp/base <commit>
    .venv/bin/python bench/bench_ab.py --base /tmp/base [--rounds 4] -- bench/bench_lockstep.py --seconds 20 --repeat 1

Runs the benchmark script of each checkout in turn, ``--rounds`` times, each in its own
process with that checkout first on ``sys.path`` (this venv's packages, the other
checkout's hicdev), so both see the same machine load. Prints every wall time and the
best and median per side. A shared machine is noisy: read the ratio of one run.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _child_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run(checkout: Path, script: list[str]) -> tuple[float, float, str]:
    """Process wall and CPU time (imports included, the same on both sides) and the script's last line.

    CPU time is the steadier measure on a loaded machine: other processes stretch the wall time.
    """
    env = dict(os.environ, PYTHONPATH=str(checkout))
    t0, c0 = time.perf_counter(), _child_cpu()
    out = subprocess.run([sys.executable, str(checkout / script[0]), *script[1:]], cwd=checkout, env=env,
                         check=True, capture_output=True, text=True).stdout
    lines = [ln for ln in out.splitlines() if ln.strip()]
    return time.perf_counter() - t0, _child_cpu() - c0, lines[-1] if lines else ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", type=Path, required=True, help="the other checkout (before the change)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("script", nargs=argparse.REMAINDER, help="-- SCRIPT [ARGS]: a benchmark path relative to each checkout")
    args = ap.parse_args()
    script = args.script[1:] if args.script[:1] == ["--"] else args.script
    if not script:
        ap.error("give the benchmark after --")
    sides = {"base": args.base.resolve(), "this": HERE}
    walls: dict[str, list[float]] = {k: [] for k in sides}
    cpus: dict[str, list[float]] = {k: [] for k in sides}
    for r in range(args.rounds):
        for name in (("base", "this") if r % 2 == 0 else ("this", "base")):
            w, c, last = run(sides[name], script)
            walls[name].append(w)
            cpus[name].append(c)
            print(f"round {r + 1} {name}: wall {w:.2f} s, cpu {c:.2f} s   | {last}", flush=True)
    for name in sides:
        ws, cs = walls[name], cpus[name]
        print(f"RESULT {name} wall best {min(ws):.2f} s, median {statistics.median(ws):.2f} s; cpu best "
              f"{min(cs):.2f} s, median {statistics.median(cs):.2f} s ({sides[name]})")
    for label, d in (("wall", walls), ("cpu", cpus)):
        print(f"RESULT this/base {label}: best ratio {min(d['this']) / min(d['base']):.3f}, median ratio "
              f"{statistics.median(d['this']) / statistics.median(d['base']):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
