"""Benchmark: what EMG costs a lockstep session of the wrist rig (rigs/wrist-dyad.toml, with and without [emg]).

    .venv/bin/python bench/bench_wrist_emg.py [--seconds 5] [--rounds 3]

Alternates runs of `hicdev run coupling`'s session with the rig file's [emg] (the Cyton emulator on a pty,
advanced every 10 ms of control time, its samples recorded raw and, at the end, as the envelope) and
without it, recording both; prints wall seconds per simulated second of each and their ratio, per round
(compare within a round on a loaded machine).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from hicdev.config import load_wrist_rig
from hicdev.coupling_session import run_coupling


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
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
