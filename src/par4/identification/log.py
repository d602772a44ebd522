"""The log format of identification: time, motor angles and motor torques, from a run or a real robot.

A log is what ``par4 simulate --out DIR`` saves (``DIR``, ``DIR/timeseries.npz``
or ``DIR/timeseries.csv``), or any CSV or Parquet file with the columns

    t            time [s], strictly increasing, uniformly sampled (within 1 %)
    q_1 .. q_n   measured motor angles [rad] (par4's convention: eq 1, arm i's angle from the base plane)
    tau_1 .. tau_n  applied motor torques [N m]

A header may carry units (``q_1 [rad]``); other columns are ignored, except
``q_meas_1 .. q_meas_n``: a par4 run on the MuJoCo plant with encoders or
noise saves the angles its controller saw there, and a log that has them is
read from them (what a real robot's encoders give), not from the plant's
exact ``q_i``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from par4.errors import ConfigError
from par4.trajectories import read_columns

__all__ = ["Log", "LogError", "read_log", "MIN_SAMPLES"]

#: The fewest samples a log may have (before filtering).
MIN_SAMPLES = 200


class LogError(ConfigError):
    """A log that cannot be identified from: the message names the log, the column or row, and what is expected."""


@dataclass(frozen=True)
class Log:
    """One log: t (N,), q (N, n) [rad], tau (N, n) [N m], and where it came from."""

    t: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    source: str

    @property
    def dt(self) -> float:
        """The sampling period [s]."""
        return float((self.t[-1] - self.t[0]) / (self.t.size - 1))


def _columns(path: Path) -> dict[str, np.ndarray]:
    if path.is_dir():
        for name in ("timeseries.npz", "timeseries.csv"):
            if (path / name).is_file():
                return _columns(path / name)
        raise LogError(f"log {str(path)!r}: a directory without timeseries.npz or timeseries.csv")
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                out: dict[str, np.ndarray] = {}
                for k in z.files:
                    a = z[k]
                    if a.dtype.kind not in "fiu":
                        continue
                    if a.ndim == 1:
                        out[k] = a.astype(float)
                    elif a.ndim == 2 and k in ("q", "tau", "q_meas"):
                        for i in range(a.shape[1]):
                            out[f"{k}_{i + 1}"] = a[:, i].astype(float)
                return out
        except (OSError, ValueError) as exc:
            raise LogError(f"log {str(path)!r}: not a readable NPZ file ({exc})") from None
    try:
        return read_columns(path, "log")
    except ConfigError as exc:
        raise LogError(str(exc)) from None


def read_log(path, n: int) -> Log:
    """Read and check a log of an n-motor robot (module docstring: the format).

    Raises
    ------
    LogError
        A missing file or column, fewer than :data:`MIN_SAMPLES` samples, a
        non-finite value, times that do not increase or are not uniform.
    """
    p = Path(path)
    src = str(p)
    if not p.exists():
        raise LogError(f"log {src!r}: no such file or directory")
    cols = _columns(p)
    need = ["t"] + [f"q_{i + 1}" for i in range(n)] + [f"tau_{i + 1}" for i in range(n)]
    missing = [c for c in need if c not in cols]
    if missing:
        raise LogError(
            f"log {src!r}: missing column(s) {', '.join(missing)}; a log has t, q_1..q_{n}, tau_1..tau_{n} "
            f"(found {', '.join(sorted(cols)) or 'none'})"
        )
    t = cols["t"]
    angles = "q_meas" if all(f"q_meas_{i + 1}" in cols for i in range(n)) else "q"  # the encoders' angles, if saved
    q = np.column_stack([cols[f"{angles}_{i + 1}"] for i in range(n)])
    tau = np.column_stack([cols[f"tau_{i + 1}"] for i in range(n)])
    if t.size < MIN_SAMPLES:
        raise LogError(f"log {src!r}: {t.size} samples; expected at least {MIN_SAMPLES}")
    for name, a in (("t", t[:, None]), ("q", q), ("tau", tau)):
        bad = ~np.all(np.isfinite(a), axis=1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise LogError(f"log {src!r}: {name} is not finite at row {row + 1} (t = {t[row]!r}); expected numbers")
    dt = np.diff(t)
    if np.any(dt <= 0):
        row = int(np.flatnonzero(dt <= 0)[0])
        raise LogError(
            f"log {src!r}: time does not increase at row {row + 2} (t = {t[row + 1]:.9g} s after {t[row]:.9g} s)"
        )
    mean = (t[-1] - t[0]) / (t.size - 1)
    if np.abs(dt - mean).max() > 0.01 * mean:
        row = int(np.argmax(np.abs(dt - mean)))
        raise LogError(
            f"log {src!r}: sampling is not uniform (step {dt[row]:.6g} s at row {row + 2}, mean {mean:.6g} s); "
            "expected a constant sampling period within 1 %"
        )
    return Log(t, q, tau, src)
