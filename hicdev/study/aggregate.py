"""A study's results: every task and the mean and SD per grid point, as JSON, CSV and Parquet.

``results.json`` is ``{"tasks": [{"seed", "params", "status", "result"}],
"aggregate": [{"params", "n", "mean", "sd"}]}``; ``result``, ``mean`` and ``sd``
are keyed like the analysis's ``--json`` object (None where a value is None).
``mean`` and ``sd`` are over the grid point's done tasks (the simulations); the
SD is the sample SD (n - 1) unless the study says ``[aggregate] sd =
"population"``, and None for a single simulation. The tables (``tasks.csv``,
``aggregate.csv`` and their ``.parquet``) have one column per leaf of the result
(``nrmse_percent.FJI.dx``, list elements by index) and the tasks' id, grid point,
wall times, error and log path besides.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .spec import GridPoint, Study
from .task import write_json

RESULTS_JSON = "results.json"


def _stat(values: list, fn):
    """fn over the tasks' values of one node, keeping the node's shape (dicts, lists, None)."""
    first = values[0]
    if isinstance(first, dict):
        return {k: _stat([v[k] if isinstance(v, dict) else None for v in values], fn) for k in first}
    if isinstance(first, list):
        if not all(isinstance(v, list) and len(v) == len(first) for v in values):
            return None
        return [_stat([v[i] for v in values], fn) for i in range(len(first))]
    if any(v is None or isinstance(v, bool) or not isinstance(v, (int, float)) for v in values):
        return None
    out = fn(np.asarray(values, dtype=float))
    return None if out is None or not math.isfinite(out) else float(out)


def aggregate_point(results: list[dict], ddof: int) -> tuple[dict | None, dict | None]:
    if not results:
        return None, None
    mean = _stat(results, lambda a: a.mean())
    sd = _stat(results, lambda a: a.std(ddof=ddof) if len(a) > ddof else None)
    return mean, sd


def aggregate(study: Study, records: list[dict]) -> list[dict]:
    ddof = 1 if study.file.aggregate.sd == "sample" else 0
    out = []
    for point in study.points:
        done = [r["result"] for r in records if r["status"] == "done" and _same_point(r, point)]
        mean, sd = aggregate_point(done, ddof)
        out.append({"params": point.params, "n": len(done), "mean": mean, "sd": sd})
    return out


def _same_point(rec: dict, point: GridPoint) -> bool:
    return rec["id"].rsplit("/", 1)[0] == point.id


def results_object(study: Study, records: list[dict]) -> dict:
    return {"tasks": [{"seed": r["seed"], "params": r["params"], "status": r["status"], "result": r["result"]}
                      for r in records],
            "aggregate": aggregate(study, records)}


# -- tables --------------------------------------------------------------------------------
def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    if isinstance(obj, list):
        out = {}
        for i, v in enumerate(obj):
            out.update(flatten(v, f"{prefix}{i}."))
        return out
    return {prefix[:-1]: obj}


def _cell(v):
    """Numbers stay numbers (ints as floats, one type per column); anything else becomes JSON text."""
    if v is None:
        return None
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    return json.dumps(v)


def _params_columns(params: dict) -> dict:
    return {f"params.{k}": _cell(v) for k, v in params.items()}


def task_rows(records: list[dict]) -> list[dict]:
    rows = []
    for r in records:
        row = {"id": r["id"], "point": r["point"], "seed": r["seed"], "status": r["status"],
               **_params_columns(r["params"]),
               "wall_s": _cell(sum(r.get("wall_s", {}).values()) if r.get("wall_s") else None),
               "error": r.get("error"), "log": r.get("log")}
        row.update({f"result.{k}": _cell(v) for k, v in flatten(r["result"] or {}).items()})
        rows.append(row)
    return rows


def aggregate_rows(study: Study, agg: list[dict]) -> list[dict]:
    rows = []
    for point, a in zip(study.points, agg):
        row = {"point": point.label or point.id, **_params_columns(a["params"]), "n": a["n"]}
        for part in ("mean", "sd"):
            row.update({f"{part}.{k}": _cell(v) for k, v in flatten(a[part] or {}).items()})
        rows.append(row)
    return rows


def _columns(rows: list[dict]) -> list[str]:
    cols: dict[str, None] = {}
    for r in rows:
        cols.update(dict.fromkeys(r))
    return list(cols)


def write_table(rows: list[dict], stem: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = _columns(rows)
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, cols, restval="")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if v is None else v for k, v in r.items()})
    table = pa.Table.from_pylist([{c: r.get(c) for c in cols} for r in rows])
    pq.write_table(table, stem.with_suffix(".parquet"))


def write_results(study: Study, records: list[dict], out: str | Path) -> dict:
    """results.json, tasks.csv/.parquet, aggregate.csv/.parquet in ``out``; returns the results object."""
    out = Path(out)
    obj = results_object(study, records)
    write_json(out / RESULTS_JSON, obj)
    write_table(task_rows(records), out / "tasks")
    write_table(aggregate_rows(study, obj["aggregate"]), out / "aggregate")
    return obj
