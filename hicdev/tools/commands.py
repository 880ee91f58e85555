"""The commands of the tools for the first hour at a real rig: ``hicdev scan``, ``hicdev zero``, ``hicdev rigs``.

Registered on the ``hicdev`` group in hicdev/cli.py; the work is in
hicdev/tools/scan.py, hicdev/tools/zero.py and hicdev/rigfiles.py.
"""

from __future__ import annotations

import json
import math
import sys

import click

from hicdev.config import ConfigError, load_any_rig
from hicdev.console import EXIT_FAILURE

RIG_HELP = "rig file (TOML): a path, or a packaged rig's name (hicdev rigs)"


def _load(rig: str, bus: str | None):
    from hicdev.cli import _load as load

    return load(rig, bus)


def _check_duration(value: float) -> None:
    from hicdev.cli import _check_duration as check

    check(value)


@click.command()
@click.option("--bus", default=None, help="the bus to scan (default: the rig file's)")
@click.option("--rig", "rig_file", default=None, help=RIG_HELP + "; its node IDs are read and checked for clashes")
@click.option("--listen", type=float, default=1.0, show_default=True, help="seconds to listen before reading")
@click.option("--probe", is_flag=True, help="also SDO-read 0x1000 of every node ID 1..127 (reads only)")
@click.option("--ask-jr3", is_flag=True, help="send the JR3 board's get-state and full-scale queries (rig file's node)")
@click.option("--nmt-reset", is_flag=True, help="send NMT reset communication to all nodes first (they reboot "
                                                "their communication and announce themselves; not on a running rig)")
def scan(bus: str | None, rig_file: str | None, listen: float, probe: bool, ask_jr3: bool, nmt_reset: bool) -> None:
    """List the nodes on a bus: boot-up and heartbeat states, identity objects, the JR3 board, ID clashes.

    Only listens and reads (SDO uploads of 0x1000, 0x1008, 0x1009, 0x100A, 0x1018)
    unless --ask-jr3 or --nmt-reset asks for more. An emulated rig file given without
    --bus is scanned with its emulators started here. Exit status 1 on a clash with the rig file.
    """
    from hicdev.tools.scan import run_scan
    from hicdev.wire.bus import BusError

    _check_duration(listen)
    cfg = _load(rig_file, bus) if rig_file else None
    if bus is None and cfg is None:
        raise click.ClickException("--bus: give the bus to scan (or --rig FILE, whose bus is scanned)")
    if ask_jr3 and cfg is None:
        raise click.ClickException("--ask-jr3: needs --rig FILE (the JR3's node ID and firmware)")
    try:
        # an emulated rig file without --bus: its emulators serve the scan, in this process
        report = run_scan(cfg, bus or cfg.rig.bus, serve=bus is None, listen_s=listen, probe=probe, ask_jr3=ask_jr3,
                          nmt_reset=nmt_reset)
    except (BusError, ConfigError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(report.format())
    if report.clashes:
        sys.exit(EXIT_FAILURE)


@click.command()
@click.option("--rig", "rig_file", required=True, help=RIG_HELP)
@click.option("--bus", default=None, help="override the rig file's bus")
@click.option("--yes", is_flag=True, help="do not wait for Enter (hands are already off the handle)")
@click.option("--window", type=float, default=0.5, show_default=True, help="seconds of load checked before and after")
@click.option("--tolerance-force", type=float, default=0.5, show_default=True,
              help="N: the largest SD of a force (and mean after the tare) that counts as steady")
@click.option("--tolerance-moment", type=float, default=0.05, show_default=True, help="N m, the same for moments")
@click.option("--out", type=click.Path(dir_okay=False), default=None,
              help="JSON record of the offsets and checks (default: jr3-zero-DATE-TIME.json here)")
@click.option("--overwrite", is_flag=True, help="replace --out if it exists")
def zero(rig_file: str, bus: str | None, yes: bool, window: float, tolerance_force: float,
         tolerance_moment: float, out: str | None, overwrite: bool) -> None:
    """Tare the JR3 with nobody touching the handle; check the load is steady before and after.

    Needs the rig idle (no session running); the drives are not enabled. The offsets
    (the load the tare removed) and both checks are written to --out. `hicdev run`
    tares again by itself at start (after the filter settles): this command is the
    check of the sensor and the record of its offsets.
    """
    import time
    from pathlib import Path

    from hicdev.tools.zero import ZeroError, run_zero
    from hicdev.wire.bus import BusError

    for name, v in (("--window", window), ("--tolerance-force", tolerance_force),
                    ("--tolerance-moment", tolerance_moment)):
        if not (math.isfinite(v) and v > 0):
            raise click.ClickException(f"{name}: must be a finite number > 0, got {v}")
    cfg = _load(rig_file, bus)
    out = out or f"jr3-zero-{time.strftime('%Y%m%d-%H%M%S')}.json"
    if Path(out).exists() and not overwrite:
        raise click.ClickException(f"--out: {out} exists; give another file, or --overwrite to replace it")
    click.echo(f"JR3 node {cfg.jr3.node_id} on {cfg.rig.bus} ({cfg.rig.name}): HANDS OFF THE HANDLE and its "
               "cable until the check is done.", err=True)
    if not yes:
        click.prompt("Press Enter when nobody touches the handle (Ctrl-C to cancel)", default="",
                     show_default=False, prompt_suffix=" ", err=True)
    try:
        res = run_zero(cfg, window_s=window, tol_force=tolerance_force, tol_moment=tolerance_moment)
    except (BusError, ConfigError, ZeroError) as exc:
        raise click.ClickException(str(exc)) from None
    Path(out).write_text(json.dumps(res.to_json(), indent=2) + "\n")
    units = ("N", "N", "N", "N m", "N m", "N m")
    click.echo("offsets removed: " + ", ".join(f"{k} {v:+.3f} {u}" for (k, v), u in zip(res.offsets.items(), units)))
    worst = max(res.before.sd[:3])
    click.echo(f"load steady before (largest force SD {worst:.3f} N over {res.before.samples} samples) and after "
               f"(largest |mean| {max(abs(m) for m in res.after.mean[:3]):.3f} N); record: {out}")


@click.command("rigs")
def rigs() -> None:
    """List the packaged rig files (--rig NAME works from any folder) and protocols."""
    from hicdev.rigfiles import packaged

    for kind in ("rigs", "protocols"):
        click.echo(f"{kind}:")
        for name, path in packaged(kind).items():
            first = ""
            if kind == "rigs":
                try:
                    c = load_any_rig(path)
                    first = f"{c.rig.name}, bus {c.rig.bus}" + (", emulated" if c.rig.emulated else "") + (
                        ", emulator in another process" if c.rig.emulator_peer else "")
                except ConfigError as exc:
                    first = f"invalid: {exc}"
            click.echo(f"  {name:<28} {first}  ({path})" if first else f"  {name:<28} ({path})")
