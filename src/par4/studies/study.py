"""Running a study: the one entry point for every kind (grid, ensemble, tune).

It sits above the runner (chunks, executors, storage) and the tuner, which
both build on the runner, so neither imports the other.
"""

from __future__ import annotations

import contextlib
import sys
import types
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from par4.compiling import fewer_collections
from par4.errors import ConfigError, StudyWarning
from par4.io import output_lock, output_target
from par4.studies.progress import Progress
from par4.studies.runner import ClusterLost, StudyInterrupted, done_pairs, make_executor, plan_chunks, run_chunks
from par4.studies.spec import StudySpec, check_size, degenerate_inputs, load_study, parse_study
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
        spec = load_study(spec, samples=samples)
    elif isinstance(spec, dict):
        spec = parse_study(spec, samples=samples)
    spec = spec.with_samples(samples)
    check_size(spec)  # before anything is planned or written
    for line in degenerate_inputs(spec):  # runs that would all be alike: said, once, in the caller's process
        warnings.warn(line, StudyWarning, stacklevel=2)
    _refuse_in_a_starting_worker()
    store = StudyStore(out)
    # one writer at a time: a second par4 on this --out is refused at once (the lock simulate and batch hold)
    with output_lock(_lock_path(out)):
        store.open(spec, resume=resume)
        try:
            with fewer_collections():  # the scheduling's short-lived objects (par4.compiling.fewer_collections)
                opts = (workers, scheduler, quiet, executor, on_chunk, progress_stream, fork_workers)
                return _run_opened(spec, store, *opts)
        except Exception:
            with contextlib.suppress(OSError):  # the refusal is the error to report, not a failed clean-up
                store.discard()  # stopped before any run (a bad --workers, no cluster): no study left, a retry starts
            raise


def _lock_path(out: str | Path) -> Path:
    """The path whose writer's lock guards study directory ``out`` (``.`` is its absolute path: a name to lock)."""
    import os

    p = output_target(out)  # a link: the lock beside its target, which another path to it finds too
    return p if p.name else Path(os.path.abspath(p))


def stored_statuses(out: str | Path):
    """How many of a study's stored runs ended in each status (a Counter); a tuning study's: trials and evaluation."""
    store = StudyStore(out)
    kind = store.read_spec()["spec"]["study"]["kind"]
    phases = ("tune", "evaluate") if kind == "tune" else ("grid",) if kind == "grid" else ("ensemble",)
    counts = store.status_counts(phases[0])
    for phase in phases[1:]:
        counts.update(store.status_counts(phase))
    return counts


def _refuse_in_a_starting_worker() -> None:
    """Refuse a study started while this process is a spawned worker importing its parent's script.

    A spawned worker (Dask's local cluster from a script) imports the
    parent's main module as ``__mp_main__``; a script without a
    ``if __name__ == "__main__":`` guard would run its study again there,
    from that module's top-level code (what the stack shows).
    """
    frame: types.FrameType | None = sys._getframe(1)  # noqa: SLF001 - the stack, to see who runs the study: cheap, once a study
    while frame is not None:
        if frame.f_code.co_name == "<module>" and frame.f_globals.get("__name__") == "__mp_main__":
            break
        frame = frame.f_back
    if frame is not None:
        raise ConfigError(
            "run_study: called while this process starts as a worker of a local cluster, which imports the "
            'script that started it; put the script\'s code under if __name__ == "__main__":'
        )


def _set_aside_bad_chunks(spec, store) -> None:
    """A resumed study runs again the samples of chunks it cannot trust, moved aside first (with a warning)."""
    import warnings

    phases = ("tune", "evaluate") if spec.kind == "tune" else ("grid",) if spec.kind == "grid" else ("ensemble",)
    bad = [b for phase in phases for b in store.set_aside(phase)]
    if bad:
        (f, why), more = bad[0], len(bad) - 1
        others = f" and {more} more" if more else ""
        warnings.warn(
            f"chunk {f.name} {why}{others}: set aside in {str(store.dir / 'rejected')!r}; their samples run again",
            stacklevel=3,
        )


def _run_opened(spec, store, workers, scheduler, quiet, executor, on_chunk, progress_stream, fork_workers) -> Path:
    if not store.created:
        _set_aside_bad_chunks(spec, store)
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
    shared = not isinstance(executor, str)
    ex: Any = None
    progress: Progress | None = None
    try:
        if pending:
            ex = (
                executor if shared else make_executor(executor, workers=workers, scheduler=scheduler, fork=fork_workers)
            )
        # the first progress line once the executor runs: a refused --workers or --scheduler prints only its error
        stored = store.status_counts(phase) if already else None
        progress = Progress(total, done=already, label=spec.name, quiet=quiet, stream=progress_stream, counts=stored)
        if pending:
            chunks = plan_chunks(spec, done, ex.workers)  # enough tasks for every worker
            run_chunks(ex, store, spec, phase, chunks, progress, on_chunk)
    except KeyboardInterrupt:
        with _interrupts_ignored():  # a second Ctrl-C (or SIGTERM) while the study stops in order: no effect
            if progress is not None:
                progress.close()
            if ex is not None:
                ex.close()
                ex = None
            stored = total - sum(len(u) for _, u in plan_chunks(spec, done_pairs(store, spec)))
        raise StudyInterrupted(stored, total, store.dir) from None
    except ClusterLost as exc:
        if progress is not None:
            progress.close()
        stored = total - sum(len(u) for _, u in plan_chunks(spec, done_pairs(store, spec)))
        raise ClusterLost(
            f"{exc}: {stored} of {total} runs stored in {store.dir}; run the same command with --resume "
            "on a cluster with workers"
        ) from None
    finally:
        if ex is not None and not shared:
            ex.close()
    if progress is not None:
        progress.close()
    return store.dir


@contextlib.contextmanager
def _interrupts_ignored():
    """SIGINT and SIGTERM ignored in the block (main thread only): the study is already stopping, in order,
    and says what it kept when it has stopped."""
    import signal

    saved = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            saved[sig] = signal.signal(sig, signal.SIG_IGN)
    except ValueError:  # not the main thread: signals reach the main thread only
        pass
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
