"""Run a study on ``dask.distributed``: a local cluster on all cores, or an existing one.

>>> from par4.studies import load, run_study  # run_study lives in par4.studies.study
>>> run_study("examples/studies/ensemble.toml", "out/", samples=20)   # doctest: +SKIP
>>> load("out/").groupby("controller").rmse.median()                 # doctest: +SKIP

The study is cut into chunks of samples, from the spec, what is already
stored and the number of workers (enough tasks for every worker, as few as
that allows); each chunk's runs go to a worker as one task, and its rows are
written to the Parquet dataset as soon as it finishes.  The chunking never
changes a row: a run's arithmetic is the same alone or in the lockstep
ensemble.  Every run is
a pure function of the spec and its sample id (its draws come from
``SeedSequence(seed, spawn_key=(stream, sample_id))``), so the rows are
bit-identical whatever the cluster's shape, the order the chunks finish in,
or how many times the study was interrupted and resumed.
"""

from __future__ import annotations

import json
import logging
import math
import os
import pickle
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from par4.errors import ConfigError, Par4Error
from par4.io import die_with_parent, sigint_deferred
from par4.studies.batch import metric_columns
from par4.studies.distributions import sample_rng
from par4.studies.spec import StudySpec, get_value, parse_study, set_value
from par4.studies.storage import StudyStore

__all__ = [
    "StudyInterrupted",
    "ClusterLost",
    "evaluate_units",
    "unpack_rows",
    "plan_chunks",
    "done_pairs",
    "make_executor",
    "LazyExecutor",
    "EXECUTORS",
    "available_cores",
]

#: Ways to run the chunks: ``dask`` (default), ``processes`` (a plain process pool, for comparison), ``inline``.
EXECUTORS = ("dask", "processes", "inline")


class ClusterLost(Par4Error, RuntimeError):
    """The Dask cluster a study runs on lost every worker, or its scheduler stopped answering.

    The chunks finished before are stored: ``--resume`` on a working cluster runs the rest.
    """


class StudyInterrupted(KeyboardInterrupt):
    """A study stopped by Ctrl-C; every finished chunk is stored.

    Attributes
    ----------
    done, total : int
        Runs stored, runs of the whole study.
    directory : Path
    """

    def __init__(self, done: int, total: int, directory: Path):
        super().__init__(
            f"interrupted: {done} of {total} runs stored in {directory}; run the same command with --resume to continue"
        )
        self.done, self.total, self.directory = done, total, directory


# ---- one run ---------------------------------------------------------------


def _metric_columns(m) -> dict:
    d = {"rmse": m.rmse, "rmse_xz": m.rmse_xz, "peak_torque": m.peak_torque, "saturated_fraction": m.saturated_fraction}
    for name, vec in (("rmse", m.rmse_axis), ("iae", m.iae), ("ise", m.ise), ("max_abs_error", m.max_abs_error)):
        for ax, v in zip("xyz", vec):
            d[f"{name}_{ax}"] = float(v)
    for i, v in enumerate(m.rms_torque_motor):
        d[f"rms_torque_{i + 1}"] = float(v)
    return {k: float(d[k]) for k in metric_columns(len(m.rms_torque_motor))}


def _cell(v):
    """A value as a Parquet cell: numbers and strings as they are, vectors as JSON."""
    if isinstance(v, (tuple, list)):
        return json.dumps([float(a) for a in v])
    if hasattr(v, "tolist"):
        return _cell(v.tolist())
    return v


def _simulate(sc) -> dict:
    """status, message, samples and metrics of one run (the metrics its loop accumulated)."""
    from par4.simulation.engine import run_arrays

    r = run_arrays(sc)
    return _run_columns(r, sc)


def _run_columns(r, sc) -> dict:
    from par4.simulation.engine import run_metrics

    return {
        "status": r.status,
        "message": r.message,
        "samples": int(r.samples),
        **_metric_columns(run_metrics(r, sc.robot.n)),
    }


