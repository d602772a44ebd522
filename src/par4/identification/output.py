"""What ``par4 identify`` writes: the identified robot file, identification.json and an offline HTML page."""

from __future__ import annotations

import math
from pathlib import Path

from par4.identification.core import Identification, predict
from par4.io import atomic_directory, dumps

__all__ = ["write_identification", "identification_page", "json_summary"]


def json_summary(ident: Identification) -> dict:
    """identification.json's content (the validation rows without their data)."""
    d = ident.summary()
    if "validation" in d:
        d["validation"] = {"logs": [{k: v for k, v in row.items() if k != "_data"} for row in d["validation"]["logs"]]}
    from par4 import __version__

    d["par4_version"] = __version__
    return d


def _force_figure(title: str, data, series: dict):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=3, cols=1, shared_xaxes=True, subplot_titles=[f"{title}: F_{a} [N]" for a in "xyz"])
    colours = {"measured": "#222", "identified": "#1f77b4", "nominal": "#d62728"}
    for r in range(3):
        fig.add_trace(
            go.Scattergl(
                x=data.t, y=data.y[:, r], name="measured J_m^T tau", line={"color": "#222"}, showlegend=r == 0
            ),
            row=r + 1,
            col=1,
        )
        for name, F in series.items():
            fig.add_trace(
                go.Scattergl(
                    x=data.t,
                    y=F[:, r],
                    name=name,
                    line={"color": colours.get(name, None), "dash": "dot"},
                    showlegend=r == 0,
                ),
                row=r + 1,
                col=1,
            )
    fig.update_layout(height=640, margin={"l": 50, "r": 20, "t": 40, "b": 40})
    fig.update_xaxes(title_text="t [s]", row=3, col=1)
    return fig


def _residual_figure(ident: Identification):
    import plotly.graph_objects as go

    fig = go.Figure()
    for d in ident.data:
        res = d.y - predict(ident.value, d)
        for r, a in enumerate("xyz"):
            fig.add_trace(go.Scattergl(x=d.t, y=res[:, r], name=f"{a} ({Path(d.source).name})", mode="lines"))
    fig.update_layout(
        height=360, xaxis_title="t [s]", yaxis_title="residual [N]", margin={"l": 50, "r": 20, "t": 20, "b": 40}
    )
    return fig


def identification_page(ident: Identification) -> str:
    """The HTML page: the parameter table with 95 % intervals, measured against predicted forces, residuals."""
    from par4.report.html import escape, figure_html, page

    rows = []
    for name, p in ident.parameters().items():
        lo, hi = p["value"] - 1.96 * p["std"], p["value"] + 1.96 * p["std"]
        rel = "n/a" if not math.isfinite(p["relative"]) else f"{100 * p['relative']:.3g} %"
        rows.append(
            f"<tr><td class=l>{escape(name)}</td><td>{p['value']:.6g}</td><td>{p['std']:.3g}</td><td>{rel}</td>"
            f"<td>[{lo:.6g}, {hi:.6g}]</td><td>{p['nominal']:.6g}</td><td class=l>{escape(p['unit'])}"
            f"{' (fixed)' if p['fixed'] else ''}</td></tr>"
        )
    table = (
        "<table><tr><th class=l>parameter</th><th>value</th><th>std</th><th>relative</th><th>95 % interval</th>"
        "<th>nominal</th><th class=l>unit</th></tr>" + "".join(rows) + "</table>"
        f"<p>condition number {ident.condition_number:.4g}; residual RMS per axis "
        + ", ".join(f"{a} {v:.4g} N" for a, v in zip("xyz", ident.residual_rms))
        + f"; {sum(d.t.size for d in ident.data)} samples at {ident.options['fs']:.4g} Hz, "
        f"cut-off {ident.options['cutoff']:g} Hz.</p>"
    )
    d0 = ident.data[0]
    sections = [
        ("parameters", "Parameters", table),
        (
            "fit",
            "Measured and predicted plate forces (fitted log)",
            figure_html(
                "fit",
                _force_figure(
                    Path(d0.source).name,
                    d0,
                    {"identified": predict(ident.value, d0), "nominal": predict(ident.nominal, d0)},
                ),
            ),
        ),
        ("residuals", "Residuals", figure_html("res", _residual_figure(ident))),
    ]
    if ident.validation:
        parts = []
        for k, row in enumerate(ident.validation["logs"]):
            d = row["_data"]
            parts.append(
                f"<p>{escape(Path(row['log']).name)}: torque RMS identified {row['identified']['torque_rms']:.4g} N m, "
                f"nominal {row['nominal']['torque_rms']:.4g} N m (ratio {row['torque_ratio']:.3g})</p>"
            )
            parts.append(
                figure_html(
                    f"val{k}",
                    _force_figure(
                        Path(d.source).name,
                        d,
                        {"identified": predict(ident.value, d), "nominal": predict(ident.nominal, d)},
                    ),
                )
            )
        sections.append(("validation", "Validation on held-out logs", "".join(parts)))
    sub = f"{len(ident.data)} log(s): " + ", ".join(Path(d.source).name for d in ident.data)
    return page("par4 identification", sub, sections)


def write_identification(ident: Identification, out: str | Path, *, overwrite: bool = False) -> Path:
    """Write DIR/robot.toml, DIR/identification.json and DIR/identification.html, whole or not at all."""
    out = Path(out)
    summary = json_summary(ident)
    html = identification_page(ident)
    with atomic_directory(out, overwrite=overwrite) as tmp:
        ident.robot.save(tmp / "robot.toml")
        (tmp / "identification.json").write_text(dumps(summary, indent=2) + "\n")
        (tmp / "identification.html").write_text(html)
    return out
