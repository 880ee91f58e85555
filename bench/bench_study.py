"""Benchmark of studies on Dask (issue 15): 1 worker against 2 on the same study, and the
scheduling overhead per task (goals: 2 workers >= 1.5x faster than 1; overhead < 5 % of a task).

    .venv/bin/python bench/bench_study.py [--seeds N] [--trials N] [--workers 1 2]

The study is the shipped chapter-4 pair (protocols/static_posture.toml and
protocols/dynamic_reaching.toml on rigs/linear-axes-arm.toml) cut down with grid
overrides to one dynamic block of --trials trials (20 perturbed) and two static
postures, so a task takes about 20 s of CPU instead of 85 s; each worker count
runs the same tasks from scratch on a fresh LocalCluster. Prints RESULT lines:
wall from the first submission to the last result (cluster start apart), the mean
task time, the speed-up, and the overhead per task: the gaps between one task's end
and the next one's start on the same worker, and the wall not spent in tasks
(1 worker). The machine's load average before each run says how shared it was.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hicdev.study.runner import run_study  # noqa: E402
from hicdev.study.spec import parse_study  # noqa: E402

SPEEDUP_GOAL = 1.5
OVERHEAD_GOAL = 0.05


def study_text(seeds: int, trials: int) -> str:
    return f"""
[study]
name = "bench_study"
rig = "{ROOT / 'rigs' / 'linear-axes-arm.toml'}"
analysis = "impedance"
seeds = {list(range(1, seeds + 1))}
[protocols]
static = "{ROOT / 'protocols' / 'static_posture.toml'}"
dynamic = "{ROOT / 'protocols' / 'dynamic_reaching.toml'}"
[[points]]
label = "short"
[points.set]
"protocol.dynamic.task.blocks" = 1
"protocol.dynamic.task.trials_per_block" = {trials}
"protocol.dynamic.task.perturbed_per_block" = 20
"protocol.dynamic.perturbation.repetitions" = 1
"protocol.static.task.positions" = [[0.0, 0.45], [0.0, 0.55]]
"""


def measure(study, workers: int, out: Path) -> dict:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    run = run_study(study, out, workers=workers, stream=None)
    total = time.perf_counter() - t0
    recs = run.records
    if any(r["status"] != "done" for r in recs):
        raise SystemExit(f"{workers} workers: a task failed: {[r.get('error') for r in recs if r['status'] != 'done']}")
    body = [sum(r["wall_s"].values()) for r in recs]
    by_worker: dict[str, list] = {}
    for r in recs:
        by_worker.setdefault(r["worker"], []).append((r["started"], r["finished"]))
    gaps = [b[0] - a[1] for spans in by_worker.values() for a, b in zip(sorted(spans), sorted(spans)[1:])]
    cpu = sum(r["cpu_s"] for r in recs)
    return {"workers": workers, "wall": run.wall_s, "startup": total - run.wall_s, "load": load,
            "load_after": os.getloadavg()[0], "task_mean": sum(body) / len(body), "task_sum": sum(body),
            "cpu_mean": cpu / len(recs), "cores": cpu / run.wall_s, "gaps": gaps, "n": len(recs)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=4, help="tasks per run (one per seed)")
    ap.add_argument("--trials", type=int, default=30, help="trials of the dynamic session (20 perturbed)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    study = parse_study(study_text(args.seeds, args.trials), str(ROOT / "bench" / "bench_study.toml"))
    base = Path(tempfile.mkdtemp(prefix="bench-study-"))
    print(f"{len(study.tasks)} tasks per run, {os.cpu_count()} cores; study folders in {base}", flush=True)
    res = []
    for w in args.workers:
        m = measure(study, w, base / f"workers{w}")
        res.append(m)
        gap = sum(m["gaps"]) / len(m["gaps"]) if m["gaps"] else float("nan")
        print(f"RESULT workers={w} wall_s {m['wall']:.1f} (cluster start {m['startup']:.1f} s apart; load average "
              f"before {m['load']:.2f}, after {m['load_after']:.2f}); task_mean_s {m['task_mean']:.1f}; "
              f"task_cpu_s {m['cpu_mean']:.1f}; cores_obtained {m['cores']:.2f} (the tasks' CPU / wall); "
              f"gap_between_tasks_s {gap:.3f} ({100 * gap / m['task_mean']:.2f} % of a task)", flush=True)
        if w == 1:
            idle = (m["wall"] - m["task_sum"]) / m["n"]
            print(f"RESULT overhead_per_task_s {idle:.3f} ({100 * idle / m['task_mean']:.2f} % of a task; goal "
                  f"< {100 * OVERHEAD_GOAL:.0f} %): wall not spent in tasks with 1 worker, per task", flush=True)
    ok = True
    one = next((m for m in res if m["workers"] == 1), None)
    for m in res:
        if one is not None and m["workers"] > 1:
            s = one["wall"] / m["wall"]
            print(f"RESULT speedup_{m['workers']}_workers {s:.2f}x (goal >= {SPEEDUP_GOAL}x with 2); mean task "
                  f"{m['task_mean']:.1f} s against {one['task_mean']:.1f} s with 1 worker; CPU per task "
                  f"{m['cpu_mean']:.1f} s against {one['cpu_mean']:.1f} s; the cores the study obtained "
                  f"{m['cores']:.2f} against {one['cores']:.2f}: the speed-up the machine allowed "
                  f"{m['cores'] / one['cores'] * one['cpu_mean'] / m['cpu_mean']:.2f}x")
            ok &= m["workers"] != 2 or s >= SPEEDUP_GOAL
        if m["gaps"]:
            ok &= max(m["gaps"]) < OVERHEAD_GOAL * m["task_mean"]
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
