"""Soak under load (issue 16 item 4): a real-time 1 kHz admittance session with the arm while both cores are busy.

    .venv/bin/python bench/bench_soak.py [--minutes 30] [--fifo 0] [--load 2] [--rig rigs/linear-axes-arm.toml]
                                         [--json FILE]

The session is the one `hicdev run admittance` runs: the emulated linear-axes
rig with the arm participant, in real time (the emulators in their own
process, over a socket pair), recording through the background recorder
process. Why a loaded run without ``--fifo`` can stop on the drives' heartbeat
watch, measured: docs/real-time.md ("The loaded soak: who starves"). ``--load N`` starts N processes that spin a CPU each (default 2: both
cores of this machine) for the whole run; ``--load 0`` is the unloaded run.

Reported: p50/p99/max period error of the SYNC clock, late cycles (deadlines
skipped after a stall, answers not in by 0.7 period, and cycles more than half a
period late), the resident memory (VmRSS) of every hicdev process (the
controller and the recorder) after the first 10 % of the run and at its end
with the growth in %, whether a safety stop happened, and whether nothing was
lost: the recording's /axes sample count equals the cycle count.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def start_load(n: int) -> list[subprocess.Popen]:
    spin = "while True:\n    pass\n"
    return [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(n)]


def soak(minutes: float, fifo: int, load: int, rig: str, chunk_s: float = 5.0) -> dict:
    from hicdev.config import load_rig
    from hicdev.recording.reader import read_recording
    from hicdev.session import Session

    cfg = load_rig(rig)
    loaders = start_load(load)
    tmp = tempfile.TemporaryDirectory(prefix="hicdev-soak-")
    out = Path(tmp.name) / "soak.mcap"
    try:
        sess = Session(cfg, lockstep=False, out=out, fifo_priority=fifo, command="bench/bench_soak.py")
        try:
            sess.bring_up()
            app = sess.admittance_app()
            app.start()
            loop = sess.make_loop(app)
            pids = {"controller": os.getpid(), "recorder": sess._file_recorder._proc.pid}
            total = minutes * 60.0
            warm = max(chunk_s, 0.1 * total)
            mem0 = mem_peak = None
            t_run = 0.0
            while t_run < total - 1e-9:  # after a stop too: the loop records on, the stop is reported
                step = min(chunk_s, total - t_run)
                loop.run(step)
                t_run += step
                mem = {k: rss_kib(p) for k, p in pids.items()}
                if mem0 is None and t_run >= warm - 1e-9:
                    mem0 = dict(mem)
                mem_peak = mem if mem_peak is None else {k: max(v, mem_peak[k]) for k, v in mem.items()}
            mem1 = {k: rss_kib(p) for k, p in pids.items()}
            stop = sess.safety.stop
            stats = loop.stats
            clock = sess.clock
            cycles = loop.k
        finally:
            sess.close()
        recorder_cpu = sess._file_recorder.child_cpu_s
        rec = read_recording(out)
        samples = len(rec.channels["/axes"]["t"])
    finally:
        for p in loaders:
            p.kill()
            p.wait()
        tmp.cleanup()
    mem0 = mem0 or mem1
    period = cfg.period
    return {
        "minutes": minutes, "load_processes": load, "fifo": sess.clock.fifo_priority, "rig": rig,
        "cycles": cycles, "recorder_cpu_share": round(recorder_cpu / (cycles * period), 3),
        "p50_error_us": clock.percentile_us(50),
        "p99_error_us": clock.percentile_us(99),
        "max_error_us": clock.max_error * 1e6,
        "overruns": sess.clock.overruns,
        "late_answers": stats.late_answers,
        "cycles_over_half_period_late": int(clock.hist[int(0.5 * period * 1e6):].sum()),
        "safety_stop": None if stop is None else f"{stop.cause}: {stop.message} (at {stop.time:.1f} s of control time)",
        "recorded_samples": samples,
        "nothing_lost": samples == cycles,
        "rss_kib_start": mem0, "rss_kib_end": mem1, "rss_kib_peak": mem_peak,
        "rss_growth_pct": {k: round(100.0 * (mem1[k] - mem0[k]) / mem0[k], 2) for k in mem1},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority of the controller (root), 0 = off")
    ap.add_argument("--load", type=int, default=2, help="processes spinning a CPU each during the run")
    ap.add_argument("--rig", default=str(ROOT / "rigs" / "linear-axes-arm.toml"))
    ap.add_argument("--json", default=None, help="also write the result here")
    a = ap.parse_args()
    t0 = time.monotonic()
    r = soak(a.minutes, a.fifo, a.load, a.rig)
    print(f"soak {a.minutes:g} min, {r['load_processes']} load processes, fifo {r['fifo']}: {r['cycles']} cycles "
          f"in {time.monotonic() - t0:.0f} s wall")
    print(f"period error p50 {r['p50_error_us']:.0f} us, p99 {r['p99_error_us']:.0f} us, max {r['max_error_us']:.0f} us; "
          f"overruns {r['overruns']}, late answers {r['late_answers']}, "
          f"cycles > half a period late {r['cycles_over_half_period_late']}")
    print(f"recorder process: {100 * r['recorder_cpu_share']:.1f} % of a core")
    print(f"safety stop: {r['safety_stop'] or 'none'}; recording {r['recorded_samples']} samples for "
          f"{r['cycles']} cycles ({'nothing lost' if r['nothing_lost'] else 'LOST SAMPLES'})")
    for k in r["rss_kib_end"]:
        print(f"memory {k}: {r['rss_kib_start'][k] / 1024:.1f} MiB after warm-up, {r['rss_kib_end'][k] / 1024:.1f} MiB "
              f"at the end ({r['rss_growth_pct'][k]:+.2f} %)")
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
