"""The result of one closed-loop run, its metrics, and its files."""

from __future__ import annotations

import csv
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from par4.errors import ConfigError
from par4.io import atomic_directory, dumps
from par4.units import label, units_of

__all__ = ["STATUSES", "SimulationResult", "Metrics", "compute_metrics", "improvement"]

#: How a run can end.
STATUSES = ("completed", "diverged", "left_workspace", "singular", "constraint_violated", "plant_error")


#: Rows of a series table formatted per block in :func:`write_csv_rows` (the text of a block is held in memory).
CSV_BLOCK_ROWS = 4096


def write_csv_rows(fh, table: np.ndarray) -> None:
    """Write a 2-D float table as CSV rows (``\\r\\n`` ends, as :func:`csv.writer` writes them), in blocks.

    Each value is ``repr`` of the float, the shortest text that reads back to
    the same number, the text ``csv.writer`` writes for a float; joined in
    blocks of :data:`CSV_BLOCK_ROWS` rows instead of one ``writerow`` each
    (a third less time for a run's 10,001 rows of 37 columns).
    """
    r = float.__repr__
    for start in range(0, table.shape[0], CSV_BLOCK_ROWS):
        rows = np.asarray(table[start : start + CSV_BLOCK_ROWS], dtype=float).tolist()  # ints as floats, too
        fh.write("".join([",".join(map(r, row)) + "\r\n" for row in rows]))


