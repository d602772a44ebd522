"""Reference trajectories of the plate.

A trajectory is a frozen dataclass with ``evaluate(t) -> (X, V, A)``; t may be
a scalar or an array of shape (N,), giving arrays of shape (3,) or (N, 3)
[m, m/s, m/s^2].  Any object with that method can be simulated (see
:class:`Custom` for one built from three functions).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

from par4.errors import ConfigError, check_number

__all__ = [
    "Sinusoid",
    "Circle",
    "PointToPoint",
    "PickAndPlace",
    "Custom",
    "FileTrajectory",
    "read_columns",
    "TRAJECTORIES",
    "make_trajectory",
    "quintic",
]


def _finite(name, value):
    return check_number(f"trajectory.{name}", value)


def _point(name, value):
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"trajectory.{name} = {value!r}: expected 3 finite numbers (x, y, z) [m]")
    return tuple(float(a) for a in arr)


def _positive(name, value):
    return check_number(f"trajectory.{name}", value, positive=True)


class _Trajectory:
    """A built-in trajectory: :meth:`evaluate_into` writes X, X', X'' into arrays the caller owns.

    :meth:`evaluate` returns them as three new arrays; the simulation writes
    them straight into the columns of its reference table (one pass, no
    stacking), through the same code.
    """

    name: ClassVar[str] = ""

    def evaluate(self, t):
        """(X, X', X'') at times t: three arrays of shape t.shape + (3,) [m, m/s, m/s^2]."""
        t = np.asarray(t, dtype=float)
        X, V, A = (np.empty(np.shape(t) + (3,)) for _ in range(3))
        self.evaluate_into(t, X, V, A)
        return X, V, A

    def evaluate_into(self, t, X, V, A) -> None:  # each trajectory writes its own
        raise NotImplementedError(f"{type(self).__name__} has no evaluate_into")

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"name": self.name}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            d[f.name] = list(v) if isinstance(v, tuple) else v
        return d


@dataclass(frozen=True)
class Sinusoid(_Trajectory):
    """The paper's reference, eq (51): x = x_c + a sin(2 pi f t + phase), y, z fixed.

    Defaults: a = 0.15 m, f = 3 Hz (6 pi rad/s), phase = 3 pi / 2, centre
    (0, 0, -0.53) m, so the plate starts at rest at x = -0.15 m.
    """

    amplitude: float = 0.15
    frequency: float = 3.0
    phase: float = 1.5 * math.pi
    centre: tuple = (0.0, 0.0, -0.53)
    name: ClassVar[str] = "sinusoid"

    def __post_init__(self):
        object.__setattr__(self, "amplitude", _finite("amplitude", self.amplitude))
        object.__setattr__(self, "frequency", _positive("frequency", self.frequency))
        object.__setattr__(self, "phase", _finite("phase", self.phase))
        object.__setattr__(self, "centre", _point("centre", self.centre))

    def evaluate_into(self, t, X, V, A) -> None:
        t = np.asarray(t, dtype=float)
        w = 2 * math.pi * self.frequency
        th = w * t + self.phase
        cx, cy, cz = self.centre
        a = self.amplitude
        sin = np.sin(th)  # once, for X and A
        X[..., 0] = cx + a * sin
        X[..., 1] = cy + 0.0  # + 0.0: a centre of -0.0 gives +0.0, as it always has
        X[..., 2] = cz + 0.0
        V[..., 0] = a * w * np.cos(th)
        V[..., 1:] = 0.0
        A[..., 0] = -a * w * w * sin
        A[..., 1:] = 0.0


@dataclass(frozen=True)
class Circle(_Trajectory):
    """A horizontal circle at constant speed: radius r, frequency f, centre c.

    Defaults: r = 0.1 m, f = 2 Hz (1.26 m/s, 15.8 m/s^2), centre (0, 0, -0.55).
    """

    radius: float = 0.1
    frequency: float = 2.0
    centre: tuple = (0.0, 0.0, -0.55)
    name: ClassVar[str] = "circle"

    def __post_init__(self):
        object.__setattr__(self, "radius", _positive("radius", self.radius))
        object.__setattr__(self, "frequency", _positive("frequency", self.frequency))
        object.__setattr__(self, "centre", _point("centre", self.centre))

    def evaluate_into(self, t, X, V, A) -> None:
        t = np.asarray(t, dtype=float)
        w = 2 * math.pi * self.frequency
        r = self.radius
        cx, cy, cz = self.centre
        c, s = np.cos(w * t), np.sin(w * t)
        X[..., 0] = cx + r * c
        X[..., 1] = cy + r * s
        X[..., 2] = cz + 0.0
        V[..., 0] = -r * w * s
        V[..., 1] = r * w * c
        V[..., 2] = 0.0
        A[..., 0] = -r * w * w * c
        A[..., 1] = -r * w * w * s
        A[..., 2] = 0.0


