"""Recording benchmarks: data lost to SIGKILL (benchmark (c) of the issue) and cost per control cycle.

    .venv/bin/python bench/bench_recording_kill.py kill  [--kills 20] [--rate 1000] [--flush-interval 0.05] [--background]
    .venv/bin/python bench/bench_recording_kill.py cycle [--cycles 20000]

``kill``: a child process records a 1 kHz rig-like load paced by the wall
clock (7 CAN frames and 4 channel samples per cycle, control time = monotonic
seconds since start) and, after each cycle, stores the last control time it
handed to the recorder in a memory-mapped side file (page cache survives
SIGKILL). The parent kills it with SIGKILL at a random moment, reads the
killed file and reports lost data = last handed-over time - last recorded time.
With --background the child records through BackgroundRecorder, as a session
does: the recorder process outlives the killed controller and finishes the
file, so it is complete (not truncated) and loses only what was not yet sent.

``cycle``: the same per-cycle load in a tight loop (lockstep-like, data time
advancing 1 ms per cycle) and its wall cost per cycle, for the recorder as
built and for two alternatives (json.dumps per sample; mcap's own Writer).
"""

from __future__ import annotations

import argparse
import json
import math
import mmap
import os
import random
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hicdev.recording import Recorder, read_recording

SIDE = struct.Struct("<d")

AXES = {"x1": "m", "x2": "m", "v1": "m/s", "v2": "m/s", "target1": "m", "target2": "m",
        "statusword1": "", "statusword2": ""}
FORCE = {"fx": "N", "fy": "N", "fz": "N", "mx": "N m", "my": "N m", "mz": "N m"}
ADM = {"u1": "N", "u2": "N", "upert1": "N", "upert2": "N", "v1": "m/s", "v2": "m/s", "a1": "m/s^2", "a2": "m/s^2"}
CTRL = {"mode": "", "overruns": "", "period_error": "s"}
FRAMES = ((0x080, b""), (0x201, b"\x10\x27\x00\x00"), (0x202, b"\x20\x4e\x00\x00"),
          (0x181, b"\x37\x06\x10\x27\x00\x00"), (0x182, b"\x37\x06\x20\x4e\x00\x00"),
          (0x1A0, b"\x01\x02\x03\x04\x05\x06\x07\x08"), (0x1A1, b"\x11\x12\x13\x14\x15\x16\x17\x18"))