@dataclass
class SimulationResult:
    """Time series of one run, sampled on the integration grid t_k = k dt.

    Shapes: N samples (N = n_steps + 1 for a completed run; fewer when the run
    stopped early: every sample up to the last good state is kept).

    Attributes
    ----------
    t : (N,) [s]
    X, V, A : (N, 3) plate position [m], velocity [m/s], acceleration [m/s^2]
    X_ref, V_ref, A_ref : (N, 3) reference
    error, error_rate : (N, 3) e = X_ref - X, e' = V_ref - V
    tau_cmd : (N, n) torques the controller asked for (eq 18) [N m], n motors
    tau : (N, n) torques applied after saturation, held until the next sample
    q, qd : (N, n) joint angles [rad], rates [rad/s]
    lyapunov, lyapunov_rate : (N,) V(t) of eq (39) and its time derivative
    constraint_violation : (N,) largest loop-closure error [m] (MuJoCo plant),
        or None for the simplified model (closed by construction)
    q_meas : (N, n) the measured joint angles the controller saw [rad] (the
        MuJoCo plant with encoders or noise; held between controller samples,
        so row k's ``tau_cmd`` was computed from row k's ``q_meas``), or None
        where the controller sees the exact state
    status : str, one of :data:`STATUSES`
    message : str, what happened, when and where
    config : dict, the full scenario and par4 version

    With ``simulation.record_every = k`` in ``config`` the series is thinned to
    every k-th sample (and the last) when the result is built, after its
    metrics were computed on every sample (``k = 0`` keeps no series).  The
    engines record every sample and the thinning happens here, so it saves
    the memory of results kept (a batch with ``--series``) and the files, not
    the peak of the run itself.
    """

    t: np.ndarray
    X: np.ndarray
    V: np.ndarray
    A: np.ndarray
    X_ref: np.ndarray
    V_ref: np.ndarray
    A_ref: np.ndarray
    tau_cmd: np.ndarray
    tau: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    lyapunov: np.ndarray
    lyapunov_rate: np.ndarray
    status: str = "completed"
    message: str = ""
    config: dict = field(default_factory=dict)
    constraint_violation: np.ndarray | None = None
    q_meas: np.ndarray | None = None
    #: metrics of the full-resolution run (its loop's, or computed before any thinning)
    full_metrics: Metrics | None = field(default=None, repr=False)
    #: samples the run recorded and its last time, before any thinning
    run_samples: int | None = None
    run_final_time: float | None = None
    #: a stateful controller's state after each sample's update (N, size), with ``simulation.record_state``
    state: np.ndarray | None = None
    #: the names of the state's entries (its layout, ``Controller.state_labels``)
    state_labels: tuple = ()

    SERIES = ("t", "X", "V", "A", "X_ref", "V_ref", "A_ref", "tau_cmd", "tau", "q", "qd", "lyapunov", "lyapunov_rate")

    def __post_init__(self):
        if self.run_samples is None:
            self.run_samples = int(len(self.t))
            self.run_final_time = float(self.t[-1]) if len(self.t) else 0.0
        k = (self.config.get("simulation") or {}).get("record_every", 1) if isinstance(self.config, dict) else 1
        thin = k != 1 and len(self.t) and (self.run_samples == len(self.t))  # not yet thinned
        if thin and self.full_metrics is None:
            self.full_metrics = compute_metrics(self, self.config.get("robot", {}).get("tau_max", 90.0))
        if thin:
            n = len(self.t)
            idx = np.arange(0, n, k) if k else np.zeros(0, dtype=int)
            if k and idx[-1] != n - 1:
                idx = np.append(idx, n - 1)
            for name in self.SERIES:
                setattr(self, name, getattr(self, name)[idx])
            if self.constraint_violation is not None:
                self.constraint_violation = self.constraint_violation[idx]
            if self.state is not None:
                self.state = self.state[idx]
            if self.q_meas is not None:
                self.q_meas = self.q_meas[idx]

    @property
    def error(self) -> np.ndarray:
        return self.X_ref - self.X

    @property
    def error_rate(self) -> np.ndarray:
        return self.V_ref - self.V

    @property
    def success(self) -> bool:
        return self.status == "completed"

    def metrics(self, tau_max: float | None = None) -> Metrics:
        default = self.config.get("robot", {}).get("tau_max", 90.0)
        if tau_max is None:
            tau_max = default
        if self.full_metrics is not None and tau_max == default:
            return self.full_metrics
        return compute_metrics(self, tau_max)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: getattr(self, k) for k in self.SERIES}
        if self.constraint_violation is not None:
            out["constraint_violation"] = self.constraint_violation
        if self.state is not None:
            out["state"] = self.state
        if self.q_meas is not None:
            out["q_meas"] = self.q_meas
        return out

    def summary(self) -> dict:
        """JSON-ready: controller, status, message, metrics and their ``units`` (:mod:`par4.units`)."""
        ctrl = self.config.get("controller", {}).get("name")
        metrics = self.metrics().to_dict()
        return {
            "controller": ctrl,
            "status": self.status,
            "message": self.message,
            "metrics": metrics,
            "samples": int(self.run_samples),  # type: ignore[arg-type]  # set in __post_init__
            "final_time": float(self.run_final_time),  # type: ignore[arg-type]
            "units": units_of([*metrics, "final_time"]),  # par4.units: each metric's unit
        }

    def plot(self, kind: str = "overview", ax=None):
        """A matplotlib figure of the run; see :func:`par4.simulation.plots.plot_result`."""
        from par4.simulation.plots import plot_result

        return plot_result(self, kind, ax=ax)

    def to_pandas(self):
        """The time series as a pandas DataFrame indexed by t; see :func:`par4.simulation.plots.to_pandas`."""
        from par4.simulation.plots import to_pandas

        return to_pandas(self)

    def save(self, directory: str | Path, *, overwrite: bool = False) -> Path:
        """Write ``timeseries.csv``, ``timeseries.npz``, ``metrics.json``, ``config.json`` and ``scenario.toml``.

        The directory is written atomically (:func:`par4.io.atomic_directory`):
        built beside ``directory`` and renamed into place once complete.  An
        existing non-empty directory is refused unless ``overwrite``; so is a
        directory another process is writing.  ``scenario.toml`` re-runs the
        scenario (``par4 simulate --config DIR/scenario.toml``); it is left out
        for a trajectory that is not a registered one.
        """
        with atomic_directory(directory, overwrite=overwrite) as tmp:
            self.write_files(tmp)
        return Path(directory)

    def write_files(self, d: Path) -> None:
        """Write the files of :meth:`save` into an existing directory ``d`` (not atomically)."""
        arrays = self.arrays()
        extra = {
            **({"state_labels": np.array(self.state_labels, dtype=str)} if self.state is not None else {}),
            "status": self.status,
            "message": self.message,
            "config": dumps(self.config),
            "summary": dumps(self.summary()),
        }
        np.savez_compressed(d / "timeseries.npz", **arrays, **extra)  # type: ignore[arg-type]
        cols, data = [], []
        for k, a in arrays.items():
            a2 = a.reshape(a.shape[0], int(np.prod(a.shape[1:])))
            if a2.shape[1] == 1:
                cols.append(k)
            elif k in ("tau_cmd", "tau", "q", "qd", "q_meas"):  # one column per motor
                cols.extend(f"{k}_{i + 1}" for i in range(a2.shape[1]))
            elif k == "state":  # a controller's state: one column per entry, by its label
                labels = list(self.state_labels) or [str(i) for i in range(a2.shape[1])]
                cols.extend(f"state_{lab}" for lab in labels)
            else:
                cols.extend(f"{k}_{s}" for s in "xyz"[: a2.shape[1]])
            data.append(a2)
        table = np.hstack(data) if data else np.empty((0, 0))
        with open(d / "timeseries.csv", "w", newline="") as fh:
            csv.writer(fh).writerow([label(c) for c in cols])  # "X_x [m]": par4.units.strip_unit reads it
            write_csv_rows(fh, table)
        (d / "metrics.json").write_text(dumps(self.summary(), indent=2))
        (d / "config.json").write_text(dumps(self.config, indent=2))
        from par4.simulation.configfile import config_toml

        text = config_toml(self.config)
        if text is not None:
            (d / "scenario.toml").write_text(text)

    @classmethod
    def load(cls, path: str | Path) -> SimulationResult:
        """Read back a result written by :meth:`save` (from its ``timeseries.npz``)."""
        p = Path(path)
        if p.is_dir():
            p = p / "timeseries.npz"
        try:
            return cls._load(p)
        except (ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            # a damaged or foreign file: say which, not NumPy's advice to load pickles
            raise ConfigError(
                f"{str(p)!r}: not a par4 run's series file ({type(exc).__name__}); rewrite it with "
                "par4 simulate --out, or point at another run"
            ) from None

    @classmethod
    def _load(cls, p: Path) -> SimulationResult:
        with np.load(p, allow_pickle=False) as z:
            kw = {k: z[k] for k in cls.SERIES}
            cv = z["constraint_violation"] if "constraint_violation" in z.files else None
            extra: dict = {}
            if "state" in z.files:
                extra["state"] = z["state"]
                extra["state_labels"] = tuple(str(v) for v in z["state_labels"]) if "state_labels" in z.files else ()
            qm = z["q_meas"] if "q_meas" in z.files else None
            if "summary" in z.files:  # the series may be thinned: keep the run's own figures
                summ = json.loads(str(z["summary"]))
                m = {k: (tuple(v) if isinstance(v, list) else v) for k, v in summ["metrics"].items()}
                extra.update(
                    full_metrics=Metrics(**m),  # type: ignore[arg-type]
                    run_samples=summ["samples"],
                    run_final_time=summ["final_time"],
                )
            return cls(
                **kw,
                status=str(z["status"]),
                message=str(z["message"]),
                config=json.loads(str(z["config"])),
                constraint_violation=cv,
                q_meas=qm,
                **extra,
            )


@dataclass(frozen=True)
class Metrics:
    """Tracking and effort figures of one run (errors in m, torques in N m).

    Every figure is None for a run with fewer than two samples (nothing to
    measure); a non-finite figure is written as ``null`` in JSON files.

    rmse : eq (52), all three axes; rmse_xz: x and z only; rmse_axis (3,);
    iae, ise : (3,) integrals of |e| and e^2 over time (trapezoidal) [m s, m^2 s];
    max_abs_error : (3,); peak_torque : max |tau| over motors and time (applied);
    peak_torque_motor, rms_torque_motor : (n,); saturated_fraction : fraction of
    samples where some motor's commanded torque exceeds tau_max.
    """

    rmse: float | None
    rmse_xz: float | None
    rmse_axis: tuple
    iae: tuple
    ise: tuple
    max_abs_error: tuple
    peak_torque: float | None
    peak_torque_motor: tuple
    rms_torque_motor: tuple
    saturated_fraction: float | None

    @classmethod
    def empty(cls, n_motors: int) -> Metrics:
        """The metrics of a run with fewer than two samples (of a robot with ``n_motors`` motors): every
        figure None."""
        return cls(
            None,
            None,
            (None,) * 3,
            (None,) * 3,
            (None,) * 3,
            (None,) * 3,
            None,
            (None,) * n_motors,
            (None,) * n_motors,
            None,
        )

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def _trapz(y, t):
    if len(t) < 2:
        return np.zeros(y.shape[1:])
    return np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)[:, None], axis=0)