def quintic(tau):
    """Minimum-jerk profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on [0, 1], clamped.

    Returns s, ds/dtau, d2s/dtau2 (zero velocity and acceleration at both ends).
    """
    tau = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    ds = 30 * tau**2 * (1 - tau) ** 2
    dds = 60 * tau * (1 - tau) * (1 - 2 * tau)
    return s, ds, dds


@dataclass(frozen=True)
class PointToPoint(_Trajectory):
    """A quintic (minimum-jerk) move from ``start`` to ``end`` in ``move_time``, then hold."""

    start: tuple = (-0.15, 0.0, -0.55)
    end: tuple = (0.15, 0.05, -0.6)
    move_time: float = 0.3
    t0: float = 0.0
    name: ClassVar[str] = "p2p"

    def __post_init__(self):
        object.__setattr__(self, "start", _point("start", self.start))
        object.__setattr__(self, "end", _point("end", self.end))
        object.__setattr__(self, "move_time", _positive("move_time", self.move_time))
        object.__setattr__(self, "t0", _finite("t0", self.t0))

    def evaluate_into(self, t, X, V, A) -> None:
        t = np.asarray(t, dtype=float)
        T = self.move_time
        s, ds, dds = quintic((t - self.t0) / T)
        a, b = np.array(self.start), np.array(self.end)
        D = b - a
        X[...] = a + s[..., None] * D
        V[...] = (ds / T)[..., None] * D
        A[...] = (dds / T**2)[..., None] * D


@dataclass(frozen=True)
class PickAndPlace(_Trajectory):
    """The standard pick-and-place cycle: up ``lift``, across ``span``, down ``lift``, and back.

    Each of the six segments is a quintic (minimum-jerk) move with its own
    duration; the plate stops at each corner.  Defaults: 25 mm up, 305 mm
    across (along x), 25 mm down, centred on (0, 0, -0.58) m, 0.1 s vertical
    and 0.3 s horizontal segments: one cycle is 1 s, and the cycle repeats.
    """

    lift: float = 0.025
    span: float = 0.305
    centre: tuple = (0.0, 0.0, -0.58)
    vertical_time: float = 0.1
    horizontal_time: float = 0.3
    name: ClassVar[str] = "pick_and_place"

    def __post_init__(self):
        object.__setattr__(self, "lift", _positive("lift", self.lift))
        object.__setattr__(self, "span", _positive("span", self.span))
        object.__setattr__(self, "centre", _point("centre", self.centre))
        object.__setattr__(self, "vertical_time", _positive("vertical_time", self.vertical_time))
        object.__setattr__(self, "horizontal_time", _positive("horizontal_time", self.horizontal_time))

    def _corners(self):
        c = np.array(self.centre)
        h = np.array([self.span / 2, 0, 0])
        up = np.array([0, 0, self.lift])
        pts = [c - h, c - h + up, c + h + up, c + h, c + h + up, c - h + up, c - h]
        tv, th = self.vertical_time, self.horizontal_time
        durations = [tv, th, tv, tv, th, tv]
        return np.array(pts), np.array(durations)

    @property
    def period(self) -> float:
        return 4 * self.vertical_time + 2 * self.horizontal_time

    def evaluate_into(self, t, X, V, A) -> None:
        t = np.asarray(t, dtype=float)
        pts, dur = self._corners()
        starts = np.concatenate([[0.0], np.cumsum(dur)[:-1]])
        tc = np.mod(t, self.period)
        seg = np.clip(np.searchsorted(starts, tc, side="right") - 1, 0, len(dur) - 1)
        T = dur[seg]
        s, ds, dds = quintic((tc - starts[seg]) / T)
        D = pts[seg + 1] - pts[seg]
        X[...] = pts[seg] + s[..., None] * D
        V[...] = (ds / T)[..., None] * D
        A[...] = (dds / T**2)[..., None] * D


