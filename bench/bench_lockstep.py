"""Benchmark (a): simulated 1 kHz admittance in lockstep, wall time for 60 s of control time.

    .venv/bin/python bench/bench_lockstep.py [--seconds 60] [--rig rigs/linear-axes.toml] [--record] [--arm]

The goal (issue 2): 60 s in at most 3 s of wall time (20x real time) on the
2-core development machine; with --arm (issue 3) the participant is the
neuromechanical arm (chapter 4 variant, delay 115 ms) reaching back and forth
instead of the passive hand, with the same goal. Everything crosses the bus
as CAN frames; with --record the run also writes an MCAP recording.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from hicdev.config import load_rig
from hicdev.session import run_admittance


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rig", default="rigs/linear-axes.toml")
    ap.add_argument("--record", action="store_true", help="also write an MCAP recording")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--arm", action="store_true", help="the neuromechanical arm holds the handle")
    args = ap.parse_args()
    cfg = load_rig(args.rig)
    if args.arm:
        from hicdev.config import ArmConfig

        arm = ArmConfig(model="arm", delay=0.115, alpha_k=3868.0,
                        task={"task": "hold", "target": [0.0, 0.45]})
        cfg = cfg.model_copy(update={"emulator": cfg.emulator.model_copy(update={"participant": arm})})
    walls, cpus = [], []
    for i in range(args.repeat):
        out = os.path.join(tempfile.mkdtemp(), "bench.mcap") if args.record else None
        t0 = time.perf_counter()
        sess = run_admittance(cfg, args.seconds, lockstep=True, seed=1, out=out)
        wall = time.perf_counter() - t0
        s = sess.loop.stats
        walls.append(wall)
        cpus.append(s.cpu_s)
        print(f"run {i + 1}: {s.cycles} cycles, {s.sim_s:.1f} s simulated in {wall:.2f} s wall "
              f"(loop {s.wall_s:.2f} s, CPU {s.cpu_s:.2f} s) = {s.sim_s / wall:.1f}x real time"
              f"{', recorded' if out else ''}; stop: {sess.safety.stop}")
    best = min(walls)
    print(f"RESULT lockstep {args.seconds:.0f} s simulated: best {best:.2f} s wall, "
          f"median {sorted(walls)[len(walls) // 2]:.2f} s; {args.seconds / best:.1f}x real time "
          f"(goal >= 20x){' with recording' if args.record else ''}{' with the arm' if args.arm else ''}; "
          f"loop CPU best {min(cpus):.3f} s")


if __name__ == "__main__":
    main()
