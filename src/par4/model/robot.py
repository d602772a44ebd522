"""Robot description: geometry and inertial parameters of a Delta/Par4-like robot.

The defaults are Table 1 of the paper.  Derived quantities (I_tot, eq 8, and
M_tot, eq 10) are properties, never stored, so that ``dataclasses.replace``
keeps them consistent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from par4.errors import ConfigError, read_toml

__all__ = ["Robot", "DEFAULT_ROBOT", "ROBOTS", "load_robot"]


def _exact_trig(angle: float) -> tuple[float, float]:
    """cos and sin, snapped to exact 0/+-1 where the angle is a multiple of pi/2.

    ``cos(pi/2)`` is 6e-17 in floating point.  Snapping keeps the mirror
    symmetry of the default robot exact, so a reference with y = 0 produces a
    y error of exactly zero (the paper's Matlab runs report 1e-17 instead).
    """
    c, s = math.cos(angle), math.sin(angle)
    c = round(c) if abs(c - round(c)) < 1e-15 else c
    s = round(s) if abs(s - round(s)) < 1e-15 else s
    return float(c), float(s)


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Robot:
    """Geometry and inertia of a Delta/Par4-like robot with n >= 3 arms (Table 1 by default).

    Parameters
    ----------
    R_b : float
        Base radius: distance of each motor axis from the base centre [m].
    R_tp : float
        Travelling-plate radius: distance of each forearm attachment from the
        plate centre [m].  Must be smaller than ``R_b``.
    l_A : float
        Arm length [m].
    l_B : float
        Forearm length [m].
    m_tp : float
        Travelling-plate mass [kg].
    I_act : float
        Motor rotor inertia [kg m^2].
    I_arm : float
        Arm inertia about the motor axis [kg m^2].
    m_f : float
        Forearm mass [kg]; half of it is lumped at each end (assumption 3).
    tau_max : float
        Torque limit of each motor [N m].
    alpha : tuple of n >= 3 floats
        Motor-axis orientations alpha_i [rad], eq (2): (i-1) pi/2 by default
        (the four-arm Par4).  Three angles 2 pi / 3 apart give the classic
        Delta (:data:`ROBOTS` ``"delta3"``).  Two arms closer than 1 degree
        are refused (they would share a motor axis).
    gravity : float
        Gravitational acceleration g along -z [m/s^2] (0: the paper's model,
        which has none; 9.80665 for a robot on Earth).
    viscous : float or tuple of n floats
        Viscous friction of each motor, tau_f = b q' [N m s/rad] (0); one
        number is every motor's.
    coulomb : float or tuple of n floats
        Coulomb friction of each motor, tau_f = c sign(q') [N m] (0).
    m_g : float or None
        The mass gravity pulls on at the plate [kg]; None is M_tot (eq 10),
        the simplified model's lumping: plate, payload and half of each
        forearm move with the plate.
    m_e : float or None
        The mass gravity pulls on at each elbow [kg]; None is m_f / 2, the
        other half of each forearm (assumption 3).  The arms' own weight is
        left out: Table 1 gives their inertia, not their mass.
    """

    R_b: float = 0.35
    R_tp: float = 0.1
    l_A: float = 0.35
    l_B: float = 0.8
    m_tp: float = 0.6
    I_act: float = 0.003
    I_arm: float = 0.071
    m_f: float = 0.3
    tau_max: float = 90.0
    alpha: tuple[float, ...] = field(default=(0.0, math.pi / 2, math.pi, 3 * math.pi / 2))
    gravity: float = 0.0
    viscous: float | tuple[float, ...] = 0.0
    coulomb: float | tuple[float, ...] = 0.0
    m_g: float | None = None
    m_e: float | None = None

    def __post_init__(self) -> None:
        for name in ("R_b", "R_tp", "l_A", "l_B", "m_tp", "I_act", "I_arm", "m_f", "tau_max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"robot.{name} = {value!r}: expected a number")
            if not math.isfinite(value):
                raise ConfigError(f"robot.{name} = {value!r}: expected a finite number")
            if name in ("I_act", "I_arm", "m_f"):
                if value < 0:
                    raise ConfigError(f"robot.{name} = {value!r}: expected a value >= 0")
            elif value <= 0:
                raise ConfigError(f"robot.{name} = {value!r}: expected a value > 0")
            object.__setattr__(self, name, float(value))
        try:
            alpha = tuple(self.alpha)
        except TypeError:
            alpha = ()
        if len(alpha) < 3 or not all(
            isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) and abs(a) < 1e6 for a in alpha
        ):
            raise ConfigError(
                f"robot.alpha = {self.alpha!r}: expected 3 or more finite motor-axis angles in radians "
                "(one per arm, |alpha| < 1e6)"
            )
        for i in range(len(alpha)):
            for j in range(i):
                gap = abs(math.remainder(float(alpha[i]) - float(alpha[j]), 2 * math.pi))
                if gap < math.radians(1.0):
                    raise ConfigError(
                        f"robot.alpha = {list(self.alpha)!r}: arms {j + 1} and {i + 1} are {math.degrees(gap):.3g} "
                        "degrees apart; expected distinct motor axes at least 1 degree apart"
                    )
        object.__setattr__(self, "alpha", tuple(float(a) for a in alpha))
        self._check_loads()
        if self.R_tp >= self.R_b:
            raise ConfigError(
                f"robot.R_tp = {self.R_tp!r}: expected a value < R_b = {self.R_b!r} "
                "(the plate must be smaller than the base)"
            )
        try:
            finite = all(math.isfinite(v) for v in (self.I_tot, self.M_tot, self.l_A**2 + self.l_B**2 + self.R_b**2))
        except OverflowError:
            finite = False
        if not finite:
            name = max(("R_b", "R_tp", "l_A", "l_B", "m_tp", "I_act", "I_arm", "m_f"), key=lambda k: getattr(self, k))
            raise ConfigError(
                f"robot.{name} = {getattr(self, name)!r}: too large; the inertia I_tot = I_act + I_arm "
                "+ m_f l_A^2 / 2, the mass M_tot or the squared lengths overflow a float"
            )
        if self.m_tp + 2 * self.m_f <= 0:
            raise ConfigError("robot: the plate and forearm masses must not all be zero")
        if self.I_act + self.I_arm + self.m_f * self.l_A**2 / 2 <= 0:
            raise ConfigError("robot: I_act, I_arm and m_f must not all be zero")
        # The plate attachment of arm i lies R_b - R_tp inside its motor axis.
        # With the plate on the base axis the forearm end is at least
        # R_b - R_tp from the shoulder, so arm plus forearm must be longer
        # than that or no arm angle closes the loop (the workspace is empty).
        r = self.R_b - self.R_tp
        if self.l_A + self.l_B <= r:
            raise ConfigError(
                f"robot.l_B = {self.l_B!r}: the forearm is too short to reach the plate "
                f"from any arm angle; expected l_B > R_b - R_tp - l_A = {r - self.l_A:.6g} m"
            )

    def _check_loads(self) -> None:
        """Validate gravity, friction and the gravity masses (numbers, finite, >= 0 where physical)."""

        def number(name, value, nonneg=True):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"robot.{name} = {value!r}: expected a finite number")
            if nonneg and value < 0:
                raise ConfigError(f"robot.{name} = {value!r}: expected a value >= 0")
            return float(value)

        object.__setattr__(self, "gravity", number("gravity", self.gravity, nonneg=False))
        for name in ("m_g", "m_e"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, number(name, value))
        for name in ("viscous", "coulomb"):
            value = getattr(self, name)
            if isinstance(value, (list, tuple, np.ndarray)):
                if len(value) != self.n:
                    raise ConfigError(
                        f"robot.{name} = {list(value)!r}: expected one number or {self.n} (one per motor)"
                    )
                object.__setattr__(self, name, tuple(number(name, v) for v in value))
            else:
                object.__setattr__(self, name, number(name, value))

    # ---- derived quantities -------------------------------------------------

    def per_motor(self, name: str) -> np.ndarray:
        """``viscous`` or ``coulomb`` as one value per motor, shape (n,)."""
        value = getattr(self, name)
        return np.array(value, dtype=float) if isinstance(value, tuple) else np.full(self.n, float(value))

    @property
    def gravity_masses(self) -> tuple[float, float]:
        """(plate, each elbow) masses gravity pulls on [kg]: m_g and m_e, by default M_tot and m_f / 2."""
        return (self.M_tot if self.m_g is None else self.m_g, self.m_f / 2 if self.m_e is None else self.m_e)

    @property
    def has_loads(self) -> bool:
        """Whether gravity or friction enter the model (all zero by default: the paper's model)."""
        return self.gravity != 0.0 or bool(np.any(self.per_motor("viscous"))) or bool(np.any(self.per_motor("coulomb")))

    @property
    def n(self) -> int:
        """Number of arms and motors (len(alpha); 4 for the Par4, 3 for a Delta)."""
        return len(self.alpha)

    @property
    def I_tot(self) -> float:
        """Inertia about each motor axis, eq (8): I_act + I_arm + m_f l_A^2 / 2 [kg m^2]."""
        return self.I_act + self.I_arm + self.m_f * self.l_A**2 / 2

    @property
    def M_tot(self) -> float:
        """Translating mass, eq (10): m_tp + n m_f / 2 [kg]."""
        return self.m_tp + self.n * self.m_f / 2

    @cached_property
    def u(self) -> np.ndarray:
        """Radial unit vectors u_i of eq (3), shape (n, 3)."""
        return _frozen([[c, s, 0.0] for c, s in map(_exact_trig, self.alpha)])

    @cached_property
    def v(self) -> np.ndarray:
        """Motor-axis unit vectors v_i of eq (3), shape (n, 3)."""
        return _frozen([[-s, c, 0.0] for c, s in map(_exact_trig, self.alpha)])

    @cached_property
    def P_A(self) -> np.ndarray:
        """Motor (shoulder) positions P_Ai, eq (1), shape (n, 3) [m]."""
        return _frozen(self.R_b * self.u)

    # ---- I/O ----------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the parameters (TOML/JSON-ready)."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["alpha"] = list(self.alpha)
        for name in ("viscous", "coulomb"):
            if isinstance(d[name], tuple):
                d[name] = list(d[name])
        for name in ("m_g", "m_e"):  # None (the lumping) is the key left out
            if d[name] is None:
                del d[name]
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "robot") -> Robot:
        """Build from a mapping, refusing unknown keys with their path."""
        if not isinstance(data, dict):
            raise ConfigError(f"{where} = {data!r}: expected a table of robot parameters")
        known = {f.name for f in fields(cls)}
        for key in data:
            if key not in known:
                raise ConfigError(f"{where}.{key}: unknown key; accepted keys are {', '.join(sorted(known))}")
        kwargs = dict(data)
        for key in ("alpha", "viscous", "coulomb"):
            if key in kwargs:
                a = kwargs[key]
                kwargs[key] = tuple(a) if isinstance(a, (list, tuple)) else a
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            msg = str(exc)
            if where != "robot" and msg.startswith("robot"):
                msg = where + msg[len("robot") :]
            raise ConfigError(msg) from None

    @classmethod
    def load(cls, path: str | Path) -> Robot:
        """Load from a TOML file; a ``[robot]`` table or top-level keys."""
        data = read_toml(path, "robot")
        if set(data) == {"robot"}:
            return cls.from_dict(data["robot"], "robot")
        return cls.from_dict(data, "robot")

    def save(self, path: str | Path) -> None:
        """Write the parameters as a TOML file with a ``[robot]`` table."""
        import tomli_w

        Path(path).write_text(tomli_w.dumps({"robot": self.to_dict()}))

    def replace(self, **changes: Any) -> Robot:
        """A copy with some parameters changed (validated again)."""
        return replace(self, **changes)


DEFAULT_ROBOT = Robot()

#: Named robots, accepted wherever a robot file is: ``par4`` (Table 1, four
#: arms 90 degrees apart, the default) and ``delta3`` (the classic three-arm
#: Delta: the same Table-1 links, arms 120 degrees apart, no redundancy).
ROBOTS: dict[str, Robot] = {
    "par4": DEFAULT_ROBOT,
    "delta3": Robot(alpha=(0.0, 2 * math.pi / 3, 4 * math.pi / 3)),
}


def load_robot(spec: str | Path | Robot | None) -> Robot:
    """A robot from a name in :data:`ROBOTS`, a TOML file, or a Robot (returned as is); None is ``par4``.

    Raises
    ------
    ConfigError
        If ``spec`` is neither a known name nor a readable robot file.
    """
    if spec is None:
        return DEFAULT_ROBOT
    if isinstance(spec, Robot):
        return spec
    key = str(spec)
    if key in ROBOTS:
        return ROBOTS[key]
    if not Path(key).exists() and not key.endswith(".toml"):
        hint = ""
        if key.lower().replace("_", "-").startswith("par4-minus-"):  # par4.analysis.arms' presets
            hint = (
                " (par4-minus-K, arm K's motor removed, is an arm set of the analyses: workspace, capability, "
                "cycle, redundancy; a simulation drives every arm)"
            )
        raise ConfigError(f"robot {key!r}: not a file and not a named robot; named robots: {', '.join(ROBOTS)}{hint}")
    return Robot.load(key)