@dataclass(frozen=True)
class Custom(_Trajectory):
    """A user trajectory from three vectorised functions of t: position, velocity, acceleration."""

    position: Callable[[Any], Any]
    velocity: Callable[[Any], Any]
    acceleration: Callable[[Any], Any]
    name: ClassVar[str] = "custom"

    def evaluate_into(self, t, X, V, A) -> None:
        t = np.asarray(t, dtype=float)
        for f, out in ((self.position, X), (self.velocity, V), (self.acceleration, A)):
            v = np.asarray(f(t), dtype=float)
            if v.shape != np.shape(t) + (3,):
                raise ConfigError(
                    f"custom trajectory: {f!r} returned shape {v.shape} for t of shape {np.shape(t)}; "
                    f"expected {np.shape(t) + (3,)}"
                )
            out[...] = v

    def to_dict(self) -> dict:
        return {"name": self.name, "position": repr(self.position)}


def _column_name(header: str) -> str:
    """A column's name without its unit: ``X_x [m]`` -> ``X_x``."""
    h = header.strip()
    if h.endswith("]") and "[" in h:
        h = h[: h.rindex("[")].strip()
    return h


def read_columns(path, what: str = "file") -> dict[str, np.ndarray]:
    """The numeric columns of a CSV (header row, comma-separated) or Parquet file, by name (units dropped).

    Headers ``name`` and ``name [unit]`` both give ``name``.  A ConfigError
    names the file when it is missing, unreadable or has a non-numeric cell.
    """
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {str(p)!r}: no such file")
    if p.suffix.lower() in (".parquet", ".pq"):
        try:
            import pyarrow.parquet as pq

            table = pq.read_table(p)
        except ImportError as exc:
            raise ConfigError(f"{what} {str(p)!r}: reading Parquet needs pyarrow (pip install pyarrow)") from exc
        except Exception as exc:
            raise ConfigError(f"{what} {str(p)!r}: not a readable Parquet file ({exc})") from None
        out = {}
        for name in table.column_names:
            try:
                out[_column_name(name)] = np.asarray(table.column(name).to_numpy(), dtype=float)
            except (TypeError, ValueError):
                raise ConfigError(f"{what} {str(p)!r}: column {name!r} is not numeric") from None
        return out
    try:
        with open(p, encoding="utf-8") as fh:
            header = fh.readline()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {str(p)!r}: not a readable CSV file ({exc})") from None
    names = [_column_name(h) for h in header.strip().split(",")]
    if not header.strip() or len(set(names)) != len(names):
        raise ConfigError(f"{what} {str(p)!r}: expected a header row of distinct column names, got {header.strip()!r}")
    try:
        data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise ConfigError(f"{what} {str(p)!r}: a row is not {len(names)} numbers ({exc})") from None
    if data.size == 0:
        data = np.zeros((0, len(names)))
    if data.shape[1] != len(names):
        raise ConfigError(f"{what} {str(p)!r}: {data.shape[1]} columns of data for {len(names)} names in the header")
    return {n: data[:, i].copy() for i, n in enumerate(names)}


