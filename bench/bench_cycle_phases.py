"""Where a real-time cycle's time goes, and why a late cycle was late (issue 17: the cause of the p99).

    .venv/bin/python bench/bench_cycle_phases.py [--seconds 10] [--rig rigs/linear-axes.toml] [--frozen]
        [--no-record] [--fifo 0] [--no-slice] [--emulator-other] [--unplaced] [--load N]

Under ``perf sched record -- ...`` (then ``perf sched timehist``) the printed pids say whose
scheduling delays to read and which tasks ran meanwhile (docs/real-time.md).

Runs hicdev's admittance session in real time against the emulated rig in its
own process (as ``hicdev run admittance`` does) and times every cycle's parts:
the sleep (how late ``time.sleep`` returned), the spin, SYNC, waiting for the
answers (with the recorder's hand-over, which real time does meanwhile),
reading the drivers, the safety check and the admittance, and the cycle's end
(heartbeat). The garbage collector's
passes are timed through ``gc.callbacks``; the controller's heartbeats on the
wall clock give the longest silence the drives saw; the five longest stalls
say where they happened. ``--load N`` spins N processes meanwhile (the soak's
load), ``--no-slice`` runs the clock without its short slice,
``--emulator-other`` puts the emulator process under SCHED_OTHER. The session
places the controller and its children as the rig file says (``control_cpu``,
by default the controller on the last CPU, its children on the others);
``--unplaced`` leaves that to the kernel (``control_cpu = "none"``).

Each cycle whose period error is at or beyond the p99 gets one cause, the
first that holds:

- ``work``: the previous cycle's work ended after this deadline (its longest
  part is named: answers, app, end, ...);
- ``gc``: a collection ran in the previous cycle or the sleep;
- ``sleep``: the previous cycle ended in time, but ``time.sleep`` returned
  after the deadline (the kernel woke the process late, or gave its core to
  another);
- ``spin``: sleep returned in time, the spin ended late (the process lost its
  core while spinning).
"""

from __future__ import annotations

import argparse
import collections
import gc
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from hicdev.config import load_rig  # noqa: E402
import hicdev.controllers.loop as loop_module  # noqa: E402
from hicdev.controllers.loop import RealTimeClock  # noqa: E402
from hicdev.session import Session  # noqa: E402

PARTS = ("sync", "answers", "read", "app", "end")


