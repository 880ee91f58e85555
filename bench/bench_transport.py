"""Benchmark: one control cycle's frames between two processes, per local transport.

    .venv/bin/python bench/bench_transport.py [--cycles 5000] [--rate 1000]

The controller process sends a SYNC and waits for the 4 answers the linear-axes
rig sends per cycle (2 TPDOs, 2 JR3 frames), then sends 2 RPDOs; a forked child
answers. Printed per transport: the round trip SYNC -> 4th answer (p50, p99)
and the CPU time of both processes per cycle. Transports: hicdev's socket-pair
bus (hicdev/wire/pair.py) and python-can's udp_multicast on loopback (if the
machine routes multicast there). Used to choose the emulator process's bus
(docs/real-time.md).
"""

from __future__ import annotations

import argparse
import os
import random
import resource
import signal
import time

import can
import numpy as np

from hicdev.wire.pair import PairBus, socket_pair


def answer(bus: can.BusABC) -> None:
    """The child: 4 answers to every SYNC, like the emulated rig."""
    frames = [can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False) for i in (0x185, 0x186, 0x601, 0x681)]
    while True:
        try:
            msg = bus.recv(1.0)
        except can.CanError:
            os._exit(0)
        if msg is not None and msg.arbitration_id == 0x080:
            for f in frames:
                bus.send(f)


def drive(bus: can.BusABC, cycles: int, rate: float) -> np.ndarray:
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    rpdo = [can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False) for i in (0x205, 0x206)]
    rtt = np.empty(cycles)
    next_t = time.perf_counter()
    for k in range(cycles):
        next_t += 1.0 / rate
        while time.perf_counter() < next_t:
            time.sleep(max(0.0, next_t - time.perf_counter() - 2e-4))
        t0 = time.perf_counter()
        bus.send(sync)
        got = 0
        while got < 4:
            msg = bus.recv(0.1)
            if msg is None:
                break
            got += 1
        rtt[k] = time.perf_counter() - t0
        for f in rpdo:
            bus.send(f)
    return rtt


def run(name: str, make, cycles: int, rate: float) -> None:
    try:
        ctl, dev = make()
    except Exception as exc:
        print(f"{name:14s} not available here: {type(exc).__name__}: {exc}")
        return
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    pid = os.fork()
    if pid == 0:
        ctl_close = getattr(ctl, "_sock", None)
        if ctl_close is not None:
            ctl_close.close()
        answer(dev)
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    rtt = drive(ctl, cycles, rate)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    os.kill(pid, signal.SIGTERM)
    os.waitpid(pid, 0)
    rc = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_ctl = (r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime) / cycles
    cpu_dev = (rc.ru_utime + rc.ru_stime - c0.ru_utime - c0.ru_stime) / cycles
    ctl.shutdown()
    print(f"{name:14s} round trip p50 {np.percentile(rtt, 50) * 1e6:6.1f} us  p99 {np.percentile(rtt, 99) * 1e6:7.1f} us  "
          f"CPU per cycle: controller {cpu_ctl * 1e6:5.1f} us, answering process {cpu_dev * 1e6:5.1f} us", flush=True)


def pair():
    a, b = socket_pair()
    return PairBus(a, "controller"), PairBus(b, "device")


def multicast():
    port = random.randrange(20000, 60000)
    kw = dict(interface="udp_multicast", channel="239.74.163.2", port=port, hop_limit=0)
    ctl = can.Bus(**kw)
    dev = can.Bus(**kw)
    return ctl, dev


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--rate", type=float, default=1000.0)
    args = ap.parse_args()
    for name, make in (("socket pair", pair), ("udp_multicast", multicast)):
        run(name, make, args.cycles, args.rate)


if __name__ == "__main__":
    main()
