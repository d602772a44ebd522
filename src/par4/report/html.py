"""One self-contained HTML file of a run, a comparison or a study.

Everything the page needs is inside it: plotly's JavaScript bundle (from the
``plotly`` package, inlined, no CDN), the data, the styles and the animation
script.  The page makes no network request; it opens from a file, an e-mail
attachment or a USB stick, offline.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from par4.errors import ConfigError, InputFileError
from par4.io import dumps, format_number, write_atomic
from par4.report import animation, figures
from par4.units import label as unit_label

__all__ = [
    "build_report",
    "write_report",
    "check_report_path",
    "load_source",
    "RowsSource",
    "page",
    "figure_html",
    "escape",
]


@dataclass
class RowsSource:
    """The rows of a batch or a study, for a report or a plot (one row a run; see :func:`build_report`).

    Parameters
    ----------
    rows : list of dict
        One per run: the columns that pair runs across controllers (a batch's grid axes, a
        study's ``cell`` and ``sample_id``) before ``status``, then the status and the metrics.
    base_config : dict
        The base configuration (a batch's) or the spec (a study's), shown as it is.
    what : str
        ``batch`` or ``study``: the page's title says which.
    name : str, optional
        The study's name.
    complete : bool
        False for an interrupted batch or study: the page says how many runs of ``planned`` it has.
    planned : int, optional
        The runs the batch or study was to have.
    convergence : dict, optional
        A tuning study's trials: label -> list of (trial number, objective), in trial order.
    resume : str, optional
        The command that finishes an incomplete one, for the page.
    """

    rows: list
    base_config: dict = field(default_factory=dict)
    what: str = "batch"
    name: str | None = None
    complete: bool = True
    planned: int | None = None
    convergence: dict | None = None
    resume: str | None = None


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#222;background:#fafafa}
header{background:#243447;color:#fff;padding:14px 24px}
header h1{margin:0;font-size:1.4em} header p{margin:4px 0 0;opacity:.8;font-size:.9em}
nav{padding:6px 24px;background:#e9eef3;font-size:.9em} nav a{margin-right:14px;color:#243447}
main{padding:8px 24px;max-width:1200px}
section{background:#fff;border:1px solid #ddd;border-radius:6px;margin:14px 0;padding:10px 16px}
h2{font-size:1.15em;margin:6px 0 10px}
table{border-collapse:collapse;font-size:.85em} td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
td{white-space:nowrap} .scroll{overflow-x:auto;max-width:100%;max-height:640px;overflow-y:auto}
.warn{background:#fff4e5;border-left:4px solid #b25e00;padding:6px 10px;font-weight:bold}
th{background:#f0f0f0} td.l,th.l{text-align:left}
pre{background:#f6f6f6;padding:8px;overflow:auto;max-height:420px;font-size:.8em}
.controls{display:flex;gap:14px;align-items:center;flex-wrap:wrap;margin:6px 0}
.controls input[type=range]{width:420px}
#par4-anim{width:100%;height:620px}
.status-completed{color:#1b7d2f}.status-bad{color:#b22222;font-weight:bold}
"""


def _plotly_js() -> str:
    from plotly.offline import get_plotlyjs

    js = get_plotlyjs()
    return re.sub(r"//# sourceMappingURL=\S*", "", js)


def _esc(x) -> str:
    return html.escape(str(x))


def _script_json(obj) -> str:
    return json.dumps(obj, separators=(",", ":")).replace("</", "<\\/")


def load_source(path: str | Path):
    """What a saved path holds: ``("runs", {name: SimulationResult})`` or ``("study", rows, base)``.

    Accepted: a run directory (``timeseries.npz``) or that file; a directory of
    run directories (``par4 compare --out``); a batch directory (``batch.csv``).
    """
    from par4.simulation.results import SimulationResult

    p = Path(path)
    if not p.exists():
        raise InputFileError(f"report source {str(p)!r}: no such file or directory")
    if p.is_file() and p.suffix == ".npz":
        res = SimulationResult.load(p)
        return "runs", {_name(res, p.parent.name): res}
    if p.is_dir() and (p / "timeseries.npz").exists():
        res = SimulationResult.load(p)
        return "runs", {_name(res, p.name): res}
    if p.is_dir() and (p / "batch.json").exists():
        data = json.loads((p / "batch.json").read_text())
        rows = data.get("rows", [])
        return "rows", RowsSource(
            rows,
            data.get("base", {}),
            "batch",
            complete=bool(data.get("complete", True)),
            planned=data.get("runs", len(rows)),
            resume=f"par4 batch ... --out {p} --resume",
        )
    if p.is_dir() and (p / "study.json").exists():
        raise ConfigError(
            f"report source {str(p)!r}: a study directory; par4 report reads it (par4.studies.report.study_source)"
        )
    if p.is_dir():
        subs = sorted(d for d in p.iterdir() if (d / "timeseries.npz").exists())
        if subs:
            return "runs", {d.name: SimulationResult.load(d) for d in subs}
    raise ConfigError(
        f"report source {str(p)!r}: expected a run directory (timeseries.npz), a directory of runs "
        "(par4 compare --out) or a batch directory (batch.json)"
    )


def _name(res, fallback: str) -> str:
    return str(res.config.get("controller", {}).get("name") or fallback or "run")


def _robot_of(res):
    from par4.model.robot import Robot

    d = res.config.get("robot") if res.config else None
    return Robot.from_dict(d) if d else Robot()


def _summary_table(runs: Mapping) -> str:
    head = [
        "run",
        "status",
        "RMSE [m]",
        "RMSE_xz [m]",
        "max|e_x| [m]",
        "max|e_y| [m]",
        "max|e_z| [m]",
        "peak tau [N m]",
        "saturated [%]",
        "samples",
        "t_end [s]",
    ]
    rows = []
    for name, r in runs.items():
        s = r.summary()
        m = s["metrics"]
        cls = "status-completed" if r.status == "completed" else "status-bad"
        cells = [f'<td class="l">{_esc(name)}</td>', f'<td class="l {cls}">{_esc(r.status)}</td>']
        cells += [f"<td>{format_number(v, '.4e')}</td>" for v in (m["rmse"], m["rmse_xz"], *m["max_abs_error"])]
        cells += [
            f"<td>{format_number(m['peak_torque'], '.2f')}</td>",
            f"<td>{format_number(m['saturated_fraction'], '.1f', 100)}</td>",
            f"<td>{s['samples']}</td>",
            f"<td>{format_number(s['final_time'], '.4g')}</td>",
        ]
        rows.append("<tr>" + "".join(cells) + "</tr>")
    msgs = "".join(f"<li><b>{_esc(n)}</b>: {_esc(r.message)}</li>" for n, r in runs.items() if r.message)
    return (
        "<table><tr>"
        + "".join(f"<th>{h}</th>" for h in head)
        + "</tr>"
        + "".join(rows)
        + "</table>"
        + (f"<ul>{msgs}</ul>" if msgs else "")
    )


def _metrics_details(runs: Mapping) -> str:
    out = []
    for name, r in runs.items():
        out.append(
            f"<details><summary>{_esc(name)}: metrics.json</summary><pre>"
            f"{_esc(dumps(r.summary(), indent=2))}</pre></details>"
        )
        out.append(
            f"<details><summary>{_esc(name)}: config.json</summary><pre>"
            f"{_esc(dumps(r.config, indent=2))}</pre></details>"
        )
    return "".join(out)


def _figure_div(anchor: str, fig) -> str:
    import plotly.io as pio

    spec = json.loads(pio.to_json(fig, validate=False))
    div = f"par4-fig-{anchor}"
    cfg = {"displaylogo": False, "responsive": True}
    return (
        f'<div id="{div}" class="par4-fig"></div><script>Plotly.newPlot("{div}",'
        f"{_script_json(spec['data'])},{_script_json(spec['layout'])},{_script_json(cfg)});</script>"
    )


def _animation_section(runs: Mapping, robot=None) -> str:
    data = animation.animation_data(dict(runs), robot or _robot_of(next(iter(runs.values()))))
    if not data["runs"]:
        return "<p>No samples to animate.</p>"
    options = "".join(f'<option value="{i}">{_esc(r["name"])}</option>' for i, r in enumerate(data["runs"]))
    sel = f'<label>run <select id="par4-anim-run">{options}</select></label>' if len(data["runs"]) > 1 else ""
    speeds = "".join(
        f'<option value="{v}"{" selected" if v == 0.25 else ""}>{v:g}x</option>'
        for v in (0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0)
    )
    return (
        f'<div class="controls"><button id="par4-anim-play" type="button">Play</button>'
        f'<input id="par4-anim-slider" type="range" min="0" max="{len(data["runs"][0]["t"]) - 1}" value="0" '
        f'aria-label="time">'
        f'<span id="par4-anim-time">t = 0 s</span>'
        f'<label>speed <select id="par4-anim-speed">{speeds}</select></label>{sel}</div>'
        f'<div id="par4-anim"></div>{animation.data_script(data)}'
        f"<p>{data['n']} arms, drawn from the run's own joint angles q and plate positions X "
        f"({len(data['runs'][0]['t'])} frames; speed in simulated seconds per second). Drag to rotate, "
        f"scroll to zoom.</p>"
        f"<script>{animation.ANIMATION_JS}</script>"
    )


def _study_table(rows: list[dict], limit: int = 300) -> str:
    if not rows:
        return "<p>No rows.</p>"
    cols = [c for c in rows[0] if c != "message"]

    def cell(v):  # a figure, n/a where a run has none (a stopped or refused row's null)
        return format_number(v, ".4e") if v is None or isinstance(v, float) else _esc(v)

    body = "".join("<tr>" + "".join(f"<td>{cell(r.get(c, ''))}</td>" for c in cols) + "</tr>" for r in rows[:limit])
    more = (
        f"<p>{len(rows) - limit} more rows not shown (batch.csv, par4.studies.load).</p>" if len(rows) > limit else ""
    )
    head = "".join(f"<th>{_esc(unit_label(c))}</th>" for c in cols)  # "rmse [m]" (par4.units)
    # wide tables scroll in their box (a cell never wraps a number); the message of a run is in batch.json
    return '<div class="scroll"><table><tr>' + head + "</tr>" + body + "</table></div>" + more


def _page(title: str, subtitle: str, sections: list[tuple[str, str, str]]) -> str:
    nav = "".join(f'<a href="#{a}">{_esc(h)}</a>' for a, h, _ in sections)
    body = "".join(f'<section id="{a}"><h2>{_esc(h)}</h2>{c}</section>' for a, h, c in sections)
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f'<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_esc(title)}</title><style>{_CSS}</style>"
        f"<script>{_plotly_js()}</script></head><body>"
        f"<header><h1>{_esc(title)}</h1><p>{_esc(subtitle)}</p></header><nav>{nav}</nav>"
        f"<main>{body}</main></body></html>\n"
    )


