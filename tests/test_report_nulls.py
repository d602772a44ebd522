"""The HTML report of runs whose metrics are undefined: null (a run stopped before two samples), NaN, no series.

Each figure without a value reads ``n/a`` in the page's tables, never ``None`` or ``nan``;
the report is written and the command exits as it documents (a stopped run: 1).
"""

import json
import re
from dataclasses import replace
from html.parser import HTMLParser

import numpy as np
import pytest

from par4.cli import main
from par4.report import write_report
from par4.simulation.results import SimulationResult

SINGULAR = "--start=0,0,-1.1224972160321824"  # every arm stretched: a singular pose, the run stops at t = 0
SHORT = ["--duration", "0.01"]


class _Cells(HTMLParser):
    """The text of every <td> of the page's <section id=...> of interest."""

    def __init__(self, sections):
        super().__init__()
        self.sections, self.cells = set(sections), []
        self._in, self._td = None, None

    def handle_starttag(self, tag, attrs):
        if tag == "section" and dict(attrs).get("id") in self.sections:
            self._in = dict(attrs)["id"]
        elif tag == "td" and self._in:
            self._td = []

    def handle_endtag(self, tag):
        if tag == "section":
            self._in = None
        elif tag == "td" and self._td is not None:
            self.cells.append("".join(self._td).strip())
            self._td = None

    def handle_data(self, data):
        if self._td is not None:
            self._td.append(data)


def _cells(text: str, sections=("summary", "rows")) -> list[str]:
    p = _Cells(sections)
    p.feed(text)
    assert p.cells, "no metrics table in the page"
    return p.cells


def _check_tables(text: str) -> list[str]:
    cells = _cells(text)
    assert "n/a" in cells
    bad = [c for c in cells if re.fullmatch(r"(?i)none|nan|[+-]?inf", c)]
    assert not bad, f"undefined figures printed as {sorted(set(bad))}"
    return cells


def _strict(text: str):
    def refuse(c):
        raise ValueError(f"non-JSON constant {c}")

    return json.loads(text, parse_constant=refuse)


def _details_json(text: str) -> list:
    """The page's metrics.json blocks, parsed as strict JSON."""
    blocks = re.findall(r"metrics\.json</summary><pre>(.*?)</pre>", text, re.S)
    import html

    return [_strict(html.unescape(b)) for b in blocks]


def test_simulate_report_of_a_run_stopped_at_its_start(tmp_path, capsys):
    page = tmp_path / "sing.html"
    assert main(["simulate", SINGULAR, *SHORT, "--report", str(page), "--out", str(tmp_path / "sing")]) == 1
    assert "stopped:" in capsys.readouterr().out
    text = page.read_text()
    cells = _check_tables(text)
    assert "singular" in cells
    assert _details_json(text)[0]["metrics"]["rmse"] is None
    assert "No samples to animate" in text

    # the saved run, reported later: the same page
    assert main(["report", str(tmp_path / "sing")]) == 0
    assert "wrote" in capsys.readouterr().out
    _check_tables((tmp_path / "sing" / "report.html").read_text())


def test_compare_report_of_stopped_runs(tmp_path, capsys):
    page = tmp_path / "cmp.html"
    code = main(["compare", "--controllers", "apd,anpd", SINGULAR, *SHORT, "--report", str(page)])
    assert code == 1
    capsys.readouterr()
    cells = _check_tables(page.read_text())
    assert cells.count("singular") == 2


def test_report_of_a_directory_mixing_completed_stopped_and_seriesless_runs(tmp_path, capsys):
    d = tmp_path / "mixed"
    assert main(["simulate", SINGULAR, *SHORT, "--out", str(d / "a_stopped")]) == 1
    assert main(["simulate", *SHORT, "--record-every", "0", "--out", str(d / "b_no_series")]) == 0
    assert main(["simulate", *SHORT, "--out", str(d / "c_completed")]) == 0
    capsys.readouterr()
    assert main(["report", str(d), "-o", str(tmp_path / "mixed.html")]) == 0
    text = (tmp_path / "mixed.html").read_text()
    cells = _check_tables(text)
    assert cells.count("completed") == 2 and "singular" in cells
    # the completed runs keep their figures, the one without series included
    row = cells[cells.index("b_no_series") :][:11]
    assert row[1] == "completed" and all(re.fullmatch(r"-?\d\.\d{4}e[+-]\d\d", v) for v in row[2:7])
    # the animation plays the one run with series; its data is strict JSON
    m = re.search(r'<script type="application/json" id="par4-anim-data">(.*?)</script>', text, re.S)
    anim = _strict(m.group(1).replace("<\\/", "</"))
    assert [r["name"] for r in anim["runs"]] == ["c_completed"]
    assert [s["metrics"]["rmse"] is None for s in _details_json(text)] == [True, False, False]
    # the reference is drawn from a run that has samples, not from the first (stopped at its start)
    for fig in ("path", "plane"):
        m = re.search(rf'Plotly\.newPlot\("par4-fig-{fig}",(\[.*?\]),\{{', text, re.S)
        ref = [tr for tr in json.loads(m.group(1).replace("<\\/", "</")) if tr.get("name") == "reference"]
        x = ref[0]["x"]
        assert x.get("bdata") if isinstance(x, dict) else x, f"{fig}: the reference has no samples"


def test_batch_report_of_a_grid_with_a_stopped_row(tmp_path, capsys):
    page, out = tmp_path / "b.html", tmp_path / "b"
    grid = "start=0,0,-1.1224972160321824;0,0.01,-0.9"
    code = main(["batch", "--grid", grid, *SHORT, "--workers", "1", "--out", str(out), "--report", str(page)])
    assert code == 1  # a stopped run, none refused
    capsys.readouterr()
    for text in (page.read_text(), None):
        if text is None:  # the saved batch, reported later
            assert main(["report", str(out)]) == 0
            text = (out / "report.html").read_text()
        cells = _check_tables(text)
        assert "singular" in cells and "completed" in cells


def _nan_run(tmp_path):
    """A completed run whose series hold NaN: its metrics are NaN (not None)."""
    assert main(["simulate", *SHORT, "--out", str(tmp_path / "ok")]) == 0
    res = SimulationResult.load(tmp_path / "ok")
    X = res.X.copy()
    X[5:, :] = np.nan
    return replace(res, X=X, full_metrics=None, run_samples=None, run_final_time=None)


def test_report_of_a_run_with_nan_metrics(tmp_path, capsys):
    res = _nan_run(tmp_path)
    assert np.isnan(res.metrics().rmse)
    text = write_report(res, tmp_path / "nan.html").read_text()
    _check_tables(text)
    assert _details_json(text)[0]["metrics"]["rmse"] is None  # strict JSON: null, not NaN

    # the same run in a saved file of a par4 that kept no summary: the figures are computed again, NaN
    d = tmp_path / "nan"
    res.save(d)
    with np.load(d / "timeseries.npz") as z:
        keep = {k: z[k] for k in z.files if k != "summary"}
    np.savez_compressed(d / "timeseries.npz", **keep)
    assert np.isnan(SimulationResult.load(d).metrics().rmse)
    assert main(["report", str(d)]) == 0
    capsys.readouterr()
    _check_tables((d / "report.html").read_text())


@pytest.mark.parametrize("value", [None, float("nan"), float("inf"), np.float64("nan")])
def test_the_one_formatting_of_a_figure(value):
    from par4.io import format_number as _num

    assert _num(value) == "n/a"
    assert _num(np.float64(0.25), ".1f", 100) == "25.0" and _num(3, ".2f") == "3.00"