def compute_metrics(result: SimulationResult, tau_max: float) -> Metrics:
    """Metrics of a run from its series; a run that stopped early is measured over what it ran.

    A run's own figures are the ones its loop accumulated
    (:func:`par4.simulation.engine.run_metrics`, kept in ``full_metrics``);
    this recomputes them from the recorded series, for another torque limit
    or for a result built by hand.  The two agree to rounding (the sums are
    taken in another order).  Fewer than two samples give :meth:`Metrics.empty`.
    """
    with np.errstate(all="ignore"):  # overflow to inf is reported as null, not a warning
        return _compute_metrics(result, tau_max)


def _motor_count(result: SimulationResult) -> int:
    """Motors of the robot that ran: the torque series' columns, else its configuration's arms, else the
    default robot's."""
    if np.ndim(result.tau) == 2:
        return int(np.shape(result.tau)[1])
    robot = result.config.get("robot") if isinstance(result.config, dict) else None
    if isinstance(robot, dict) and isinstance(robot.get("alpha"), (list, tuple)):
        return len(robot["alpha"])
    from par4.model.robot import Robot

    return Robot().n


def _compute_metrics(result: SimulationResult, tau_max: float) -> Metrics:
    e = result.error
    if len(e) < 2:
        return Metrics.empty(_motor_count(result))
    n = len(e)
    rmse = float(np.sqrt(np.sum(e**2) / n))
    rmse_xz = float(np.sqrt(np.sum(e[:, [0, 2]] ** 2) / n))
    tau = result.tau
    return Metrics(
        rmse=rmse,
        rmse_xz=rmse_xz,
        rmse_axis=tuple(float(v) for v in np.sqrt(np.mean(e**2, axis=0))),
        iae=tuple(float(v) for v in _trapz(np.abs(e), result.t)),
        ise=tuple(float(v) for v in _trapz(e**2, result.t)),
        max_abs_error=tuple(float(v) for v in np.max(np.abs(e), axis=0)),
        peak_torque=float(np.max(np.abs(tau))) if tau.size else 0.0,
        peak_torque_motor=tuple(float(v) for v in np.max(np.abs(tau), axis=0)),
        rms_torque_motor=tuple(float(v) for v in np.sqrt(np.mean(tau**2, axis=0))),
        saturated_fraction=float(np.mean(np.any(np.abs(result.tau_cmd) > tau_max * (1 + 1e-12), axis=1))),
    )


def improvement(baseline: float, better: float) -> float:
    """Percentage reduction as Tables 3-4 compute it: 100 (baseline - better) / baseline."""
    return 100.0 * (baseline - better) / baseline
