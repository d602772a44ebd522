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

import csv
import itertools
import json
import multiprocessing as mp
import os
import traceback
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from par4.control import make_controller
from par4.errors import ConfigError
from par4.model.robot import Robot
from par4.simulation.scenario import Scenario, Settings

__all__ = ["grid", "apply_change", "run_batch", "BatchResult", "METRIC_COLUMNS"]

#: Metric columns of a batch row (vectors are split per axis / motor).
METRIC_COLUMNS = ("rmse", "rmse_xz", "rmse_x", "rmse_y", "rmse_z", "iae_x", "iae_y", "iae_z", "ise_x", "ise_y",
                  "ise_z", "max_abs_error_x", "max_abs_error_y", "max_abs_error_z", "peak_torque",
                  "rms_torque_1", "rms_torque_2", "rms_torque_3", "rms_torque_4", "saturated_fraction")


def apply_change(sc: Scenario, key: str, value: Any) -> Scenario:
    """One variant: ``key`` is ``controller``, ``controller.<gain>``, ``robot.<field>``,
    ``simulation.<setting>`` (or a bare setting name), or ``trajectory.<field>``."""
    head, _, tail = key.partition(".")
    if head == "controller" and not tail:
        return replace(sc, controller=make_controller(value))
    if head == "controller":
        ctrl = sc.controller
        gains = {f.name: getattr(ctrl.gains, f.name) for f in fields(ctrl.gains)}
        if tail not in gains:
            raise ConfigError(f"grid key {key!r}: {ctrl.name} has no gain {tail!r}; it has {', '.join(gains)}")
        return replace(sc, controller=make_controller(ctrl.name, {**gains, tail: value}))
    if head == "robot":
        if tail not in {f.name for f in fields(Robot)}:
            raise ConfigError(f"grid key {key!r}: unknown robot field {tail!r}")
        return replace(sc, robot=replace(sc.robot, **{tail: value}))
    if head == "trajectory":
        if tail not in {f.name for f in fields(sc.trajectory)}:
            raise ConfigError(f"grid key {key!r}: unknown field {tail!r} of trajectory {sc.trajectory.name}")
        return replace(sc, trajectory=replace(sc.trajectory, **{tail: value}))
    name = tail if head == "simulation" else key
    if name not in {f.name for f in fields(Settings)}:
        raise ConfigError(
            f"grid key {key!r}: unknown; use controller, controller.<gain>, robot.<field>, "
            "trajectory.<field> or simulation.<setting>"
        )
    if name == "start" and value is not None:
        value = tuple(value)
    return replace(sc, settings=replace(sc.settings, **{name: value}))


def grid(base: Scenario, axes: dict[str, Sequence[Any]]) -> list[tuple[dict, Scenario]]:
    """The Cartesian product of ``axes`` applied to ``base``: a list of (changes, scenario).

    ``controller`` is applied first so that gain keys refer to the chosen controller.
    Invalid combinations are kept as (changes, exception) and become failed rows.
    """
    keys = sorted(axes, key=lambda k: (k != "controller", ))
    out = []
    for values in itertools.product(*(axes[k] for k in keys)):
        changes = dict(zip(keys, values))
        sc: Any = base
        try:
            for k, v in changes.items():
                sc = apply_change(sc, k, v)
        except (ValueError, TypeError) as exc:
            sc = exc
        out.append((changes, sc))
    return out


def _row_from_metrics(m) -> dict:
    d = {"rmse": m.rmse, "rmse_xz": m.rmse_xz, "peak_torque": m.peak_torque,
         "saturated_fraction": m.saturated_fraction}
    for name, vec in (("rmse", m.rmse_axis), ("iae", m.iae), ("ise", m.ise), ("max_abs_error", m.max_abs_error)):
        for ax, v in zip("xyz", vec):
            d[f"{name}_{ax}"] = v
    for i, v in enumerate(m.rms_torque_motor):
        d[f"rms_torque_{i + 1}"] = v
    return d


