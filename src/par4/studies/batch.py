"""Batch runs: many scenario variants on all cores, one table of metrics.

>>> from par4.studies.batch import grid, run_batch
>>> from par4.simulation.scenario import Scenario
>>> scenarios = grid(Scenario(), {"controller": ["apd", "anpd"], "controller.kp": [1e4, 2e4]})
>>> table = run_batch(scenarios, workers=2)          # doctest: +SKIP
>>> table.rows[0]["rmse"]                            # doctest: +SKIP

Each run is independent and deterministic, so a batch gives bit-identical
rows whatever the number of workers.  A run that fails, at set-up (an
unreachable start, a bad value) or on the way (divergence, leaving the
workspace), is a row with its status and message: a batch never loses rows.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import multiprocessing as mp
import os
import shutil
import signal
import traceback
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from par4.control import make_controller
from par4.errors import ConfigError
from par4.io import (
    OutputError,
    append_line,
    atomic_directory,
    check_output_dir,
    die_with_parent,
    drop_torn_line,
    dumps,
    install_directory,
    output_lock,
    output_target,
    sigint_deferred,
    temporary_sibling,
    write_atomic,
)
from par4.model.robot import Robot
from par4.simulation.scenario import Scenario, Settings, parse_key
from par4.units import label, units_of

__all__ = ["grid", "apply_change", "run_batch", "BatchResult", "BatchInterrupted", "METRIC_COLUMNS", "metric_columns"]


def metric_columns(n_motors: int) -> tuple[str, ...]:
    """Metric columns of a batch or study row of a robot with ``n_motors`` motors (vectors split per
    axis / motor: ``rmse_x`` ... ``rmse_z``, ``rms_torque_1`` ... ``rms_torque_<n_motors>``)."""
    return (
        "rmse",
        "rmse_xz",
        *(f"{name}_{ax}" for name in ("rmse", "iae", "ise", "max_abs_error") for ax in "xyz"),
        "peak_torque",
        *(f"rms_torque_{i + 1}" for i in range(n_motors)),
        "saturated_fraction",
    )


#: Metric columns of a row of the default robot (:class:`~par4.model.robot.Robot`, the Par4's four motors);
#: :func:`metric_columns` gives those of another motor count.
METRIC_COLUMNS = metric_columns(Robot().n)


def apply_change(sc: Scenario, key: str, value: Any, *, what: str = "grid key") -> Scenario:
    """One variant: ``key`` is ``controller``, ``controller.<gain>``, ``robot.<field>``,
    ``simulation.<setting>`` (or a bare setting name), or ``trajectory.<field>``; ``what`` names the
    key in a refusal (``grid key``, as of ``par4 batch``)."""
    k = parse_key(key, elements=False)
    head, tail = (k.table, k.name) if k.label is None else (None, "")
    if head == "controller" and not tail:
        return replace(sc, controller=make_controller(value))
    if head == "controller":
        ctrl = sc.controller
        gains = {f.name: getattr(ctrl.gains, f.name) for f in fields(ctrl.gains)}
        if tail not in gains:
            raise ConfigError(f"{what} {key!r}: {ctrl.name} has no gain {tail!r}; it has {', '.join(gains)}")
        # by its class: a user's controller need not be registered under its name
        return replace(sc, controller=make_controller(type(ctrl), {**gains, tail: value}))
    if head == "robot":
        known = [f.name for f in fields(Robot)]
        if tail not in known:
            raise ConfigError(f"{what} {key!r}: unknown robot field {tail!r}; accepted: {', '.join(known)}")
        return replace(sc, robot=replace(sc.robot, **{tail: value}))
    if head == "trajectory":
        known = [f.name for f in fields(sc.trajectory)]
        if tail not in known:
            raise ConfigError(
                f"{what} {key!r}: unknown field {tail!r} of trajectory {sc.trajectory.name}; "
                f"accepted: {', '.join(known)}"
            )
        return replace(sc, trajectory=replace(sc.trajectory, **{tail: value}))
    name = tail if head == "simulation" else key
    if name not in {f.name for f in fields(Settings)}:
        raise ConfigError(
            f"{what} {key!r}: unknown; use controller, controller.<gain>, robot.<field>, "
            "trajectory.<field> or simulation.<setting>"
        )
    if name == "start" and value is not None and np.ndim(value) > 0:  # a single number: Settings refuses it
        value = tuple(value)
    return replace(sc, settings=replace(sc.settings, **{name: value}))


def grid(
    base: Scenario, axes: dict[str, Sequence[Any]], *, gains: dict[str, dict] | None = None
) -> list[tuple[dict, Scenario]]:
    """The Cartesian product of ``axes`` applied to ``base``: a list of (changes, scenario).

    ``controller`` is applied first so that gain keys refer to the chosen controller; ``gains``
    (a scenario file's ``[controllers.NAME]`` tables, by name) are the gains each controller of
    that axis starts from.  Invalid combinations are kept as (changes, exception) and become failed rows.
    """
    keys = sorted(axes, key=lambda k: (k != "controller",))
    out = []
    for values in itertools.product(*(axes[k] for k in keys)):
        changes = dict(zip(keys, values))
        sc: Any = base
        try:
            for k, v in changes.items():
                if k == "controller" and gains and isinstance(v, str) and gains.get(v):
                    sc = replace(sc, controller=make_controller(v, gains[v]))
                    continue
                sc = apply_change(sc, k, v)
        except (ValueError, TypeError) as exc:
            sc = exc
        out.append((changes, sc))
    return out


def _row_from_metrics(m) -> dict:
    d = {"rmse": m.rmse, "rmse_xz": m.rmse_xz, "peak_torque": m.peak_torque, "saturated_fraction": m.saturated_fraction}
    for name, vec in (("rmse", m.rmse_axis), ("iae", m.iae), ("ise", m.ise), ("max_abs_error", m.max_abs_error)):
        for ax, v in zip("xyz", vec):
            d[f"{name}_{ax}"] = v
    for i, v in enumerate(m.rms_torque_motor):
        d[f"rms_torque_{i + 1}"] = v
    return d


def _run_one(item) -> tuple[dict, Any]:
    """One row (JSON-exact: what is written is what is kept) and, with ``keep``, the result.

    The metrics are the ones the run's loop accumulated
    (:func:`~par4.simulation.engine.run_metrics`), as ``par4 simulate``
    reports them, so a row equals the single run bit for bit with or without
    series, alone or in the lockstep ensemble (:func:`_run_items`).  With
    ``series_dir`` the result is saved there by the worker and not sent back.
    """
    index, changes, sc, keep, series_dir = item
    row: dict[str, Any] = {"index": index, **{k: _cell(v) for k, v in changes.items()}}
    res = None
    if isinstance(sc, Exception):
        row.update(status="refused", message=f"{type(sc).__name__}: {sc}")
        return _exact(row), None
    try:
        from par4.simulation import simulate

        res = simulate(sc)
        row.update(
            status=res.status, message=res.message, samples=res.summary()["samples"], **_row_from_metrics(res.metrics())
        )
        if keep and series_dir is not None:
            res.save(Path(series_dir) / f"run_{index:05d}", overwrite=True)
            res = None
    except Exception as exc:  # noqa: BLE001 - a batch never loses a row
        _failed(row, exc)
        res = None
    return _exact(row), (res if keep else None)


def _failed(row: dict, exc: BaseException) -> None:
    """The status and message of a run that raised."""
    if isinstance(exc, (ValueError, RuntimeError, ArithmeticError)):
        row.update(status="refused" if isinstance(exc, ValueError) else "error", message=f"{type(exc).__name__}: {exc}")
    elif isinstance(exc, MemoryError):
        row.update(
            status="error",
            message="MemoryError: the run did not fit in memory; lower simulation.memory_budget or shorten the run",
        )
    else:
        tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__, limit=2))
        row.update(status="error", message=f"{type(exc).__name__}: {exc} ({tb})")


def _run_items(items) -> list[tuple[dict, Any]]:
    """Rows of several items, in order: those without series in the lockstep ensemble, the rest one by one."""
    from par4.simulation.engine import run_metrics
    from par4.simulation.ensemble import run_together

    out: list = [None] * len(items)
    runs = run_together([None if it[3] else it[2] for it in items])  # items that keep series run alone
    for j, r in enumerate(runs):
        if r is None:
            continue
        index, changes, sc = items[j][:3]
        row: dict[str, Any] = {"index": index, **{k: _cell(v) for k, v in changes.items()}}
        if isinstance(r, BaseException):
            _failed(row, r)
        else:
            metrics = _row_from_metrics(run_metrics(r, sc.robot.n))
            row.update(status=r.status, message=r.message, samples=int(r.samples), **metrics)
        out[j] = (_exact(row), None)
    return [o if o is not None else _run_one(it) for o, it in zip(out, items)]


def _exact(row: dict) -> dict:
    """The row as it reads back from its JSON line (NaN and inf become None)."""
    return json.loads(dumps(row))


def _cell(v):
    if isinstance(v, (tuple, list, np.ndarray)):
        return json.dumps([float(a) for a in v])
    return v


def _chunk(items, size):
    for i in range(0, len(items), size):
        yield items[i : i + size]


def _run_chunk(chunk):
    return _run_items(chunk)


def _worker_init(parent: int | None = None):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and ends the workers
    die_with_parent(parent)  # and a parent killed outright (SIGKILL) takes them with it
    _warm()


def _warm():
    from par4.simulation import simulate

    simulate(Scenario(), duration=2e-4)


@dataclass
class BatchResult:
    """One row per run, in input order: its changes, status, message and metrics.

    ``results`` holds the :class:`~par4.simulation.results.SimulationResult` of each run
    when the batch was run with ``keep_series=True`` (None for failed runs).
    """

    rows: list[dict]
    results: list | None = None
    base_config: dict = field(default_factory=dict)

    @property
    def columns(self) -> list[str]:
        cols: list[str] = []
        for r in self.rows:
            for k in r:
                if k not in cols:
                    cols.append(k)
        return cols

    def column(self, name: str) -> np.ndarray:
        return np.array(
            [r.get(name, np.nan) for r in self.rows], dtype=object if name in ("status", "message") else float
        )

    def csv_text(self) -> str:
        """The table as CSV text (floats with ``repr``: they read back exactly; None is empty); a header
        ``name [unit]`` where the column has a unit (:mod:`par4.units`)."""
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.columns, lineterminator="\n")
        w.writerow({c: label(c) for c in self.columns})  # "rmse [m]" (par4.units; strip_unit reads it back)
        for r in self.rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
        return buf.getvalue()

    def to_csv(self, path: str | Path) -> None:
        write_atomic(path, self.csv_text())

    def json_text(self, complete: bool = True, total: int | None = None) -> str:
        from par4 import __version__

        return dumps(
            {
                "par4_version": __version__,
                "complete": complete,
                "runs": len(self.rows) if total is None else total,
                "base": self.base_config,
                "rows": self.rows,
                "units": units_of(self.columns),
            },
            indent=1,
        )

    def statuses(self) -> dict[str, int]:
        """How many rows ended with each status."""
        out: dict[str, int] = {}
        for r in self.rows:
            out[r["status"]] = out.get(r["status"], 0) + 1
        return out

    def save(self, directory: str | Path, *, overwrite: bool = False) -> Path:
        """``batch.csv``, ``batch.json`` (rows and base configuration), and ``series/run_<i>/``.

        Written atomically (:func:`par4.io.atomic_directory`); a non-empty
        directory is refused unless ``overwrite``.
        """
        with atomic_directory(directory, overwrite=overwrite) as d:
            (d / "batch.csv").write_text(self.csv_text())
            (d / "batch.json").write_text(self.json_text())
            if self.results:
                for r, res in zip(self.rows, self.results):
                    if res is not None:
                        res.save(d / "series" / f"run_{r['index']:05d}")
        return Path(directory)


class BatchInterrupted(KeyboardInterrupt):
    """Ctrl-C during a batch: the rows that finished are kept (saved when the batch has a directory)."""

    def __init__(self, done: int, total: int, out: str | Path | None):
        self.done, self.total, self.out = done, total, out
        where = f"saved to {out} (finish with --resume)" if out is not None else "done (none saved: no --out)"
        super().__init__(f"{done} of {total} runs {where}")


_ROWS = "rows.jsonl"


def _fingerprint(items, base_config) -> str:
    """What identifies a batch: its base configuration and every run's changes."""
    return dumps({"base": base_config, "runs": [[i, {k: _cell(v) for k, v in ch.items()}] for i, ch, *_ in items]})


def _read_rows(path: Path) -> dict[int, dict]:
    """The complete rows of a rows file (a last line without its newline was cut off: dropped)."""
    rows: dict[int, dict] = {}
    if not path.exists():
        return rows
    text = path.read_text()
    for line in text.split("\n")[:-1]:
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        rows[int(r["index"])] = r
    return rows


class _BatchDir:
    """The output directory of a batch as it runs: rows appended as they finish, the table at the end."""

    def __init__(self, out, items, base_config, *, overwrite, resume, axes=None):
        self.axes = axes
        self.out = Path(out)
        self.items, self.base_config = items, base_config
        self.overwrite, self.resume = overwrite, resume
        self.fp = _fingerprint(items, base_config)

    def open(self) -> dict[int, dict]:
        """Create the directory (atomically) or, resuming, read the rows already there."""
        out = self.out
        if self.resume and out.is_dir() and any(out.iterdir()):
            fp = out / "fingerprint.json"
            if not fp.exists():
                raise OutputError(
                    f"--out {str(out)!r}: not a par4 batch directory (no fingerprint.json); cannot --resume it"
                )
            if fp.read_text() != self.fp:
                again = (
                    "--resume and --overwrite: choose one (--overwrite starts the batch again)"
                    if self.overwrite
                    else "--resume needs the same command (or use --overwrite to start again)"
                )
                raise OutputError(
                    f"--out {str(out)!r}: the batch saved there has another base scenario or grid; {again}"
                )
            drop_torn_line(out / _ROWS)  # a row cut short (a full disk): its run runs again
            return _read_rows(out / _ROWS)
        check_output_dir(out, overwrite=self.overwrite)
        from par4.simulation.configfile import config_toml

        tmp = temporary_sibling(out)
        try:
            (tmp / "fingerprint.json").write_text(self.fp)
            (tmp / _ROWS).write_text("")
            text = config_toml(self.base_config, grid=self.axes)
            if text is not None:
                (tmp / "scenario.toml").write_text(text.replace("par4 simulate", "par4 batch"))
            empty = BatchResult([], base_config=self.base_config)
            (tmp / "batch.json").write_text(empty.json_text(False, len(self.items)))
            install_directory(tmp, out)
        except BaseException:  # Ctrl-C or an error here leaves nothing behind
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return {}

    def append(self, row: dict) -> None:
        try:
            append_line(self.out / _ROWS, dumps(row))
        except OSError as exc:
            raise OutputError(
                f"--out {str(self.out)!r}: cannot save a row to {str(self.out / _ROWS)!r} "
                f"({exc.strerror or exc}); the rows saved before it are kept: free the space or make it "
                "writable and run the same command with --resume"
            ) from None

    def finish(self, result: BatchResult, complete: bool) -> None:
        for name, text in (
            ("batch.csv", result.csv_text()),
            ("batch.json", result.json_text(complete, len(self.items))),
        ):
            try:
                write_atomic(self.out / name, text)
            except OSError as exc:
                raise OutputError(
                    f"--out {str(self.out)!r}: cannot write {str(self.out / name)!r} ({exc.strerror or exc}); "
                    f"the rows are kept in {_ROWS}: free the space or make it writable and run the same command "
                    "with --resume"
                ) from None


def _run_pool(todo, workers, size, on_done):
    """Run ``todo`` on ``workers`` processes, calling ``on_done(row, result)`` as runs finish.

    Workers ignore SIGINT; on Ctrl-C (or any error) the parent kills them and
    ignores further Ctrl-C until they are gone, so no worker outlives it.
    """
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    _warm()  # compile or load once, before forking, so that workers inherit it
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # forked workers inherit "ignore"
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),))
    try:
        pending = {ex.submit(_run_chunk, c): c for c in _chunk(todo, size)}
    finally:
        signal.signal(signal.SIGINT, old)
    try:
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                chunk = pending.pop(f)
                try:
                    out = f.result()
                except BrokenProcessPool:
                    out = [
                        (
                            _exact(
                                {
                                    "index": it[0],
                                    **{k: _cell(v) for k, v in it[1].items()},
                                    "status": "error",
                                    "message": "a worker process died (killed, perhaps for memory)",
                                }
                            ),
                            None,
                        )
                        for it in chunk
                    ]
                for row, res in out:
                    on_done(row, res)
        ex.shutdown(wait=True)
    except BaseException:
        prev = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            procs = list(getattr(ex, "_processes", {}).values())
            for p in procs:
                p.terminate()
            ex.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.join(timeout=2)
                if p.is_alive():
                    p.kill()
                    p.join(timeout=1)
        finally:
            signal.signal(signal.SIGINT, prev)
        raise


