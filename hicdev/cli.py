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
@click.option("--instructions", "instructions", metavar="HOST:PORT", default=None,
              help="listen here for the protocol's instructions to the emulated participant (the controller's "
                   "rig file names the same address as [rig] participant_link)")
@click.option("--seed", type=int, default=None,
              help="the emulated rig's seed (noise, participant), overriding [emulator] seed; a protocol session "
                   "over --instructions must run with the same one")
def emulate(rig_kind: str, rig_file: str, bus: str | None, lockstep: bool, duration: float | None,
            instructions: str | None, seed: int | None) -> None:
    """Run an emulated rig as its own process, for any client on that bus.

    With --instructions, a protocol run in another process (`hicdev run PROTOCOL`
    with a rig file naming that participant_link) tells the emulated participant
    what to do; in lockstep each instruction takes effect at the same cycle as in
    a one-process run.
    """
    import time

    from hicdev.rig import EmulatedRig
    from hicdev.wire.participant_link import LinkError, parse_address

    cfg = _load(rig_file, bus)
    if seed is not None:
        if seed < 0:
            raise click.BadParameter(f"a seed must be >= 0, got {seed}", param_hint="--seed")
        cfg = cfg.model_copy(update={"emulator": cfg.emulator.model_copy(update={"seed": seed})})
    if instructions is not None:
        try:
            parse_address(instructions)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--instructions") from None
    try:
        emu = EmulatedRig(cfg, lockstep=lockstep, instructions=instructions)
    except LinkError as exc:  # the instruction address is taken or not ours
        raise click.ClickException(str(exc)) from None
    except Exception as exc:  # any failure to open the bus: say which bus and why
        raise click.ClickException(f"cannot serve on {cfg.rig.bus}: {exc}") from None
    ids = ", ".join(f"{n}=node {a.node_id}" for n, a in cfg.axes.items())
    hears = f", instructions on {instructions}" if instructions else ""
    click.echo(f"emulating {cfg.rig.name} on {cfg.rig.bus}: drives {ids}, JR3 node {cfg.jr3.node_id}"
               f"{hears}, seed {cfg.emulator.seed}{' (lockstep)' if lockstep else ''}; Ctrl-C to stop", err=True)
    t0 = time.monotonic()
    try:
        while duration is None or time.monotonic() - t0 < duration:
            time.sleep(0.05)
            if emu.host.error is not None:
                raise click.ClickException(f"emulator failed: {emu.host.error}")
            if emu.listener is not None and emu.listener.error is not None:
                raise click.ClickException(f"instruction listener on {instructions} failed: {emu.listener.error}")
    except KeyboardInterrupt:
        pass
    finally:
        heard = emu.listener.received if emu.listener is not None else None
        emu.close()
        click.echo(f"served {emu.sim.cycles} SYNC cycles"
                   + (f", {heard} instructions" if heard is not None else ""), err=True)
        for t, ins, why in emu.sim.refused_instructions:
            click.echo(f"the participant could not follow {ins} at t = {t:.3f} s: {why}", err=True)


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
        from hicdev.wire.bus import BusError

        try:
            sess = run_admittance(cfg, duration, lockstep=lockstep, seed=seed, out=out, command=command,
                                  fifo_priority=fifo, on_session=lambda s: _estop_key_thread(s.safety))
        except (BusError, ConfigError) as exc:
            raise click.ClickException(str(exc)) from None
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
    from hicdev.devices import DeviceError
    from hicdev.experiment.engine import run_protocol_cli
    from hicdev.recording.background import RecordingError
    from hicdev.wire.bus import BusError

    try:
        run_protocol_cli(what, cfg, lockstep=lockstep, seed=seed, out=out, resume=resume, command=command)
    except (BusError, ConfigError) as exc:
        raise click.ClickException(str(exc)) from None
    except (DeviceError, RecordingError) as exc:
        raise click.ClickException(f"session ended with the drives disabled: {exc}") from None


