"""Benchmark: the EMG calibration recovers the emulated participants' true activation -> torque gains.

    .venv/bin/python bench/bench_emg_calibration.py [--seeds 1 2 3 4 5] [--protocol protocols/emg_calibration.toml]

Per seed: the calibration protocol runs in lockstep on rigs/wrist-dyad.toml (both handles' emulated
wrist models in isometric mode, the Cyton emulator on a pty), then hicdev.analysis.emg_calibration fits
each muscle's gain; prints each gain's error against the emulator's true gain, and the largest |error|
over all seeds and muscles (the acceptance: within 5 %), and the wall time per seed.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from hicdev.analysis.emg_calibration import calibrate
from hicdev.config import load_wrist_rig
from hicdev.experiment.emg_calibration import run_calibration


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--protocol", default="protocols/emg_calibration.toml")
    ap.add_argument("--rig", default="rigs/wrist-dyad.toml")
    args = ap.parse_args()
    cfg = load_wrist_rig(args.rig)
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            out = Path(tmp) / f"cal{seed}.mcap"
            w0 = time.perf_counter()
            run_calibration(cfg, args.protocol, lockstep=True, seed=seed, out=out)
            wall = time.perf_counter() - w0
            res = calibrate(out)
            errs = {f"{m}{who}": round(f["error_pct"], 2) for who, p in res["participants"].items()
                    for m, f in p["muscles"].items()}
            worst = max(worst, *map(abs, errs.values()))
            print(json.dumps({"seed": seed, "wall_s": round(wall, 1), "error_pct": errs}), flush=True)
    print(json.dumps({"seeds": args.seeds, "max_abs_error_pct": round(worst, 2), "within_5pct": worst <= 5.0}))


if __name__ == "__main__":
    main()
