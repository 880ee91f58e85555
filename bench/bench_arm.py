"""Benchmark of the neuromechanical arm (issue 3).

    .venv/bin/python bench/bench_arm.py [--seconds 20] [--rig-seconds 60] [--rig rigs/linear-axes.toml]

Prints (best of --repeat runs, ratios of one run, never a fixed absolute time):
  1. ArmParticipant.step() cost per 1 ms control period (hold, reach, reference);
  2. the arm alone against an admittance cart (hicdev.models.participant.simulate):
     goal >= 100x real time;
  3. the linear-axes rig with the arm as participant, in lockstep, admittance on
     (hicdev.session.run_admittance): goal >= 20x real time.
"""

from __future__ import annotations

import argparse
import os
import time

from hicdev.models.participant import ArmParticipant, simulate

TASKS = {
    "hold": {"task": "hold", "target": [0.0, 0.45]},
    "reach": {"task": "reach", "start": [0.0, 0.30], "goal": [0.0, 0.55], "duration": 2.0},
    "reference": {"task": "track_reference"},
}


def step_cost(task: dict, steps: int) -> float:
    """Seconds per step() call, the arm fed a fixed handle state (no cart)."""
    p = ArmParticipant(seed=1)
    p.reset(0.0, (0.0, -0.15) if task["task"] == "reach" else (0.0, 0.0))
    p.instruct(task)
    step = p.step
    pos, vel = (0.0, 0.0), (0.0, 0.0)
    t0 = time.perf_counter()
    for i in range(steps):
        step(i * 1e-3, 1e-3, pos, vel)
    return (time.perf_counter() - t0) / steps


def arm_alone(seconds: float) -> float:
    """Wall seconds for ``seconds`` of simulated reaching and holding on the admittance cart."""
    p = ArmParticipant(seed=1)
    t0 = time.perf_counter()
    simulate(p, seconds, [(0.0, TASKS["reach"])], start=(0.0, 0.30))
    return time.perf_counter() - t0


def rig_with_arm(rig_path: str, seconds: float) -> tuple[float, float, str]:
    """(simulated s, wall s, stop reason) of an admittance session on the emulated rig with the arm."""
    from hicdev.config import load_rig
    from hicdev.session import run_admittance

    cfg = load_rig(rig_path)
    participant = ArmParticipant(seed=1, handle_origin=(0.0, 0.45),
                                 initial_task={"task": "track_reference"})
    t0 = time.perf_counter()
    sess = run_admittance(cfg, seconds, lockstep=True, seed=1, participant=participant)
    wall = time.perf_counter() - t0
    return sess.loop.stats.sim_s, wall, str(sess.safety.stop)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated s for the arm alone")
    ap.add_argument("--rig-seconds", type=float, default=60.0, help="simulated s on the rig (0 = skip)")
    ap.add_argument("--rig", default="rigs/linear-axes.toml")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print("load average (1, 5, 15 min): %.2f %.2f %.2f on %d cores" % (*os.getloadavg(), os.cpu_count()))
    for name, task in TASKS.items():
        best = min(step_cost(task, 20000) for _ in range(args.repeat))
        print(f"step() {name:9s}: {best * 1e6:6.2f} us per 1 ms period (budget ~15 us)")
    best = min(arm_alone(args.seconds) for _ in range(args.repeat))
    print(f"RESULT arm alone: {args.seconds:.0f} s simulated in {best:.3f} s wall = "
          f"{args.seconds / best:.0f}x real time (goal >= 100x)")
    if args.rig_seconds > 0:
        runs = [rig_with_arm(args.rig, args.rig_seconds) for _ in range(args.repeat)]
        sim, wall, stop = min(runs, key=lambda r: r[1])
        print(f"RESULT rig + arm lockstep: {sim:.1f} s simulated in {wall:.2f} s wall = "
              f"{sim / wall:.1f}x real time (goal >= 20x); safety stop: {stop}")


if __name__ == "__main__":
    main()
