"""Reports of runs: a self-contained HTML page (plots and a 3D animation) and quick PNG plots.

* :func:`write_report` / :func:`build_report` -- the HTML page (:mod:`par4.report.html`).
* :func:`par4.report.quick.plot_run_dir` -- PNGs of a saved run (figures from :mod:`par4.simulation.plots`).
* :func:`to_pandas` -- a run's time series as a pandas DataFrame.
"""

from par4.report.html import build_report, load_source, write_report

__all__ = ["build_report", "write_report", "load_source"]
