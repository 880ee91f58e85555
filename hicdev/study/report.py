"""A study's tables (markdown), plots (PNG) and HTML report, from its results object.

Each value is printed as ``mean (SD) [SD']``: the mean over simulations, SD the
thesis's (Remark 4.5: the mean over simulations of the within-simulation SD, over
perturbed trials for NRMSEs, over windows for D and K NAEs) and SD' the SD of the
simulations' means across simulations. pi has no within-simulation SD (one fit
over the whole static session, as under Table 4.3).
"""

from __future__ import annotations

import html
import json
from pathlib import Path

NRMSE_KEYS = ("dx", "dv", "da", "du")
NAE_LABELS = ("pi1", "pi2", "pi3", "D11", "D12", "D21", "D22", "K11", "K12", "K21", "K22")
PLOT_METHODS = ("FJI", "GOM")  # ERD's NRMSEs are two orders larger; the thesis drops it after Table 4.1


def _get(obj, *path):
    for p in path:
        if obj is None:
            return None
        obj = obj[p] if isinstance(obj, dict) else (obj[p] if isinstance(obj, list) and p < len(obj) else None)
    return obj


def _fmt(mean, within=None, across=None) -> str:
    if mean is None:
        return "–"
    s = f"{mean:.2f}"
    if within is not None:
        s += f" ({within:.2f})"
    if across is not None:
        s += f" [{across:.2f}]"
    return s


def _nae_path(i: int) -> tuple[str, int]:
    return ("pi", i) if i < 3 else (("D", i - 3) if i < 7 else ("K", i - 7))


def point_title(study, i: int) -> str:
    p = study.points[i]
    if p.label:
        return p.label
    return ", ".join(f"{k} = {json.dumps(v)}" for k, v in p.params.items()) or "the files as they are"