class TimedClock(RealTimeClock):
    """RealTimeClock that keeps, per cycle, when the wait began, when sleep returned and when it woke."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.marks: list[tuple[float, float, float, float]] = []  # (called, deadline, slept, woke)

    def wait(self, k: int) -> float:
        called = time.perf_counter()
        deadline = self.t0 + k * self.period
        if deadline - called > self.spin:
            time.sleep(deadline - called - self.spin)
        slept = time.perf_counter()
        r = super().wait(k)  # the spin (sleep already done: it skips it)
        woke = self.t_last
        self.marks.append((called, deadline, slept, woke))
        return r


def run(args) -> dict:
    spin = [subprocess.Popen([sys.executable, "-c", "while True:\n    pass\n"]) for _ in range(args.load)]
    try:
        return _run(args)
    finally:
        for p in spin:
            p.kill()
            p.wait()


def _run(args) -> dict:
    cfg = load_rig(args.rig)
    if args.unplaced:
        cfg = cfg.model_copy(update={"rig": cfg.rig.model_copy(update={"control_cpu": "none"})})
    out = None if args.no_record else os.path.join(tempfile.mkdtemp(), "phases.mcap")
    sess = Session(cfg, lockstep=False, seed=1, out=out, fifo_priority=args.fifo)
    clock = TimedClock(cfg.period, capacity=int(args.seconds / cfg.period) + 10, fifo_priority=args.fifo,
                       cpu=sess.clock.cpu)  # the session's placement
    sess.clock = clock
    gcs: list[tuple[float, float, int]] = []
    beats: list[float] = []  # wall times the controller's heartbeat was sent
    gc_start = [0.0]

    def on_gc(phase, info):
        if phase == "start":
            gc_start[0] = time.perf_counter()
        else:
            gcs.append((gc_start[0], time.perf_counter(), info["generation"]))

    try:
        if args.emulator_other:
            for tid in os.listdir(f"/proc/{sess.rig.emulator.pid}/task"):
                os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
        pids = {"controller": os.getpid(), "emulator": sess.rig.emulator.pid,
                "recorder": getattr(getattr(sess._file_recorder, "_proc", None), "pid", None)}
        sess.bring_up()
        if args.frozen:
            sess.rig.emulator.freeze_physics()
        app = sess.admittance_app()
        app.start()
        loop = sess.make_loop(app)
        times: list[list[float]] = []
        cur: list[float] = []
        port, inner_wait, inner_app, inner_end = loop.port, loop._wait_answers, app.cycle, loop.on_cycle_end
        inner_sync = port.sync

        def sync():
            inner_sync()
            cur.append(time.perf_counter())

        def wait_answers():
            r = inner_wait()
            cur.append(time.perf_counter())
            return r

        def app_cycle(t, stopped):
            cur.append(time.perf_counter())  # read done (and safety.check follows: counted in app)
            inner_app(t, stopped)
            cur.append(time.perf_counter())

        def end(t):
            inner_end(t)
            cur.append(time.perf_counter())
            times.append(cur.copy())
            cur.clear()

        port.sync, loop._wait_answers, app.cycle, loop.on_cycle_end = sync, wait_answers, app_cycle, end
        beat_id = 0x700 + cfg.rig.master_node_id
        port.taps.append(lambda t, arb, data, rx: beats.append(time.monotonic()) if arb == beat_id and not rx else None)
        gc.callbacks.append(on_gc)
        try:
            loop.run(args.seconds)
        finally:
            gc.callbacks.remove(on_gc)
        stop = sess.safety.stop
    finally:
        sess.close()
    return {"heartbeat_watch_ms": float(cfg.rig.master_timeout_ms), "beats": np.array(beats), "pids": pids, "marks": np.array(clock.marks), "times": np.array(times), "gcs": gcs, "overruns": clock.overruns,
            "stop": stop}


def analyse(r: dict) -> None:
    marks, times = r["marks"], r["times"]
    n = min(len(marks), len(times))
    marks, times = marks[:n], times[:n]
    called, deadline, slept, woke = marks.T
    gcs = [g for g in r["gcs"] if g[0] >= called[0]]  # not the clock's own collect before the first deadline
    err = (woke - deadline) * 1e6
    # parts of cycle k: woke -> sync -> answers -> read -> app -> end
    edges = np.column_stack([woke, times])
    dur = np.diff(edges, axis=1) * 1e6
    work = (times[:, -1] - woke) * 1e6
    print(f"pids {r['pids']} (for perf sched timehist)")
    print(f"cycles {n}, overruns {r['overruns']}, stop {r['stop']}")
    print(f"period error us: p50 {np.percentile(err, 50):.1f} p99 {np.percentile(err, 99):.1f} "
          f"max {err.max():.1f}")
    print(f"work per cycle us: p50 {np.percentile(work, 50):.1f} p99 {np.percentile(work, 99):.1f} "
          f"max {work.max():.1f}")
    for i, name in enumerate(PARTS):
        d = dur[:, i]
        print(f"  {name:8s} p50 {np.percentile(d, 50):7.1f}  p99 {np.percentile(d, 99):7.1f}  max {d.max():8.1f} us")
    oversleep = (slept - np.maximum(called, deadline - 2e-4)) * 1e6  # how late sleep returned past its target
    print(f"sleep return past its target us: p50 {np.percentile(oversleep, 50):.1f} "
          f"p99 {np.percentile(oversleep, 99):.1f} max {oversleep.max():.1f}")
    print(f"gc passes {len(gcs)}: " + ", ".join(f"gen{g} {sum(1 for x in gcs if x[2] == g)}" for g in (0, 1, 2))
          + (f"; longest {max(b - a for a, b, _ in gcs) * 1e6:.0f} us" if gcs else ""))
    if len(r["beats"]) > 1:
        gaps = np.diff(r["beats"]) * 1e3
        print(f"controller heartbeat gaps ms: p50 {np.median(gaps):.1f} max {gaps.max():.1f} "
              f"(the drives stop at {r['heartbeat_watch_ms']:.0f})")
    # The longest stalls: in which part of a cycle (or in the sleep before it) the time went.
    waits = np.column_stack([oversleep, (woke - slept) * 1e6, dur])
    names = ("sleep", "spin") + PARTS
    worst = np.argsort(waits.max(axis=1))[-5:][::-1]
    print("longest stalls: " + "; ".join(f"cycle {k}: {names[int(np.argmax(waits[k]))]} {waits[k].max() / 1e3:.1f} ms"
                                         for k in worst))
    thr = np.percentile(err, 99)
    causes = collections.Counter()
    longest = collections.Counter()
    gc_t = np.array([(a, b) for a, b, _ in gcs]) if gcs else np.zeros((0, 2))
    for k in np.nonzero(err >= thr)[0]:
        if k == 0:
            continue
        prev_end = times[k - 1, -1]
        lo, hi = woke[k - 1], woke[k]
        if len(gc_t) and np.any((gc_t[:, 1] > lo) & (gc_t[:, 0] < hi)):
            causes["gc"] += 1
        elif prev_end > deadline[k]:
            causes["work"] += 1
            longest[PARTS[int(np.argmax(dur[k - 1]))]] += 1
        elif slept[k] > deadline[k]:
            causes["sleep"] += 1
        else:
            causes["spin"] += 1
    print(f"cycles at or beyond p99 ({thr:.1f} us): {dict(causes)}; of 'work', the longest part: {dict(longest)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rig", default="rigs/linear-axes.toml")
    ap.add_argument("--frozen", action="store_true", help="the bare responder (physics frozen)")
    ap.add_argument("--no-record", action="store_true", help="no recording")
    ap.add_argument("--fifo", type=int, default=0)
    ap.add_argument("--load", type=int, default=0, help="processes spinning a CPU each meanwhile (as bench_soak.py)")
    ap.add_argument("--no-slice", action="store_true", help="the controller without its short fair slice (before)")
    ap.add_argument("--unplaced", action="store_true", help="control_cpu = 'none': the kernel places the controller "
                    "and its children (default: the rig file's placement)")
    ap.add_argument("--emulator-other", action="store_true", help="the emulator process under SCHED_OTHER")
    args = ap.parse_args()
    if args.no_slice:
        loop_module.short_slice = lambda: False
    analyse(run(args))


if __name__ == "__main__":
    main()
