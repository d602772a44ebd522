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


#: The registry of built-in trajectories, by name.
TRAJECTORIES: dict[str, type] = {c.name: c for c in (Sinusoid, Circle, PointToPoint, PickAndPlace)}


def make_trajectory(name: str, params: dict | None = None):
    """Build a registered trajectory from its name and parameters (unknown keys refused)."""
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