def _as_source(source):
    from par4.simulation.results import SimulationResult

    if isinstance(source, (str, Path)):
        return load_source(source)
    if isinstance(source, SimulationResult):
        return "runs", {_name(source, "run"): source}
    if isinstance(source, Mapping):
        bad = [k for k, v in source.items() if not isinstance(v, SimulationResult)]
        if bad or not source:
            raise TypeError(
                f"report source: expected a mapping of names to SimulationResult; "
                f"{'it is empty' if not source else f'{bad[0]!r} is not one'}"
            )
        return "runs", dict(source)
    if isinstance(source, RowsSource):
        return "rows", source
    if hasattr(source, "rows") and hasattr(source, "base_config"):  # BatchResult
        return "rows", RowsSource(list(source.rows), dict(source.base_config), "batch")
    raise TypeError(
        f"report source {type(source).__name__}: expected a SimulationResult, a mapping of them, "
        "a BatchResult, a RowsSource or a saved path"
    )


def build_report(source, *, title: str | None = None, notes: list[tuple[str, str]] | None = None, robot=None) -> str:
    """The report's HTML text.

    Parameters
    ----------
    source : SimulationResult, mapping of name -> SimulationResult, BatchResult, RowsSource, or path
        A path is read with :func:`load_source`; a study directory's rows come from
        :func:`par4.studies.report.study_source`.
    title : str, optional
    notes : list of (heading, text), optional
        Extra sections shown as preformatted text (e.g. a reproduction's report.md).
    robot : Robot, optional
        The geometry the animation draws (default: the first run's ``config["robot"]``,
        else Table 1).  Anything with ``u``, ``P_A`` (n, 3), ``R_b``, ``R_tp`` and ``l_A``.
    """
    from par4 import __version__

    kind, *payload = _as_source(source)
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    sections: list[tuple[str, str, str]] = []
    if kind == "runs":
        runs = payload[0]
        title = title or ("par4 run: " + ", ".join(runs) if len(runs) == 1 else "par4 comparison: " + ", ".join(runs))
        sections.append(("summary", "Summary", _summary_table(runs)))
        sections.append(("animation", "3D animation", _animation_section(runs, robot)))
        for anchor, heading, fig in figures.run_figures(runs):
            sections.append((anchor, heading, _figure_div(anchor, fig)))
        sections.append(("config", "Configuration and metrics", _metrics_details(runs)))
    else:
        (src,) = payload
        rows = src.rows
        named = f"{src.name!r}, " if src.name else ""
        runs_n = f"{len(rows)} run{'' if len(rows) == 1 else 's'}"
        title = title or f"par4 {src.what}: {named}{runs_n}" + ("" if src.complete else " (incomplete)")
        if not src.complete:
            more = f"; {_esc(src.resume)} finishes it" if src.resume else ""
            planned = f" of {src.planned}" if src.planned is not None else ""
            sections.append(
                (
                    "incomplete",
                    "Incomplete",
                    f'<p class="warn">INCOMPLETE: this {src.what} was interrupted; {len(rows)}{planned} runs '
                    f"are stored{more}.  The figures and the table show the stored runs only.</p>",
                )
            )
        for anchor, heading, fig in figures.study_figures(rows):
            sections.append((anchor, heading, _figure_div(anchor, fig)))
        if src.convergence:
            sections.append(
                (
                    "convergence",
                    "Tuning convergence",
                    _figure_div("convergence", figures.fig_convergence(src.convergence)),
                )
            )
        sections.append(("rows", "Runs", _study_table(rows)))
        what = "Base configuration" if src.what == "batch" else "Study spec"
        sections.append(("config", what, f"<pre>{_esc(dumps(src.base_config, indent=2))}</pre>"))
    for i, (heading, text) in enumerate(notes or []):
        sections.append((f"note{i}", heading, f"<pre>{_esc(text)}</pre>"))
    return _page(title, f"written by par4 {__version__} on {stamp}; self-contained, works offline", sections)