def unit_scenario(spec: StudySpec, unit: tuple, shared: dict | None = None) -> tuple[dict, Any]:
    """The row's inputs of one unit and its scenario (or the exception that refused it).

    ``shared`` (a dict the caller keeps for the units of one spec) holds what
    the units have in common, the base scenario of each controller and the
    grid's cells, so that a chunk builds them once.
    """
    phase, ci, sid, label, trial, gains = unit
    shared = {} if shared is None else shared
    row: dict[str, Any] = {
        "phase": phase,
        "cell": int(ci),
        "sample_id": int(sid),
        "controller": label,
        "trial": int(trial),
    }
    try:
        if ("base", label) not in shared:
            shared["base", label] = spec.base_scenario(label)
        if "cells" not in shared:
            shared["cells"] = spec.grid_cells()
        sc = shared["base", label]
        cell = shared["cells"][ci]
        for k, v in cell.items():  # each input in the row before it is applied: a refused value is kept too
            v = tuple(v) if isinstance(v, list) else v
            row[k] = _cell(v)
            sc = set_value(sc, k, v, label)
        for k, v in (gains or {}).items():
            row[k] = _cell(v)
            sc = set_value(sc, k, v, label)
        if spec.distributions:
            stream = {"tune": "tune", "evaluate": "evaluate"}.get(phase, "ensemble")
            rng = sample_rng(spec.seed, sid, stream)
            for d in spec.distributions:
                draw = d.draw(rng)  # drawn for every controller, so the samples stay paired
                applies = not d.key.startswith("controllers.") or d.key.split(".")[1] == label
                value = d.value(draw, get_value(sc, d.key, label)) if applies else None
                row[d.key] = _cell(value)
                if applies:
                    sc = set_value(sc, d.key, value, label)
        _read_back(row, sc, label, [*cell, *(gains or {}), *(d.key for d in spec.distributions)])
    except Exception as exc:  # noqa: BLE001 - refused below, with its words
        return row, exc
    return row, sc


def _read_back(row: dict, sc, label: str, keys) -> None:
    """Each input of the row as the scenario that runs holds it (not as it was asked for).

    A value that reads back equal keeps the cell it was asked as (an integer gain stays an integer, a
    scalar gain stays a scalar where its axes are equal); one that differs is replaced by what runs.
    """
    for k in keys:
        if row.get(k) is None and k.startswith("controllers.") and k.split(".")[1] != label:
            continue  # another controller's gain: not this run's input
        got = get_value(sc, k, label)
        if got is not None and np.ndim(got) > 0 and not isinstance(row.get(k), str):
            flat = np.ravel(np.asarray(got, dtype=float))
            if flat.size and np.all(flat == flat[0]):  # a per-axis gain given as one number
                got = float(flat[0])
        asked = row.get(k)
        asked_v = json.loads(asked) if isinstance(asked, str) and asked.startswith("[") else asked
        if not _same(asked_v, got):
            row[k] = _cell(got)


def _same(a, b) -> bool:
    try:
        return bool(np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float)))
    except (TypeError, ValueError):
        return a == b


def _failed(row: dict, exc: BaseException) -> dict:
    if isinstance(exc, (ValueError, TypeError)):  # an unreachable start, a bad value: a refused row
        row.update(status="refused", message=f"{type(exc).__name__}: {exc}", samples=0)
    else:  # a study never loses a row
        tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__, limit=2))
        row.update(status="error", message=f"{type(exc).__name__}: {exc} ({tb})", samples=0)
    return row


def _finish_row(row: dict, spec: StudySpec, sc) -> dict:
    """The row with every metric column of its robot (NaN where the run gave none).

    The robot is the run's (``sc``), or the base scenario's where the run's scenario was refused.
    """
    n = sc.robot.n if not isinstance(sc, BaseException) else spec.n_motors()
    for m in metric_columns(n):
        row.setdefault(m, math.nan)
    return row


def run_unit(spec: StudySpec, unit: tuple) -> dict:
    """One run of a study, as its row.

    Parameters
    ----------
    spec : StudySpec
    unit : tuple
        ``(phase, cell, sample_id, label, trial, gains)``: the grid cell's
        index, the sample id, the controller label, the tuning trial (-1 if
        none) and gain overrides (a dict, or None).
    """
    row, sc = unit_scenario(spec, unit)
    if isinstance(sc, BaseException):
        return _finish_row(_failed(row, sc), spec, sc)
    try:
        row.update(_simulate(sc))
    except Exception as exc:  # noqa: BLE001 - a study never loses a row
        _failed(row, exc)
    return _finish_row(row, spec, sc)


