"""Reports of runs: a self-contained HTML page (plots and a 3D animation) and quick PNG plots.

* :func:`write_report` / :func:`build_report` -- the HTML page (:mod:`par4.report.html`).
* :func:`plot_result` / :func:`plot_run_dir` -- matplotlib figures (:mod:`par4.report.plots`).
* :func:`to_pandas` -- a run's time series as a pandas DataFrame.
"""

from par4.report.html import build_report, load_source, write_report

__all__ = ["build_report", "write_report", "load_source"]
