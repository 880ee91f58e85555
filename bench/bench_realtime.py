"""Benchmark (b): real-time 1 kHz control, hicdev against a bare python-can loop, in one run.

    .venv/bin/python bench/bench_realtime.py [--seconds 60] [--segment 10] [--fifo 0]

Both loops use the same clock (sleep to 200 us before the deadline, then
spin) on python-can's virtual bus with the device side on its own thread:

- bare: SYNC + 2 RPDOs out, 2 TPDOs back from a bare answering thread;
- hicdev: the full admittance session on the emulated linear-axes rig (two
  CiA 402 drive emulators, the JR3 emulator, the hand model), recording on.

Printed for each: achieved rate, p50/p99 period error, overruns (deadlines
skipped after a stall) and CPU share (CPU time / wall time: both threads, and
for hicdev the recorder process too). The machine stalls at random for up to
100 ms and its stalls come and go over minutes, so the two loops run in
alternating segments (``--segment`` seconds each, ``--seconds`` in all for
each loop) and the statistics pool each loop's segments.
Goals (issue 2): hicdev p99 <= 1.5x bare p99, CPU share <= 2x bare.

``--live``: instead of bare against hicdev, hicdev with the live view on against
hicdev with it off, in alternating segments of the same run. "On" is the
Foxglove WebSocket server (``--live`` of ``hicdev run``) with a client in another
process subscribed to every topic (bench/foxglove_client.py). Goal (issue 14):
p99 and CPU share at most 10 % worse (ratios <= 1.10).
"""

from __future__ import annotations

import argparse
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time

import can
import numpy as np

from hicdev.config import load_rig
from hicdev.controllers.loop import RealTimeClock
from hicdev.live import LiveOptions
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
    return {"errors": clock.errors[: clock.n].copy(), "overruns": clock.overruns, "late": late,
            "wall": wall, "cpu": cpu, "span": clock.t_last - clock.t_first, "cycles": clock.n}


def hicdev_loop(seconds: float, cfg, fifo: int = 0, live: bool = False) -> dict:
    out = os.path.join(tempfile.mkdtemp(), "rt.mcap")
    client = []

    def watch(sess) -> None:  # a viewer subscribed to every topic, in its own process
        url = sess.live.publishers[0].url
        client.append(subprocess.Popen([sys.executable, os.path.join(os.path.dirname(__file__), "foxglove_client.py"),
                                        url], stdout=subprocess.PIPE, text=True))

    sess = run_admittance(cfg, seconds, lockstep=False, seed=1, out=out, fifo_priority=fifo,
                          live=LiveOptions("127.0.0.1", 0) if live else None, on_session=watch if live else None)
    s, clock = sess.loop.stats, sess.clock
    res = {"errors": clock.errors[: clock.n].copy(), "overruns": clock.overruns, "late": s.late_answers,
           "wall": s.wall_s, "cpu": s.cpu_s + sess.recorder.child_cpu_s, "span": clock.t_last - clock.t_first,
           "cycles": clock.n, "stop": sess.safety.stop}
    if live:
        client[0].terminate()
        res["received"] = int(client[0].communicate(timeout=10)[0].strip() or 0)
        res["dropped"] = sess.live.dropped_messages
        res["live_cpu"] = sess.live.thread_cpu_s
    return res


def pool(parts: list[dict]) -> dict:
    e = np.abs(np.concatenate([p["errors"] for p in parts]))
    span = sum(p["span"] for p in parts)
    return {"achieved_rate_hz": sum(p["cycles"] - 1 for p in parts) / span,
            "p50_error_us": float(np.percentile(e, 50) * 1e6), "p99_error_us": float(np.percentile(e, 99) * 1e6),
            "max_error_us": float(e.max() * 1e6), "overruns": sum(p["overruns"] for p in parts),
            "late_answers": sum(p["late"] for p in parts),
            "cpu_share": sum(p["cpu"] for p in parts) / sum(p["wall"] for p in parts)}


