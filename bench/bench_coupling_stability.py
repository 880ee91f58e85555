"""The virtual coupling of eq. 5.15 between two emulated wrist handles over the lockstep bus: pure spring
and with the delay-compensating damper (hicdev/controllers/virtual_coupling.py), at two stiffnesses.

    .venv/bin/python bench/bench_coupling_stability.py [--seconds 20] [--stiffness 17.2 34.4] [--late]

Two handles (I/O module + encoder counter each) on one lockstep bus, a passive
hand at each (inertia 0.0037, wrist 2.0 Nm/rad, damping 0.02 Nm s/rad
assumed), hand 1 pushing 1 N m for 2 s; each 1 ms cycle the controller reads
both encoders and sends the coupling torque through the I/O modules (torque
limit 5 N m), once with b_VC = 0 (the thesis's law) and once with the default
b_VC = k_VC (1.5 T + 1/(2 pi f_c)); with --late also with every command sent
one cycle late (the torque of the angles read at SYNC k goes out after SYNC
k+1: the worst latency the damper is sized for). Prints, per run, the largest
|theta_1 - theta_2| (rad, true angles) in each 2 s window (the first holds
the push), and the wall time. A growing column is a growing oscillation.
Numbers, not a test: tests/test_virtual_coupling.py checks the decay.
"""

from __future__ import annotations

import argparse
import time

from hicdev.controllers.virtual_coupling import VirtualCoupling, compensating_damping
from hicdev.drivers.cia401 import Cia401IoModule
from hicdev.drivers.cia406 import Cia406Encoder
from hicdev.drivers.wrist_actuator import AmplifierActuator
from hicdev.emulators.node import LockstepHost
from hicdev.emulators.wrist_handle import WristHandleSim
from hicdev.models.passive_wrist import PassiveWrist
from hicdev.models.wrist_hardware import PEAK_CURRENT, SENSOR_CAPACITY, TORQUE_CONSTANT
from hicdev.wire.bus import open_bus
from hicdev.wire.port import CanPort

NODES = ((21, 22), (23, 24))


def run(stiffness: float, damping: float | None, seconds: float, channel: str,
        late: bool = False) -> tuple[list[float], float]:
    hands = (PassiveWrist(push=1.0, push_start=0.0, push_duration=2.0), PassiveWrist())
    sims = [WristHandleSim(io, enc, seed=k, participant=h) for k, ((io, enc), h) in enumerate(zip(NODES, hands))]
    hosts = [LockstepHost(open_bus(f"virtual:{channel}", lockstep=True), sim) for sim in sims]
    port = CanPort(open_bus(f"virtual:{channel}", lockstep=True), clock=sims[0].time)
    try:
        for sim in sims:
            sim.power_on()
        encs, acts = [], []
        for io_id, enc_id in NODES:
            enc, io = Cia406Encoder(port, enc_id, f"encoder {enc_id}"), Cia401IoModule(port, io_id, f"io {io_id}")
            for dev in (enc, io):
                dev.find(2.0)
                dev.configure()
            act = AmplifierActuator(io, f"actuator {io_id}", TORQUE_CONSTANT, PEAK_CURRENT, SENSOR_CAPACITY,
                                    torque_limit=5.0)
            act.enable()
            encs.append(enc)
            acts.append(act)
        coupling = VirtualCoupling(stiffness, torque_limit=5.0, damping=damping)
        windows = [0.0] * int(seconds // 2)
        held = (0.0, 0.0)
        t0 = time.perf_counter()
        for n in range(int(seconds * 1000)):
            port.send(0x080, b"")
            if not port.wait_until(lambda: all(e.pending for e in encs) and all(a.pending for a in acts), 1.0):
                raise SystemExit(f"no TPDOs after SYNC {n}")
            for e, a in zip(encs, acts):
                e.read()
                a.read()
            t1, t2 = coupling.torques(encs[0].angle, encs[1].angle)
            if late:  # send last cycle's
                (t1, t2), held = held, (t1, t2)
            acts[0].set_torque(t1)
            acts[1].set_torque(t2)
            for a in acts:
                a.write()
            w = min(n // 2000, len(windows) - 1)
            windows[w] = max(windows[w], abs(sims[0].handle.angle - sims[1].handle.angle))
        return windows, time.perf_counter() - t0
    finally:
        for host in hosts:
            host.close()
        port.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--stiffness", type=float, nargs="+", default=[17.2, 34.4])
    ap.add_argument("--late", action="store_true", help="also run with every command sent one cycle late")
    args = ap.parse_args()
    for k, stiffness in enumerate(args.stiffness):
        for late in (False, True) if args.late else (False,):
            for damping in (0.0, None):
                b = compensating_damping(stiffness, 0.001) if damping is None else damping
                windows, wall = run(stiffness, damping, args.seconds, f"coupling-bench-{k}-{b}-{late}", late)
                cols = " ".join(f"{x:.1e}" for x in windows)
                print(f"k_VC {stiffness:5.1f} N m/rad, b_VC {b:.4f} N m s/rad{', 1 cycle late' if late else ''}: "
                      f"max |dtheta| per 2 s window: {cols}   ({args.seconds:g} s in {wall:.1f} s wall)")


if __name__ == "__main__":
    main()
