"""Benchmark (b): real-time 1 kHz control, hicdev against a bare python-can loop, fairly (issue 17).

    .venv/bin/python bench/bench_realtime.py [--runs 3] [--seconds 15] [--segment 5] [--fifo 0] [--thread]
    .venv/bin/python bench/bench_realtime.py --live      # the live view on against off (issue 14)

Both loops use the same clock (sleep to 200 us before the deadline, then
spin) on the same CPU (the rig file's ``control_cpu``; the session places the
emulator process and recorder on the others, and the bare loop runs against
that placement). The devices answer from another process, over the socket-pair bus a
real-time session uses (hicdev/wire/pair.py), in two ways:

- "emulated rig": the emulated linear-axes rig in its own process, physics and
  all (hicdev/emulator_process.py: two CiA 402 drive emulators, the JR3
  emulator, the hand model), as every real-time session on it runs;
- "bare responder": the same process with its physics frozen
  (``EmulatorProcess.freeze_physics``): every SYNC is answered by the same
  nodes with the same frames, nothing simulated in between.

Four loops, in alternating segments (``--segment`` s each, ``--seconds`` in all
for each loop, per run):

- bare   @ rig : SYNC, wait for the 4 synchronous answers (2 TPDOs, 2 JR3
  frames), send the 2 RPDOs (captured from hicdev's own first cycles) and the
  controller heartbeat every 100 ms; after hicdev's bring-up of the rig;
- hicdev @ rig : the full admittance session (drivers, supervision, safety,
  admittance, recording in its child process);
- bare   @ bare responder, hicdev @ bare responder: the same two, physics frozen.

(a) = hicdev @ rig against bare @ rig; (b) = hicdev @ bare responder against
bare @ bare responder: the controller's own cost, whatever the emulator does.
Printed per loop: achieved rate, p50/p99 period error, overruns (deadlines
skipped after a stall), late answers and CPU share (CPU time / wall time of the
controller process, for hicdev plus its recorder process; never the
emulator's). ``--runs`` runs in a row, every run's ratios and the worst.
``--thread`` adds hicdev with the emulators on a thread of its own process (how
real time ran before issue 17) to each segment, against bare @ rig.
Goals (issue 17, item 3): p99 ratio <= 1.5 and CPU ratio <= 2.0 in every run.

``--live``: hicdev @ rig with the live view on against off, in alternating
segments of the same run. "On" is the Foxglove WebSocket server (``--live`` of
``hicdev run``, in its own process) with a client in another process
subscribed to every topic (bench/foxglove_client.py); its CPU share adds the
live view's process. Goal (issue 14): p99 and CPU at most 10 % worse (ratios
<= 1.10), the median of three runs.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from hicdev.config import load_rig
from hicdev.controllers.loop import RealTimeClock
from hicdev.live import LiveOptions
from hicdev.session import Session, run_admittance
from hicdev.wire.frames import data_frame

SYNC_ID = 0x080


def bare_loop(seconds: float, cfg, fifo: int = 0, frozen: bool = False) -> dict:
    """The bare loop against the emulated rig in its own process, after hicdev's bring-up of it."""
    sess = Session(cfg, lockstep=False, seed=1)
    try:
        sess.bring_up()
        app = sess.admittance_app()
        app.start()
        port = sess.rig.port
        sent, received = [], []
        port.taps.append(lambda t, arb, data, rx: (received if rx else sent).append((arb, data)))
        sess.make_loop(app).run(0.2)  # hicdev's own first cycles: what the devices answer, what it sends
        cycles = sum(1 for arb, _ in sent if arb == SYNC_ID)
        answers = {a for a in {arb for arb, _ in received}
                   if sum(1 for arb, _ in received if arb == a) >= 0.9 * cycles}
        rpdos = {arb: data for arb, data in sent if 0x200 <= arb < 0x580}  # the last set-points of each drive
        if frozen:
            sess.rig.emulator.freeze_physics()
        res = _bare_cycles(port.bus, seconds, cfg, fifo, answers, rpdos, sess.clock.cpu)
    finally:
        sess.close()
    return res