def run_batch(
    scenarios: Iterable[Scenario] | Iterable[tuple[dict, Any]],
    *,
    workers: int | None = None,
    keep_series: bool = False,
    chunk_size: int | None = None,
    base: Scenario | None = None,
    out: str | Path | None = None,
    overwrite: bool = False,
    resume: bool = False,
    axes: dict | None = None,
) -> BatchResult:
    """Run many scenarios, on ``workers`` processes (default: all cores).

    Parameters
    ----------
    scenarios : iterable of Scenario, or of (changes, Scenario) pairs from :func:`grid`
    workers : int, optional
        Number of processes; 1 runs in this process.
    keep_series : bool
        Keep every run's time series (memory: about 3 MB per 10,000-step run;
        with ``out`` they are saved in ``out/series/`` by the workers instead).
    chunk_size : int, optional
        Runs sent to a worker at a time, run together in the lockstep ensemble
        when they keep no series (default: up to 64, fewer for small batches).
    out : str or Path, optional
        Directory of the batch.  Each row is appended to ``rows.jsonl`` as its
        run finishes (a complete line or none); ``batch.csv`` and
        ``batch.json`` are written at the end, or when interrupted.
    overwrite : bool
        Replace a non-empty ``out`` (refused otherwise).
    resume : bool
        ``out`` holds the same batch, interrupted: run only the rows it lacks.
        The final table is bit for bit the one of an uninterrupted batch.
    axes : dict, optional
        The grid, written with ``base`` as ``out/scenario.toml`` (``par4 batch --config`` re-runs it).

    Raises
    ------
    BatchInterrupted
        On Ctrl-C (a ``KeyboardInterrupt``), once the workers are gone and the
        finished rows saved.
    """
    items = []
    series_dir = str(Path(out) / "series") if (out is not None and keep_series) else None
    for i, s in enumerate(scenarios):
        changes, sc = s if isinstance(s, tuple) else ({}, s)
        items.append((i, changes, sc, keep_series, series_dir))
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers = {workers!r}: expected an integer >= 1")
    base_config = (base or Scenario()).to_dict()
    done: dict[int, dict] = {}
    kept: dict[int, Any] = {}
    if out is not None:
        out = output_target(out)  # a link to a directory: the batch is written there, the link kept
    ctx = output_lock(out) if out is not None else contextlib.nullcontext()
    with ctx:
        bdir = None
        if out is not None:
            bdir = _BatchDir(out, items, base_config, overwrite=overwrite, resume=resume, axes=axes)
            done = bdir.open()

        def on_done(row, res):
            # Ctrl-C is held off while a row is saved and counted: both happen or neither
            with sigint_deferred():
                if bdir is not None:
                    bdir.append(row)
                done[row["index"]] = row
                kept[row["index"]] = res

        def result() -> BatchResult:
            order = sorted(done)
            return BatchResult(
                rows=[done[i] for i in order],
                results=[kept.get(i) for i in order] if keep_series and out is None else None,
                base_config=base_config,
            )

        todo = [it for it in items if it[0] not in done]
        try:
            n_workers = min(workers, max(len(todo), 1))
            # runs without series go to the lockstep ensemble a chunk at a time; rows are saved per chunk
            size = chunk_size or max(1, min(64, len(todo) // (4 * n_workers)))
            if n_workers == 1:
                for part in _chunk(todo, size):
                    for row, res in _run_items(part):
                        on_done(row, res)
            else:
                _run_pool(todo, n_workers, size, on_done)
        except KeyboardInterrupt:
            prev = signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                if bdir is not None:
                    # the file is what was saved: a row appended just before Ctrl-C counts too
                    done.update(_read_rows(bdir.out / _ROWS))
                    bdir.finish(result(), complete=False)
            finally:
                signal.signal(signal.SIGINT, prev)
            raise BatchInterrupted(len(done), len(items), out) from None
        res = result()
        if bdir is not None:
            bdir.finish(res, complete=True)
    return res
