"""The ``hicdev`` command."""

from __future__ import annotations

import json
import sys
import threading

import click

from hicdev.config import ConfigError, load_rig


def _load(rig: str, bus: str | None):
    try:
        cfg = load_rig(rig)
        return cfg.with_bus(bus) if bus else cfg
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None


def _estop_key_thread(safety) -> None:
    """On a terminal, the key 'e' or space is an E-stop (Ctrl-C too)."""
    if not sys.stdin.isatty():
        return
    import termios
    import tty

    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)

    def read_keys():
        try:
            tty.setcbreak(fd)
            while True:
                ch = sys.stdin.read(1)
                if not ch:
                    return
                if ch in ("e", "E", " "):
                    safety.estop("E-stop key")
                    return
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, old)

    threading.Thread(target=read_keys, daemon=True, name="hicdev-estop-key").start()


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="hicdev")
def main() -> None:
    """hicdev: hardware-in-the-loop devices for physical human-robot interaction.

    The same drivers run against emulated or real hardware; only the rig
    file's bus changes.
    """


@main.command()
@click.argument("rig_kind", type=click.Choice(["linear-axes"]))
@click.option("--rig", "rig_file", default="rigs/linear-axes.toml", show_default=True,
              type=click.Path(exists=True, dir_okay=False),
              help="rig file (TOML) describing node ids and the emulated physics")
@click.option("--bus", help="bus to serve on, overriding the rig file (e.g. socketcan:vcan0, remote:ws://127.0.0.1:54701/)")
@click.option("--lockstep", is_flag=True, help="advance the simulation only on SYNC, timers on simulated time")
@click.option("--duration", type=float, default=None, help="stop after this many wall seconds (default: until Ctrl-C)")
def emulate(rig_kind: str, rig_file: str, bus: str | None, lockstep: bool, duration: float | None) -> None:
    """Run an emulated rig as its own process, for any client on that bus."""
    import time

    from hicdev.rig import EmulatedRig

    cfg = _load(rig_file, bus)
    try:
        emu = EmulatedRig(cfg, lockstep=lockstep)
    except Exception as exc:
        raise click.ClickException(f"cannot serve on {cfg.rig.bus}: {exc}") from None
    ids = ", ".join(f"{n}=node {a.node_id}" for n, a in cfg.axes.items())
    click.echo(f"emulating {cfg.rig.name} on {cfg.rig.bus}: drives {ids}, JR3 node {cfg.jr3.node_id}"
               f"{' (lockstep)' if lockstep else ''}; Ctrl-C to stop", err=True)
    t0 = time.monotonic()
    try:
        while duration is None or time.monotonic() - t0 < duration:
            time.sleep(0.05)
            if emu.host.error is not None:
                raise click.ClickException(f"emulator failed: {emu.host.error}")
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()
        click.echo(f"served {emu.sim.cycles} SYNC cycles", err=True)


@main.command()
@click.argument("what")
@click.option("--rig", "rig_file", default="rigs/linear-axes.toml", show_default=True,
              type=click.Path(exists=True, dir_okay=False), help="rig file (TOML)")
@click.option("--duration", type=float, default=10.0, show_default=True, help="seconds of control time (admittance)")
@click.option("--lockstep", is_flag=True, help="simulated time, as fast as the CPU allows (emulated rigs)")
@click.option("--seed", type=int, default=None, help="seed of the emulated rig and the protocol's randomisation")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="MCAP recording to write")
@click.option("--bus", default=None, help="override the rig file's bus")
@click.option("--resume", type=click.Path(exists=True, dir_okay=False), default=None,
              help="resume a protocol session from this recording's last completed trial")
@click.option("--fifo", type=int, default=0, help="real time only: SCHED_FIFO priority (root), 0 = off")
def run(what: str, rig_file: str, duration: float, lockstep: bool, seed: int | None, out: str | None,
        bus: str | None, resume: str | None, fifo: int) -> None:
    """Run WHAT on a rig: 'admittance' (free admittance control) or a protocol file.

    Ctrl-C, SIGTERM or the key 'e' stop the rig safely (quick stop, disable).
    """
    cfg = _load(rig_file, bus)
    command = " ".join(["hicdev", *sys.argv[1:]])
    if what == "admittance":
        from hicdev.devices import DeviceError
        from hicdev.recording.background import RecordingError
        from hicdev.session import run_admittance

        try:
            sess = run_admittance(cfg, duration, lockstep=lockstep, seed=seed, out=out, command=command,
                                  fifo_priority=fifo, on_session=lambda s: _estop_key_thread(s.safety))
        except DeviceError as exc:
            raise click.ClickException(f"rig bring-up failed (drives disabled): {exc}") from None
        except RecordingError as exc:
            raise click.ClickException(f"recording failed, session ended with the drives disabled: {exc}") from None
        loop = sess.loop
        s = loop.stats if loop else None
        if s:
            click.echo(f"ran {s.cycles} cycles ({s.sim_s:.2f} s of control time) in {s.wall_s:.2f} s wall "
                       f"({s.realtime_factor:.1f}x real time), late answers {s.late_answers}", err=True)
            if s.clock:
                click.echo("clock: " + ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}"
                                                 for k, v in s.clock.items()), err=True)
        if sess.safety.stop:
            st = sess.safety.stop
            click.echo(f"SAFETY STOP at t = {st.time:.3f} s: {st.cause}: {st.message}", err=True)
        if out:
            click.echo(f"recording: {out}", err=True)
        return
    from hicdev.experiment.engine import run_protocol_cli

    run_protocol_cli(what, cfg, lockstep=lockstep, seed=seed, out=out, resume=resume, command=command)


@main.command()
@click.argument("recording", type=click.Path(exists=True, dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
def inspect(recording: str, as_json: bool) -> None:
    """Summarise a recording: channels, message counts, rates, duration, events."""
    from hicdev.recording.summary import format_summary, summarize

    summary = summarize(recording)
    click.echo(json.dumps(summary, indent=2, default=str) if as_json else format_summary(summary))


@main.group()
def export() -> None:
    """Export a recording to other formats."""


@export.command("candump")
@click.argument("recording", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None, help="log file (default: stdout)")
@click.option("--interface", default="can0", show_default=True, help="interface name written in each line")
def export_candump(recording: str, output: str | None, interface: str) -> None:
    """Write the raw CAN frames of RECORDING in candump -l log format."""
    from hicdev.recording.candump import write_candump
    from hicdev.recording.reader import read_recording

    rec = read_recording(recording)
    if output:
        with open(output, "w") as fh:
            n = write_candump(rec, fh, interface=interface)
        click.echo(f"wrote {n} frames to {output}", err=True)
    else:
        write_candump(rec, sys.stdout, interface=interface)


@main.group()
def model() -> None:
    """Neuromechanical models and their ground truth."""


@model.command("arm")
@click.option("--json", "as_json", is_flag=True, help="print the ground truth as one JSON object")
def model_arm(as_json: bool) -> None:
    """Ground truth of the two-link six-muscle arm (base inertial parameters, impedances)."""
    from hicdev.models.ground_truth import arm_ground_truth

    gt = arm_ground_truth()
    if as_json:
        click.echo(json.dumps(gt))
    else:
        click.echo(json.dumps(gt, indent=2))


if __name__ == "__main__":
    main()