@dataclass(frozen=True, eq=False)
class FileTrajectory(_Trajectory):
    """A trajectory read from a file: samples or waypoints ``t, x, y, z`` [s, m], a quintic spline through them.

    ``path`` is a CSV (header row ``t,x,y,z``; ``X_x``, ``X_y``, ``X_z`` and
    headers with units, ``x [m]``, are accepted too) or a Parquet file.  The
    interpolant is scipy's interpolating B-spline of degree 5 (3 for 4 or 5
    points), so velocity and acceleration are continuous.  Before the first
    time the plate holds the first point, after the last it holds the last
    one (velocity and acceleration 0 there).  Times must increase strictly;
    the largest gap between two points may not exceed ``max_step`` [s] (0.1:
    a coarser file is refused, since the spline between far-apart points is
    the interpolant's guess, not the user's path; waypoint files set it).
    Poses outside the workspace are refused when the run tabulates the
    reference, at the first such time.
    """

    path: str = ""
    max_step: float = 0.1
    name: ClassVar[str] = "file"

    def __post_init__(self):
        from scipy.interpolate import make_interp_spline

        object.__setattr__(self, "path", str(self.path))
        object.__setattr__(self, "max_step", _positive("max_step", self.max_step))
        cols = read_columns(self.path, "trajectory file")
        keys = [("t", "x", "y", "z"), ("t", "X_x", "X_y", "X_z")]
        for k in keys:
            if all(c in cols for c in k):
                break
        else:
            raise ConfigError(
                f"trajectory file {self.path!r}: columns {', '.join(cols) or 'none'}; expected t, x, y, z "
                "(or t, X_x, X_y, X_z)"
            )
        t = cols[k[0]]
        X = np.column_stack([cols[c] for c in k[1:]])
        if t.size < 4:
            raise ConfigError(f"trajectory file {self.path!r}: {t.size} points; expected at least 4")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(X))):
            row = int(np.flatnonzero(~(np.isfinite(t) & np.all(np.isfinite(X), axis=1)))[0])
            raise ConfigError(f"trajectory file {self.path!r}: row {row + 1} is not finite")
        dt = np.diff(t)
        if np.any(dt <= 0):
            row = int(np.flatnonzero(dt <= 0)[0])
            raise ConfigError(
                f"trajectory file {self.path!r}: time t = {t[row + 1]:g} s at row {row + 2} does not increase "
                f"(previous {t[row]:g} s); expected strictly increasing times"
            )
        if dt.max() > self.max_step:
            row = int(np.argmax(dt))
            raise ConfigError(
                f"trajectory file {self.path!r}: a gap of {dt.max():g} s after t = {t[row]:g} s is coarser than "
                f"max_step = {self.max_step:g} s; sample the path more finely or raise trajectory.max_step"
            )
        spline = make_interp_spline(t, X, k=5 if t.size >= 6 else 3)
        object.__setattr__(self, "_spline", (spline, spline.derivative(1), spline.derivative(2), t[0], t[-1]))
        import hashlib

        object.__setattr__(self, "_digest", hashlib.sha256(np.ascontiguousarray(np.c_[t, X]).tobytes()).hexdigest())

    def __eq__(self, other):
        return isinstance(other, FileTrajectory) and (self.path, self.max_step, self._digest) == (  # type: ignore[attr-defined]
            other.path,
            other.max_step,
            other._digest,  # type: ignore[attr-defined]
        )

    def __hash__(self):
        return hash((self.path, self.max_step, self._digest))  # type: ignore[attr-defined]

    @property
    def span(self) -> tuple[float, float]:
        """The first and last times of the file [s]."""
        s = self._spline  # type: ignore[attr-defined]
        return float(s[3]), float(s[4])

    def evaluate_into(self, t, X, V, A) -> None:
        t = np.asarray(t, dtype=float)
        sp, d1, d2, t0, t1 = self._spline  # type: ignore[attr-defined]
        tc = np.clip(t, t0, t1)
        inside = ((t >= t0) & (t <= t1))[..., None]
        X[...] = sp(tc)
        V[...] = np.where(inside, d1(tc), 0.0)
        A[...] = np.where(inside, d2(tc), 0.0)

    def to_dict(self) -> dict:
        return {"name": self.name, "path": self.path, "max_step": self.max_step}


#: The registry of built-in trajectories, by name.
TRAJECTORIES: dict[str, type] = {c.name: c for c in (Sinusoid, Circle, PointToPoint, PickAndPlace, FileTrajectory)}


def make_trajectory(name: str, params: dict | None = None):
    """Build a registered trajectory from its name and parameters (unknown keys refused).

    ``file:PATH`` is :class:`FileTrajectory` of that path (the CLI's ``--trajectory file:PATH``).
    """
    if str(name).startswith("file:"):
        return FileTrajectory(path=str(name)[5:], **dict(params or {}))
    key = str(name).lower().replace("-", "_")
    if key not in TRAJECTORIES:
        raise ConfigError(f"trajectory {name!r}: unknown; choose one of {', '.join(TRAJECTORIES)}")
    cls = TRAJECTORIES[key]
    params = dict(params or {})
    known = {f.name for f in fields(cls)}
    for k in params:
        if k not in known:
            raise ConfigError(f"trajectory.{k}: unknown key for {key}; accepted: {', '.join(sorted(known))}")
    return cls(**params)
