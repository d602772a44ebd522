"""Quick figures (matplotlib: PNG, SVG or PDF) of saved runs, comparisons, batches and studies (``par4 plot``)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from par4.errors import ConfigError, InputFileError
from par4.io import write_atomic
from par4.simulation import plots
from par4.simulation.results import SimulationResult

__all__ = ["plot_run_dir", "plot_source", "plot_rows", "FORMATS"]

#: The figure formats ``par4 plot`` writes.
FORMATS = ("png", "svg", "pdf")


def plot_run_dir(run_dir: str | Path, out: str | Path | None = None, dpi: int = 120, fmt: str = "png") -> list[Path]:
    """Write ``overview.png`` and one figure per kind of a saved run; returns the paths.

    Parameters
    ----------
    run_dir : path
        A directory written by ``SimulationResult.save`` (``par4 simulate --out``).
    out : path, optional
        Where the figures go (default: ``run_dir/plots``).
    fmt : str
        ``png``, ``svg`` or ``pdf``.
    """
    d = Path(run_dir)
    if not (d / "timeseries.npz").exists():
        raise InputFileError(
            f"run directory {str(d)!r}: no timeseries.npz (expected a directory written by par4 simulate --out)"
        )
    res = SimulationResult.load(d)
    if len(res.t) == 0:
        raise ConfigError(
            f"run directory {str(d)!r}: the run kept no samples (saved with --record-every 0, or stopped at t = 0); "
            "nothing to plot: its metrics are in metrics.json"
        )
    o = _out_dir(d, out, fmt)
    return [_save(plots.plot_result(res, kind), o / f"{kind}.{fmt}", dpi, fmt) for kind in plots.KINDS]


def plot_source(path: str | Path, out: str | Path | None = None, dpi: int = 120, fmt: str = "png", source=None):
    """The figures of what ``path`` holds; returns the paths written.

    * a run directory: :func:`plot_run_dir`;
    * a directory of runs (``par4 compare --out``): ``comparison_<kind>.<fmt>``, the runs overlaid
      (:func:`par4.simulation.plots.plot_overlay`);
    * a batch directory, or ``source`` (a :class:`par4.report.html.RowsSource`, e.g. a study's from
      :func:`par4.studies.report.study_source`): :func:`plot_rows`.
    """
    from par4.report.html import load_source

    d = Path(path)
    if source is None and (d / "timeseries.npz").exists():
        return plot_run_dir(d, out, dpi, fmt)
    if source is None:
        kind, payload = load_source(d)
        if kind == "runs":
            runs = payload
            empty = [n for n, r in runs.items() if len(r.t) == 0]
            if empty:
                raise ConfigError(f"{str(d)!r}: the run {empty[0]} kept no samples; nothing to plot")
            o = _out_dir(d, out, fmt)
            return [
                _save(plots.plot_overlay(runs, k), o / f"comparison_{k}.{fmt}", dpi, fmt) for k in plots.OVERLAY_KINDS
            ]
        source = payload
    return plot_rows(source, _out_dir(d, out, fmt), dpi, fmt)


def plot_rows(source, out: str | Path, dpi: int = 120, fmt: str = "png", group: str = "controller") -> list[Path]:
    """Figures of a batch's or a study's rows: ``distributions``, ``paired`` and, for tuning, ``convergence``.

    ``distributions``: each metric's values per ``group`` (a box, every run a point) with the mean and
    its 95 % bootstrap interval; ``paired``: the mean paired difference (same variant or sample,
    b - a) with its 95 % bootstrap interval; ``convergence``: a tuning campaign's trials and the best
    so far per controller.
    """
    from par4.report.figures import METRICS, bootstrap_mean_ci, convergence_series, is_number, paired_differences
    from par4.units import label

    o = Path(out)
    o.mkdir(parents=True, exist_ok=True)
    rows = source.rows
    if not rows:
        raise ConfigError(f"{source.what}: no rows to plot")
    plt = _plt()
    groups = list(dict.fromkeys(str(r.get(group, "all")) for r in rows))
    metrics = [m for m in METRICS if any(is_number(r.get(m)) for r in rows)]
    paths = []
    fig, axs = plt.subplots(1, max(1, len(metrics)), figsize=(3.2 * max(1, len(metrics)) + 1, 4), squeeze=False)
    for ax, m in zip(axs[0], metrics):
        vals = [
            np.array([float(r[m]) for r in rows if str(r.get(group, "all")) == g and is_number(r.get(m))])
            for g in groups
        ]
        pos = np.arange(1, len(groups) + 1)
        ax.boxplot([v if len(v) else [np.nan] for v in vals], positions=pos, widths=0.5, showfliers=False)
        for j, v in enumerate(vals):
            if not len(v):
                continue
            jitter = np.random.default_rng(j).uniform(-0.12, 0.12, len(v))  # fixed: the figure is reproducible
            ax.plot(pos[j] + jitter, v, ".", color=f"C{j % 10}", alpha=0.5, ms=4)
            mean, lo, hi = bootstrap_mean_ci(v)
            err = [[mean - lo], [hi - mean]] if np.isfinite(lo) else None
            ax.errorbar(pos[j] + 0.3, mean, yerr=err, fmt="D", color="k", ms=4, capsize=3)
        ax.set_xticks(pos, groups, rotation=30 if len(groups) > 3 else 0)
        ax.set_ylabel(label(m))
        if m == "rmse" and all(np.all(v > 0) for v in vals if len(v)):
            ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    named = f" {source.name!r}" if getattr(source, "name", None) else ""
    fig.suptitle(
        f"par4 {source.what}{named}: {len(rows)} runs by {group} (box; diamond: mean, 95 % bootstrap interval)"
        + ("" if source.complete else " - INCOMPLETE"),
        fontsize=9,
    )
    fig.tight_layout()
    paths.append(_save(fig, o / f"distributions.{fmt}", dpi, fmt))
    pairs = {m: paired_differences(rows, m, group) for m in metrics}
    pairs = {m: p for m, p in pairs.items() if p}
    if pairs:
        fig, axs = plt.subplots(
            len(pairs), 1, figsize=(8, 1.2 + 1.1 * sum(len(p) for p in pairs.values())), squeeze=False
        )
        for ax, (m, ps) in zip(axs[:, 0], pairs.items()):
            y = np.arange(len(ps))
            mean = np.array([p["mean"] for p in ps])
            lo, hi = np.array([p["lo"] for p in ps]), np.array([p["hi"] for p in ps])
            spread = np.vstack([mean - lo, hi - mean])
            ax.errorbar(mean, y, xerr=np.where(np.isfinite(spread), spread, 0), fmt="o", capsize=4)
            ax.axvline(0, color="k", lw=0.8)
            ax.set_yticks(y, [f"{p['b']} - {p['a']} ({p['pairs']} pairs)" for p in ps])
            ax.set_xlabel(f"paired difference of {label(m)}")
            ax.grid(alpha=0.3)
        fig.suptitle("Paired differences (same variant or sample, b - a), 95 % bootstrap intervals", fontsize=9)
        fig.tight_layout()
        paths.append(_save(fig, o / f"paired.{fmt}", dpi, fmt))
    conv = getattr(source, "convergence", None)
    if conv:
        fig, ax = plt.subplots(figsize=(8, 4))
        positive = True
        for j, (lab, trials) in enumerate(conv.items()):
            n, v, best = convergence_series(trials)
            positive &= bool(np.all(v > 0))
            ax.plot(n, v, ".", color=f"C{j % 10}", alpha=0.6, label=f"{lab} trials")
            ax.step(
                n,
                best,
                where="post",
                color=f"C{j % 10}",
                ls=plots.DASHES[j % len(plots.DASHES)],
                label=f"{lab} best so far",
            )
        if positive:
            ax.set_yscale("log")
        ax.set_xlabel("trial")
        ax.set_ylabel("objective")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        ax.set_title("Tuning convergence", fontsize=9)
        fig.tight_layout()
        paths.append(_save(fig, o / f"convergence.{fmt}", dpi, fmt))
    return paths


def _plt():
    import matplotlib.pyplot as plt

    return plt


def _out_dir(d: Path, out, fmt: str) -> Path:
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    o = Path(out) if out else d / "plots"
    if o.exists() and not o.is_dir():
        raise ConfigError(f"--out {str(o)!r}: exists and is not a directory; give a directory for the plots")
    o.mkdir(parents=True, exist_ok=True)
    return o


def _save(fig, path: Path, dpi: int, fmt: str) -> Path:
    plt = _plt()
    buf = io.BytesIO()
    # fixed metadata: the same figure gives the same file (no creation date in the PDF or SVG)
    meta = {"png": {"Software": None}, "svg": {"Date": None}, "pdf": {"CreationDate": None}}[fmt]
    fig.savefig(buf, dpi=dpi, format=fmt, metadata=meta)
    plt.close(fig)
    write_atomic(path, buf.getvalue())  # each figure complete or absent (one of an earlier call replaced whole)
    return path
