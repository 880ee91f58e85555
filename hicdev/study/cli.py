"""``hicdev study STUDY.toml [--workers N] [--scheduler ADDRESS] [--out DIR] [--report DIR]``."""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path

import click

STUDY_JSON = "study.json"  # the study file's path and text, for `hicdev study --report DIR`


@click.command("study")
@click.argument("study_file", metavar="STUDY.toml", required=False, type=click.Path(dir_okay=False))
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="worker processes of the local cluster (default: one per core)")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="run on an existing Dask cluster, e.g. tcp://HOST:8786 (`dask scheduler`, `dask worker`)")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="the study folder: tasks, results.json, CSV, Parquet, plots (default: ./study-NAME)")
@click.option("--report", "report_dir", type=click.Path(file_okay=False), default=None,
              help="also write an HTML report there; without STUDY.toml, DIR is a study folder to report on")
def study(study_file: str | None, workers: int | None, scheduler: str | None, out_dir: str | None,
          report_dir: str | None) -> None:
    """Run a study: every (grid point, seed) of STUDY.toml as one task on Dask, then mean and SD.

    Re-running the same study in the same folder runs only the tasks not finished
    (resume). A failed task keeps its log and the others complete; the exit status
    is then 1. docs/studies.md describes the study file and the outputs.
    """
    from hicdev.config import ConfigError
    from hicdev.study.aggregate import RESULTS_JSON, write_results
    from hicdev.study.report import format_markdown, write_html, write_plots
    from hicdev.study.runner import run_study
    from hicdev.study.spec import load_study, parse_study

    if study_file is None:
        if report_dir is None:
            raise click.UsageError("give STUDY.toml to run, or --report DIR for a study folder's report")
        d = Path(report_dir)
        try:
            saved = json.loads((d / STUDY_JSON).read_text())
            obj = json.loads((d / RESULTS_JSON).read_text())
            st = parse_study(saved["text"], saved["source"])
            records = json.loads((d / "tasks.json").read_text())
        except (OSError, ValueError, KeyError) as exc:
            raise click.ClickException(f"{d}: not a study folder with results ({exc})") from None
        except ConfigError as exc:
            raise click.ClickException(str(exc)) from None
        click.echo(f"report: {write_html(st, obj, records, d)}", err=True)
        return
    if workers is not None and scheduler is not None:
        raise click.UsageError("--workers is for the local cluster; a cluster at --scheduler has its own workers")
    try:
        st = load_study(study_file)
        out = Path(out_dir or f"study-{st.name}")
        out.mkdir(parents=True, exist_ok=True)
        (out / STUDY_JSON).write_text(json.dumps({"source": str(Path(study_file).resolve()),
                                                  "text": Path(study_file).read_text()}))
        # A shell starts a background job with SIGINT ignored, and Python keeps it so; a study stops
        # on SIGINT (the results so far written, the rest left for the next run) however it started.
        if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        run = run_study(st, out, workers=workers, scheduler=scheduler, stream=sys.stderr)
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None
    obj = write_results(st, run.records, out)
    (out / "tasks.json").write_text(json.dumps(run.records, indent=1))
    write_plots(st, obj, out)
    click.echo(format_markdown(st, obj), nl=False)
    failed = [r for r in run.records if r["status"] != "done"]
    for r in failed:
        click.echo(f"FAILED {r['id']}: {r.get('error')} (log: {r.get('log')})", err=True)
    click.echo(f"{run.ran} tasks run in {run.wall_s:.1f} s, {run.skipped} finished before; results: "
               f"{out / RESULTS_JSON}, tasks.csv/.parquet, aggregate.csv/.parquet, nrmse.png, nae.png", err=True)
    if report_dir:
        click.echo(f"report: {write_html(st, obj, run.records, report_dir)}", err=True)
    if run.interrupted:
        click.echo(f"interrupted: {len(st.tasks) - len(run.records)} of {len(st.tasks)} tasks not finished; the "
                   f"results are those of the finished ones; run the same command again to finish", err=True)
        sys.exit(130)
    if failed:
        sys.exit(1)