def _run_one(item) -> tuple[dict, Any]:
    index, changes, sc, keep = item
    row: dict[str, Any] = {"index": index, **{k: _cell(v) for k, v in changes.items()}}
    if isinstance(sc, Exception):
        row.update(status="refused", message=f"{type(sc).__name__}: {sc}")
        return row, None
    try:
        s = sc.settings
        if s.engine == "compiled" and s.method == "rk4" and s.plant == "model" and not keep:
            # fast path: the kernel's own metrics, no result object
            from par4.simulation.engine import kernel_metrics, run_arrays

            r = run_arrays(sc)
            row.update(status=r.status, message=r.message, samples=r.samples,
                       **_row_from_metrics(kernel_metrics(r.metrics, r.samples)))
            return row, None
        from par4.simulation import simulate

        res = simulate(sc)
        row.update(status=res.status, message=res.message, samples=len(res.t), **_row_from_metrics(res.metrics()))
        return row, (res if keep else None)
    except (ValueError, RuntimeError, ArithmeticError) as exc:
        row.update(status="refused" if isinstance(exc, ValueError) else "error",
                   message=f"{type(exc).__name__}: {exc}")
        return row, None
    except Exception as exc:  # noqa: BLE001 - a batch never loses a row
        row.update(status="error", message=f"{type(exc).__name__}: {exc} ({traceback.format_exc(limit=2)})")
        return row, None


def _cell(v):
    if isinstance(v, (tuple, list, np.ndarray)):
        return json.dumps([float(a) for a in v])
    return v


def _chunk(items, size):
    for i in range(0, len(items), size):
        yield items[i : i + size]


def _run_chunk(chunk):
    return [_run_one(it) for it in chunk]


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
        return np.array([r.get(name, np.nan) for r in self.rows], dtype=object if name in ("status", "message") else float)

    def to_csv(self, path: str | Path) -> None:
        cols = self.columns
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            for r in self.rows:
                w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})

    def save(self, directory: str | Path) -> Path:
        """``batch.csv``, ``batch.json`` (rows and base configuration), and ``series/run_<i>.npz``."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.to_csv(d / "batch.csv")
        from par4 import __version__

        (d / "batch.json").write_text(json.dumps({"par4_version": __version__, "base": self.base_config,
                                                  "rows": self.rows}, indent=1))
        if self.results:
            for r, res in zip(self.rows, self.results):
                if res is not None:
                    res.save(d / "series" / f"run_{r['index']:05d}")
        return d


def run_batch(
    scenarios: Iterable[Scenario] | Iterable[tuple[dict, Any]],
    *,
    workers: int | None = None,
    keep_series: bool = False,
    chunk_size: int | None = None,
    base: Scenario | None = None,
) -> BatchResult:
    """Run many scenarios, on ``workers`` processes (default: all cores).

    Parameters
    ----------
    scenarios : iterable of Scenario, or of (changes, Scenario) pairs from :func:`grid`
    workers : int, optional
        Number of processes; 1 runs in this process.
    keep_series : bool
        Keep every run's time series (memory: about 3 MB per 10,000-step run).
    chunk_size : int, optional
        Runs sent to a worker at a time (default: enough for about 4 chunks per worker).
    """
    items = []
    for i, s in enumerate(scenarios):
        changes, sc = s if isinstance(s, tuple) else ({}, s)
        items.append((i, changes, sc, keep_series))
    if workers is None:
        workers = os.cpu_count() or 1
    if workers < 1:
        raise ConfigError(f"workers = {workers!r}: expected an integer >= 1")
    workers = min(workers, max(len(items), 1))
    done: dict[int, tuple] = {}
    if not keep_series:
        # samples that share a law, dt and horizon on the compiled model: the ensemble kernel, `workers` threads
        from par4.simulation.engine import kernel_metrics
        from par4.simulation.ensemble import ensemble_key, run_ensemble

        eligible = [it for it in items if isinstance(it[2], Scenario) and ensemble_key(it[2]) is not None]
        for (index, changes, _, _), r in zip(eligible, run_ensemble([it[2] for it in eligible], threads=workers)):
            row: dict[str, Any] = {"index": index, **{k: _cell(v) for k, v in changes.items()}}
            if isinstance(r, Exception):
                row.update(status="refused" if isinstance(r, ValueError) else "error",
                           message=f"{type(r).__name__}: {r}")
            else:
                row.update(status=r.status, message=r.message, samples=r.samples,
                           **_row_from_metrics(kernel_metrics(r.metrics, r.samples)))
            done[index] = (row, None)
    rest = [it for it in items if it[0] not in done]
    workers = min(workers, max(len(rest), 1))
    if workers == 1 or not rest:
        out = [_run_one(it) for it in rest]
    else:
        _warm()  # compile or load once, before forking, so that workers inherit it
        size = chunk_size or max(1, len(rest) // (4 * workers))
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_warm) as ex:
            out = [r for chunk in ex.map(_run_chunk, _chunk(rest, size)) for r in chunk]
    out = sorted([*done.values(), *out], key=lambda r: r[0]["index"])
    rows = [r for r, _ in out]
    results = [res for _, res in out] if keep_series else None
    return BatchResult(rows=rows, results=results, base_config=(base or Scenario()).to_dict())
