"""A/B of a benchmark between two checkouts, alternating in one run (before/after a change).

    git worktree add /tmp/base <commit>
    .venv/bin/python bench/bench_ab.py --base /tmp/base [--rounds 4] -- bench/bench_lockstep.py --seconds 20 --repeat 1
    .venv/bin/python bench/bench_ab.py --base /tmp/base --same-script --metric "loop CPU best ([0-9.]+) s" \
        -- bench/bench_lockstep.py --seconds 20 --repeat 1

Runs the benchmark script of each checkout in turn, ``--rounds`` times, each in its own
process with that checkout first on ``sys.path`` (this venv's packages, the other
checkout's hicdev), so both see the same machine load. Prints every wall time and the
best and median per side. A shared machine is noisy: read the ratio of one run.
``--same-script`` runs this checkout's benchmark file on both sides (each side's
hicdev), for a benchmark the other checkout lacks or prints differently;
``--metric REGEX`` also compares the number the regex finds in the last line
(e.g. the control loop's own CPU time, without imports and bring-up).
"""

from __future__ import annotations

import argparse
import os
import re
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


def run(checkout: Path, script: list[str], script_home: Path | None = None) -> tuple[float, float, str]:
    """Process wall and CPU time (imports included, the same on both sides) and the script's last line.

    CPU time is the steadier measure on a loaded machine: other processes stretch the wall time.
    """
    env = dict(os.environ, PYTHONPATH=str(checkout))
    t0, c0 = time.perf_counter(), _child_cpu()
    out = subprocess.run([sys.executable, str((script_home or checkout) / script[0]), *script[1:]], cwd=checkout, env=env,
                         check=True, capture_output=True, text=True).stdout
    lines = [ln for ln in out.splitlines() if ln.strip()]
    return time.perf_counter() - t0, _child_cpu() - c0, lines[-1] if lines else ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", type=Path, required=True, help="the other checkout (before the change)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--same-script", action="store_true", help="run this checkout's benchmark file on both sides")
    ap.add_argument("--metric", help="regex with one group: a number in the last line to compare too")
    ap.add_argument("script", nargs=argparse.REMAINDER, help="-- SCRIPT [ARGS]: a benchmark path relative to each checkout")
    args = ap.parse_args()
    script = args.script[1:] if args.script[:1] == ["--"] else args.script
    if not script:
        ap.error("give the benchmark after --")
    sides = {"base": args.base.resolve(), "this": HERE}
    walls: dict[str, list[float]] = {k: [] for k in sides}
    cpus: dict[str, list[float]] = {k: [] for k in sides}
    metrics: dict[str, list[float]] = {k: [] for k in sides}
    for r in range(args.rounds):
        for name in (("base", "this") if r % 2 == 0 else ("this", "base")):
            w, c, last = run(sides[name], script, HERE if args.same_script else None)
            walls[name].append(w)
            cpus[name].append(c)
            if args.metric:
                m = re.search(args.metric, last)
                if m is None:
                    ap.error(f"--metric {args.metric!r} not found in {name}'s last line: {last!r}")
                metrics[name].append(float(m.group(1)))
            print(f"round {r + 1} {name}: wall {w:.2f} s, cpu {c:.2f} s   | {last}", flush=True)
    for name in sides:
        ws, cs = walls[name], cpus[name]
        print(f"RESULT {name} wall best {min(ws):.2f} s, median {statistics.median(ws):.2f} s; cpu best "
              f"{min(cs):.2f} s, median {statistics.median(cs):.2f} s ({sides[name]})")
    for label, d in (("wall", walls), ("cpu", cpus)) + ((("metric", metrics),) if args.metric else ()):
        print(f"RESULT this/base {label}: best ratio {min(d['this']) / min(d['base']):.3f}, median ratio "
              f"{statistics.median(d['this']) / statistics.median(d['base']):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
