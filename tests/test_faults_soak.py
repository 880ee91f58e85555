"""Issue 16 item 4: the soak under load, short. bench/bench_soak.py --minutes 30 is the full one (README).

``make test`` runs it for 15 s (``HICDEV_SOAK_MINUTES``, default 0.25); ``make test-soak``, which
.ci/run calls, runs the 2-minute version. Both cores are loaded by two spinning processes.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from hicdev.controllers.loop import RealTimeClock
from rigtools import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import bench_soak  # noqa: E402

MINUTES = float(os.environ.get("HICDEV_SOAK_MINUTES", "0.25"))
# A stop under load is a timing result (the emulators share the controller's process and CPU here):
# the benchmark reports it; only `make test-soak` (HICDEV_SOAK_STRICT=1) fails on one.
STRICT = os.environ.get("HICDEV_SOAK_STRICT") == "1"


def test_the_real_time_clock_keeps_constant_memory_however_long_it_runs():
    """Found by the soak: the period errors of every cycle were kept in an array that doubled (16 MB and
    a copy inside a cycle in 30 minutes at 1 kHz); now a ring of the last ones and a histogram."""
    clock = RealTimeClock(1e-6, capacity=4096)  # a 1 us period: 100 000 cycles in a fraction of a second
    clock.start()
    held = clock.errors.nbytes + clock.hist.nbytes
    try:
        for k in range(100_000):
            clock.wait(k)
    finally:
        clock.stop()
    assert clock.errors.nbytes + clock.hist.nbytes == held
    assert clock.n == 100_000 and int(clock.hist.sum()) == 100_000
    s = clock.stats()
    assert s["p50_error_us"] <= s["p99_error_us"] <= s["max_error_us"]
    small = RealTimeClock(1e-6, capacity=1000)  # no wrap: the histogram's percentiles against numpy's
    small.start()
    try:
        for k in range(1000):
            small.wait(k)
    finally:
        small.stop()
    e = small.errors * 1e6
    for q in (50, 99):
        assert abs(small.percentile_us(q) - np.floor(np.percentile(e, q, method="inverted_cdf"))) <= 1.0


@pytest.mark.slow
def test_a_real_time_soak_with_both_cores_loaded_loses_nothing_and_does_not_grow():
    r = bench_soak.soak(MINUTES, fifo=0, load=2, rig=str(ROOT / "rigs" / "linear-axes-arm.toml"))
    if STRICT:
        assert r["safety_stop"] is None
    assert r["recorded_samples"] == r["cycles"] == int(round(MINUTES * 60 * 1000))
    for proc, growth in r["rss_growth_pct"].items():
        assert growth < 5.0, (proc, r["rss_kib_start"], r["rss_kib_end"])
