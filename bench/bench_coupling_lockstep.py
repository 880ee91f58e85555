"""`hicdev run coupling --lockstep` with recording: wall time for N s of control time, and who spends it.

    .venv/bin/python bench/bench_coupling_lockstep.py [--seconds 20] [--repeat 3] [--profile]

The goal (issue 10): >= 30x real time with recording on. Each run is the
session `hicdev run coupling --rig rigs/wrist-dyad.toml --lockstep --out FILE`
builds (run_coupling), everything over the lockstep bus as CAN frames: SYNC,
4 TPDOs, 2 RPDOs and the controller's heartbeat per cycle. Prints wall and
CPU per run and the best. With --profile, one more run under cProfile splits
the in-process time (the recorder's child process excluded) between the wrist
rig's own code (its emulators, models, drivers, controllers) and the shared
machinery (hub, port, CANopen slave/node, recorder, loop), by the file of each
function's own time.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from hicdev.config import load_wrist_rig
from hicdev.coupling_session import run_coupling

OWN = ("emulators/wrist_", "emulators/cia40", "models/quadrature", "models/wrist_hardware", "models/passive_wrist",
       "drivers/cia40", "drivers/wrist_", "controllers/virtual_coupling", "controllers/coupling_app",
       "controllers/wrist_safety", "wrist_rig", "coupling_session")


def one(cfg, seconds: float) -> tuple[float, float]:
    out = os.path.join(tempfile.mkdtemp(), "bench.mcap")
    t0 = time.perf_counter()
    sess = run_coupling(cfg, seconds, lockstep=True, out=out)
    wall = time.perf_counter() - t0
    s = sess.loop.stats
    assert sess.safety.stop is None and s.cycles == round(seconds * 1000)
    return wall, s.cpu_s


def profile(cfg, seconds: float) -> None:
    import cProfile
    import pstats

    pr = cProfile.Profile()
    pr.enable()
    one(cfg, seconds)
    pr.disable()
    own = shared = 0.0
    by_file: dict[str, float] = {}
    for (path, _line, _name), (_cc, _nc, tottime, _ct, _callers) in pstats.Stats(pr).stats.items():
        if "hicdev/" in path:
            key = path.split("hicdev/", 1)[1]
        else:
            key = "(python, numpy, python-can, ...)"
        by_file[key] = by_file.get(key, 0.0) + tottime
        if any(o in path for o in OWN):
            own += tottime
        else:
            shared += tottime
    total = own + shared
    print(f"profile (cProfile's own times, {total:.2f} s in all): wrist rig's own code {own:.2f} s "
          f"({100 * own / total:.0f} %), everything else {shared:.2f} s ({100 * shared / total:.0f} %)")
    for key, t in sorted(by_file.items(), key=lambda kv: -kv[1])[:12]:
        print(f"  {t:6.2f} s  {100 * t / total:4.1f} %  {key}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    cfg = load_wrist_rig("rigs/wrist-dyad.toml")
    walls = []
    for i in range(args.repeat):
        wall, cpu = one(cfg, args.seconds)
        walls.append(wall)
        print(f"run {i + 1}: {args.seconds:g} s of control time in {wall:.2f} s wall (CPU of this process "
              f"{cpu:.2f} s) = {args.seconds / wall:.1f}x real time, recorded")
    best = min(walls)
    print(f"RESULT coupling lockstep {args.seconds:g} s with recording: best {best:.2f} s wall, median "
          f"{sorted(walls)[len(walls) // 2]:.2f} s; {args.seconds / best:.1f}x real time (goal >= 30x)")
    if args.profile:
        profile(cfg, args.seconds)


if __name__ == "__main__":
    main()