def _bare_cycles(bus, seconds: float, cfg, fifo: int, answers: set, rpdos: dict, cpu: int | None) -> dict:
    period = cfg.period
    beat = data_frame(0x700 + cfg.rig.master_node_id, b"\x05")
    beat_every = int(round(cfg.rig.master_heartbeat_ms * 1e-3 / period))
    sync = data_frame(SYNC_ID, b"")
    out = [data_frame(arb, data) for arb, data in sorted(rpdos.items())]
    n_answers = len(answers)
    clock = RealTimeClock(period, capacity=int(seconds / period) + 10, fifo_priority=fifo, cpu=cpu)  # hicdev's placement
    clock.start()
    w0, c0 = time.perf_counter(), time.process_time()
    late = 0
    try:
        for k in range(int(seconds / period)):
            clock.wait(k)
            bus.send(sync)
            got = 0
            deadline = time.monotonic() + 0.7 * period
            while got < n_answers:
                msg = bus.recv(max(0.0, deadline - time.monotonic()))
                if msg is None:
                    late += 1
                    break
                if msg.arbitration_id in answers:
                    got += 1
            for m in out:
                bus.send(m)
            if k % beat_every == 0:
                bus.send(beat)
    finally:
        clock.stop()  # the thread as before: the next segment's children must not inherit its slice
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return {"errors": clock.errors[: clock.n].copy(), "overruns": clock.overruns, "late": late,
            "wall": wall, "cpu": cpu, "span": clock.t_last - clock.t_first, "cycles": clock.n, "stop": None}


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process so far (/proc/PID/stat)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def hicdev_loop(seconds: float, cfg, fifo: int = 0, live: bool = False, frozen: bool = False,
                thread: bool = False) -> dict:
    out = os.path.join(tempfile.mkdtemp(), "rt.mcap")
    client = []

    def watch(sess) -> None:  # a viewer subscribed to every topic, in its own process
        url = sess.live.publishers[0].url
        client.append(subprocess.Popen([sys.executable, os.path.join(os.path.dirname(__file__), "foxglove_client.py"),
                                        url], stdout=subprocess.PIPE, text=True))

    children = {}

    def after_bring_up(sess):
        if frozen:  # after bring-up (the JR3 tare needs its filter running)
            sess.rig.emulator.freeze_physics()
        # The recorder's (and live view's) CPU from here on: not their interpreters' start-up.
        procs = [getattr(sess._file_recorder, "_proc", None)] + [getattr(p, "_proc", None)
                                                                for p in (sess.live.publishers if sess.live else [])]
        children.update({p.pid: proc_cpu_s(p.pid) for p in procs if p is not None})
        return None

    sess = run_admittance(cfg, seconds, lockstep=False, seed=1, out=out, fifo_priority=fifo,
                          live=LiveOptions("127.0.0.1", 0) if live else None, on_session=watch if live else None,
                          status=after_bring_up, emulator_process=not thread)
    s, clock = sess.loop.stats, sess.clock
    res = {"errors": clock.errors[: clock.n].copy(), "overruns": clock.overruns, "late": s.late_answers,
           "wall": s.wall_s, "cpu": s.cpu_s + sess.recorder.child_cpu_s - sum(children.values()),
           "span": clock.t_last - clock.t_first,
           "cycles": clock.n, "stop": sess.safety.stop}
    if live:
        client[0].terminate()
        res["received"] = int(client[0].communicate(timeout=10)[0].strip() or 0)
        res["dropped"] = sess.live.dropped_messages
        live_pid = sess.live.publishers[0]._proc.pid
        res["live_cpu"] = sess.live.publisher_cpu_s - children.get(live_pid, 0.0)  # its start-up is subtracted
        res["cpu"] += sess.live.publisher_cpu_s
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
    return (f"{name:12s} rate {st['achieved_rate_hz']:7.1f} Hz  p50 {st['p50_error_us']:7.1f} us  "
            f"p99 {st['p99_error_us']:7.1f} us  max {st['max_error_us']:8.1f} us  overruns {st['overruns']:4d}  "
            f"late {st['late_answers']:4d}  CPU {100 * st['cpu_share']:5.1f} %")


LOOPS = {"bare@rig": lambda a, cfg: bare_loop(a.segment, cfg, a.fifo),
         "hicdev@rig": lambda a, cfg: hicdev_loop(a.segment, cfg, a.fifo),
         "bare@bare": lambda a, cfg: bare_loop(a.segment, cfg, a.fifo, frozen=True),
         "hicdev@bare": lambda a, cfg: hicdev_loop(a.segment, cfg, a.fifo, frozen=True),
         "thread@rig": lambda a, cfg: hicdev_loop(a.segment, cfg, a.fifo, thread=True)}
RATIOS = (("(a) hicdev/bare, emulated rig", "hicdev@rig", "bare@rig"),
          ("(b) hicdev/bare, bare responder", "hicdev@bare", "bare@bare"),
          ("    emulator on a thread/bare", "thread@rig", "bare@rig"))


def p99(r: dict) -> float:
    return float(np.percentile(np.abs(r["errors"]), 99) * 1e6)


