"""Scenario: everything a run needs (robot, trajectory, controller, settings), and its TOML file.

A scenario file looks like::

    [robot]                 # optional, Table 1 by default
    m_tp = 0.8

    [trajectory]            # optional, the paper's sinusoid by default
    name = "sinusoid"
    amplitude = 0.15

    [simulation]            # optional
    duration = 1.0
    dt = 1e-4
    control_dt = 1e-4       # 0 = continuous control
    saturation = "clip"     # clip | scale | none
    start = [-0.1, 0.0, -0.53]   # at rest there; omitted = on the reference
    method = "rk4"          # rk4 | DOP853 | Radau
    engine = "compiled"     # compiled | reference
    record_every = 1        # keep every k-th sample (0: metrics only)
    memory_budget = 1e9     # bytes a run may allocate (default: half the available memory)

    [controller]            # the controller of par4 simulate (--controller overrides it)
    name = "anpd"

    [controllers.anpd]      # gain overrides per controller
    preset = "paper-literal"
    kp = 1e5

    [compare]
    controllers = ["apd", "anpd", "nanpd"]

    [mujoco]                # options of the MuJoCo plant (plant = "mujoco")
    gravity = 9.81
    viscous = 0.05

    [grid]                  # for par4 batch: the Cartesian product of these
    controller = ["apd", "anpd"]
    "simulation.start" = [[-0.15, 0.0, -0.53], [-0.145, 0.0, -0.53]]

Unknown keys and bad values are refused with the key's path in the message.
``par4 simulate --out DIR`` writes ``DIR/scenario.toml`` in this form, every
default filled in (:mod:`par4.simulation.configfile`); ``examples/scenario.toml``
is a commented one.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from par4.control import ANPD, SATURATION_MODES, Controller, make_controller, resolve_controller
from par4.errors import ConfigError, read_toml
from par4.errors import check_number as _num
from par4.model.robot import ROBOTS, Robot, load_robot
from par4.plants import PLANTS
from par4.plants.mujoco import MujocoOptions
from par4.trajectories import Sinusoid, make_trajectory

__all__ = [
    "Settings",
    "Scenario",
    "METHODS",
    "ENGINES",
    "PLANTS",
    "load_scenario_file",
    "parse_scenario",
    "ScenarioKey",
    "parse_key",
]

#: Integration methods: fixed-step RK4, or scipy's adaptive solvers.
METHODS = ("rk4", "DOP853", "Radau")
#: Simulation engines (see :mod:`par4.simulation.engine`).
ENGINES = ("compiled", "reference")


@dataclass(frozen=True)
class Settings:
    """How a closed loop is simulated.

    Parameters
    ----------
    duration : float
        Horizon [s] (1.0).
    dt : float
        Integration step [s] (1e-4); the recording grid for every method.
    control_dt : float or None
        Controller sample period [s], a whole multiple of ``dt``; the torque is
        held between samples (zero-order hold).  None means ``dt``; 0 means
        continuous control (the controller is evaluated at every RK4 stage or
        solver evaluation).
    saturation : str
        ``clip`` (per motor, default), ``scale`` (direction-preserving) or ``none``.
    start : 3 floats or None
        Start at rest at this plate position [m]; None starts on the reference
        (its position and velocity at t = 0).
    method : str
        ``rk4`` (fixed step) or an adaptive scipy method, ``DOP853`` or ``Radau``
        (always continuous control, reference engine).
    rtol, atol : float
        Tolerances of the adaptive methods.
    max_speed : float
        A plate speed above this [m/s] ends the run as ``diverged`` (100).
    engine : str
        ``compiled`` (numba) or ``reference`` (NumPy).
    plant : str
        ``model`` (the simplified model) or ``mujoco``.
    distribution : str
        How the motors share the plate force: ``pinv`` (eq 18, default),
        ``minmax``, ``preload`` or ``saturation_aware``
        (:mod:`par4.control.distribution`).
    preload : float
        The internal torque [N m] of ``distribution = "preload"`` (0 otherwise).
    memory_budget : float or None
        Bytes a run may allocate (see :mod:`par4.simulation.budget`); None: half
        the memory available when the scenario is built.
    record_every : int
        Keep every k-th recorded sample (and the last); 0 keeps no series, only
        the metrics.  The metrics are computed on every step either way.
    record_state : bool
        Keep the series of a stateful controller's state (``result.state``,
        one row per sample, columns named by ``result.state_labels``).
    """

    duration: float = 1.0
    dt: float = 1e-4
    control_dt: float | None = None
    saturation: str = "clip"
    start: tuple | None = None
    method: str = "rk4"
    rtol: float = 1e-10
    atol: float = 1e-12
    max_speed: float = 100.0
    engine: str = "compiled"
    plant: str = "model"
    distribution: str = "pinv"
    preload: float = 0.0
    memory_budget: float | None = None
    record_every: int = 1
    record_state: bool = False

    def __post_init__(self):
        w = "simulation"
        object.__setattr__(self, "duration", _num(f"{w}.duration", self.duration, positive=True))
        object.__setattr__(self, "dt", _num(f"{w}.dt", self.dt, positive=True))
        if self.dt > self.duration:
            raise ConfigError(f"{w}.dt = {self.dt!r}: expected a step no longer than duration = {self.duration!r}")
        if not self.duration / self.dt < 1e15:
            raise ConfigError(
                f"{w}.dt = {self.dt!r}: duration / dt = {self.duration / self.dt:.4g} steps; "
                "expected fewer than 1e15 (lengthen dt or shorten the duration)"
            )
        if self.control_dt is not None:
            c = _num(f"{w}.control_dt", self.control_dt, nonneg=True)
            if c > 0:
                ratio = c / self.dt
                if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
                    raise ConfigError(
                        f"{w}.control_dt = {c!r}: expected 0 (continuous) or a whole multiple "
                        f"of dt = {self.dt!r} (got {ratio:.6g} steps)"
                    )
            if c > self.duration:
                raise ConfigError(
                    f"{w}.control_dt = {c!r}: the controller period is longer than the run "
                    f"(duration = {self.duration!r}); the controller would act once"
                )
            object.__setattr__(self, "control_dt", c)
        if self.saturation not in SATURATION_MODES:
            raise ConfigError(f"{w}.saturation = {self.saturation!r}: choose one of {', '.join(SATURATION_MODES)}")
        if self.start is not None:
            try:
                st = tuple(float(v) for v in self.start)
            except (TypeError, ValueError):
                st = ()
            if len(st) != 3 or not all(math.isfinite(v) for v in st):
                raise ConfigError(f"{w}.start = {self.start!r}: expected 3 finite numbers (x, y, z) [m]")
            object.__setattr__(self, "start", st)
        if self.method not in METHODS:
            raise ConfigError(f"{w}.method = {self.method!r}: choose one of {', '.join(METHODS)}")
        object.__setattr__(self, "rtol", _num(f"{w}.rtol", self.rtol, positive=True))
        object.__setattr__(self, "atol", _num(f"{w}.atol", self.atol, positive=True))
        object.__setattr__(self, "max_speed", _num(f"{w}.max_speed", self.max_speed, positive=True))
        if self.engine not in ENGINES:
            raise ConfigError(f"{w}.engine = {self.engine!r}: choose one of {', '.join(ENGINES)}")
        from par4.control.distribution import check_distribution

        object.__setattr__(self, "preload", _num(f"{w}.preload", self.preload))
        object.__setattr__(
            self, "distribution", check_distribution(self.distribution, 4, self.preload, where=f"{w}.distribution")
        )
        if self.preload != 0 and self.distribution != "preload":
            raise ConfigError(
                f"{w}.preload = {self.preload!r}: has no effect with distribution = "
                f"{self.distribution!r}; set distribution = 'preload' or leave preload at 0"
            )
        if not isinstance(self.plant, str) or self.plant not in PLANTS:
            raise ConfigError(f"{w}.plant = {self.plant!r}: choose one of {', '.join(PLANTS)}")
        if self.method != "rk4" and self.control_dt:
            raise ConfigError(
                f"{w}.control_dt = {self.control_dt!r}: {self.method} always uses continuous "
                "control; give control_dt = 0 (or none) or method = rk4"
            )
        if self.memory_budget is not None:
            object.__setattr__(self, "memory_budget", _num(f"{w}.memory_budget", self.memory_budget, positive=True))
        r: Any = self.record_every
        if isinstance(r, float) and r.is_integer():
            r = int(r)
        if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r <= 2**53:  # past 2^53: not an index NumPy takes
            raise ConfigError(
                f"{w}.record_every = {self.record_every!r}: expected an integer from 0 to 2^53 "
                "(1 keeps every sample, k every k-th, 0 only the metrics)"
            )
        object.__setattr__(self, "record_every", r)
        if not isinstance(self.record_state, (bool, np.bool_)):
            raise ConfigError(f"{w}.record_state = {self.record_state!r}: expected true or false")
        object.__setattr__(self, "record_state", bool(self.record_state))

    @property
    def n_steps(self) -> int:
        """Number of integration steps (duration / dt, rounded)."""
        return int(round(self.duration / self.dt))

    @property
    def hold_steps(self) -> int:
        """Integration steps per controller sample; 0 for continuous control."""
        if self.control_dt is None:
            return 1
        if self.control_dt == 0:
            return 0
        return int(round(self.control_dt / self.dt))

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        if not self.record_state:  # written only where asked: the files of every other run are as they were
            del d["record_state"]
        d["start"] = list(self.start) if self.start is not None else None
        d["control_dt"] = self.dt if self.control_dt is None else self.control_dt
        if self.method != "rk4":  # what is in effect: continuous control on the NumPy engine
            d["control_dt"], d["engine"] = 0.0, "reference"
        return d


@dataclass(frozen=True)
class Scenario:
    """A robot, a reference, a controller and the simulation settings."""

    robot: Robot = field(default_factory=Robot)
    trajectory: Any = field(default_factory=Sinusoid)
    controller: Any = field(default_factory=ANPD)
    settings: Settings = field(default_factory=Settings)
    mujoco: MujocoOptions = field(default_factory=MujocoOptions)

    def __post_init__(self):
        _check_parts(self)
        s = self.settings
        if s.plant == "mujoco" and self.mujoco.delay:
            period = s.dt if s.control_dt is None else s.control_dt
            if self.mujoco.delay * period >= s.duration:
                raise ConfigError(
                    f"mujoco.delay = {self.mujoco.delay!r}: a delay of {self.mujoco.delay * period:.6g} s is not "
                    f"shorter than the run (duration = {s.duration!r}); no computed torque would be applied"
                )
        from par4.simulation.budget import check_budget

        check_budget(s, self.mujoco if s.plant == "mujoco" else None)

    def replace(self, **changes) -> Scenario:
        """A copy with some parts replaced; ``settings`` keys may be given directly."""
        sk = {k: changes.pop(k) for k in list(changes) if k in {f.name for f in fields(Settings)}}
        s = replace(self, **changes)
        return replace(s, settings=replace(s.settings, **sk)) if sk else s

    def to_dict(self) -> dict:
        """The full configuration, ready for TOML/JSON."""
        from par4 import __version__

        d = {
            "par4_version": __version__,
            "robot": self.robot.to_dict(),
            "trajectory": _trajectory_dict(self.trajectory),
            "controller": self.controller.to_dict(),
            "simulation": {k: v for k, v in self.settings.to_dict().items() if v is not None},
        }
        if self.settings.plant == "mujoco":
            d["mujoco"] = self.mujoco.to_dict()
        return d


def _check_parts(sc: Scenario) -> None:
    """Each part of a scenario is of its kind: a ConfigError naming the field, the value and what it takes.

    A name where an object belongs (``controller="apd"``), None, a class or a
    plain table would otherwise fail later, inside the run, as an AttributeError.
    """
    c = sc.controller
    if not isinstance(c, Controller) or type(c).laws()[0] is None:
        if isinstance(c, type) and issubclass(c, Controller) and c.laws()[0] is not None:
            hint = f"an instance, not the class: {c.__qualname__}() or par4.control.make_controller({c.key()!r})"
        elif isinstance(c, Controller):
            hint = "a controller with a law (a subclass of par4.control.Controller that sets law)"
        else:
            name = c.strip() if isinstance(c, str) and c.strip() else "anpd"
            hint = f"a controller instance, such as par4.control.make_controller({name!r})"
        raise ConfigError(f"Scenario.controller = {c!r}: expected {hint}")
    r = sc.robot
    if not isinstance(r, Robot):
        example = repr(r) if isinstance(r, str) and r in ROBOTS else "'par4'"
        hint = f"par4.model.robot.load_robot({example})"
        if isinstance(r, dict):
            hint = "par4.model.robot.Robot.from_dict(...)"
        raise ConfigError(f"Scenario.robot = {r!r}: expected a par4.model.robot.Robot, such as {hint}")
    tr = sc.trajectory
    if isinstance(tr, type) or not callable(getattr(tr, "evaluate", None)):
        name = tr if isinstance(tr, str) and tr.strip() else "sinusoid"
        raise ConfigError(
            f"Scenario.trajectory = {tr!r}: expected a trajectory, an object with evaluate(t) -> (X, V, A), "
            f"such as par4.trajectories.make_trajectory({name!r})"
        )
    if not isinstance(sc.settings, Settings):
        hint = "Settings(**...)" if isinstance(sc.settings, dict) else "Settings(duration=1.0)"
        raise ConfigError(
            f"Scenario.settings = {sc.settings!r}: expected a par4.simulation.Settings, such as {hint} "
            "(or Scenario().replace(duration=...))"
        )
    if not isinstance(sc.mujoco, MujocoOptions):
        hint = "MujocoOptions.from_dict(...)" if isinstance(sc.mujoco, dict) else "MujocoOptions()"
        raise ConfigError(
            f"Scenario.mujoco = {sc.mujoco!r}: expected a par4.plants.mujoco.MujocoOptions, such as {hint}"
        )


def _trajectory_dict(trajectory) -> dict:
    """A trajectory's configuration: its ``to_dict()``, or for any other object with ``evaluate`` its class and repr.

    Such a trajectory runs on every engine (the run tabulates it), but its
    record cannot be loaded back: a saved ``scenario.toml`` names its class
    for the reader, and ``--config`` refuses it (an unknown trajectory name).
    """
    if hasattr(trajectory, "to_dict"):
        return trajectory.to_dict()
    cls = type(trajectory)
    text = repr(trajectory)
    d = {"name": f"{cls.__module__}:{cls.__qualname__}"}
    if " at 0x" not in text:  # object's default repr holds a memory address: the same run would differ
        d["repr"] = text
    return d


_TOP = {"robot", "trajectory", "simulation", "controller", "controllers", "compare", "grid", "mujoco"}

#: The parts of a scenario a key names by its head (``robot.m_tp``); ``controllers.<label>.<gain>`` is
#: a gain of one controller label.
KEY_TABLES = ("controller", "robot", "trajectory", "simulation", "mujoco")
_INDEX = re.compile(r"^(.*)\[(\d+)\]$")


class ScenarioKey(NamedTuple):
    """A scenario key taken apart by :func:`parse_key` (its form only: nothing is looked up).

    key : the key as given; base : the key without its element index (``simulation.start`` of
    ``simulation.start[0]``); index : the element, or None; table : the part it names
    (:data:`KEY_TABLES`, ``simulation`` for a bare name such as ``duration``), or None for a head that
    names none; name : the gain, field, option or setting ("" where there is none: ``controller``
    itself, ``robot``); label : the controller label of ``controllers.<label>.<gain>``, else None;
    bare : the key is a single name without a head (``duration``, ``foo``).
    """

    key: str
    base: str
    index: int | None  # type: ignore[assignment]  # the field, not tuple.index (unused on a key)
    table: str | None
    name: str
    label: str | None = None
    bare: bool = False

    @property
    def unlabelled(self) -> str:
        """The base key with ``controllers.<label>.<gain>`` as ``controller.<gain>``."""
        return f"controller.{self.name}" if self.label is not None else self.base

    @property
    def canonical(self) -> str:
        """The base key of what it sets: :attr:`unlabelled`, and ``simulation.<setting>`` for a bare
        setting name."""
        return f"simulation.{self.base}" if self.bare else self.unlabelled


def parse_key(key: str, *, elements: bool = True) -> ScenarioKey:
    """The parts of a scenario key: ``controller``, ``controller.<gain>``, ``controllers.<label>.<gain>``,
    ``robot.<field>``, ``trajectory.<field>``, ``mujoco.<option>``, ``simulation.<setting>`` or a bare
    setting name (``duration``), each optionally with an element ``[i]`` (``simulation.start[0]``).

    The single resolver of these forms (``par4 batch``'s grid keys, a study's keys); it checks the form
    only, so each caller refuses what names nothing in its own words.  With ``elements=False`` a
    trailing ``[i]`` is part of the last name (a caller that takes no element refuses it as a name).
    """
    m = _INDEX.match(key) if elements else None
    base, index = (m.group(1), int(m.group(2))) if m else (key, None)
    head, _, tail = base.partition(".")
    if head == "controllers":
        label, _, gain = tail.partition(".")
        return ScenarioKey(key, base, index, "controller", gain, label=label)
    if head in KEY_TABLES:
        return ScenarioKey(key, base, index, head, tail)
    if not tail:
        return ScenarioKey(key, base, index, "simulation", base, bare=True)
    return ScenarioKey(key, base, index, None, tail)


def load_scenario_file(path: str | Path) -> dict:
    """Read and check a scenario TOML file.

    Returns
    -------
    dict with keys ``robot`` (Robot), ``trajectory`` (object), ``settings``
    (dict of Settings fields), ``gains`` (dict name -> overrides),
    ``controllers`` (list of names for ``par4 compare``, or None), ``grid``
    (dict for ``par4 batch``), ``mujoco`` (MujocoOptions) and ``controller``
    (the name of ``[controller] name``, for ``par4 simulate``, or None).
    """
    return parse_scenario(read_toml(path, "scenario"))


def _check_gain_values(where: str, gains) -> None:
    """Gains are numbers or lists of numbers (a ConfigError, not a TypeError, for anything else)."""
    if not isinstance(gains, dict):
        raise ConfigError(f"{where} = {gains!r}: expected a table of gains")
    for k, v in gains.items():
        if k == "preset":
            continue
        vals = v if isinstance(v, (list, tuple)) else [v]
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in vals):
            raise ConfigError(f"{where}.{k} = {v!r}: expected a number or 3 numbers (x, y, z)")


def parse_scenario(data: dict) -> dict:
    """Check a scenario mapping (a parsed scenario file); returns what :func:`load_scenario_file` does."""
    if not isinstance(data, dict):
        raise ConfigError(f"scenario = {data!r}: expected a table")
    for k in data:
        if k not in _TOP:
            raise ConfigError(f"{k}: unknown key in the scenario file; accepted: {', '.join(sorted(_TOP))}")
        if k not in ("grid", "robot") and not isinstance(data[k], dict):
            raise ConfigError(f"{k} = {data[k]!r}: expected a table [{k}]")
    rdata = data.get("robot", {})
    if isinstance(rdata, str):
        if rdata not in ROBOTS:
            raise ConfigError(
                f"robot = {rdata!r}: unknown named robot; choose one of {', '.join(ROBOTS)} or give a [robot] table"
            )
        robot = load_robot(rdata)
    else:
        robot = Robot.from_dict(rdata, "robot")
    traj = dict(data.get("trajectory", {}))
    name = traj.pop("name", "sinusoid")
    trajectory = make_trajectory(name, traj)
    sim = dict(data.get("simulation", {}))
    known = {f.name for f in fields(Settings)}
    for k in sim:
        if k not in known:
            raise ConfigError(f"simulation.{k}: unknown key; accepted: {', '.join(sorted(known))}")
    Settings(**sim)  # validate now, with paths
    gains = data.get("controllers", {})
    if not isinstance(gains, dict):
        raise ConfigError(f"controllers = {gains!r}: expected tables [controllers.NAME]")
    for cname, g in gains.items():
        table = f'controllers."{cname}"' if any(c in str(cname) for c in ".: ") else f"controllers.{cname}"
        resolve_controller(cname, where=table)
        _check_gain_values(table, g)
        make_controller(cname, g)  # validate the overrides
    compare = data.get("compare", {})
    for k in compare:
        if k != "controllers":
            raise ConfigError(f"compare.{k}: unknown key; accepted: controllers")
    names = compare.get("controllers")
    if names is not None:
        if not isinstance(names, list) or not names:
            raise ConfigError(f"compare.controllers = {names!r}: expected a non-empty list of controller names")
        for n in names:
            resolve_controller(n, where="compare.controllers")
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError(f"grid = {grid!r}: expected a table of KEY = [values]")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ConfigError(f"grid.{k} = {v!r}: expected a non-empty list of values")
    mujoco = MujocoOptions.from_dict(data.get("mujoco", {}))
    ctrl = data.get("controller", {})
    if isinstance(ctrl, dict) and not set(ctrl) - {"name"} and not isinstance(ctrl.get("name", ""), str):
        raise ConfigError(
            f"controller.name = {ctrl['name']!r}: expected a controller's name, a string "
            '(apd, anpd, ... or "module:Class")'
        )
    if not isinstance(ctrl, dict) or set(ctrl) - {"name"}:
        raise ConfigError(
            f"controller = {ctrl!r}: expected a table with one key, name (gains go in [controllers.NAME])"
        )
    if "name" in ctrl:
        make_controller(ctrl["name"])  # validate
    if sim.get("method", "rk4") != "rk4" and sim.get("engine") == "compiled":
        raise ConfigError(
            f"simulation.engine = 'compiled': method = {sim['method']!r} always runs on the "
            "reference (NumPy) engine; remove engine or use method = rk4"
        )
    return {
        "robot": robot,
        "trajectory": trajectory,
        "settings": sim,
        "gains": gains,
        "controllers": names,
        "grid": grid,
        "mujoco": mujoco,
        "controller": ctrl.get("name"),
    }
