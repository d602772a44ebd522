"""Quick PNG plots of a saved run (``par4 plot RUN_DIR``)."""

from __future__ import annotations

import io
from pathlib import Path

from par4.errors import ConfigError, InputFileError
from par4.io import write_atomic
from par4.simulation import plots
from par4.simulation.results import SimulationResult

__all__ = ["plot_run_dir"]


def plot_run_dir(run_dir: str | Path, out: str | Path | None = None, dpi: int = 120) -> list[Path]:
    """Write ``overview.png`` and one PNG per kind of a saved run; returns the paths.

    Parameters
    ----------
    run_dir : path
        A directory written by ``SimulationResult.save`` (``par4 simulate --out``).
    out : path, optional
        Where the PNGs go (default: ``run_dir/plots``).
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
    o = Path(out) if out else d / "plots"
    if o.exists() and not o.is_dir():
        raise ConfigError(f"--out {str(o)!r}: exists and is not a directory; give a directory for the plots")
    o.mkdir(parents=True, exist_ok=True)
    import matplotlib.pyplot as plt

    paths = []
    for kind in plots.KINDS:
        fig = plots.plot_result(res, kind)
        p = o / f"{kind}.png"
        buf = io.BytesIO()
        fig.savefig(buf, dpi=dpi, format="png")
        plt.close(fig)
        write_atomic(p, buf.getvalue())  # each plot complete or absent (a plot of an earlier call replaced whole)
        paths.append(p)
    return paths
