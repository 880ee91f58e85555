"""`hicdev analyze impedance --report DIR`: an HTML report with tables (also CSV, JSON) and figures,
rendered in headless Chromium (Debian's chromium package; .ci/run installs it)."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest
from click.testing import CliRunner

from hicdev.analysis.html import HtmlReport
from hicdev.cli import main
from test_analyze_cli import DYNAMIC, STATIC, _record

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
if CHROMIUM is None and os.environ.get("CI"):
    raise RuntimeError("CI must have chromium for the browser test of the HTML report (.ci/run installs it)")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("report_sessions")
    _record(d / "dynamic.mcap", DYNAMIC, 7)
    _record(d / "static.mcap", STATIC, 7)
    out = d / "report"
    res = CliRunner().invoke(main, ["analyze", "impedance", str(d / "static.mcap"), str(d / "dynamic.mcap"),
                                    "--report", str(out)])
    assert res.exit_code == 0, res.output
    assert f"report: {out / 'index.html'}" in res.output
    return out


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tables, self.images, self.captions, self._in = [], [], [], None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.tables.append(a.get("id"))
        if tag == "img":
            self.images.append(a["src"])
        if tag == "figcaption":
            self._in = "cap"

    def handle_endtag(self, tag):
        if tag == "figcaption":
            self._in = None

    def handle_data(self, data):
        if self._in == "cap":
            self.captions.append(data)


TABLES = {"cutoffs", "pi", "D_q", "K_q", "nrmse", "nae", "fit_criteria", "seeds", "versions", "inputs"}
FIGURES = ["jerk_esd.png", "nrmse_time.png", "endpoint_ellipses.png"]


def test_the_report_has_every_table_as_html_csv_and_json_and_every_figure(report):
    page = _Page()
    page.feed((report / "index.html").read_text())
    assert set(page.tables) == TABLES
    assert page.images == FIGURES
    for f in FIGURES:
        assert (report / f).stat().st_size > 10_000
    tables = json.loads((report / "tables.json").read_text())
    assert set(tables) == TABLES
    pi = tables["pi"]
    assert pi["columns"] == ["", "pi1 [kg m^2]", "pi2 [kg m^2]", "pi3 [kg m^2]"]
    assert [r[0] for r in pi["rows"]] == ["truth", "twin fit", "FJI", "GOM", "ERD"]
    assert [r[0] for r in tables["D_q"]["rows"]] == ["truth (mean over trials)", "twin fit", "FJI", "GOM", "ERD"]
    assert "SD K11 [N m/rad]" in tables["K_q"]["columns"]
    crit = tables["fit_criteria"]
    assert crit["columns"] == ["", "RSS [(N m)^2]", "AIC", "BIC"] and all(len(r) == 4 for r in crit["rows"])
    assert all(isinstance(v, float) for r in crit["rows"] for v in r[1:]) and "eq. 4.29" in crit["note"]
    for name, t in tables.items():
        with open(report / f"{name}.csv") as fh:
            rows = list(csv.reader(fh))
        assert rows[0] == t["columns"] and len(rows) == len(t["rows"]) + 1
    seeds = dict((r[0], r[1]) for r in tables["seeds"]["rows"])
    assert seeds == {"static": "7", "dynamic": "7"}
    assert any(r[0] == "hicdev" for r in tables["versions"]["rows"])
    text = (report / "index.html").read_text()
    assert "black solid: the truth" in text and "FJI estimate" in text and "Fig. 4.6" in text
    assert "hicdev analyze impedance" in text or "pytest" in text  # the command line that ran


def test_the_html_writer_escapes_and_refuses_bad_tables(tmp_path):
    rep = HtmlReport("a <b> & c")
    rep.table("t", "caption <x>", ["a", "b"], [["<script>", float("nan")]])
    with pytest.raises(ValueError, match="has 1 cells, expected 2"):
        rep.table("u", "", ["a", "b"], [[1]])
    rep.figure("missing.png", "a figure")
    with pytest.raises(ValueError, match="figure files missing: missing.png"):
        rep.write(tmp_path)
    rep.figures.clear()
    rep.write(tmp_path)
    text = (tmp_path / "index.html").read_text()
    assert "<script>" not in text and "&lt;script&gt;" in text
    assert json.loads((tmp_path / "tables.json").read_text())["t"]["rows"] == [["<script>", None]]


@pytest.mark.skipif(CHROMIUM is None, reason="needs the chromium browser (Debian package chromium; "
                    ".ci/run installs it, and under CI a missing one is an error)")
def test_headless_chromium_shows_the_tables_and_the_images(report, tmp_path):
    # the DOM after loading, with a script that reports which images decoded and their sizes
    probe = report / "probe.html"
    probe.write_text((report / "index.html").read_text().replace("</body>", """<script>
window.addEventListener('load', () => {
  const out = document.createElement('pre'); out.id = 'probe';
  out.textContent = JSON.stringify({
    tables: [...document.querySelectorAll('table')].map(t => [t.id, t.rows.length, t.offsetHeight]),
    images: [...document.images].map(i => [i.getAttribute('src'), i.complete, i.naturalWidth, i.offsetWidth])});
  document.body.appendChild(out);
});</script></body>"""))
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000", "--dump-dom", probe.as_uri()]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=120).stdout
    m = re.search(r'<pre id="probe">(.*?)</pre>', dom, re.S)
    assert m, f"chromium gave no probe in its DOM: {dom[:500]}"
    seen = json.loads(m.group(1).replace("&quot;", '"'))
    assert {t[0] for t in seen["tables"]} == TABLES
    assert all(rows >= 2 and height > 0 for _, rows, height in seen["tables"])
    assert [i[0] for i in seen["images"]] == FIGURES
    assert all(done and natural > 500 and shown > 100 for _, done, natural, shown in seen["images"]), seen["images"]
    shot = tmp_path / "page.png"
    subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                    f"--user-data-dir={tmp_path / 'profile2'}", f"--screenshot={shot}", "--window-size=1200,2000",
                    (report / "index.html").as_uri()], capture_output=True, timeout=120)
    assert shot.stat().st_size > 20_000  # a page with content, not a blank one