def run_units(spec: StudySpec, units: list) -> list[dict]:
    """The rows of several units, in order: those that share a law, dt and horizon run in the lockstep ensemble.

    A row equals :func:`run_unit`'s for the same unit bit for bit (the
    ensemble's arithmetic is the single run's); a unit the ensemble cannot
    take, or one it refuses, runs alone.
    """
    from par4.simulation.ensemble import run_together

    shared: dict = {}
    built = [unit_scenario(spec, u, shared) for u in units]
    rows: list = [None] * len(units)
    for j, r in enumerate(run_together([sc for _, sc in built])):
        if r is not None and not isinstance(r, BaseException):  # a refused sample runs alone, for its words
            row = dict(built[j][0])
            row.update(_run_columns(r, built[j][1]))
            rows[j] = _finish_row(row, spec, built[j][1])
    return [r if r is not None else run_unit(spec, u) for r, u in zip(rows, units)]


def evaluate_units(spec_json: str, units_json: str) -> bytes:
    """Run a chunk of units on a worker; returns their rows in order, pickled (the task every executor runs).

    What goes in and out is opaque to the executor: the spec and the units
    as JSON text, the rows as one pickle (:func:`unpack_rows`).  Dask walks a
    task's list arguments element by element looking for futures, and sends
    a list of dicts as one message frame per dict; two strings and one bytes
    object cost it nothing of the sort (on 2 cores, 4,000 runs: about a
    third less CPU in the process that holds the scheduler and collects the
    rows, CPU the runs need).
    """
    spec = _spec_from_json(spec_json)
    rows = run_units(spec, [tuple(u) for u in json.loads(units_json)])
    return pickle.dumps(rows, protocol=pickle.HIGHEST_PROTOCOL)


class WorkerDied(str):
    """What an executor gives for a task whose worker process died running it (the reason)."""


def died_rows(spec: StudySpec, units: list, why: str) -> list[dict]:
    """The rows of a task whose worker died: each unit's inputs, status ``error`` and the reason."""
    rows = []
    for u in units:
        row, sc = unit_scenario(spec, tuple(u))
        row.update(status="error", message=f"the worker process running it died ({why})", samples=0)
        rows.append(_finish_row(row, spec, sc))
    return rows


def unpack_rows(payload: bytes) -> list[dict]:
    """The rows of a chunk from what :func:`evaluate_units` returned."""
    return pickle.loads(payload)


_SPECS: dict = {}


def _spec_from_json(spec_json: str) -> StudySpec:
    if spec_json not in _SPECS:
        _SPECS.clear()
        _SPECS[spec_json] = parse_study(json.loads(spec_json))
    return _SPECS[spec_json]


# ---- chunks ----------------------------------------------------------------


#: Samples a task gets by default when the workers allow it: the lockstep kernel's chunk (a task's runs of
#: one law step together, and a smaller group vectorises less), and few enough tasks that the scheduler's
#: cost per task (a few ms on Dask) stays far below the task's.
MIN_CHUNK = 64
#: Most samples a task gets by default (progress and Ctrl-C act between tasks).
MAX_CHUNK = 256
#: Tasks each worker gets at least, where the study is large enough (the last ones balance the load).
TASKS_PER_WORKER = 4
#: Fewest samples a task gets: the lockstep ensemble's smallest group.
SMALLEST_CHUNK = 4


