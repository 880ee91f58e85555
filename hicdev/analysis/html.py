"""A small HTML report writer any analysis can use: sections, tables, figures, provenance.

    rep = HtmlReport("Impedance analysis")
    rep.section("Estimates")
    rep.table("pi", "Base inertial parameters", ["", "pi1 [kg m^2]"], [["FJI", 0.1]])
    rep.figure("ellipses.png", "Fig. 4.10 ...")
    rep.provenance(command="hicdev analyze ...", seeds={"static": 5}, versions={...})
    rep.write("report/")   # report/index.html, report/<table>.csv, report/tables.json

A table is written three ways: in the page, as ``<name>.csv`` and in ``tables.json``
(``{name: {"caption", "columns", "rows"}}``, numbers as numbers, NaN as null).
Figures are files in the same folder, referenced by relative path, so the folder
moves as a whole. No JavaScript, no external assets: the page opens offline.
"""

from __future__ import annotations

import csv
import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

STYLE = """
body { font-family: sans-serif; max-width: 70em; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
caption { text-align: left; font-weight: bold; padding-bottom: 0.3em; }
figure { margin: 1em 0 2em; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.95em; } code, pre { background: #f4f4f4; }
pre { padding: 0.5em; white-space: pre-wrap; }
"""


def _cell_text(v: Any, digits: int) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _json_value(v: Any) -> Any:
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


@dataclass
class Table:
    name: str
    caption: str
    columns: list[str]
    rows: list[list[Any]]
    digits: int = 4
    note: str = ""


@dataclass
class HtmlReport:
    title: str
    _body: list[str] = field(default_factory=list)
    tables: dict[str, Table] = field(default_factory=dict)
    figures: list[str] = field(default_factory=list)

    def section(self, heading: str, text: str = "") -> None:
        self._body.append(f"<h2>{html.escape(heading)}</h2>")
        if text:
            self.paragraph(text)

    def paragraph(self, text: str) -> None:
        self._body.append(f"<p>{html.escape(text)}</p>")

    def table(self, name: str, caption: str, columns: Sequence[str], rows: Sequence[Sequence[Any]], *,
              digits: int = 4, note: str = "") -> Table:
        """A table; ``name`` is its file name (``name.csv``) and its key in tables.json."""
        if name in self.tables:
            raise ValueError(f"table {name!r} is already in the report")
        cols = list(columns)
        for r in rows:
            if len(r) != len(cols):
                raise ValueError(f"table {name}: row {list(r)!r} has {len(r)} cells, expected {len(cols)}")
        t = Table(name, caption, cols, [[_json_value(v) for v in r] for r in rows], digits, note)
        self.tables[name] = t
        head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(_cell_text(v, digits))}</td>" for v in r) + "</tr>"
                       for r in t.rows)
        self._body.append(f'<table id="{html.escape(name)}"><caption>{html.escape(caption)}</caption>'
                          f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        if note:
            self._body.append(f'<p class="note">{html.escape(note)}</p>')
        return t

    def figure(self, src: str | Path, caption: str) -> None:
        """An image file in the report folder (``src`` relative to it) with its caption."""
        src = Path(src).name if Path(src).is_absolute() else str(src)
        self.figures.append(str(src))
        self._body.append(f'<figure><img src="{html.escape(str(src))}" alt="{html.escape(caption)}">'
                          f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    def provenance(self, *, command: str, seeds: dict[str, Any], versions: dict[str, str],
                   inputs: Sequence[str] = ()) -> None:
        self.section("How this report was made")
        self._body.append(f"<p>Command:</p><pre>{html.escape(command)}</pre>")
        rows = [[k, "–" if v is None else str(v)] for k, v in seeds.items()]
        self.table("seeds", "Seeds of the analysed sessions", ["session", "seed"], rows)
        if inputs:
            self.table("inputs", "Recordings", ["recording"], [[p] for p in inputs])
        self.table("versions", "Software versions", ["package", "version"], [[k, v] for k, v in versions.items()])

    def html(self) -> str:
        return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(self.title)}</title><style>{STYLE}</style></head><body>"
                f"<h1>{html.escape(self.title)}</h1>\n" + "\n".join(self._body) + "\n</body></html>\n")

    def write(self, folder: str | Path) -> Path:
        """Write index.html, one CSV per table and tables.json into ``folder``; returns the page's path."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        missing = [f for f in self.figures if not (folder / f).is_file()]
        if missing:
            raise ValueError(f"report {folder}: figure files missing: {', '.join(missing)}")
        for t in self.tables.values():
            with open(folder / f"{t.name}.csv", "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(t.columns)
                w.writerows([["" if v is None else v for v in r] for r in t.rows])
        tables = {t.name: {"caption": t.caption, "columns": t.columns, "rows": t.rows, **({"note": t.note} if t.note else {})}
                  for t in self.tables.values()}
        (folder / "tables.json").write_text(json.dumps(tables, indent=1, allow_nan=False))
        page = folder / "index.html"
        page.write_text(self.html())
        return page


__all__ = ["HtmlReport", "Table"]
