"""Benchmark (b): real-time 1 kHz control, hicdev against a bare python-can loop, in one run.

    .venv/bin/python bench/bench_realtime.py [--seconds 60] [--fifo 0]

Both loops use the same clock (sleep to 200 us before the deadline, then
spin) on python-can's virtual bus with the device side on its own thread:

- bare: SYNC + 2 RPDOs out, 2 TPDOs back from a bare answering thread;
- hicdev: the full admittance session on the emulated linear-axes rig (two
  CiA 402 drive emulators, the JR3 emulator, the hand model), recording on.

Printed for each: achieved rate, p50/p99 period error, overruns (a SYNC more
than a period late) and CPU share (process CPU time / wall time, both threads).
The machine stalls at random for up to 100 ms; compare the two within a run.
Goals (issue 2): hicdev p99 <= 1.5x bare p99, CPU share <= 2x bare.
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import tempfile
import threading
import time

import can

from hicdev.config import load_rig
from hicdev.controllers.loop import RealTimeClock
from hicdev.session import run_admittance


def bare_loop(seconds: float, period: float = 0.001, fifo: int = 0) -> dict:
    channel = f"bare-{os.getpid()}"
    ctl = can.Bus(interface="virtual", channel=channel)
    dev = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()
    pack = struct.Struct("<Hi").pack

    def answer():
        n = 0
        while not stop.is_set():
            msg = dev.recv(0.01)
            if msg is not None and msg.arbitration_id == 0x080:
                n += 1
                dev.send(can.Message(arbitration_id=0x185, data=pack(0x1237, n), is_extended_id=False))
                dev.send(can.Message(arbitration_id=0x186, data=pack(0x1237, -n), is_extended_id=False))

    th = threading.Thread(target=answer, daemon=True)
    th.start()
    clock = RealTimeClock(period, capacity=int(seconds / period) + 10, fifo_priority=fifo)
    clock.start()
    w0, c0 = time.perf_counter(), time.process_time()
    late = 0
    for k in range(int(seconds / period)):
        clock.wait(k)
        ctl.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        got = 0
        deadline = time.monotonic() + 0.7 * period
        while got < 2:
            msg = ctl.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                late += 1
                break
            got += 1
        ctl.send(can.Message(arbitration_id=0x205, data=pack(0x000F, k), is_extended_id=False))
        ctl.send(can.Message(arbitration_id=0x206, data=pack(0x000F, -k), is_extended_id=False))
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    stop.set()
    th.join(1)
    ctl.shutdown()
    dev.shutdown()
    st = clock.stats()
    st.update(cpu_share=cpu / wall, late_answers=late, wall_s=wall)
    return st


def hicdev_loop(seconds: float, rig: str, fifo: int = 0) -> dict:
    cfg = load_rig(rig)
    out = os.path.join(tempfile.mkdtemp(), "rt.mcap")
    sess = run_admittance(cfg, seconds, lockstep=False, seed=1, out=out, fifo_priority=fifo)
    s = sess.loop.stats
    st = dict(s.clock)
    st.update(cpu_share=s.cpu_s / s.wall_s, late_answers=s.late_answers, wall_s=s.wall_s,
              safety_stop=str(sess.safety.stop))
    return st


def fmt(name: str, st: dict) -> str:
    return (f"{name:7s} rate {st['achieved_rate_hz']:7.1f} Hz  p50 {st['p50_error_us']:7.1f} us  "
            f"p99 {st['p99_error_us']:7.1f} us  max {st['max_error_us']:8.1f} us  overruns {st['overruns']:4d}  "
            f"late {st['late_answers']:4d}  CPU {100 * st['cpu_share']:5.1f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rig", default="rigs/linear-axes.toml")
    ap.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority for both loops (root), 0 = off")
    args = ap.parse_args()
    bare = bare_loop(args.seconds, fifo=args.fifo)
    print(fmt("bare", bare), flush=True)
    hic = hicdev_loop(args.seconds, args.rig, fifo=args.fifo)
    print(fmt("hicdev", hic), flush=True)
    if hic.get("safety_stop") not in (None, "None"):
        print(f"hicdev run ended with a safety stop: {hic['safety_stop']}")
    r99 = hic["p99_error_us"] / bare["p99_error_us"]
    rcpu = hic["cpu_share"] / bare["cpu_share"]
    print(f"RESULT real time {args.seconds:.0f} s at 1 kHz: p99 ratio {r99:.2f} (goal <= 1.5), "
          f"CPU ratio {rcpu:.2f} (goal <= 2.0)")
    sys.exit(0)


if __name__ == "__main__":
    main()
