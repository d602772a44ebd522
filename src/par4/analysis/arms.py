"""Robots with any number of arms for the analyses: presets and a geometry view.

:class:`ArmSet` carries the Table 1 parameters of a :class:`~par4.model.robot.Robot`
with its own motor angles alpha (length n >= 3) and, optionally, arms whose
motor is removed (the arm stays, with its inertia and mass, but gives no
torque).  It has the attributes that :mod:`par4.model.kinematics` and
:mod:`par4.model.dynamics` read (``u``, ``v``, ``P_A``, ``R_b`` ...,
``I_tot``, ``M_tot`` = m_tp + n m_f / 2, eq 10), so their functions work on
it unchanged and return n rows.

Presets (``--robot NAME``):

``par4``
    The paper's robot: four arms at 0, 90, 180, 270 degrees (Table 1).
``par4-minus-one``
    The same four arms with the motor of arm 4 removed (arm 4 passive):
    three torques for three degrees of freedom, the mass of four arms.
``par4-minus-1`` ... ``par4-minus-4``
    The same with the motor of arm k removed (``par4-minus-one`` is
    ``par4-minus-4``; arms 1 and 3 lie along x, the pick-and-place axis).
``delta3``
    A classic three-arm Delta with Table 1's dimensions, arms at 0, 120,
    240 degrees, M_tot = m_tp + 3 m_f / 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from par4.errors import ConfigError
from par4.model.robot import ROBOTS, Robot

__all__ = ["PRESETS", "ArmSet", "arm_set", "resolve_robot"]


@dataclass(frozen=True)
class ArmSet:
    """An n-armed Delta/Par4-like robot for the analyses.

    Parameters
    ----------
    robot : Robot
        Dimensions, masses, inertias and tau_max (Table 1 by default).
    alpha : tuple of n floats
        Motor-axis orientations [rad], n >= 3 (eq 2 generalised).
    passive : tuple of int
        0-based indices of arms whose motor is removed: they move with the
        plate and carry inertia but produce no torque.
    payload : float
        Mass added to the plate [kg] (>= 0).
    name : str
        A label for reports.
    """

    robot: Robot = field(default_factory=Robot)
    alpha: tuple = (0.0, math.pi / 2, math.pi, 3 * math.pi / 2)
    passive: tuple = ()
    payload: float = 0.0
    name: str = "par4"

    def __post_init__(self) -> None:
        alpha = tuple(float(a) for a in self.alpha)
        if len(alpha) < 3 or not all(math.isfinite(a) for a in alpha):
            raise ConfigError(f"arms.alpha = {self.alpha!r}: expected n >= 3 finite angles [rad]")
        object.__setattr__(self, "alpha", alpha)
        self.robot.replace(alpha=alpha)  # the arrangement checks of Robot (distinct axes)
        passive = tuple(sorted({int(i) for i in self.passive}))
        if any(not 0 <= i < len(alpha) for i in passive) or len(alpha) - len(passive) < 3:
            raise ConfigError(
                f"arms.passive = {self.passive!r}: expected indices in 0..{len(alpha) - 1} leaving at least 3 motors"
            )
        object.__setattr__(self, "passive", passive)
        if (
            isinstance(self.payload, bool)
            or not isinstance(self.payload, (int, float))
            or not (math.isfinite(self.payload) and self.payload >= 0)
        ):
            raise ConfigError(f"payload = {self.payload!r}: expected a finite mass >= 0 [kg]")
        object.__setattr__(self, "payload", float(self.payload))

    # the attributes the model functions read
    def __getattr__(self, item):
        if item in ("R_b", "R_tp", "l_A", "l_B", "m_tp", "I_act", "I_arm", "m_f", "tau_max"):
            return getattr(self.robot, item)
        raise AttributeError(item)

    @property
    def n(self) -> int:
        """Number of arms (motors plus passive arms)."""
        return len(self.alpha)

    @property
    def n_motors(self) -> int:
        """Number of driven arms."""
        return len(self.alpha) - len(self.passive)

    @property
    def active(self) -> np.ndarray:
        """Boolean mask (n,) of the driven arms."""
        m = np.ones(self.n, dtype=bool)
        m[list(self.passive)] = False
        return m

    @property
    def I_tot(self) -> float:
        """Inertia about each motor axis, eq (8) [kg m^2]."""
        return self.robot.I_tot

    @property
    def M_tot(self) -> float:
        """Translating mass, eq (10) with n arms, plus the payload: m_tp + payload + n m_f / 2 [kg]."""
        return self.robot.m_tp + self.payload + self.n * self.robot.m_f / 2

    @cached_property
    def arms(self) -> Robot:
        """The robot with this set's n arms (every arm, driven or passive)."""
        return self.robot.replace(alpha=self.alpha)

    @property
    def u(self) -> np.ndarray:
        """Radial unit vectors u_i of eq (3), shape (n, 3)."""
        return self.arms.u

    @property
    def v(self) -> np.ndarray:
        """Motor-axis unit vectors v_i of eq (3), shape (n, 3)."""
        return self.arms.v

    @property
    def P_A(self) -> np.ndarray:
        """Shoulder positions P_Ai, eq (1), shape (n, 3) [m]."""
        return self.arms.P_A

    def with_payload(self, payload: float) -> ArmSet:
        """A copy with another payload [kg]."""
        return ArmSet(self.robot, self.alpha, self.passive, payload, self.name)

    def jacobian(self, X) -> np.ndarray:
        """J_m of all n arms, eq (5), shape (n, 3) [rad/m]."""
        from par4.model.kinematics import jacobian

        return jacobian(self, np.asarray(X, dtype=float))  # type: ignore[arg-type]  # duck-typed robot

    def motor_jacobian(self, X) -> np.ndarray:
        """The rows of J_m of the driven arms, shape (n_motors, 3) [rad/m]."""
        return self.jacobian(X)[self.active]


def _deg(*a):
    return tuple(math.radians(x) for x in a)


#: Preset arm layouts, by name: (alpha [rad], passive arms).
PRESETS = {
    "par4": (_deg(0, 90, 180, 270), ()),
    "par4-minus-one": (_deg(0, 90, 180, 270), (3,)),
    "delta3": (ROBOTS["delta3"].alpha, ()),
    **{f"par4-minus-{k}": (_deg(0, 90, 180, 270), (k - 1,)) for k in range(1, 5)},
}


def arm_set(name: str = "par4", robot: Robot | None = None, payload: float = 0.0) -> ArmSet:
    """A preset of :data:`PRESETS` with the parameters of ``robot`` (Table 1 by default)."""
    key = str(name).lower().replace("_", "-")
    if key not in PRESETS:
        raise ConfigError(f"robot {name!r}: unknown preset; choose one of {', '.join(PRESETS)} or a TOML file")
    alpha, passive = PRESETS[key]
    return ArmSet(robot or Robot(), alpha, passive, payload, key)


def resolve_robot(spec: str | None, payload: float = 0.0) -> ArmSet:
    """``--robot``: None (the default robot), a preset name, or a robot TOML file."""
    if spec is None:
        return arm_set("par4", payload=payload)
    key = str(spec).lower().replace("_", "-")
    if key in PRESETS:
        return arm_set(key, payload=payload)
    path = Path(spec)
    if not path.exists():
        raise ConfigError(f"--robot {spec!r}: no such file and not a preset ({', '.join(PRESETS)})")
    robot = Robot.load(path)
    return ArmSet(robot, tuple(robot.alpha), (), payload, path.stem)