def default_chunk(spec: StudySpec, n_items: int, workers: int | None = None) -> int:
    """Samples per task: the spec's ``chunk_size``, else about 64 tasks of 64 to 256 samples.

    With ``workers`` given, a task gets fewer samples (down to
    :data:`SMALLEST_CHUNK`) where that is needed for every worker to get
    about :data:`TASKS_PER_WORKER` tasks: 100 samples on 2 workers are 8
    tasks of 13, 1,000 samples on 32 workers 125 tasks of 8.
    """
    if spec.chunk_size:
        return spec.chunk_size
    size = max(MIN_CHUNK, min(MAX_CHUNK, math.ceil(n_items / 64)))
    if workers:
        size = min(size, max(SMALLEST_CHUNK, math.ceil(n_items / (TASKS_PER_WORKER * workers))))
    return size


def plan_chunks(spec: StudySpec, done: set | None = None, workers: int | None = None) -> list[tuple[str, list]]:
    """The chunks of a grid or ensemble study's runs not yet ``done``: (key, units).

    Chunks are cut from the spec (``chunk_size``, or from the study's size
    and the number of ``workers``: :func:`default_chunk`); ``done`` is a set
    of finished (cell, sample id) pairs, left out.  A chunk's key names its
    first pair, so the chunks of a resumed or grown study never collide with
    the stored ones, whatever the chunk size then and now.
    """
    phase = "grid" if spec.kind == "grid" else "ensemble"
    done = done or set()
    n_cells = len(spec.grid_cells())
    size = default_chunk(spec, n_cells * spec.samples, workers)
    pairs = [(ci, sid) for ci in range(n_cells) for sid in range(spec.samples) if (ci, sid) not in done]
    out = []
    for k in range(0, len(pairs), size):
        part = pairs[k : k + size]
        units = [(phase, ci, sid, label, -1, None) for ci, sid in part for label in spec.controllers]
        out.append((f"{part[0][0]:05d}-{part[0][1]:09d}", units))
    return out


def done_pairs(store: StudyStore, spec: StudySpec) -> set:
    """(cell, sample id) pairs whose runs are all stored."""
    phase = "grid" if spec.kind == "grid" else "ensemble"
    if not store.done(phase):  # a new study: nothing to read (and pandas, 0.2 s to import, not needed)
        return set()
    df = store.read_phase(phase)
    if not len(df):
        return set()
    n = df.groupby(["cell", "sample_id"]).size()
    return {(int(c), int(s)) for (c, s), k in n.items() if k >= len(spec.controllers)}