class Load:
    """One rig-like control cycle worth of recorder calls."""

    def __init__(self, rec: Recorder):
        self.rec = rec
        self.ch = (rec.define_channel("/axes", AXES), rec.define_channel("/force", FORCE),
                   rec.define_channel("/admittance", ADM), rec.define_channel("/controller", CTRL))

    def cycle(self, t: float, k: int) -> None:
        frame = self.rec.frame
        for i, (arb_id, data) in enumerate(FRAMES):
            frame(t, arb_id, data, i >= 3)
        s = math.sin(t)
        axes, force, adm, ctrl = self.ch
        axes.write(t, (0.1 * s, -0.1 * s, 0.3 * s, -0.3 * s, 0.1 * s + 1e-4, -0.1 * s, 0x1637, 0x1637))
        force.write(t, (3.1 * s, -2.2 * s, 9.81 + s, 0.01 * s, -0.02 * s, 0.003 * s))
        adm.write(t, (3.1 * s, -2.2 * s, 0.0, 0.0, 0.3 * s, -0.3 * s, 1.2 * s, -1.2 * s))
        ctrl.write(t, ("run", k // 1000, 1e-5 * s))
        self.rec.tick(t)


# -- kill ------------------------------------------------------------------

def child(out: str, side: str, rate: float, flush_interval: float, duration: float,
          background: bool = False) -> None:
    with open(side, "r+b") as f:
        mm = mmap.mmap(f.fileno(), SIDE.size)
    if background:
        from hicdev.recording.background import BackgroundRecorder as make
    else:
        make = Recorder
    rec = make(out, metadata={"bench": {"what": "kill"}}, flush_interval=flush_interval)
    load = Load(rec)
    period = 1.0 / rate
    t0 = time.monotonic()
    k = 0
    while True:
        t = time.monotonic() - t0
        if t > duration:
            break
        load.cycle(t, k)
        SIDE.pack_into(mm, 0, t)  # handed over: the recorder has everything up to t
        k += 1
        wait = t0 + k * period - time.monotonic()
        if wait > 0:
            time.sleep(wait)
    rec.close()


def last_recorded(path: str) -> tuple[float, bool]:
    r = read_recording(path)
    ends = [float(r.frames.t.max())] if len(r.frames) else []
    ends += [float(c["t"].max()) for c in r.channels.values() if len(c["t"])]
    return (max(ends) if ends else 0.0), r.truncated


def one_kill(tmp: Path, i: int, rate: float, flush_interval: float, rng: random.Random,
             background: bool = False) -> tuple[float, bool]:
    out, side = tmp / f"kill{i}.mcap", tmp / f"kill{i}.side"
    side.write_bytes(SIDE.pack(-1.0))
    proc = subprocess.Popen([sys.executable, __file__, "child", str(out), str(side), "--rate", str(rate),
                             "--flush-interval", str(flush_interval)] + (["--background"] if background else []))
    kill_at = rng.uniform(0.4, 1.2)  # of control time in the child
    deadline = time.monotonic() + 30
    while SIDE.unpack(side.read_bytes())[0] < kill_at:
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"child ended early (rc={proc.returncode})")
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    handed = SIDE.unpack(side.read_bytes())[0]
    recorded, truncated = last_recorded(str(out))
    deadline = time.monotonic() + 10
    while background and truncated and time.monotonic() < deadline:
        time.sleep(0.05)  # the recorder process is finishing the file
        recorded, truncated = last_recorded(str(out))
    return handed - recorded, truncated


def run_kills(kills: int, rate: float, flush_interval: float, seed: int, background: bool = False) -> None:
    rng = random.Random(seed)
    losses, not_truncated = [], 0
    with tempfile.TemporaryDirectory() as d:
        for i in range(kills):
            loss, truncated = one_kill(Path(d), i, rate, flush_interval, rng, background)
            losses.append(loss * 1e3)
            not_truncated += not truncated
            print(f"kill {i + 1:3d}: lost {loss * 1e3:6.1f} ms of data")
    p50, mx = statistics.median(losses), max(losses)
    print(f"\n{kills} SIGKILLs at {rate:.0f} Hz, flush_interval {flush_interval * 1e3:.0f} ms: "
          f"lost data p50 {p50:.1f} ms, max {mx:.1f} ms; files read as truncated: {kills - not_truncated}/{kills}"
          f"{' (background recorder)' if background else ''}")
    print(f"README: SIGKILL mid-run loses p50 {p50:.0f} ms / max {mx:.0f} ms of data "
          f"({kills} kills, 1 kHz, flush every {flush_interval * 1e3:.0f} ms; bench/bench_recording_kill.py kill)")


# -- cycle -----------------------------------------------------------------

def time_recorder(cycles: int) -> tuple[float, float]:
    """(us per cycle all in, us per cycle of hot-path calls only)."""
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(os.path.join(d, "c.mcap"))
        load = Load(rec)
        t0 = time.perf_counter()
        for k in range(cycles):
            load.cycle(k * 1e-3, k)
        rec.close()
        total = time.perf_counter() - t0
        rec = Recorder(os.path.join(d, "h.mcap"), flush_interval=1e9)  # never flushes: hot path only
        load = Load(rec)
        rec.tick(0.0)
        t0 = time.perf_counter()
        for k in range(cycles):
            load.cycle(k * 1e-3, k)
        hot = time.perf_counter() - t0
        rec.close()
    return total / cycles * 1e6, hot / cycles * 1e6


class _NullChannel:
    def write(self, t: float, values: tuple) -> None:
        pass


class _NullRecorder:
    """The load's own cost (computing the values), to subtract."""

    def define_channel(self, topic: str, fields: dict, description: str = "") -> _NullChannel:
        return _NullChannel()

    def frame(self, t: float, arb_id: int, data: bytes, received: bool) -> None:
        pass

    def tick(self, t: float) -> None:
        pass


def time_baseline(cycles: int) -> float:
    load = Load(_NullRecorder())  # type: ignore[arg-type]
    t0 = time.perf_counter()
    for k in range(cycles):
        load.cycle(k * 1e-3, k)
    return (time.perf_counter() - t0) / cycles * 1e6


def time_alternative(cycles: int) -> float:
    """Per sample json.dumps of a dict and mcap.writer.Writer.add_message for every message."""
    from mcap.writer import Writer

    with tempfile.TemporaryDirectory() as d, open(os.path.join(d, "a.mcap"), "wb") as f:
        w = Writer(f, chunk_size=1 << 30)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        cids = [w.register_channel(f"/c{i}", "json", sid) for i in range(4)]
        names = [list(AXES), list(FORCE), list(ADM), list(CTRL)]
        frames: list = []
        t0 = time.perf_counter()
        for k in range(cycles):
            t = k * 1e-3
            ns = round(t * 1e9)
            for i, (arb_id, data) in enumerate(FRAMES):
                frames.append((t, arb_id, data, i >= 3))
            s = math.sin(t)
            vals = [(0.1 * s, -0.1 * s, 0.3 * s, -0.3 * s, 0.1 * s, -0.1 * s, 0x1637, 0x1637),
                    (3.1 * s, -2.2 * s, 9.81 + s, 0.01 * s, -0.02 * s, 0.003 * s),
                    (3.1 * s, -2.2 * s, 0.0, 0.0, 0.3 * s, -0.3 * s, 1.2 * s, -1.2 * s),
                    ("run", k // 1000, 1e-5 * s)]
            for cid, keys, v in zip(cids, names, vals):
                w.add_message(cid, ns, json.dumps(dict(zip(keys, v))).encode(), ns)
            if k % 50 == 49:
                w.add_message(cids[0], ns, json.dumps({"f": [[a, b, c.hex(), d] for a, b, c, d in frames]}).encode(), ns)
                frames = []
                w.flush()
        w.finish()
        return (time.perf_counter() - t0) / cycles * 1e6


def run_cycle(cycles: int, repeat: int) -> None:
    totals, hots, alts, bases = [], [], [], []
    for _ in range(repeat):
        bases.append(time_baseline(cycles))
        total, hot = time_recorder(cycles)
        totals.append(total)
        hots.append(hot)
        alts.append(time_alternative(cycles))
    base = min(bases)
    total, hot, alt = min(totals) - base, min(hots) - base, min(alts) - base
    print(f"recorder cost per 1 kHz cycle (7 frames + 4 channel samples of 8/6/8/3 fields; {cycles} cycles, "
          f"best of {repeat}; the load's own {base:.1f} us subtracted):")
    print(f"  Recorder all in (hot path + JSON encode + chunk + zstd + write): {total:5.1f} us")
    print(f"  of which hot path (frame() x7, Channel.write() x4, tick()):     {hot:5.1f} us")
    print(f"  alternative: json.dumps per sample + mcap Writer per message:  {alt:5.1f} us ({alt / total:.1f}x)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    k = sub.add_parser("kill")
    k.add_argument("--kills", type=int, default=20)
    k.add_argument("--rate", type=float, default=1000.0)
    k.add_argument("--flush-interval", type=float, default=0.05)
    k.add_argument("--seed", type=int, default=1)
    k.add_argument("--background", action="store_true", help="record through BackgroundRecorder, as sessions do")
    c = sub.add_parser("cycle")
    c.add_argument("--cycles", type=int, default=20000)
    c.add_argument("--repeat", type=int, default=3)
    ch = sub.add_parser("child")
    ch.add_argument("out")
    ch.add_argument("side")
    ch.add_argument("--rate", type=float, default=1000.0)
    ch.add_argument("--flush-interval", type=float, default=0.05)
    ch.add_argument("--duration", type=float, default=10.0)
    ch.add_argument("--background", action="store_true")
    a = ap.parse_args()
    if a.what == "kill":
        run_kills(a.kills, a.rate, a.flush_interval, a.seed, a.background)
    elif a.what == "cycle":
        run_cycle(a.cycles, a.repeat)
    else:
        child(a.out, a.side, a.rate, a.flush_interval, a.duration, a.background)


if __name__ == "__main__":
    main()
