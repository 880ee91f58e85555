"""`hicdev faults`: run the fault catalog against the emulated rig and print one table (docs/safety.md)."""

from __future__ import annotations

import json
import sys
import time

import click

from hicdev.console import EXIT_FAILURE


@click.command("faults")
@click.option("--rig", "rig_file", default="linear-axes", show_default=True,
              help="emulated rig file (a path, or a packaged rig's name) the faults are injected into")
@click.option("--json", "as_json", is_flag=True, help='print {"faults": [{"fault": ..., "ok": ...}]} instead of the table')
@click.option("--only", default=None, metavar="TEXT", help="run only the faults whose name contains TEXT")
def faults(rig_file: str, as_json: bool, only: str | None) -> None:
    """Inject every fault of the catalog (hicdev/faults/catalog.toml) and check what the rig did.

    Per fault: its layer, detection deadline, when it was detected (ms after the
    injection), what the rig did, ms of recording lost, and whether that matches
    docs/safety.md and the invariants (no drive enabled after the deadline or
    powered after its ramp, nothing recorded before the fault lost, no process
    left behind). Exit status 1 if any fault is not ok.
    """
    from hicdev.config import ConfigError
    from hicdev.faults.runner import format_table, load_catalog, run_catalog
    from hicdev.rigfiles import resolve_rig

    entries = [e for e in load_catalog() if only is None or only.lower() in e["name"].lower()]
    if not entries:
        raise click.ClickException(f"--only {only!r}: no fault in the catalog has that in its name")
    t0 = time.monotonic()

    def progress(row) -> None:
        click.echo(f"{'ok ' if row.ok else 'NO '} {row.fault}: {row.outcome}", err=True)

    try:
        rows = run_catalog(resolve_rig(rig_file), entries, progress=progress)
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None
    if as_json:
        click.echo(json.dumps({"faults": [r.as_json() for r in rows]}, indent=1))
    else:
        click.echo(format_table(rows))
    click.echo(f"{len(rows)} faults in {time.monotonic() - t0:.0f} s", err=True)
    if not all(r.ok for r in rows):
        sys.exit(EXIT_FAILURE)