# ---- executors -------------------------------------------------------------


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), else ``os.cpu_count()``."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _ignore_sigint(parent: int | None = None) -> None:
    """A pool worker's start: Ctrl-C is the parent's to handle, and the worker dies with its parent."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent)


def _resource_tracker_running() -> None:
    """Start multiprocessing's resource tracker now, in this thread, if it is not running.

    Spawning a process starts it on first need, and its start unblocks SIGINT
    (and SIGTERM) in the thread that starts it (``pthread_sigmask(SIG_UNBLOCK)``
    in ``resource_tracker.ensure_running``, Python 3.11): a local cluster's
    event-loop thread, whose spawned workers would then see a Ctrl-C (a
    traceback from each) while :class:`par4.io.sigint_deferred` held it off.  Started
    here, outside that block, the later calls find it running and leave the
    signal mask alone.
    """
    from multiprocessing import resource_tracker

    try:
        resource_tracker.ensure_running()
    except Exception:  # noqa: BLE001 - without it, the workers may only see a Ctrl-C
        pass


def _can_fork() -> bool:
    """Whether this process may fork its workers: the platform forks and no other Python thread runs.

    A thread may hold a lock (numba's compiler lock, a logging handler's, the
    allocator's) at the moment of the fork; the child would inherit it held
    and wait on it for ever, or crash.  With other Python threads about (a
    Dask client's, a test runner's), the workers are spawned instead: slower
    to start, and safe.  The executors fork their workers as they start, so
    the answer still holds then.  Threads a C library starts are not seen:
    every process has OpenBLAS's (numpy starts it at import; OpenBLAS stops
    and restarts it around a fork itself), so counting them would rule out
    forking everywhere; numba's parallel layer, when a parallel kernel has
    run, is not counted either.
    """
    import multiprocessing as mp
    import threading

    return "fork" in mp.get_all_start_methods() and threading.active_count() == 1


def _warm() -> None:
    """Load the compiled kernel in this process (a 2-step run)."""
    from par4.simulation import simulate
    from par4.simulation.scenario import Scenario

    simulate(Scenario(), duration=2e-4)


class _Inline:
    """Runs each task when its result is asked for, in this process."""

    name = "inline"
    workers = 1

    def map_unordered(self, fn, args_list):
        for i, args in enumerate(args_list):
            yield i, fn(*args)

    def cancel(self):
        pass

    def close(self):
        pass


class _Pool:
    """A plain process pool (concurrent.futures), for comparison with Dask."""

    name = "processes"

    def __init__(self, workers):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("fork") if _can_fork() else mp.get_context("spawn")
        if ctx.get_start_method() == "fork":
            _warm()
        self.ex = ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=_ignore_sigint, initargs=(os.getpid(),)
        )
        try:  # start the workers now, while _can_fork's answer holds (forked: all of them; spawned: one)
            self.ex.submit(os.getpid).result()
        except BaseException:
            self.ex.shutdown(wait=False, cancel_futures=True)
            raise
        self.workers = workers
        self.futures = []

    def map_unordered(self, fn, args_list):
        from concurrent.futures import as_completed

        futs = {self.ex.submit(fn, *a): i for i, a in enumerate(args_list)}
        self.futures = list(futs)
        for f in as_completed(futs):
            yield futs[f], f.result()

    def cancel(self):
        """Cancel the tasks of the last map not yet started (the pool keeps running)."""
        for f in self.futures:
            f.cancel()

    def close(self):
        self.cancel()
        self.ex.shutdown(wait=True, cancel_futures=True)


#: Dask settings of the local cluster par4 starts (a cluster given by ``--scheduler`` keeps its own): its
#: processes share the machine's cores with the runs, and nobody looks at this cluster's dashboard, so the
#: dashboard's bookkeeping is sparse.  The workers' statistical profiler (a stack sample every 10 ms) is off;
#: the system monitors (CPU and memory of each process, every 0.5 s; the nannies' memory check, every
#: 0.1 s) and the event loops' health checks (every 20 ms) run every second or few, which leaves the
#: runs more of the cores than Dask's defaults do.  The memory limit is unchanged; a nanny checks it every second
#: instead of every 0.1 s.
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
}


class _Dask:
    """A dask.distributed client: on a local cluster par4 starts and stops, or on ``scheduler``."""

    name = "dask"

    def __init__(self, workers=None, scheduler=None, fork=False):
        from dask.distributed import Client, LocalCluster

        self.cluster = None
        if scheduler:
            _check_greets(scheduler)
            try:
                self.client = Client(scheduler, timeout=30)
            except OSError as exc:
                raise ConfigError(f"--scheduler {scheduler!r}: cannot reach it ({exc})") from None
            except (ValueError, TypeError) as exc:  # dask's parse of the address
                raise ConfigError(
                    f"--scheduler {scheduler!r}: not a scheduler address ({exc}); expected tcp://HOST:PORT"
                ) from None
            except MemoryError:  # what it sent, read as a Dask message, announced exabytes
                raise ConfigError(
                    f"--scheduler {scheduler!r}: not a Dask scheduler (what it sent is not Dask's protocol)"
                ) from None
            try:
                _check_workers(self.client, scheduler)
            except BaseException:
                self.client.close()
                raise
            self.workers = max(1, sum(self.client.nthreads().values()))
        else:
            import dask

            n = workers or available_cores()
            self.workers = n
            # forking is fast (workers inherit the loaded kernel) but safe only from a process whose
            # threads hold no lock a child needs: par4's own command line; spawn elsewhere
            method = "fork" if fork and _can_fork() else "spawn"
            if method == "fork":
                _warm()  # load the compiled kernel once: forked workers inherit it (spawned ones load it each)
            # workers never see Ctrl-C (they inherit it held off while they start): this process stops them
            # in order; a Ctrl-C while the cluster starts stops it, then interrupts the study
            config = {"distributed.worker.multiprocessing-method": method, **LOCAL_CLUSTER_CONFIG}
            if method == "spawn":
                _resource_tracker_running()
            try:
                with dask.config.set(config), sigint_deferred():
                    self.cluster = LocalCluster(
                        n_workers=n,
                        threads_per_worker=1,
                        processes=True,
                        dashboard_address=":0",
                        silence_logs=logging.ERROR,
                    )
            except KeyboardInterrupt:  # held off while the cluster started, raised as the block ended
                if self.cluster is not None:
                    self.cluster.close()
                raise
            except (RuntimeError, OSError, TimeoutError) as exc:
                hint = (
                    '; a script that runs a study must do so under if __name__ == "__main__": (spawned workers '
                    "import it)"
                    if method == "spawn"
                    else ""
                )
                raise ConfigError(f"the local Dask cluster did not start ({type(exc).__name__}: {exc}){hint}") from None
            self.client = Client(self.cluster)
            try:  # the local workers die with this process, whatever kills it (their nannies run in it)
                self.client.run(die_with_parent)
            except Exception:  # noqa: BLE001 - best effort: the cluster works without it
                pass
        self.futures = []

    def map_unordered(self, fn, args_list):
        from concurrent.futures import CancelledError

        from dask.distributed import KilledWorker, as_completed
        from distributed.comm.core import CommClosedError

        if not args_list:
            return
        # one map (one message to the scheduler) rather than a submit per task: 2-3 ms a task less
        futs = self.client.map(fn, *zip(*args_list), pure=False)
        index = {f.key: i for i, f in enumerate(futs)}
        self.futures = futs
        for f in self._completed(futs, as_completed):
            try:
                res = f.result()
            except KilledWorker as exc:  # the task's runs killed each worker that took them (a user's law)
                res = WorkerDied(f"{type(exc).__name__}: {' '.join(str(exc).split())}")
            except (CancelledError, CommClosedError, OSError, TimeoutError) as exc:  # the scheduler has gone
                raise ClusterLost(f"the Dask scheduler stopped answering ({type(exc).__name__}: {exc})") from None
            yield index[f.key], res
            f.release()

    def _completed(self, futs, as_completed):
        """The futures as they finish; :class:`ClusterLost` when the cluster has had no worker for
        :data:`WORKER_WAIT` s (tasks would wait for ever) or its scheduler stops answering."""
        import time

        ac = as_completed(futs)
        left, alone_since, looked = len(futs), None, time.monotonic()
        while left:
            batch = ac.next_batch(block=False)
            if batch:
                left -= len(batch)
                yield from batch
                continue
            now = time.monotonic()
            if now - looked >= WORKER_POLL:  # no task finished for a while: does the cluster still work?
                looked = now
                try:
                    workers = len(self.client.nthreads())
                except Exception as exc:  # noqa: BLE001 - the scheduler's connection is gone
                    raise ClusterLost(f"the Dask scheduler stopped answering ({type(exc).__name__}: {exc})") from None
                if workers:
                    alone_since = None
                elif alone_since is None:
                    alone_since = now
                elif now - alone_since > WORKER_WAIT:
                    raise ClusterLost(f"the Dask cluster has had no worker for {WORKER_WAIT:g} s")
            time.sleep(0.005)

    def cancel(self):
        """Cancel the tasks of the last map not yet finished (the cluster keeps running)."""
        if self.futures:
            self.client.cancel(self.futures)

    def close(self):
        try:
            if self.futures:
                self.client.cancel(self.futures)
            if self.cluster is not None:
                # the local workers' heartbeats race the scheduler's shutdown and log an ERROR with a
                # traceback; quiet them now that no task is left (errors during the study stay visible)
                self.client.run(_quiet_logs)
        except Exception:  # noqa: BLE001 - closing anyway
            pass
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


#: Seconds a ``tcp://`` scheduler has to greet a new connection (:func:`_check_greets`): Dask's client's own
#: connection timeout, so that no scheduler it would reach is refused.
GREETING_TIMEOUT = 30.0
#: Seconds a study waits for a first worker to join a scheduler that has none (:func:`_check_workers`), and
#: for a worker again once a running study's cluster has lost every one (then :class:`ClusterLost`).
WORKER_WAIT = 30.0
#: Seconds between a running study's looks at its cluster's workers while no task finishes.
WORKER_POLL = 1.0


def _check_greets(scheduler: str) -> None:
    """Refuse a ``tcp://`` address where nothing greets a new connection: something, but not a Dask scheduler.

    A Dask scheduler writes its handshake as soon as it accepts a
    connection.  A service that waits for its client to speak first (a web
    server, a Dask dashboard's port) would leave Dask's client waiting on
    it past its own timeout, for ever; this says so within
    :data:`GREETING_TIMEOUT`.  A refused or unreachable address, and other
    protocols (``tls://``, ``inproc://``), are left to Dask's client and its
    own words.
    """
    import socket
    from urllib.parse import urlsplit

    if "://" not in scheduler:  # HOST:PORT is tcp to Dask
        scheduler_url = f"tcp://{scheduler}"
    elif scheduler.startswith("tcp://"):
        scheduler_url = scheduler
    else:
        return
    try:
        parts = urlsplit(scheduler_url)
        host, port = parts.hostname, parts.port
    except ValueError:
        return  # dask's parse of the address names the problem
    if not host or port is None:
        return
    try:
        with socket.create_connection((host, port), timeout=GREETING_TIMEOUT) as sock:
            sock.settimeout(GREETING_TIMEOUT)
            try:
                greeted = bool(sock.recv(1))
            except TimeoutError:
                greeted = False
    except OSError:
        return  # refused, unreachable, timed out: Dask's client retries and reports it
    if not greeted:
        raise ConfigError(
            f"--scheduler {scheduler!r}: not a Dask scheduler (a service answers there but sent nothing in "
            f"{GREETING_TIMEOUT:g} s; a scheduler greets each connection); expected the address a `dask scheduler` "
            "prints, tcp://HOST:PORT (its default port is 8786; 8787 is its dashboard), or tls://HOST:PORT for one "
            "that speaks TLS"
        )


def _quiet_logs() -> None:
    """Log only CRITICAL from dask's loggers in this process (a local worker about to be stopped)."""
    logging.getLogger("distributed").setLevel(logging.CRITICAL)


def _par4_version() -> str:
    from par4 import __version__

    return __version__


def _check_workers(client, scheduler: str) -> None:
    """Refuse a cluster with no worker (after :data:`WORKER_WAIT` s), or whose workers run another par4.

    A study's tasks would wait for ever on a scheduler no worker has joined;
    rows from another par4 would not be this par4's.
    """
    from par4 import __version__

    if not client.nthreads():
        try:
            client.wait_for_workers(1, timeout=WORKER_WAIT)
        except (TimeoutError, OSError):
            raise ConfigError(
                f"--scheduler {scheduler!r}: no worker has joined it (waited {WORKER_WAIT:g} s); start one where "
                f"par4 is installed: dask worker {scheduler}"
            ) from None
    try:
        versions = client.run(_par4_version)
    except Exception as exc:  # noqa: BLE001 - a worker without par4 fails here
        raise ConfigError(
            f"--scheduler {scheduler!r}: the workers cannot run par4 ({type(exc).__name__}: {exc}); "
            "install par4 where they run"
        ) from None
    other = {w: v for w, v in versions.items() if v != __version__}
    if other:
        raise ConfigError(
            f"--scheduler {scheduler!r}: workers run par4 {sorted(set(other.values()))}, this is "
            f"par4 {__version__}; install the same version on every worker"
        )


class LazyExecutor:
    """An executor (:func:`make_executor`'s arguments) started when a study first needs it.

    For a caller that runs several studies on one executor, some of which
    may have nothing left to run (a resumed reproduction): nothing starts,
    and no scheduler is reached, unless a study has runs to do.
    """

    def __init__(self, kind: str = "dask", **options):
        self._kind, self._options = kind, options
        self._ex: Any = None

    def _get(self):
        if self._ex is None:
            self._ex = make_executor(self._kind, **self._options)
        return self._ex

    @property
    def name(self) -> str:
        return self._get().name

    @property
    def workers(self) -> int:
        return self._get().workers

    def map_unordered(self, fn, args_list):
        return self._get().map_unordered(fn, args_list)

    def cancel(self) -> None:
        if self._ex is not None:
            self._ex.cancel()

    def close(self) -> None:
        if self._ex is not None:
            self._ex.close()
            self._ex = None


def make_executor(kind: str = "dask", *, workers: int | None = None, scheduler: str | None = None, fork: bool = False):
    """An executor: ``dask`` (local cluster of ``workers`` processes, or ``scheduler``), ``processes``, ``inline``.

    ``fork`` makes the local Dask cluster fork its workers (fast; only from a
    process without other threads' locks, such as ``par4 study run`` itself).
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"workers = {workers!r}: expected an integer >= 1")
    if kind == "dask":
        return _Dask(workers, scheduler, fork)
    if scheduler:
        raise ConfigError(f"scheduler = {scheduler!r}: only the dask executor takes a scheduler")
    if kind == "processes":
        return _Pool(workers or available_cores())
    if kind == "inline":
        return _Inline()
    raise ConfigError(f"executor = {kind!r}: choose one of {', '.join(EXECUTORS)}")


def run_chunks(
    executor,
    store: StudyStore,
    spec: StudySpec,
    phase: str,
    chunks: list,
    progress=None,
    on_chunk: Callable | None = None,
) -> dict:
    """Run the chunks not yet stored, writing each as it finishes; returns {key: rows} of those run."""
    done = store.done(phase)
    todo = [(k, u) for k, u in chunks if k not in done]
    out: dict = {}
    if not todo:
        return out
    sj = spec.to_json()
    with _InterruptLatch() as latch:
        try:
            for i, payload in executor.map_unordered(evaluate_units, [(sj, json.dumps(u)) for _, u in todo]):
                key = todo[i][0]
                rows = died_rows(spec, todo[i][1], payload) if isinstance(payload, WorkerDied) else unpack_rows(payload)
                store.write_chunk(phase, key, rows)
                out[key] = rows
                if progress is not None:
                    progress.update(r["status"] for r in rows)
                if on_chunk is not None:
                    on_chunk(phase, key, rows)
                latch.check()
        except BaseException:
            # the executor may go on (a caller's, kept for its next study): drop these chunks' tasks from it
            try:
                getattr(executor, "cancel", lambda: None)()
            except Exception:  # noqa: BLE001 - the study's own error is the one to report
                pass
            raise
        latch.check()  # a Ctrl-C during the last chunk still ends the study as interrupted
    return out


class _InterruptLatch:
    """Ctrl-C raises KeyboardInterrupt as usual and is also remembered (main thread only).

    Python swallows an exception raised where it cannot propagate (a garbage
    collector callback, such as distributed's, or a ``__del__``: "Exception
    ignored in ..."); a Ctrl-C that lands there would be lost and the study
    would run to its end.  :meth:`check`, after each stored chunk, raises it
    again.
    """

    def __enter__(self):
        import signal

        self.hit = False
        self.old = None
        self.old_hook = None
        if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # ignored by whoever started us (cmd &): keep it so
            return self
        try:
            self.old = signal.signal(signal.SIGINT, self._handler)
        except ValueError:  # not the main thread: nothing to latch
            self.old = None
            return self
        # Python reports a swallowed exception through sys.unraisablehook ("Exception ignored in ..." and a
        # traceback): a Ctrl-C swallowed there is this latch's to raise again, not a traceback to show
        self.old_hook = sys.unraisablehook
        sys.unraisablehook = self._unraisable
        return self

    def _handler(self, signum, frame):
        self.hit = True
        raise KeyboardInterrupt

    def _unraisable(self, unraisable) -> None:
        if self.hit and unraisable.exc_type is not None and issubclass(unraisable.exc_type, KeyboardInterrupt):
            return  # raised again by check()
        (self.old_hook or sys.__unraisablehook__)(unraisable)

    def check(self) -> None:
        if self.hit:
            raise KeyboardInterrupt

    def __exit__(self, *exc):
        import signal

        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)
        if self.old_hook is not None:
            sys.unraisablehook = self.old_hook
        return False


# ---- the study -------------------------------------------------------------