def format_markdown(study, obj: dict) -> str:
    """Tables 4.1 and 4.3 style per grid point: mean (thesis SD) [SD across simulations]."""
    lines = []
    for i, a in enumerate(obj["aggregate"]):
        mean, sd = a["mean"], a["sd"]
        lines += [f"### {point_title(study, i)} (n = {a['n']} simulations)", ""]
        if mean is None:
            lines += ["no task of this point is done", ""]
            continue
        methods = list((mean.get("nrmse_percent") or {}).keys())
        c, cs = mean.get("cutoff_hz"), _get(sd, "cutoff_hz")
        if c:
            lines += [f"cut-offs f_c,HP [Hz]: x1 {_fmt(c[0], None, _get(cs, 0))}, x2 {_fmt(c[1], None, _get(cs, 1))}",
                      ""]
        lines += ["NRMSE [%] (Table 4.1): mean (SD, Remark 4.5) [SD across simulations]", "",
                  "| method | " + " | ".join(NRMSE_KEYS) + " |", "|---" * (len(NRMSE_KEYS) + 1) + "|"]
        for m in methods:
            cells = [_fmt(_get(mean, "nrmse_percent", m, k), _get(mean, "within_sd", "nrmse_percent", m, k),
                          _get(sd, "nrmse_percent", m, k)) for k in NRMSE_KEYS]
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines += ["", "NAE [%] (Table 4.3): mean (SD, Remark 4.5) [SD across simulations]", "",
                  "| method | " + " | ".join(NAE_LABELS) + " |", "|---" * (len(NAE_LABELS) + 1) + "|"]
        for m in methods:
            cells = []
            for j in range(len(NAE_LABELS)):
                key, k = _nae_path(j)
                cells.append(_fmt(_get(mean, "nae_percent", m, key, k),
                                  _get(mean, "within_sd", "nae_percent", m, key, k), _get(sd, "nae_percent", m, key, k)))
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write_plots(study, obj: dict, out: str | Path) -> list[str]:
    """nrmse.png (Fig. 4.7: mean NRMSEs per grid point) and nae.png; error bars: SD across simulations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    agg = obj["aggregate"]
    labels = [point_title(study, i) for i in range(len(agg))]
    x = np.arange(len(agg))
    names = []
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.6))
    for ax, k in zip(axes, NRMSE_KEYS):
        for j, m in enumerate(PLOT_METHODS):
            mu = [_get(a["mean"], "nrmse_percent", m, k) for a in agg]
            er = [_get(a["sd"], "nrmse_percent", m, k) for a in agg]
            mu = [np.nan if v is None else v for v in mu]
            er = [0.0 if v is None else v for v in er]
            ax.errorbar(x + (j - 0.5) * 0.15, mu, yerr=er, fmt="o", capsize=3, label=m)
        ax.set_title(f"NRMSE {k} [%]")
        ax.set_xticks(x, labels, rotation=45, ha="right", fontsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"{study.name}: mean NRMSE per grid point (bars: SD across simulations)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "nrmse.png", dpi=110)
    plt.close(fig)
    names.append("nrmse.png")
    fig, ax = plt.subplots(figsize=(10, 3.6))
    w = 0.8 / max(1, len(agg) * len(PLOT_METHODS))
    for i, a in enumerate(agg):
        for j, m in enumerate(PLOT_METHODS):
            vals, errs = [], []
            for n in range(len(NAE_LABELS)):
                key, k = _nae_path(n)
                v, e = _get(a["mean"], "nae_percent", m, key, k), _get(a["sd"], "nae_percent", m, key, k)
                vals.append(np.nan if v is None else v)
                errs.append(0.0 if e is None else e)
            off = (i * len(PLOT_METHODS) + j) * w - 0.4 + w / 2
            ax.bar(np.arange(len(NAE_LABELS)) + off, vals, w, yerr=errs, capsize=2, label=f"{m}, {labels[i]}")
    ax.set_xticks(np.arange(len(NAE_LABELS)), NAE_LABELS)
    ax.set_ylabel("NAE [%]")
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(out / "nae.png", dpi=110)
    plt.close(fig)
    names.append("nae.png")
    return names


def _md_table_html(md: str) -> str:
    """The markdown of format_markdown as HTML (headings, paragraphs, pipe tables)."""
    parts, rows = [], []

    def flush():
        if rows:
            head, body = rows[0], rows[2:]
            parts.append("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr>"
                         + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
                         + "</table>")
            rows.clear()

    for line in md.splitlines():
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
            continue
        flush()
        if line.startswith("### "):
            parts.append(f"<h3>{html.escape(line[4:])}</h3>")
        elif line:
            parts.append(f"<p>{html.escape(line)}</p>")
    flush()
    return "\n".join(parts)


def write_html(study, obj: dict, records: list[dict], out: str | Path) -> Path:
    """``out/report.html`` with the tables, the plots and every task (failed ones with their log)."""
    out = Path(out)
    plots = write_plots(study, obj, out)
    f = study.file.study
    done = sum(r["status"] == "done" for r in records)
    task_rows = "".join(
        f"<tr><td>{html.escape(r['id'])}</td><td>{r['seed']}</td><td>{html.escape(r['status'])}</td>"
        f"<td>{sum((r.get('wall_s') or {}).values()):.1f}</td>"
        f"<td>{html.escape(r.get('error') or '')}{' — log: ' + html.escape(r['log']) if r.get('log') else ''}</td></tr>"
        for r in records)
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>study {html.escape(f.name)}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto}}table{{border-collapse:collapse;margin:8px 0}}
td,th{{border:1px solid #bbb;padding:3px 6px;font-size:13px}}</style></head><body>
<h1>Study {html.escape(f.name)}</h1>
<p>{html.escape(f.description)}</p><p>reference: {html.escape(f.reference)}</p>
<p>study file {html.escape(study.source)}; analysis {html.escape(f.analysis)}; {len(records)} tasks, {done} done,
{len(records) - done} failed. Values: mean (SD) [SD'] over simulations; SD is the thesis's (Remark 4.5: the mean of
the within-simulation SDs), SD' the SD across simulations.</p>
{_md_table_html(format_markdown(study, obj))}
{''.join(f'<p><img src="{p}" style="max-width:100%"></p>' for p in plots)}
<h2>Tasks</h2><table><tr><th>task</th><th>seed</th><th>status</th><th>wall [s]</th><th>error</th></tr>{task_rows}</table>
</body></html>
"""
    path = out / "report.html"
    path.write_text(page)
    return path
