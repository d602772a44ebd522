"""Quick matplotlib plots of a run, and its time series as a pandas DataFrame.

``SimulationResult.plot()`` and ``SimulationResult.to_pandas()`` call these;
``par4 plot RUN_DIR`` writes the PNGs (:func:`par4.report.quick.plot_run_dir`).  Motors and
runs are told apart by dash style as well as colour, errors are shown on a
log-magnitude axis as well (nanometre errors vanish on millimetre axes), and
V(t) is scaled past its start-up value.
"""

from __future__ import annotations

import numpy as np

from par4.errors import ConfigError

__all__ = ["columns", "to_pandas", "plot_result", "plot_overlay", "KINDS", "OVERLAY_KINDS"]

#: What :func:`plot_result` can draw.
KINDS = ("overview", "path", "errors", "errors_log", "torques", "lyapunov")
DASHES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1)), (0, (8, 2)))
MARKERS = ("o", "s", "^", "v", "D", "x", "+", "*")
#: What :func:`plot_overlay` can draw: several runs on shared axes.
OVERLAY_KINDS = ("path", "errors_log", "torques", "lyapunov")


def columns(result) -> dict[str, np.ndarray]:
    """Flat columns of a run's series: ``t``, ``X_x`` ..., ``tau_1`` ... ``tau_n`` (n arms), ``lyapunov``..."""
    out: dict[str, np.ndarray] = {}
    for key, a in result.arrays().items():
        a = np.asarray(a)
        a2 = a.reshape(len(a), -1)
        if a2.shape[1] == 1:
            out[key] = a2[:, 0]
        elif key in ("X", "V", "A", "X_ref", "V_ref", "A_ref"):
            for j, s in enumerate("xyz"):
                out[f"{key}_{s}"] = a2[:, j]
        else:
            for j in range(a2.shape[1]):
                out[f"{key}_{j + 1}"] = a2[:, j]
    for j, s in enumerate("xyz"):
        out[f"error_{s}"] = result.error[:, j]
    return out


def to_pandas(result):
    """The run's time series as a ``pandas.DataFrame`` indexed by t [s].

    Columns as in ``timeseries.csv`` plus ``error_x/y/z``; the status, message
    and configuration are in ``df.attrs``.  Needs pandas (``pip install par4[pandas]``).
    """
    try:
        import pandas as pd
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError("SimulationResult.to_pandas needs pandas: pip install 'par4[pandas]'") from None
    cols = columns(result)
    t = cols.pop("t")
    df = pd.DataFrame(cols, index=pd.Index(t, name="t"))
    df.attrs.update(status=result.status, message=result.message, config=result.config)
    return df


def _plt():
    # matplotlib falls back to Agg by itself where there is no display
    import matplotlib.pyplot as plt

    return plt


def _markevery(n: int) -> int:
    return max(1, n // 12)


def _draw(ax, kind: str, r) -> None:
    t = r.t
    me = _markevery(len(t))
    if kind == "path":
        for j, s in enumerate("xyz"):
            ax.plot(t, r.X_ref[:, j], color=f"C{j}", ls=":", lw=1)
            ax.plot(t, r.X[:, j], color=f"C{j}", ls=DASHES[j], lw=1.2, label=f"{s} (dotted: reference)")
        ax.set_ylabel("X [m]")
    elif kind == "errors":
        for j, s in enumerate("xyz"):
            ax.plot(
                t,
                1e3 * r.error[:, j],
                color=f"C{j}",
                ls=DASHES[j],
                marker=MARKERS[j],
                markevery=me,
                ms=3,
                lw=1,
                label=f"e_{s}",
            )
        ax.set_ylabel("e [mm]")
    elif kind == "errors_log":
        for j, s in enumerate("xyz"):
            e = np.abs(r.error[:, j]).astype(float)
            e[~(e > 0)] = np.nan
            if np.any(np.isfinite(e)):
                ax.semilogy(
                    t, e, color=f"C{j}", ls=DASHES[j], marker=MARKERS[j], markevery=me, ms=3, lw=1, label=f"|e_{s}|"
                )
        ax.set_ylabel("|e| [m] (log)")
    elif kind == "torques":
        tmax = float(r.config.get("robot", {}).get("tau_max", 90.0)) if r.config else 90.0
        for m in range(r.tau.shape[1]):
            ax.plot(
                t,
                r.tau[:, m],
                color=f"C{m % 10}",
                ls=DASHES[m % len(DASHES)],
                marker=MARKERS[m % len(MARKERS)],
                markevery=(m * int(me) // max(r.tau.shape[1], 1), int(me)),
                ms=3,
                lw=1.1,
                label=f"tau_{m + 1}",
            )
        for sign in (1, -1):
            ax.axhline(sign * tmax, color="firebrick", ls="--", lw=0.8)
        ax.set_ylabel("tau [N m]")
    elif kind == "lyapunov":
        V = np.asarray(r.lyapunov, dtype=float).copy()
        V[~(V > 0)] = np.nan
        if np.any(np.isfinite(V)):
            ax.semilogy(t, V, lw=1.1, label="V(t)")
            tail = V[t >= t[0] + 0.01 * (t[-1] - t[0])] if len(t) > 1 else V
            tail = tail[np.isfinite(tail)]
            if tail.size:
                ax.set_ylim(np.percentile(tail, 0.5) / 2, tail.max() * 2)
        ax.set_ylabel("V(t) [J] (log; axis past t = 0)")
    else:
        raise ConfigError(f"kind = {kind!r}: expected one of {', '.join(KINDS)}")
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")


_TITLES = {
    "path": "plate position (dotted: reference)",
    "errors": "tracking error",
    "errors_log": "tracking error magnitude",
    "torques": "applied torques (limits dashed)",
    "lyapunov": "V(t), eq (39)",
}


def plot_result(result, kind: str = "overview", ax=None):
    """A matplotlib figure of a run.

    Parameters
    ----------
    result : SimulationResult
    kind : str
        ``overview`` (a 2 x 2 grid: path, log errors, torques, V) or one of
        ``path``, ``errors``, ``errors_log``, ``torques``, ``lyapunov``.
    ax : matplotlib Axes, optional
        Draw a single kind into it (not ``overview``).

    Returns
    -------
    matplotlib.figure.Figure
    """
    if kind not in KINDS:
        raise ConfigError(f"kind = {kind!r}: expected one of {', '.join(KINDS)}")
    plt = _plt()
    name = result.config.get("controller", {}).get("name", "run") if result.config else "run"
    if kind == "overview":
        if ax is not None:
            raise ConfigError("ax: an overview draws its own 2 x 2 grid; pass kind= one panel to use ax")
        fig, axs = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
        for a, k in zip(axs.flat, ("path", "errors_log", "torques", "lyapunov")):
            _draw(a, k, result)
            a.set_title(_TITLES[k], fontsize=9)
        for a in axs[-1]:
            a.set_xlabel("t [s]")
        fig.suptitle(f"{name}: {result.status}")
        fig.tight_layout()
        return fig
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 4))
    else:
        fig = ax.figure
    _draw(ax, kind, result)
    ax.set_xlabel("t [s]")
    ax.set_title(f"{name}: {_TITLES[kind]}")
    fig.tight_layout()
    return fig


