"""Benchmark: what EMG costs a lockstep session of the wrist rig (rigs/wrist-dyad.toml, with and without [emg]).

    .venv/bin/python bench/bench_wrist_emg.py [--seconds 5] [--rounds 3]
    .venv/bin/python bench/bench_wrist_emg.py --real-time 20 [--drift-ppm 50]

Alternates runs of `hicdev run coupling`'s session with the rig file's [emg] (the Cyton emulator on a pty,
its activations sampled every 10 ms of control time and the emulator advanced every 40 ms, its samples recorded raw and, at the end, as the envelope) and
without it, recording both; prints wall seconds per simulated second of each and their ratio, per round
(compare within a round on a loaded machine).

--real-time S: one coupling session of S s on the wall clock, the emulated board's crystal off by
--drift-ppm; prints the clock fits (emg.clock events), the drift recovered, and each recorded sample's
control time minus the time the emulator generated it at (on the session's clock: the offset error),
p50 / p99 / max, and the loop's overruns.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from hicdev.config import load_wrist_rig
from hicdev.coupling_session import run_coupling


def real_time(seconds: float, drift_ppm: float) -> None:
    import numpy as np

    from hicdev.recording import read_recording

    cfg = load_wrist_rig("rigs/wrist-dyad.toml").with_bus("virtual:bench-emg-rt")
    cfg = cfg.model_copy(update={"emg": cfg.emg.model_copy(update={"emulator": cfg.emg.emulator.model_copy(
        update={"drift_ppm": drift_ppm})})})
    kept = {}

    def keep(sess):
        sess.rig.emg.emulator.record = True
        kept["emu"], kept["sess"] = sess.rig.emg.emulator, sess

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rt.mcap"
        sess = run_coupling(cfg, seconds, lockstep=False, out=out, on_session=keep)
        rec = read_recording(out)
    raw, hist = rec.channels["/emg/raw"], kept["emu"].history()
    # the emulator's sample times are monotonic - its origin; the session's control time is monotonic - t0
    emu_origin = kept["emu"]._origin
    truth = hist["time"] - sess.t0_monotonic if not kept["emu"].lockstep else hist["time"]
    truth = np.interp(raw["index"], hist["index"], truth)
    err_ms = (raw["t"] - truth) * 1e3
    fits = [e for e in rec.events if e["kind"] == "emg.clock"]
    print(json.dumps({"seconds": seconds, "drift_ppm_emulated": drift_ppm,
                      "drift_ppm_fitted": [round(e["drift_ppm"], 1) for e in fits],
                      "samples": int(raw["index"].size), "lost": int(raw["index"][-1] + 1 - raw["index"].size),
                      "time_error_ms": {"p50": round(float(np.percentile(err_ms, 50)), 3),
                                        "p99": round(float(np.percentile(np.abs(err_ms), 99)), 3),
                                        "max": round(float(np.max(np.abs(err_ms))), 3)},
                      "overruns": sess.loop.stats.clock.get("overruns"), "stopped": str(sess.safety.stop),
                      "emulator_origin_minus_t0_s": round(emu_origin - sess.t0_monotonic, 4)}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--real-time", type=float, default=None, metavar="S")
    ap.add_argument("--drift-ppm", type=float, default=50.0)
    args = ap.parse_args()
    if args.real_time is not None:
        real_time(args.real_time, args.drift_ppm)
        return
    cfg = load_wrist_rig("rigs/wrist-dyad.toml")
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            walls = {}
            for label, c in (("with_emg", cfg), ("without_emg", cfg.model_copy(update={"emg": None}))):
                w0 = time.perf_counter()
                run_coupling(c.with_bus(f"virtual:bench-emg-{r}-{label}"), args.seconds, lockstep=True,
                             out=Path(tmp) / f"{label}{r}.mcap")
                walls[label] = (time.perf_counter() - w0) / args.seconds
            print(json.dumps({"round": r, "wall_per_sim_s": {k: round(v, 3) for k, v in walls.items()},
                              "ratio": round(walls["with_emg"] / walls["without_emg"], 2)}), flush=True)


if __name__ == "__main__":
    main()
