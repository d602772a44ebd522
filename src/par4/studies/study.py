"""Running a study: the one entry point for every kind (grid, ensemble, tune).

It sits above the runner (chunks, executors, storage) and the tuner, which
both build on the runner, so neither imports the other.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from par4.errors import ConfigError
from par4.studies.progress import Progress
from par4.studies.runner import StudyInterrupted, done_pairs, make_executor, plan_chunks, run_chunks
from par4.studies.spec import StudySpec, load_study, parse_study
from par4.studies.storage import StudyStore
from par4.studies.tune import run_tune

__all__ = ["run_study"]


def run_study(
    spec: StudySpec | str | Path | dict,
    out: str | Path,
    *,
    samples: int | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    quiet: bool = True,
    executor: str | Any = "dask",
    on_chunk: Callable | None = None,
    progress_stream=None,
    fork_workers: bool = False,
) -> Path:
    """Run a study and store its rows under ``out``; returns the directory.

    Parameters
    ----------
    spec : StudySpec, path of a spec TOML file, or a dict of its tables
    out : str or Path
        Output directory (see :mod:`par4.studies.storage`).
    samples : int, optional
        Override the size: the ensemble size, or a tuning study's trials per controller.
    workers : int, optional
        Processes of the local cluster (default: all cores).
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:port``), instead of a local cluster.
    resume : bool
        Continue the study already in ``out``: finished runs are kept, the others run.  An
        ensemble or grid may grow: resumed with more ``samples`` (and the spec otherwise
        unchanged), it keeps every stored sample and runs the new ones.
    quiet : bool
        No progress output.
    executor : str or executor
        ``dask`` (default), ``processes`` (a plain process pool) or ``inline`` (this process); or
        an executor from :func:`par4.studies.runner.make_executor`, kept running for the caller
        (several studies on one cluster: no start per study; ``workers``, ``scheduler`` and
        ``fork_workers`` then go to ``make_executor`` instead).  On Ctrl-C it is stopped all the same.
    on_chunk : callable, optional
        Called as ``on_chunk(phase, key, rows)`` after each chunk is stored.
    progress_stream : file, optional
        Where progress goes (stderr).
    fork_workers : bool
        Fork the local cluster's workers from this process, warmed (starts in
        under a second instead of several): only from a process whose other
        threads hold no lock, e.g. a script's main process; ``par4 study run``
        does.  Spawned by default.

    Raises
    ------
    StudyInterrupted
        On Ctrl-C, after the finished chunks are stored and the cluster stopped.
    ConfigError
        For a bad spec, or an output directory that holds another study.
    """

    if isinstance(spec, (str, Path)):
        spec = load_study(spec)
    elif isinstance(spec, dict):
        spec = parse_study(spec)
    spec = spec.with_samples(samples)
    store = StudyStore(out)
    store.open(spec, resume=resume)
    try:
        return _run_opened(spec, store, workers, scheduler, quiet, executor, on_chunk, progress_stream, fork_workers)
    except (ConfigError, OSError):
        with contextlib.suppress(OSError):  # the refusal is the error to report, not a failed clean-up
            store.discard()  # refused before any run (a bad --workers, an unreachable --scheduler): no study left
        raise


def _run_opened(spec, store, workers, scheduler, quiet, executor, on_chunk, progress_stream, fork_workers) -> Path:
    if spec.kind == "tune":
        return run_tune(
            spec,
            store,
            workers=workers,
            scheduler=scheduler,
            quiet=quiet,
            executor=executor,
            on_chunk=on_chunk,
            progress_stream=progress_stream,
            fork_workers=fork_workers,
        )
    phase = "grid" if spec.kind == "grid" else "ensemble"
    total = len(spec.grid_cells()) * spec.samples * len(spec.controllers)
    done = done_pairs(store, spec)
    pending = plan_chunks(spec, done)
    already = total - sum(len(u) for _, u in pending)
    progress = Progress(total, done=already, label=spec.name, quiet=quiet, stream=progress_stream)
    shared = not isinstance(executor, str)
    ex: Any = None
    try:
        if pending:
            ex = (
                executor if shared else make_executor(executor, workers=workers, scheduler=scheduler, fork=fork_workers)
            )
            chunks = plan_chunks(spec, done, ex.workers)  # enough tasks for every worker
            run_chunks(ex, store, spec, phase, chunks, progress, on_chunk)
    except KeyboardInterrupt:
        progress.close()
        if ex is not None:
            ex.close()
            ex = None
        stored = total - sum(len(u) for _, u in plan_chunks(spec, done_pairs(store, spec)))
        raise StudyInterrupted(stored, total, store.dir) from None
    finally:
        if ex is not None and not shared:
            ex.close()
    progress.close()
    return store.dir
