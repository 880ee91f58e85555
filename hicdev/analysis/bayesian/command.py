"""The click command ``hicdev analyze bayesian`` (registered in hicdev/cli.py)."""

from __future__ import annotations

import json

import click


@click.command("bayesian")
@click.argument("sessions", nargs=-1, required=True, metavar="SESSION...")
@click.option("--report", "report_dir", type=click.Path(file_okay=False), default=None,
              help="folder for the PNG plots (simulation grids, inferred x_d, experiment SMSE)")
@click.option("--json", "as_json", is_flag=True, help="print only the JSON object of the results")
@click.option("--repeats", type=click.IntRange(1, 1000), default=100, show_default=True,
              help="random training orders per validation repetition in the experiment analysis")
@click.option("--seed", type=int, default=0, show_default=True, help="seed of the random training orders")
@click.option("--strict", is_flag=True, help="refuse a truncated recording or an incomplete session")
def analyze_bayesian(sessions: tuple[str, ...], report_dir: str | None, as_json: bool, repeats: int,
                     seed: int, strict: bool) -> None:
    """Chapter 3 on trajectory-following sessions (protocols/trajectory_following*.toml).

    Emulated-arm sessions of fewer than 15 repetitions: the simulation study (SMSE and MSLL
    of the Bayesian model and the naive GP over a 10 x 10 grid of EMVs, gamma = x and t,
    high/low stiffness by the arm's alpha_K) and, on the high-stiffness one, the inferred
    desired trajectory. Sessions of 15 repetitions: the experiment analysis (SMSE against
    the number of training points, identical and different workspace regions).
    """
    from hicdev.analysis.recordings import RecordingError

    from .report import analyze, format_text

    def _tell(notes: list[str], strict: bool) -> None:  # as hicdev analyze impedance does
        for note in notes:
            click.echo(f"{'Error' if strict else 'warning'}: {note}", err=True)
        if strict and notes:
            raise SystemExit(1)

    try:
        res = analyze(sessions, report_dir=report_dir, repeats=repeats, seed=seed,
                      tell=lambda notes: _tell(notes, strict))
    except (RecordingError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    if as_json:
        click.echo(json.dumps(res))
        return
    click.echo(format_text(res).rstrip("\n"))
    if report_dir:
        click.echo(f"plots: {report_dir}/", err=True)