def fmt(name: str, st: dict) -> str:
    return (f"{name:7s} rate {st['achieved_rate_hz']:7.1f} Hz  p50 {st['p50_error_us']:7.1f} us  "
            f"p99 {st['p99_error_us']:7.1f} us  max {st['max_error_us']:8.1f} us  overruns {st['overruns']:4d}  "
            f"late {st['late_answers']:4d}  CPU {100 * st['cpu_share']:5.1f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds of each loop in all")
    ap.add_argument("--segment", type=float, default=10.0, help="seconds per alternating segment")
    ap.add_argument("--rig", default="rigs/linear-axes.toml")
    ap.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority for both loops (root), 0 = off")
    ap.add_argument("--live", action="store_true", help="hicdev with the live view on against off (issue 14)")
    args = ap.parse_args()
    cfg = load_rig(args.rig)
    if args.live:
        return live_main(args, cfg)
    bare, hic = [], []
    for i in range(max(1, round(args.seconds / args.segment))):
        bare.append(bare_loop(args.segment, fifo=args.fifo))
        hic.append(hicdev_loop(args.segment, cfg, fifo=args.fifo))
        if hic[-1]["stop"] is not None:
            print(f"segment {i + 1}: hicdev run ended with a safety stop: {hic[-1]['stop']}")
        print(f"segment {i + 1}: bare p99 {np.percentile(np.abs(bare[-1]['errors']), 99) * 1e6:.0f} us, "
              f"hicdev p99 {np.percentile(np.abs(hic[-1]['errors']), 99) * 1e6:.0f} us", flush=True)
    b, h = pool(bare), pool(hic)
    print(fmt("bare", b))
    print(fmt("hicdev", h))
    r99 = h["p99_error_us"] / b["p99_error_us"]
    rcpu = h["cpu_share"] / b["cpu_share"]
    print(f"RESULT real time {args.seconds:.0f} s per loop at 1 kHz ({args.segment:.0f} s segments, alternating): "
          f"p99 ratio {r99:.2f} (goal <= 1.5), CPU ratio {rcpu:.2f} (goal <= 2.0)")
    sys.exit(0)


def live_main(args, cfg) -> None:
    off, on = [], []
    for i in range(max(1, round(args.seconds / args.segment))):
        off.append(hicdev_loop(args.segment, cfg, fifo=args.fifo))
        on.append(hicdev_loop(args.segment, cfg, fifo=args.fifo, live=True))
        for name, r in (("off", off[-1]), ("on", on[-1])):
            if r["stop"] is not None:
                print(f"segment {i + 1}: live {name} ended with a safety stop: {r['stop']}")
        print(f"segment {i + 1}: live off p99 {np.percentile(np.abs(off[-1]['errors']), 99) * 1e6:.0f} us, "
              f"on p99 {np.percentile(np.abs(on[-1]['errors']), 99) * 1e6:.0f} us, the client received "
              f"{on[-1]['received']} messages, dropped {on[-1]['dropped']}", flush=True)
    a, b = pool(off), pool(on)
    print(fmt("off", a))
    print(fmt("on", b))
    r99 = b["p99_error_us"] / a["p99_error_us"]
    rcpu = b["cpu_share"] / a["cpu_share"]
    print(f"RESULT live view {args.seconds:.0f} s per mode at 1 kHz ({args.segment:.0f} s segments, alternating): "
          f"p99 ratio {r99:.2f} (goal <= 1.10), CPU ratio {rcpu:.2f} (goal <= 1.10); client received "
          f"{sum(r['received'] for r in on)} messages, dropped {sum(r['dropped'] for r in on)}; the publishing thread "
          f"used {100 * sum(r['live_cpu'] for r in on) / sum(r['wall'] for r in on):.1f} % of a core")


if __name__ == "__main__":
    main()