@main.command()
@click.argument("recording", type=click.Path(exists=True, dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
def inspect(recording: str, as_json: bool) -> None:
    """Summarise a recording: channels, message counts, rates, duration, events."""
    from hicdev.recording.summary import format_summary, summarize

    try:
        summary = summarize(recording)
    except (ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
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

    try:
        rec = read_recording(recording)
    except (ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    if output:
        with open(output, "w") as fh:
            n = write_candump(rec, fh, interface=interface)
        click.echo(f"wrote {n} frames to {output}", err=True)
    else:
        write_candump(rec, sys.stdout, interface=interface)


@main.command()
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.option("--rig", "rig_file", default="rigs/linear-axes.toml", show_default=True,
              type=click.Path(exists=True, dir_okay=False), help="rig file: node IDs, physics and seed of the emulated rig")
@click.option("--bus", default=None, help="bus to replay on (default: a private in-process bus)")
@click.option("--speed", default="lockstep", show_default=True,
              help="'lockstep' (one frame at a time, simulated time) or a real-time factor, e.g. 1.0")
@click.option("--seed", type=int, default=None, help="emulator seed (as given to hicdev run --seed)")
@click.option("--external", is_flag=True, help="do not start emulators: one already serves --bus (hicdev emulate)")
@click.option("--max-report", type=int, default=20, show_default=True, help="differences to print")
def replay(log: str, rig_file: str, bus: str | None, speed: str, seed: int | None, external: bool,
           max_report: int) -> None:
    """Replay the controller's frames of LOG (candump log or MCAP) against the emulated rig.

    Prints what the emulator answered against the devices' frames in LOG;
    exit status 1 when they differ.
    """
    from hicdev.emulators.replay import ReplayError, replay_candump
    from hicdev.recording.candump import CandumpError

    cfg = _load(rig_file, bus)
    try:
        pace = "lockstep" if speed == "lockstep" else float(speed)
    except ValueError:
        raise click.BadParameter(f"{speed!r}: use 'lockstep' or a number > 0", param_hint="--speed") from None
    try:
        report = replay_candump(log, bus, rig=cfg, speed=pace, serve=not external, seed=seed)
    except (ReplayError, CandumpError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo("\n".join(report.summary().splitlines()[: 4 + max_report]))
    if not report.ok:
        raise SystemExit(1)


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


@main.group()
def analyze() -> None:
    """Analyses of recorded sessions (chapter 4)."""


@analyze.command("impedance")
@click.argument("static_rec", metavar="STATIC")
@click.argument("dynamic_rec", metavar="DYNAMIC")
@click.option("--report", "report_dir", type=click.Path(file_okay=False), default=None,
              help="folder for the PNG plots (jerk_esd.png, endpoint_ellipses.png)")
@click.option("--json", "as_json", is_flag=True, help="print only the JSON object of the results")
@click.option("--arm-lengths", nargs=2, type=float, default=None, metavar="L1 L2",
              help="participant upper-arm and forearm lengths, m (default: the recording's ground truth)")
def analyze_impedance(static_rec: str, dynamic_rec: str, report_dir: str | None, as_json: bool,
                      arm_lengths: tuple[float, float] | None) -> None:
    """Estimate pi (STATIC session) and D_q, K_q (DYNAMIC session) by feedback jerk isolation.

    STATIC and DYNAMIC are protocol recordings (MCAP); a resumed session is given as its
    parts joined by commas, or as its last part (earlier parts are found through their
    'previous' paths). Prints the tables of the thesis (with NRMSEs and NAEs when the
    recordings carry ground truth).
    """
    from hicdev.analysis.recordings import RecordingError, read_session
    from hicdev.analysis.report import analyze_sessions, format_tables, report_json

    try:
        static = read_session(static_rec.split(","))
        dynamic = read_session(dynamic_rec.split(","))
        rep = analyze_sessions(static, dynamic, arm_lengths=arm_lengths, report_dir=report_dir)
    except (RecordingError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    if as_json:
        click.echo(json.dumps(report_json(rep)))
        return
    click.echo(format_tables(rep), nl=False)
    if report_dir:
        click.echo(f"plots: {report_dir}/jerk_esd.png, {report_dir}/endpoint_ellipses.png", err=True)


from hicdev.study.cli import study as _study  # noqa: E402  (hicdev study: docs/studies.md)

main.add_command(_study)


if __name__ == "__main__":
    main()