def plot_overlay(runs: dict, kind: str = "path"):
    """A matplotlib figure of several runs on shared axes (a comparison), one style per run.

    Parameters
    ----------
    runs : dict
        name -> SimulationResult (``par4 compare --out DIR``'s runs).
    kind : str
        ``path`` (x, y, z against the reference, dotted), ``errors_log`` (|e| per axis, log),
        ``torques`` (the applied torque per motor, the limits dashed; a commanded torque beyond them
        is not drawn: the applied one is what the motors did) or ``lyapunov`` (V(t), log).

    Returns
    -------
    matplotlib.figure.Figure
    """
    if kind not in OVERLAY_KINDS:
        raise ConfigError(f"kind = {kind!r}: expected one of {', '.join(OVERLAY_KINDS)}")
    if not runs:
        raise ConfigError("runs: expected at least one run to plot")
    plt = _plt()
    n = max(r.tau.shape[1] for r in runs.values()) if kind == "torques" else 3 if kind != "lyapunov" else 1
    fig, axs = plt.subplots(n, 1, figsize=(8, 1.9 * n + 1.2), sharex=True, squeeze=False)
    axs = axs[:, 0]
    ref = max(runs.values(), key=lambda r: len(r.t))
    for j, (name, r) in enumerate(runs.items()):
        style = dict(color=f"C{j % 10}", ls=DASHES[j % len(DASHES)], lw=1.2, label=name)
        if kind == "path":
            for a in range(3):
                axs[a].plot(r.t, r.X[:, a], **style)
        elif kind == "errors_log":
            for a in range(3):
                e = np.abs(r.error[:, a]).astype(float)
                e[~(e > 0)] = np.nan
                if np.any(np.isfinite(e)):
                    axs[a].semilogy(r.t, e, **style)
        elif kind == "torques":
            for m in range(r.tau.shape[1]):
                axs[m].plot(r.t, r.tau[:, m], **style)
        else:
            V = np.asarray(r.lyapunov, dtype=float).copy()
            V[~(V > 0)] = np.nan
            if np.any(np.isfinite(V)):
                axs[0].semilogy(r.t, V, **style)
    if kind == "path":
        for a, s in enumerate("xyz"):
            axs[a].plot(ref.t, ref.X_ref[:, a], color="k", ls=":", lw=1, label="reference")
            axs[a].set_ylabel(f"X_{s} [m]")
    elif kind == "errors_log":
        for a, s in enumerate("xyz"):
            axs[a].set_ylabel(f"|e_{s}| [m]")
    elif kind == "torques":
        tmax = float(ref.config.get("robot", {}).get("tau_max", 90.0)) if ref.config else 90.0
        for m in range(n):
            for sign in (1, -1):
                axs[m].axhline(sign * tmax, color="firebrick", ls="--", lw=0.8)
            axs[m].set_ylabel(f"tau_{m + 1} [N m]")
    else:
        axs[0].set_ylabel("V(t) [J]")
    for a in axs:
        a.grid(alpha=0.3, which="both")
    axs[0].legend(fontsize=7, loc="best")
    axs[-1].set_xlabel("t [s]")
    titles = {
        "path": "plate position",
        "errors_log": "tracking error magnitude",
        "torques": "applied torques",
        "lyapunov": "V(t), eq (39)",
    }
    fig.suptitle(f"{', '.join(runs)}: {titles[kind]}")
    fig.tight_layout()
    return fig
