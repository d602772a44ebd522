"""The report's interactive plots (plotly), for one run or several overlaid.

Each function takes ``runs``, a dict of name -> SimulationResult, and returns
a ``plotly.graph_objects.Figure``.  Runs are told apart by colour *and* dash
style, so a line that lies exactly under another still shows.  Time series
are thinned to at most :data:`MAX_POINTS` samples (every k-th sample) and
stored as float32, which keeps a 1 s run's page to a few megabytes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["run_figures", "study_figures", "paired_differences", "MAX_POINTS", "DASHES", "COLORS"]

MAX_POINTS = 1500
DASHES = ("solid", "dash", "dot", "dashdot", "longdash", "longdashdot")
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")
TEMPLATE = "plotly_white"


def _go():
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    return go, make_subplots


def _idx(n: int) -> np.ndarray:
    step = max(1, int(np.ceil(n / MAX_POINTS)))
    idx = np.arange(0, n, step)
    if n and idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


def _f32(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float32)


def _style(j: int) -> dict:
    return {"color": COLORS[j % len(COLORS)], "dash": DASHES[j % len(DASHES)], "width": 1.6}


def _stack(rows: int, titles, height_per: int = 190, **kw):
    go, make_subplots = _go()
    fig = make_subplots(
        rows=rows, cols=1, shared_xaxes=True, vertical_spacing=0.04 if rows > 3 else 0.06, subplot_titles=None, **kw
    )
    for i, title in enumerate(titles):
        fig.update_yaxes(title_text=title, row=i + 1, col=1)
    fig.update_xaxes(title_text="t [s]", row=rows, col=1)
    fig.update_layout(
        template=TEMPLATE,
        height=height_per * rows + 120,
        margin=dict(l=70, r=20, t=95, b=45),
        title=dict(y=0.99, yanchor="top", x=0.01),
        legend=dict(orientation="h", y=1.0, yanchor="bottom", x=0),
        hovermode="x unified",
    )
    return go, fig


def _reference_run(runs: dict):
    """The run whose reference is drawn: the first of those with the most samples (a run stopped at its
    start has none to draw)."""
    return max(runs.values(), key=lambda r: len(r.t))


def fig_path(runs: dict):
    """Reference and actual plate position per axis [m]."""
    go, fig = _stack(3, [f"{a} [m]" for a in "xyz"])
    first = _reference_run(runs)
    i0 = _idx(len(first.t))
    for a in range(3):
        fig.add_trace(
            go.Scatter(
                x=_f32(first.t[i0]),
                y=_f32(first.X_ref[i0, a]),
                name="reference",
                legendgroup="ref",
                showlegend=a == 0,
                line=dict(color="black", width=1, dash="dot"),
            ),
            row=a + 1,
            col=1,
        )
    for j, (name, r) in enumerate(runs.items()):
        i = _idx(len(r.t))
        for a in range(3):
            fig.add_trace(
                go.Scatter(
                    x=_f32(r.t[i]), y=_f32(r.X[i, a]), name=name, legendgroup=name, showlegend=a == 0, line=_style(j)
                ),
                row=a + 1,
                col=1,
            )
    fig.update_layout(title="Plate position: reference and actual")
    return fig


def fig_errors(runs: dict):
    """Tracking error per axis e = X_ref - X [mm]."""
    go, fig = _stack(3, [f"e_{a} [mm]" for a in "xyz"])
    for j, (name, r) in enumerate(runs.items()):
        i = _idx(len(r.t))
        for a in range(3):
            fig.add_trace(
                go.Scatter(
                    x=_f32(r.t[i]),
                    y=_f32(1e3 * r.error[i, a]),
                    name=name,
                    legendgroup=name,
                    showlegend=a == 0,
                    line=_style(j),
                ),
                row=a + 1,
                col=1,
            )
    fig.update_layout(title="Tracking error per axis (linear, mm)")
    return fig


def fig_errors_log(runs: dict):
    """|e| per axis on a log axis [m]: nanometre-level errors stay visible."""
    go, fig = _stack(3, [f"|e_{a}| [m]" for a in "xyz"])
    for j, (name, r) in enumerate(runs.items()):
        i = _idx(len(r.t))
        for a in range(3):
            e = np.abs(r.error[i, a]).astype(float)
            e[~(e > 0)] = np.nan  # exact zeros have no logarithm: a gap
            fig.add_trace(
                go.Scatter(
                    x=_f32(r.t[i]),
                    y=_f32(e),
                    name=name,
                    legendgroup=name,
                    connectgaps=False,
                    showlegend=a == 0,
                    line=_style(j),
                ),
                row=a + 1,
                col=1,
            )
    fig.update_yaxes(type="log", exponentformat="power")
    for a in range(3):
        if not any(np.any(np.abs(r.error[:, a]) > 0) for r in runs.values()):
            fig.add_annotation(
                text=f"e_{'xyz'[a]} = 0 exactly in every run",
                showarrow=False,
                x=0.5,
                y=0.5,
                xref="x domain",
                yref="y domain",
                row=a + 1,
                col=1,
            )
            fig.update_yaxes(showticklabels=False, row=a + 1, col=1)
    fig.update_layout(title="Tracking error magnitude per axis (log, m; gaps where it is exactly zero)")
    return fig


def _tau_max(r) -> float:
    return float(r.config.get("robot", {}).get("tau_max", 90.0)) if r.config else 90.0


def fig_torques(runs: dict):
    """Applied (solid per-run style) and commanded (thin, dotted) torque per motor, with the limits."""
    n = max(r.tau.shape[1] for r in runs.values())
    go, fig = _stack(n, [f"tau_{m + 1} [N m]" for m in range(n)], height_per=170)
    tmax = _tau_max(next(iter(runs.values())))
    for j, (name, r) in enumerate(runs.items()):
        i = _idx(len(r.t))
        # where nothing saturates the commanded torque is the applied one: hidden until clicked in the legend
        same = bool(np.array_equal(r.tau, r.tau_cmd))
        for m in range(r.tau.shape[1]):
            fig.add_trace(
                go.Scatter(
                    x=_f32(r.t[i]),
                    y=_f32(r.tau[i, m]),
                    name=f"{name} applied",
                    legendgroup=name,
                    showlegend=m == 0,
                    line=_style(j),
                ),
                row=m + 1,
                col=1,
            )
            fig.add_trace(
                go.Scatter(
                    x=_f32(r.t[i]),
                    y=_f32(r.tau_cmd[i, m]),
                    name=f"{name} commanded",
                    legendgroup=name + "cmd",
                    showlegend=m == 0,
                    opacity=0.8,
                    visible="legendonly" if same else True,
                    line=dict(color=COLORS[j % len(COLORS)], width=1, dash="dot"),
                ),
                row=m + 1,
                col=1,
            )
    for m in range(n):
        for s in (1, -1):
            fig.add_hline(y=s * tmax, line=dict(color="#b22222", width=1, dash="longdash"), row=m + 1, col=1)
    title = f"Motor torques: applied, and commanded (dotted) where it differs; limits +-{tmax:g} N m"
    # the axes show what the motors did: the applied torque and its limit.  A saturated run's commanded
    # torque (1e4 N m against 90) would set the scale and flatten the applied one onto zero: it is clipped
    # at the axis, its peak said in the title (the Saturation panel plots its ratio to the limit)
    lim = _torque_axis_limit(runs, tmax)
    peak_cmd = max((float(np.max(np.abs(r.tau_cmd))) for r in runs.values() if r.tau_cmd.size), default=0.0)
    if np.isfinite(lim) and lim > 0:
        for m in range(n):
            fig.update_yaxes(range=[-lim, lim], row=m + 1, col=1)
        if not peak_cmd <= lim:
            title += (
                f"<br>commanded torque clipped at the axis: its peak |tau_cmd| is {peak_cmd:.4g} N m (see Saturation)"
            )
    fig.update_layout(title=title)
    return fig


def _torque_axis_limit(runs: dict, tmax: float) -> float:
    """Half the height of a torque axis: the applied torques and the limits, 10 % beyond the larger."""
    applied = [float(np.max(np.abs(r.tau))) for r in runs.values() if r.tau.size and np.isfinite(r.tau).all()]
    return 1.1 * max([tmax, *applied])


def fig_saturation(runs: dict):
    """How many motors the controller asks for more than tau_max, over time."""
    go, fig = _stack(2, ["motors saturated", "max |tau_cmd| / tau_max"], height_per=170)
    for j, (name, r) in enumerate(runs.items()):
        i = _idx(len(r.t))
        tmax = _tau_max(r)
        cnt = np.sum(np.abs(r.tau_cmd) > tmax * (1 + 1e-12), axis=1)
        # the count of a thinned series could miss a short burst: take the max over each stride
        step = max(1, int(np.ceil(len(r.t) / MAX_POINTS)))
        cnt_max = np.array([cnt[k : k + step].max() for k in i]) if len(cnt) else cnt
        ratio = np.max(np.abs(r.tau_cmd), axis=1) / tmax if r.tau_cmd.size else np.zeros(len(r.t))
        fig.add_trace(
            go.Scatter(x=_f32(r.t[i]), y=cnt_max, name=name, legendgroup=name, line_shape="hv", line=_style(j)),
            row=1,
            col=1,
        )
        fig.add_trace(
            go.Scatter(x=_f32(r.t[i]), y=_f32(ratio[i]), name=name, legendgroup=name, showlegend=False, line=_style(j)),
            row=2,
            col=1,
        )
    fig.add_hline(y=1.0, line=dict(color="#b22222", width=1, dash="longdash"), row=2, col=1)
    fig.update_layout(title="Saturation: the commanded torque against the limit")
    return fig


def _log_range(values: list[np.ndarray]):
    """A log10 axis range from the positive values, ignoring the start-up sample."""
    pos = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in values] or [np.array([])])
    if pos.size == 0:
        return None
    lo, hi = np.percentile(pos, 0.5), pos.max()
    return [float(np.log10(lo)) - 0.3, float(np.log10(hi)) + 0.3]


def fig_lyapunov(runs: dict):
    """V(t) of eq (39) on a log axis and V'(t).

    Both axes are scaled to the runs after their first 1 % (on the reference at
    rest, V(0) is some 1e-29 and would squash the rest, and V' starts with a
    transient); double-click a plot to see all of it.
    """
    go, fig = _stack(2, ["V(t) [J]", "V'(t) [W]"], height_per=230)
    tail = []
    for j, (name, r) in enumerate(runs.items()):
        i = _idx(len(r.t))
        V = np.asarray(r.lyapunov, dtype=float)
        Vp = V[i].copy()
        Vp[~(Vp > 0)] = np.nan
        fig.add_trace(go.Scatter(x=_f32(r.t[i]), y=_f32(Vp), name=name, legendgroup=name, line=_style(j)), row=1, col=1)
        fig.add_trace(
            go.Scatter(
                x=_f32(r.t[i]),
                y=_f32(r.lyapunov_rate[i]),
                name=name,
                legendgroup=name,
                showlegend=False,
                line=_style(j),
            ),
            row=2,
            col=1,
        )
        if len(r.t) > 1:
            t0 = r.t[0] + 0.01 * (r.t[-1] - r.t[0])
            tail.append(V[r.t >= t0])
    fig.update_yaxes(type="log", exponentformat="power", row=1, col=1)
    rng = _log_range(tail)
    if rng:
        fig.update_yaxes(range=rng, row=1, col=1)
    rate_list = [
        np.asarray(r.lyapunov_rate)[r.t >= r.t[0] + 0.01 * (r.t[-1] - r.t[0])] for r in runs.values() if len(r.t) > 1
    ]
    rates = np.concatenate(rate_list) if rate_list else np.array([])
    rates = rates[np.isfinite(rates)]
    if rates.size and rates.max() > rates.min():
        pad = 0.08 * (rates.max() - rates.min())
        fig.update_yaxes(range=[float(rates.min() - pad), float(rates.max() + pad)], row=2, col=1)
    fig.update_layout(
        title="Lyapunov function V(t) of eq (39) and its rate (axes scaled past the first 1 %; double-click: all)"
    )
    return fig


def fig_plane(runs: dict):
    """The path in the x-z plane: reference and actual."""
    go, _ = _go()
    fig = go.Figure()
    first = _reference_run(runs)
    i0 = _idx(len(first.t))
    fig.add_trace(
        go.Scatter(
            x=_f32(first.X_ref[i0, 0]),
            y=_f32(first.X_ref[i0, 2]),
            name="reference",
            line=dict(color="black", width=1, dash="dot"),
        )
    )
    for j, (name, r) in enumerate(runs.items()):
        i = _idx(len(r.t))
        fig.add_trace(go.Scatter(x=_f32(r.X[i, 0]), y=_f32(r.X[i, 2]), name=name, line=_style(j)))
    fig.update_layout(
        template=TEMPLATE,
        title="Path in the x-z plane",
        height=420,
        xaxis_title="x [m]",
        yaxis_title="z [m]",
        margin=dict(l=70, r=20, t=50, b=45),
    )
    fig.update_yaxes(scaleanchor="x", scaleratio=1)
    return fig


def run_figures(runs: dict) -> list[tuple[str, str, object]]:
    """(anchor, heading, figure) of every plot of a run or a comparison."""
    return [
        ("path", "Reference and actual path", fig_path(runs)),
        ("plane", "Path in the x-z plane", fig_plane(runs)),
        ("errors", "Errors per axis", fig_errors(runs)),
        ("errors-log", "Error magnitude (log)", fig_errors_log(runs)),
        ("torques", "Torques per motor", fig_torques(runs)),
        ("saturation", "Saturation", fig_saturation(runs)),
        ("lyapunov", "V(t) and V'(t)", fig_lyapunov(runs)),
    ]


# ---- studies (batch tables) -------------------------------------------------

METRICS = ("rmse", "rmse_xz", "peak_torque", "saturated_fraction")


def bootstrap_mean_ci(d: np.ndarray, level: float = 0.95, n: int = 2000, seed: int = 0):
    """(mean, low, high): the mean of ``d`` and its ``level`` percentile-bootstrap interval (NaN for < 2 values)."""
    rng = np.random.default_rng(seed)
    if len(d) < 2:
        return float(np.mean(d)), float("nan"), float("nan")
    means = rng.choice(d, size=(n, len(d)), replace=True).mean(axis=1)
    a = (1 - level) / 2
    return float(np.mean(d)), float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def paired_differences(rows: list[dict], metric: str = "rmse", group: str = "controller"):
    """Per pair of groups, the mean paired difference of a metric with a 95 % bootstrap interval.

    Rows are paired on the variant columns: those a batch row lists before its
    ``status`` (the grid's axes), less the group and ``index``.  Returns a list
    of dicts: a, b, pairs, mean, lo, hi (b - a, in the metric's unit).
    """
    first = list(rows[0]) if rows else []
    axes = first[: first.index("status")] if "status" in first else first
    keys = [k for k in axes if k not in (group, "index")]
    groups = list(dict.fromkeys(r.get(group) for r in rows))
    table: dict = {}
    for r in rows:
        key = tuple(str(r.get(k)) for k in keys)
        try:
            table.setdefault(r.get(group), {})[key] = float(r.get(metric))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            continue
    out = []
    base = groups[0] if groups else None
    for g in groups[1:]:
        common = sorted(set(table.get(base, {})) & set(table.get(g, {})))
        d = np.array([table[g][c] - table[base][c] for c in common])
        d = d[np.isfinite(d)]
        if len(d):
            mean, lo, hi = bootstrap_mean_ci(d)
            out.append({"a": base, "b": g, "pairs": int(len(d)), "mean": mean, "lo": lo, "hi": hi})
    return out


def study_figures(rows: list[dict], group: str = "controller") -> list[tuple[str, str, object]]:
    """Distributions of the metrics per group, and paired differences with intervals."""
    go, make_subplots = _go()
    groups = list(dict.fromkeys(str(r.get(group, "all")) for r in rows))
    metrics = [m for m in METRICS if any(is_number(r.get(m)) for r in rows)]
    fig = make_subplots(rows=1, cols=len(metrics) or 1, subplot_titles=metrics)
    for c, m in enumerate(metrics):
        for j, g in enumerate(groups):
            vals = [float(r[m]) for r in rows if str(r.get(group, "all")) == g and is_number(r.get(m))]
            fig.add_trace(
                go.Box(
                    y=vals,
                    name=g,
                    boxpoints="all",
                    jitter=0.4,
                    pointpos=0,
                    legendgroup=g,
                    showlegend=c == 0,
                    marker_color=COLORS[j % len(COLORS)],
                ),
                row=1,
                col=c + 1,
            )
        if m == "rmse":
            fig.update_yaxes(type="log", exponentformat="power", row=1, col=c + 1)
    fig.update_layout(
        template=TEMPLATE,
        height=460,
        title=f"Distributions per {group} (every run a point)",
        margin=dict(l=60, r=20, t=70, b=40),
    )
    out = [("distributions", "Distributions", fig)]
    pairs = {m: paired_differences(rows, m, group) for m in metrics}
    pairs = {m: p for m, p in pairs.items() if p}
    if pairs:
        fig2 = make_subplots(rows=len(pairs), cols=1, subplot_titles=list(pairs), vertical_spacing=0.12)
        for c, ps in enumerate(pairs.values()):
            fig2.add_trace(
                go.Scatter(
                    x=[p["mean"] for p in ps],
                    y=[f"{p['b']} - {p['a']} ({p['pairs']} pairs)" for p in ps],
                    mode="markers",
                    marker=dict(size=10, color="#1f77b4"),
                    showlegend=False,
                    error_x=dict(
                        type="data",
                        symmetric=False,
                        array=[p["hi"] - p["mean"] for p in ps],
                        arrayminus=[p["mean"] - p["lo"] for p in ps],
                    ),
                ),
                row=c + 1,
                col=1,
            )
            fig2.add_vline(x=0, line=dict(color="black", width=1), row=c + 1, col=1)
        fig2.update_layout(
            template=TEMPLATE,
            height=140 + 150 * len(pairs),
            margin=dict(l=260, r=20, t=70, b=40),
            title="Paired differences (same variant, b - a) with 95 % bootstrap intervals",
        )
        out.append(("paired", "Paired comparisons", fig2))
    return out


def convergence_series(trials) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(trial numbers, objectives, best so far) of a tuning campaign's ``[(trial, objective), ...]``."""
    pts = sorted((int(t), float(v)) for t, v in trials)
    n = np.array([p[0] for p in pts], dtype=int)
    v = np.array([p[1] for p in pts], dtype=float)
    best = np.fmin.accumulate(v) if len(v) else v
    return n, v, best


def fig_convergence(convergence: dict):
    """A tuning campaign: each trial's objective (points) and the best so far (a step line), per controller."""
    go, fig = _stack(1, ["objective"], height_per=360)
    for j, (label, trials) in enumerate(convergence.items()):
        n, v, best = convergence_series(trials)
        c = COLORS[j % len(COLORS)]
        fig.add_trace(go.Scatter(x=n, y=v, mode="markers", name=f"{label} trials", legendgroup=label, marker_color=c))
        fig.add_trace(
            go.Scatter(
                x=n,
                y=best,
                mode="lines",
                line_shape="hv",
                name=f"{label} best so far",
                legendgroup=label,
                line=_style(j),
            )
        )
    fig.update_xaxes(title_text="trial")
    if all(np.all(convergence_series(t)[1] > 0) for t in convergence.values()):
        fig.update_yaxes(type="log", exponentformat="power")
    fig.update_layout(title="Tuning convergence: each trial's objective and the best so far")
    return fig


def is_number(v) -> bool:
    """Whether ``v`` reads as a finite number (a row's metric; None, text and NaN do not)."""
    try:
        return np.isfinite(float(v))
    except (TypeError, ValueError):
        return False
