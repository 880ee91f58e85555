"""Benchmark: the whole impedance analysis of a static plus a dynamic session (issue 4: <= 10 s).

Synthetic sessions from the simulation of tests/test_analysis_impedance.py: a static
session of 100 trials (20 angles x 5 postures) and a dynamic session of 180 trials of
which 60 are perturbed (41 windows of 20). Times analyze_static + analyze_dynamic (all
three methods, ground truth metrics on, report plots off and on), three runs each, and
prints the median and the accuracy figures.

    .venv/bin/python bench/bench_analysis.py
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_analysis_impedance import (  # noqa: E402
    ARM, D_ADM, D_Q, K_Q, M_ADM, M_HANDLE, PI, STATIC_POSITIONS, simulate_dynamic_session, simulate_static_session,
)

from hicdev.analysis.impedance import analyze_dynamic, analyze_static, report_dict  # noqa: E402
from hicdev.analysis.plots import write_report_plots  # noqa: E402

LIMIT_S = 10.0


def run_analysis(static_trials, dynamic_trials, plots_to: Path | None):
    static = analyze_static(static_trials, ARM, M_HANDLE, true_pi=PI)
    dynamic = analyze_dynamic(dynamic_trials, static.pi_by_method(), ARM, M_ADM, D_ADM, M_HANDLE,
                              true_D=D_Q, true_K=K_Q)
    if plots_to is not None:
        write_report_plots(plots_to, dynamic.esd, dynamic.cutoff_hz, static.pi, dynamic.D_q, dynamic.K_q,
                           ARM, STATIC_POSITIONS)
    return static, dynamic


def main() -> int:
    t0 = time.perf_counter()
    static_trials = simulate_static_session(noise_nm=0.02)
    dynamic_trials = simulate_dynamic_session(180, 60, seed=3, noise_nm=0.05).trials
    print(f"simulated 100 static + 180 dynamic trials in {time.perf_counter() - t0:.1f} s (not timed below)")
    with tempfile.TemporaryDirectory() as tmp:
        for label, plots in (("analysis", None), ("analysis + plots", Path(tmp))):
            times = []
            for _ in range(3):
                start = time.perf_counter()
                static, dynamic = run_analysis(static_trials, dynamic_trials, plots)
                times.append(time.perf_counter() - start)
            print(f"{label}: median {statistics.median(times):.2f} s, runs {', '.join(f'{t:.2f}' for t in times)}"
                  f" (limit {LIMIT_S} s)")
    report = report_dict(static, dynamic)
    print("cut-offs [Hz]:", [round(v, 2) for v in report["cutoff_hz"]])
    for method, values in report["nrmse_percent"].items():
        print(f"NRMSE {method} [%]:", {k: round(v, 2) for k, v in values.items()})
    for method, values in report["nae_percent"].items():
        print(f"NAE {method} [%]:", {k: [round(x, 1) for x in v] for k, v in values.items() if v is not None})
    return 0 if statistics.median(times) <= LIMIT_S else 1


if __name__ == "__main__":
    raise SystemExit(main())