def one_run(args, cfg, names: list[str]) -> dict:
    parts: dict[str, list] = {n: [] for n in names}
    for i in range(max(1, round(args.seconds / args.segment))):
        for n in names:
            parts[n].append(LOOPS[n](args, cfg))
            if parts[n][-1]["stop"] is not None:
                print(f"  segment {i + 1}: {n} ended with a safety stop: {parts[n][-1]['stop']}")
        print(f"  segment {i + 1}: p99 " + ", ".join(f"{n} {p99(parts[n][-1]):.0f} us" for n in names), flush=True)
    return {n: pool(p) for n, p in parts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="runs in a row")
    ap.add_argument("--seconds", type=float, default=15.0, help="seconds of each loop in all, per run")
    ap.add_argument("--segment", type=float, default=5.0, help="seconds per alternating segment")
    ap.add_argument("--rig", default="rigs/linear-axes.toml")
    ap.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority for both loops (root), 0 = off")
    ap.add_argument("--thread", action="store_true", help="also hicdev with the emulators on a thread (before)")
    ap.add_argument("--live", action="store_true", help="hicdev with the live view on against off (issue 14)")
    args = ap.parse_args()
    cfg = load_rig(args.rig)
    if args.live:
        return live_main(args, cfg)
    names = ["bare@rig", "hicdev@rig", "bare@bare", "hicdev@bare"] + (["thread@rig"] if args.thread else [])
    worst: dict[str, list] = {}
    for run in range(args.runs):
        print(f"run {run + 1} of {args.runs}:", flush=True)
        st = one_run(args, cfg, names)
        for n in names:
            print("  " + fmt(n, st[n]))
        for label, num, den in RATIOS:
            if num in st:
                r99 = st[num]["p99_error_us"] / st[den]["p99_error_us"]
                rcpu = st[num]["cpu_share"] / st[den]["cpu_share"]
                w = worst.setdefault(label, [0.0, 0.0])
                w[0], w[1] = max(w[0], r99), max(w[1], rcpu)
                print(f"RESULT run {run + 1} {label}: p99 ratio {r99:.2f} (goal <= 1.5), CPU ratio {rcpu:.2f} "
                      f"(goal <= 2.0)", flush=True)
    for label, (r99, rcpu) in worst.items():
        print(f"WORST of {args.runs} runs {label}: p99 ratio {r99:.2f}, CPU ratio {rcpu:.2f} "
              f"({args.seconds:.0f} s per loop per run at 1 kHz, {args.segment:.0f} s segments, alternating)")
    sys.exit(0)


def live_main(args, cfg) -> None:
    ratios = []
    for run in range(args.runs):
        off, on = [], []
        for i in range(max(1, round(args.seconds / args.segment))):
            off.append(hicdev_loop(args.segment, cfg, fifo=args.fifo))
            on.append(hicdev_loop(args.segment, cfg, fifo=args.fifo, live=True))
            for name, r in (("off", off[-1]), ("on", on[-1])):
                if r["stop"] is not None:
                    print(f"  segment {i + 1}: live {name} ended with a safety stop: {r['stop']}")
            print(f"  segment {i + 1}: live off p99 {p99(off[-1]):.0f} us, on p99 {p99(on[-1]):.0f} us, the client "
                  f"received {on[-1]['received']} messages, dropped {on[-1]['dropped']}", flush=True)
        a, b = pool(off), pool(on)
        print("  " + fmt("off", a))
        print("  " + fmt("on", b))
        r99 = b["p99_error_us"] / a["p99_error_us"]
        rcpu = b["cpu_share"] / a["cpu_share"]
        ratios.append((r99, rcpu))
        print(f"RESULT run {run + 1} live view: p99 ratio {r99:.2f} (goal <= 1.10), CPU ratio {rcpu:.2f} (goal <= "
              f"1.10); client received {sum(r['received'] for r in on)} messages, dropped "
              f"{sum(r['dropped'] for r in on)}; the live view's process used "
              f"{100 * sum(r['live_cpu'] for r in on) / sum(r['wall'] for r in on):.1f} % of a core", flush=True)
    med = np.median(np.array(ratios), axis=0)
    print(f"MEDIAN of {args.runs} runs live view: p99 ratio {med[0]:.2f}, CPU ratio {med[1]:.2f}; worst p99 ratio "
          f"{max(r[0] for r in ratios):.2f}, worst CPU ratio {max(r[1] for r in ratios):.2f} ({args.seconds:.0f} s "
          f"per mode per run at 1 kHz, {args.segment:.0f} s segments, alternating)")


if __name__ == "__main__":
    main()
