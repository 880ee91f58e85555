"""Benchmark: the Cyton link (driver <-> emulator over a pty) in real time and in lockstep.

    .venv/bin/python bench/bench_cyton.py [--seconds 10] [--drift-ppm 50] [--lockstep-seconds 20]

Real time: the emulator streams on the wall clock with a crystal error of
--drift-ppm; the driver reads; the clock fit (hicdev.analysis.emg.fit_sample_clock)
on the host arrival times gives the rate, the drift it recovers, and how late
samples arrive after the fitted line (p50, p99, max). Lockstep: the emulator is
advanced every 1 ms (each cycle of a 1 kHz loop) or every 20 ms, and the driver
reads the samples of each advance; wall time per simulated second. Processing: envelope() on 10 min of 8 channels.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from hicdev.analysis.emg import envelope, fit_sample_clock, lockstep_clock
from hicdev.drivers.cyton import CytonBoard
from hicdev.emulators.cyton import CytonEmulator
from hicdev.models.emg import ConstantActivation, SurfaceEmgModel


def real_time(seconds: float, drift_ppm: float) -> None:
    with CytonEmulator(ConstantActivation(0.3, 0.1), seed=1, drift_ppm=drift_ppm) as emu:
        board = CytonBoard("serial:" + emu.path)
        board.open()
        board.start()
        blocks, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            blocks.append(board.read(min_samples=25, timeout=1.0))
        board.close()
    index = np.concatenate([b.index for b in blocks])
    arrival = np.concatenate([b.host_time for b in blocks])
    fit = fit_sample_clock(index, arrival, 250.0)
    late = (arrival - fit.times(index)) * 1e3
    lost = int(index[-1] + 1 - index.size)
    print(f"real time: {index.size} samples in {seconds:g} s, {lost} lost, fitted rate {1 / fit.period:.4f} Hz, "
          f"drift {fit.drift_ppm:+.1f} ppm (emulated {drift_ppm:+g}), arrival after the fitted line "
          f"p50 {np.percentile(late, 50):.2f} ms, p99 {np.percentile(late, 99):.2f} ms, max {late.max():.2f} ms")


def lockstep(seconds: float, step: float) -> None:
    with CytonEmulator(ConstantActivation(0.3, 0.1), seed=1, lockstep=True) as emu:
        board = CytonBoard("serial:" + emu.path)
        board.open()
        board.start()
        n, got = int(round(seconds / step)), 0
        t0 = time.perf_counter()
        for k in range(1, n + 1):
            got += len(board.read(min_samples=emu.advance(k * step), timeout=2.0))
        wall = time.perf_counter() - t0
        board.close()
    assert got == math.floor(round(seconds * 250, 9)), got
    print(f"lockstep, advance every {step * 1e3:g} ms: {seconds:g} s simulated ({got} samples) in {wall:.2f} s "
          f"wall, {seconds / wall:.1f}x real time, {wall / n * 1e6:.0f} us per advance")


def processing() -> None:
    n = 250 * 600
    uv = SurfaceEmgModel(seed=1).generate(np.tile([0.3, 0.1], (n, 1)))
    t0 = time.perf_counter()
    envelope(uv, lockstep_clock(0.0, 250.0).times(np.arange(n)), 250.0)
    print(f"processing: envelope of 10 min x 8 channels in {time.perf_counter() - t0:.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--drift-ppm", type=float, default=50.0)
    ap.add_argument("--lockstep-seconds", type=float, default=20.0)
    args = ap.parse_args()
    real_time(args.seconds, args.drift_ppm)
    lockstep(args.lockstep_seconds, 0.001)   # every control cycle of a 1 kHz loop
    lockstep(args.lockstep_seconds, 0.020)   # batches of 5 samples
    processing()


if __name__ == "__main__":
    main()
