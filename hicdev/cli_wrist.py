"""``hicdev run coupling`` and ``hicdev emulate wrist-dyad``: the dual wrist rig from the command line."""

from __future__ import annotations

import sys
import time

import click

from hicdev.config import ConfigError, load_wrist_rig
from hicdev.console import EXIT_SAFETY_STOP, banner, serve_until_stopped

DEFAULT_RIG = "wrist-dyad"


def load(rig: str, bus: str | None):
    from hicdev.rigfiles import resolve_rig

    try:
        cfg = load_wrist_rig(resolve_rig(rig))
        return cfg.with_bus(bus) if bus else cfg
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None


def run_coupling_cli(rig_file: str, duration: float | None, lockstep: bool, seed: int | None, out: str | None,
                     overwrite: bool, record: bool, bus: str | None, stiffness: float | None, fifo: int,
                     command: str, estop_key=None) -> None:
    """The virtual spring between the two handles for ``duration`` s (default 10), recorded."""
    from hicdev.coupling_session import run_coupling
    from hicdev.devices import DeviceError
    from hicdev.recording.background import RecordingError
    from hicdev.session import check_out
    from hicdev.wire.bus import BusError

    cfg = load(rig_file, bus)
    duration = 10.0 if duration is None else duration
    seed_used = cfg.emulator.seed if seed is None else seed
    if out is None and record:
        out = f"coupling-seed{seed_used}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    k = cfg.coupling.stiffness if stiffness is None else stiffness
    what = f"coupling at {k:g} N m/rad for {duration:g} s" if cfg.coupling.coupled else f"solo for {duration:g} s"

    def on_session(s) -> None:
        click.echo(banner(what, cfg, out, lockstep, seed_used), err=True)
        if estop_key is not None:
            estop_key(s.safety)

    try:
        check_out(out, overwrite)
        sess = run_coupling(cfg, duration, lockstep=lockstep, seed=seed, out=out, stiffness=stiffness,
                            command=command, fifo_priority=fifo, on_session=on_session)
    except (BusError, ConfigError) as exc:
        raise click.ClickException(str(exc)) from None
    except DeviceError as exc:
        raise click.ClickException(f"rig bring-up failed (enable lines off): {exc}") from None
    except RecordingError as exc:
        raise click.ClickException(f"recording failed, session ended with the enable lines off: {exc}") from None
    s = sess.loop.stats if sess.loop else None
    if s:
        click.echo(f"ran {s.cycles} cycles ({s.sim_s:.2f} s of control time) in {s.wall_s:.2f} s wall "
                   f"({s.realtime_factor:.1f}x real time), late answers {s.late_answers}", err=True)
    if sess.recorded:
        click.echo(f"recording: {out}", err=True)
    elif out:
        click.echo("no recording written: the run ended before its first cycle", err=True)
    if sess.safety.stop:
        st = sess.safety.stop
        click.echo(f"SAFETY STOP at t = {st.time:.3f} s: {st.cause}: {st.message}", err=True)
        sys.exit(EXIT_SAFETY_STOP)


def serve(rig_file: str | None, bus: str | None, lockstep: bool, duration: float | None, seed: int | None) -> None:
    """Serve the emulated wrist rig on a bus until Ctrl-C, SIGTERM or ``duration`` wall seconds."""
    from hicdev.wrist_rig import HANDLES, EmulatedWristDyad

    cfg = load(rig_file or DEFAULT_RIG, bus)
    if seed is not None:
        if seed < 0:
            raise click.ClickException(f"--seed: a seed must be >= 0, got {seed}")
        cfg = cfg.model_copy(update={"emulator": cfg.emulator.model_copy(update={"seed": seed})})
    try:
        emu = EmulatedWristDyad(cfg, lockstep=lockstep)
    except Exception as exc:  # any failure to open the bus: say which bus and why
        raise click.ClickException(f"cannot serve on {cfg.rig.bus}: {exc}") from None
    ids = ", ".join(f"{h}=io {cfg.handles[h].io_node_id}/encoder {cfg.handles[h].encoder_node_id}" for h in HANDLES)
    click.echo(f"emulating {cfg.rig.name} on {cfg.rig.bus}: {ids}, seed {cfg.emulator.seed}"
               f"{' (lockstep)' if lockstep else ''}; Ctrl-C to stop", err=True)
    stopped_by, failure = serve_until_stopped(
        emu, duration,
        lambda: None if emu.host.error is None else f"the bus {cfg.rig.bus} failed while serving: {emu.host.error}")
    why = f"stopped by {stopped_by}" if stopped_by else ("failed" if failure else "duration elapsed")
    click.echo(f"{why}: served {emu.sim.cycles} SYNC cycles", err=True)
    if failure:
        raise click.ClickException(failure)