def write_report(
    source, path: str | Path, *, title: str | None = None, notes: list[tuple[str, str]] | None = None, robot=None
) -> Path:
    """Write :func:`build_report`'s page to ``path`` (``.html``); returns the path."""
    p = check_report_path(path)
    text = build_report(source, title=title, notes=notes, robot=robot)
    p.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(p, text)  # a reader never sees half a page; an interrupted write leaves the old one
    return p


def check_report_path(path: str | Path) -> Path:
    """The report's path, refused before anything runs if it cannot be a report file (returns it as a Path)."""
    p = Path(path)
    if p.suffix.lower() not in (".html", ".htm"):
        raise ConfigError(f"report file {str(p)!r}: expected a name ending in .html")
    if p.is_dir():
        raise ConfigError(f"report file {str(p)!r}: is a directory; expected a file name ending in .html")
    return p


def page(title: str, subtitle: str, sections: list[tuple[str, str, str]]) -> str:
    """A self-contained HTML page in the report's style: (anchor, heading, HTML) sections, plotly inlined."""
    return _page(title, subtitle, sections)


def figure_html(anchor: str, fig) -> str:
    """A plotly figure as a ``<div>`` and its script, for :func:`page`."""
    return _figure_div(anchor, fig)


def escape(x) -> str:
    """HTML-escaped text."""
    return _esc(x)
