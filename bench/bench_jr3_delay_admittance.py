"""Benchmark: is the admittance stable with the JR3's force a cycle older, as on the real board?

    .venv/bin/python bench/bench_jr3_delay_admittance.py [--trials 30] [--seed 0] [--phase 0.2]

The real JR3 board answers a SYNC at its next 1 ms tick (docs/real-time.md, "The JR3 board's own
timing"), so against it most answers come after the controller's window and the admittance uses the
force of the cycle before. This runs the packaged chapter-4 dynamic protocol, shortened to one block
of --trials trials (20 perturbed, each angle once), on rigs/linear-axes-arm.toml: in lockstep (the
reference), then in real time with the emulated board answering at once (``jr3_answer = "at_sync"``)
and at its ticks (``"at_tick"``, ``jr3_tick_phase`` --phase: 0.2 puts nearly every answer after the
window). Per run: trials completed, safety stops, late answers, the share of the JR3's force frames
the controller took in after its answer window (0.7 period after the SYNC before them: the force of
such a cycle is the one before), the cart's velocity high-passed at 30 Hz while the admittance is on
(RMS), the largest velocity peak above 10 Hz, and x1's largest excursion within 0.3 s of each
perturbation onset. Where the board's ticks fall against the SYNCs is in effect arbitrary per run
(docs/real-time.md), so the share is what says how much older the force was. Real time wants a quiet
machine.
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import signal

from hicdev.config import parse_rig
from hicdev.experiment.engine import run_protocol
from hicdev.experiment.schema import load_protocol
from hicdev.recording import read_recording

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "linear-axes-arm.toml"
PROTOCOL = ROOT / "protocols" / "dynamic_reaching.toml"


def short_protocol(trials: int, folder: Path) -> Path:
    """The dynamic protocol as one block of ``trials`` trials, its 20 angles perturbed once each."""
    text = PROTOCOL.read_text()
    for key, value in (("blocks", 1), ("trials_per_block", trials), ("perturbed_per_block", 20),
                       ("repetitions", 1)):
        text, n = re.subn(rf"^{key} = \d+", f"{key} = {value}", text, count=1, flags=re.M)
        assert n == 1, key
    path = folder / "dynamic_short.toml"
    path.write_text(text)
    load_protocol(path)  # refused here, not after the rig is up
    return path


def rig(answer: str, phase: float):
    text = RIG.read_text().replace("[emulator]\n", f'[emulator]\njr3_answer = "{answer}"\njr3_tick_phase = {phase}\n', 1)
    return parse_rig(text, str(RIG))


def figures(path: Path) -> dict:
    r = read_recording(path)
    ax = r.channels["/axes"]
    t = ax["t"]
    on = [e["t"] for e in r.events if e["kind"] == "admittance.on"]
    off = [e["t"] for e in r.events if e["kind"] == "admittance.off"]
    mask = np.zeros(t.size, bool)
    for a, b in zip(on, off):
        mask |= (t >= a + 0.05) & (t <= b - 0.05)
    fs = 1.0 / np.median(np.diff(t))
    sos = signal.butter(4, 30.0, "highpass", fs=fs, output="sos")
    hf = [float(np.sqrt(np.mean(signal.sosfiltfilt(sos, ax[f"v{i}"])[mask] ** 2)) * 1e3) for i in (1, 2)]
    f, p = signal.welch(ax["v2"] * mask, fs=fs, nperseg=4096)
    peak = float(f[f > 10][np.argmax(p[f > 10])])
    excursion = []
    for t0 in (e["t"] for e in r.events if e["kind"] == "perturbation.onset"):
        k = (t >= t0) & (t <= t0 + 0.3)
        excursion.append(float(np.max(np.abs(ax["x1"][k] - ax["x1"][k][0]))) * 1e3)
    return {"trials": sum(1 for e in r.events if e["kind"] == "trial.end" and e.get("outcome") == "completed"),
            "stops": [e["message"] for e in r.events if e["kind"] == "safety.stop"],
            "hf_rms_mm_s": hf, "peak_hz": peak, "excursion_mm": (float(np.mean(excursion)), float(np.std(excursion)),
                                                                   len(excursion))}


def after_window(events: list[tuple[str, float]], window: float) -> float:
    """Share of force frames taken in more than ``window`` s after the last SYNC sent before them."""
    last, delays = None, []
    for kind, t in events:
        if kind == "sync":
            last = t
        elif last is not None:
            delays.append(t - last)
    return float(np.mean(np.array(delays) > window)) if delays else 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--phase", type=float, default=0.2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        proto = short_protocol(args.trials, folder)
        for name, answer, lockstep in (("lockstep", "at_sync", True), ("real time, at_sync", "at_sync", False),
                                       (f"real time, at_tick {args.phase}", "at_tick", False)):
            out = folder / f"{answer}-{lockstep}.mcap"
            taken: list[tuple[str, float]] = []  # ("sync" sent | "force" taken in, monotonic time)

            def watch(sess, _seed, taken=taken):
                port, jr3 = sess.rig.jr3_port, sess.rig.force
                port.taps.append(lambda t, arb, data, rx: taken.append(("sync", time.monotonic()))
                                 if arb == 0x080 and not rx else None)
                # a handler runs when the controller takes the frame in (a tap may see it earlier)
                port.subscribe(jr3.id_map.forces + sess.config.jr3.node_id,
                               lambda msg: taken.append(("force", time.monotonic())))

            run = run_protocol(proto, rig(answer, args.phase), lockstep=lockstep, seed=args.seed, out=out,
                               on_session=None if lockstep else watch)
            period = run.session.config.period
            fig = figures(out)
            after = after_window(taken, 0.7 * period) if taken else 0.0
            hf, (m, s, n) = fig["hf_rms_mm_s"], fig["excursion_mm"]
            print(f"{name}: {fig['trials']} of {args.trials} trials, late answers {run.session.loop.stats.late_answers}, "
                  f"force frames taken in after the window {100 * after:.1f} %, "
                  f"stops {fig['stops'] or 'none'}; HF (>30 Hz) velocity RMS v1 {hf[0]:.3f} / v2 {hf[1]:.3f} mm/s; "
                  f"largest peak above 10 Hz {fig['peak_hz']:.1f} Hz; perturbation excursion x1 {m:.2f} +- {s:.2f} mm "
                  f"(n = {n})", flush=True)


if __name__ == "__main__":
    main()
