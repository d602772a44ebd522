"""Controllers: a gains dataclass and a compiled law, registered by name.

A controller is a frozen dataclass with one field, ``gains`` (a frozen
:class:`Gains` dataclass whose fields are numbers or 3-vectors, one value
per axis), and three class attributes: ``name``, ``law`` and, optionally,
``potential`` (the laws' signatures are in :mod:`par4.control.laws`).  The
built-in APD, ANPD, NANPD, NAPD and CTC are defined exactly the way a user
defines their own (``examples/custom_controller.py``)::

    @register
    @dataclass(frozen=True)
    class MyPD(Controller):
        gains: MyGains = field(default_factory=MyGains)
        name: ClassVar[str] = "my_pd"
        law: ClassVar = my_law            # numba function or plain Python (compiled for you)
        potential: ClassVar = linear_potential   # optional, for V(t)

The shared torque distribution (eq 18) and saturation turn the plate force
into motor torques; a controller knows nothing of the motors.

A controller with memory (an integral, an observer) also declares a state,
a plain float64 vector whose layout it documents, and an update run once
per control sample (``examples/custom_stateful.py``)::

    @register
    @dataclass(frozen=True)
    class MyPID(Controller):
        gains: MyPIDGains = field(default_factory=MyPIDGains)
        name: ClassVar[str] = "my_pid"
        law: ClassVar = my_pid_law          # law(t, X, V, Xr, Vr, Ar, M, C, g, F, s): reads s
        update: ClassVar = my_pid_update    # update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s)
        update_order: ClassVar[str] = "after"   # or "before" the command

        def state_size(self, robot) -> int:
            return 3

The loop owns the state, one per run (one per sample of an ensemble),
starting from :meth:`Controller.initial_state`.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import math
import sys
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numba import njit
from numba.core.dispatcher import Dispatcher

from par4.control import laws
from par4.errors import ConfigError

__all__ = [
    "Gains",
    "LinearGains",
    "NonlinearGains",
    "ModelTerms",
    "Controller",
    "APD",
    "ANPD",
    "NANPD",
    "NAPD",
    "CTC",
    "PIDGains",
    "PID",
    "ADRCGains",
    "ADRC",
    "JointGains",
    "JointPD",
    "JointPID",
    "CONTROLLERS",
    "DEFAULT_CONTROLLERS",
    "register",
    "resolve_controller",
    "make_controller",
]
# ---- gains ----------------------------------------------------------------


def _is_bool(value) -> bool:
    return isinstance(value, (bool, np.bool_)) or (
        isinstance(value, (list, tuple)) and any(isinstance(v, (bool, np.bool_)) for v in value)
    )


def _vec3(name: str, value, *, positive: bool = False, nonneg: bool = False, upper=None) -> tuple:
    if _is_bool(value):  # True is not a gain of 1: a TOML or a call that meant something else
        raise ConfigError(f"{name} = {value!r}: expected a number or 3 numbers (x, y, z), not a boolean")
    arr = np.atleast_1d(np.asarray(value, dtype=float)) if not isinstance(value, str) else None
    if arr is None or arr.ndim != 1 or arr.size not in (1, 3):
        raise ConfigError(f"{name} = {value!r}: expected a number or 3 numbers (x, y, z)")
    arr = np.broadcast_to(arr, (3,))
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} = {value!r}: expected finite numbers")
    if positive and not np.all(arr > 0):
        raise ConfigError(f"{name} = {value!r}: expected values > 0")
    if nonneg and not np.all(arr >= 0):
        raise ConfigError(f"{name} = {value!r}: expected values >= 0")
    if upper is not None and not np.all(arr <= upper):
        raise ConfigError(f"{name} = {value!r}: expected values <= {upper}")
    return tuple(float(a) for a in arr)


@dataclass(frozen=True)
class Gains:
    """Base of every gains dataclass: each field a number or 3 numbers (x, y, z), made a 3-tuple.

    Subclass it with frozen dataclass fields; ``limits`` (a class attribute)
    may give per-field checks, ``{"kp": {"positive": True}, "alpha": {"upper": 2.0}}``
    (keys ``positive``, ``nonneg``, ``upper``).  Every field must be finite.
    The compiled law sees the gains as :meth:`packed`: one row per field, in
    declaration order, then the rows of :meth:`derived` (constants of the
    gains), one column per axis.
    """

    limits: ClassVar[dict[str, dict]] = {}

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(
                self, f.name, _vec3(f"gains.{f.name}", getattr(self, f.name), **self.limits.get(f.name, {}))
            )

    def array(self, name: str) -> np.ndarray:
        """One field as a (3,) array."""
        return np.array(getattr(self, name))

    def derived(self) -> list[tuple[float, float, float]]:
        """Rows the law reads after the fields: constants of the gains, computed once, not per sample (none here)."""
        return []

    def packed(self) -> np.ndarray:
        """(k, 3) float array: row j is field j (declaration order), then the :meth:`derived` rows; column i axis i.

        Built once per gains object (they are frozen; a run's set-up asks
        for them more than once) and returned as a fresh copy.
        """
        rows = self.__dict__.get("_packed")
        if rows is None:
            rows = np.array(self._rows(), dtype=float).reshape(-1, 3)
            bad = [i for i in range(len(fields(self)), rows.shape[0]) if not np.all(np.isfinite(rows[i]))]
            if bad:  # the fields are checked when set; the derived rows are the subclass's own arithmetic
                raise ConfigError(
                    f"{type(self).__name__}.derived(): row {bad[0] - len(fields(self))} = {rows[bad[0]].tolist()} "
                    "is not finite (the law would read it at every sample); check the gains it is computed from"
                )
            object.__setattr__(self, "_packed", rows)
        return rows.copy()

    def _rows(self) -> list:
        # the rows of packed, in order
        return [getattr(self, f.name) for f in fields(self)] + list(self.derived())

    def to_dict(self) -> dict[str, list[float]]:
        """Plain dict, field -> [x, y, z]."""
        return {f.name: list(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class LinearGains(Gains):
    """Constant PD gains per axis.

    Parameters
    ----------
    kp : float or 3 floats
        Proportional gain [N/m] (for CTC: [1/s^2]).
    kd : float or 3 floats
        Derivative gain [N s/m] (for CTC: [1/s]).
    """

    kp: Any = 2e4
    kd: Any = 150.0
    limits: ClassVar = {"kp": {"positive": True}, "kd": {"positive": True}}


def _as_compiled(law):
    """A scalar law of two floats run as Python, with the compiled law's overflow: inf, where Python raises.

    ``x ** y`` of floats raises ``OverflowError`` where libm's ``pow``, which
    both call, returns inf (``NonlinearGains`` then reports the derived row
    as not finite, naming the gains).
    """
    f = law.py_func

    def run(a, d):
        try:
            return f(a, d)
        except OverflowError:
            return math.inf

    return run


@dataclass(frozen=True)
class NonlinearGains(Gains):
    """Gains of the nonlinear PD, eqs (24)-(27): K_p(e) e = k_p fal(e, alpha1, delta1).

    Defaults are Table 2 except delta_y: the paper prints delta1_y = delta2_y = 0,
    which makes the y law the non-Lipschitz pure power law (see
    ``docs/reproduction.md``).  par4 uses the x values on y, the axis that the
    robot's 90-degree symmetry makes equivalent to x.  :meth:`paper_literal`
    gives Table 2 as printed.

    Parameters
    ----------
    kp, kd : float or 3 floats
        k_p [N/m^alpha1], k_d [N (s/m)^alpha2]; > 0.
    alpha1, alpha2 : float or 3 floats
        Exponents, 0 < alpha <= 2 (alpha = 1 is linear).
    delta1, delta2 : float or 3 floats
        Widths of the linear region [m], [m/s]; >= 0.
    """

    kp: Any = 1e5
    kd: Any = 5e3
    alpha1: Any = 0.1
    alpha2: Any = 0.5
    delta1: Any = (9e-4, 9e-4, 3e-4)
    delta2: Any = (416e-4, 416e-4, 324e-4)
    limits: ClassVar = {
        "kp": {"positive": True},
        "kd": {"positive": True},
        "alpha1": {"positive": True, "upper": 2.0},
        "alpha2": {"positive": True, "upper": 2.0},
        "delta1": {"nonneg": True},
        "delta2": {"nonneg": True},
    }

    def derived(self) -> list[tuple[float, float, float]]:
        """fal's slopes inside the linear regions and Phi's corner (``laws.fal_slope``, ``laws.fal_corner``).

        Computed once per gains instead of at every sample, by the laws'
        own Python (``py_func``: libm's ``pow``, which the compiled laws call
        too, so the same bits, inf where it overflows, tests/test_control.py;
        compiling the two for a call from Python would lengthen a cold run).
        """
        a1, a2, d1, d2 = self.alpha1, self.alpha2, self.delta1, self.delta2
        slope, corner = _as_compiled(laws.fal_slope), _as_compiled(laws.fal_corner)
        return [
            tuple(slope(a, d) for a, d in zip(a1, d1)),
            tuple(slope(a, d) for a, d in zip(a2, d2)),
            tuple(corner(a, d) for a, d in zip(a1, d1)),
        ]

    def _rows(self) -> list:
        # packed(): rows 0-5 the fields above, 6-8 derived() (where the nonlinear laws read them), then a
        # subclass's own fields and the rows its derived() adds after these three (super().derived() + [...]),
        # so the built-in laws read the same rows in any subclass
        own = [f.name for f in fields(NonlinearGains)]
        derived = list(self.derived())
        rows = [getattr(self, n) for n in own] + derived[:3]
        return rows + [getattr(self, f.name) for f in fields(self) if f.name not in own] + derived[3:]

    @classmethod
    def paper_literal(cls) -> NonlinearGains:
        """Table 2 exactly as printed, delta_y = 0 included."""
        return cls(delta1=(9e-4, 0.0, 3e-4), delta2=(416e-4, 0.0, 324e-4))


# ---- controllers ----------------------------------------------------------


class ModelTerms(NamedTuple):
    """Model quantities a law sees at the controller's sample of the state."""

    M: np.ndarray  # (3, 3) mass matrix [kg]
    C: np.ndarray  # (3, 3) Coriolis matrix [kg/s]


def _static(cls, name):
    v = inspect.getattr_static(cls, name, None)
    return v.__func__ if isinstance(v, staticmethod) else v


#: How par4 calls a controller's functions: (name, number of positional arguments, the call).
_CALLS = {
    "law": (10, "law(t, X, V, Xr, Vr, Ar, M, C, g, F)"),
    "state_law": (11, "law(t, X, V, Xr, Vr, Ar, M, C, g, F, s) (a law with a state)"),
    "update": (15, "update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s)"),
    "torque_law": (8, "law(t, q, qd, qr, qdr, g, tau, s) (a law on the motor angles, output = 'torque')"),
    "torque_update": (10, "update(t, h, q, qd, qr, qdr, g, tau_cmd, tau, s) (output = 'torque')"),
    "potential": (3, "potential(e, ed, g) -> (P, dP/dt)"),
}


def _compiled(f, where: str, role: str = "law"):
    if f is None:
        return f
    if not callable(f):
        raise ConfigError(f"{where} = {f!r}: expected a function (a numba @njit function or plain Python)")
    n, call = _CALLS[role]
    py = getattr(f, "py_func", f)
    try:
        sig = inspect.signature(py)
    except ValueError:  # no signature to read (a builtin): numba says more when it compiles it
        sig = None
    if sig is not None:
        if any(p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) for p in sig.parameters.values()):
            raise ConfigError(
                f"{where}: takes {py.__name__}{sig}; numba compiles no *args or **kwargs law: name the arguments, "
                f"as par4 calls {call}"
            )
        try:
            sig.bind(*([None] * n))
        except TypeError:
            raise ConfigError(f"{where}: takes {py.__name__}{sig}; par4 calls {call}") from None
    if isinstance(f, Dispatcher):
        return f
    return njit(cache=True, error_model="numpy")(f)


@dataclass(frozen=True)
class Controller:
    """Base of every controller: ``gains`` plus the class attributes ``name``, ``law``, ``potential``.

    Parameters
    ----------
    gains : Gains
        The controller's gains (a subclass declares the type and default).

    Notes
    -----
    ``law(t, X, V, Xr, Vr, Ar, M, C, g, F)`` writes the plate force F (3,)
    [N]; ``potential(e, ed, g) -> (P, dP/dt)`` is the position part of the
    Lyapunov function V = 1/2 e'^T M e' + P(e) of eq (39).  Without a
    potential the recorded V(t) and V'(t) are NaN.  A plain Python law is
    compiled with numba when the class is defined.

    A controller with a state sets ``update``; its law then takes the state
    as an 11th argument, ``law(t, X, V, Xr, Vr, Ar, M, C, g, F, s)``, and
    reads it; ``update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s)``
    writes it, once per control sample of period h [s], ``update_order``
    ``"after"`` the command (it sees this sample's force F, the distributed
    torques tau_cmd and the saturated ones tau, before any delay) or
    ``"before"`` it (it sees the previous sample's; zeros at the first).
    J is J_m (m, 3) at the controller's state.  ``s`` is a float64 vector of
    :meth:`state_size` entries, from :meth:`initial_state`; a law with a
    state runs sampled control only (``control_dt > 0``).
    """

    gains: Gains = field(default_factory=Gains)
    name: ClassVar[str] = ""
    law: ClassVar[Any] = None
    potential: ClassVar[Any] = None
    #: Whether the loop adds the robot's gravity and friction to the law's force, G(X) + J_m^T tau_f
    #: (par4.model.terms.add_load_force): True for the model-based laws, which feed the model forward.
    compensates: ClassVar[bool] = False
    update: ClassVar[Any] = None
    update_order: ClassVar[str] = "after"
    output: ClassVar[str] = "force"

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        law = _static(cls, "law")
        if law is None:
            return
        upd = _static(cls, "update")
        if upd is not None and cls.update_order not in ("before", "after"):
            raise ConfigError(
                f"{cls.__qualname__}.update_order = {cls.update_order!r}: expected 'before' or 'after' (the command)"
            )
        if cls.output not in ("force", "torque"):
            raise ConfigError(
                f"{cls.__qualname__}.output = {cls.output!r}: expected 'force' (the plate force F, distributed by "
                "eq 18) or 'torque' (the motor torques, from the motor angles)"
            )
        if cls.output == "torque" and upd is None:
            raise ConfigError(
                f"{cls.__qualname__}: a law with output = 'torque' needs an update (loop.no_joint_update when it "
                "has no state)"
            )
        torque = cls.output == "torque"
        role = "law" if upd is None else ("torque_law" if torque else "state_law")
        cls.law = staticmethod(_compiled(law, f"{cls.__qualname__}.law", role))  # type: ignore[assignment]
        pot = _static(cls, "potential")
        cls.potential = staticmethod(_compiled(pot, f"{cls.__qualname__}.potential", "potential"))  # type: ignore[assignment]
        urole = "torque_update" if torque else "update"
        cls.update = staticmethod(_compiled(upd, f"{cls.__qualname__}.update", urole))  # type: ignore[assignment]

    @classmethod
    def state_update(cls) -> Any:
        """The update of a controller with a state (a numba dispatcher), or None."""
        return _static(cls, "update")

    @property
    def stateful(self) -> bool:
        """Whether the controller has a state (an ``update``)."""
        return self.state_update() is not None

    def state_size(self, robot) -> int:
        """Entries of the state vector for ``robot`` (0: no state); a controller with a state overrides it."""
        return 0

    def initial_state(self, robot, X0, V0) -> np.ndarray:
        """The state at the run's start (plate at X0 with rate V0): zeros unless a controller says otherwise."""
        return np.zeros(self.state_size(robot))

    def state_labels(self, robot) -> list[str]:
        """A name for each entry of the state (its documented layout): ``s0``, ``s1``, ... unless overridden."""
        return [f"s{i}" for i in range(self.state_size(robot))]

    def checked_state(self, robot, X0, V0) -> np.ndarray:
        """:meth:`initial_state` checked: a finite float64 vector of :meth:`state_size` entries (a fresh copy)."""
        n = self.state_size(robot)
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ConfigError(f"controller {self.key()}: state_size = {n!r}; expected an integer >= 0")
        if not self.stateful and n:
            raise ConfigError(f"controller {self.key()}: state_size = {n} but no update; a state needs an update")
        s0 = np.array(self.initial_state(robot, np.asarray(X0, dtype=float), np.asarray(V0, dtype=float)), dtype=float)
        if s0.shape != (n,) or not np.all(np.isfinite(s0)):
            raise ConfigError(
                f"controller {self.key()}: initial_state gave {s0.tolist()!r}; expected {n} finite numbers (state_size)"
            )
        return np.ascontiguousarray(s0)

    @classmethod
    def laws(cls) -> tuple[Any, Any]:
        """(law, potential or None), as numba dispatchers."""
        return _static(cls, "law"), _static(cls, "potential")

    @classmethod
    def key(cls) -> str:
        """How scenario files and the CLI name this controller: its registered name or ``module:Class``."""
        if CONTROLLERS.get(cls.name) is cls:
            return cls.name
        return f"{cls.__module__}:{cls.__qualname__}"

    @classmethod
    def import_key(cls) -> str:
        """How a scenario file names this controller so that a fresh process finds it.

        par4's own controllers by their registered name; any other class by
        ``module:Class`` (a user's controller registered under a name is
        known only to a process that has imported its module).
        """
        if CONTROLLERS.get(cls.name) is cls and cls.__module__.startswith("par4."):
            return cls.name
        return f"{cls.__module__}:{cls.__qualname__}"

    @classmethod
    def law_fingerprint(cls) -> str:
        """A hash of the source files of the law and the potential (names a compiled kernel in the cache)."""
        h = hashlib.sha1()
        for f in (*cls.laws(), *((cls.state_update(),) if cls.state_update() is not None else ())):
            if f is None:
                h.update(b"none")
                continue
            py = f.py_func
            h.update(f"{py.__module__}:{py.__qualname__}".encode())
            try:
                h.update(Path(inspect.getfile(py)).read_bytes())
            except (OSError, TypeError):
                h.update(py.__code__.co_code)
        return h.hexdigest()[:16]

    @property
    def nonlinear(self) -> bool:
        """Whether the gains are those of the nonlinear laws (alpha, delta per axis)."""
        return isinstance(self.gains, NonlinearGains)

    def packed_gains(self) -> np.ndarray:
        """The gains as the law sees them, (k, 3)."""
        return self.gains.packed()

    def force(self, t, X, V, ref, terms, state=None) -> np.ndarray:
        """The plate force [N] of the law at (t, X, V), reference (X_d, X_d', X_d''), model terms (.M, .C).

        A controller with a state reads ``state`` (its vector; required then, not written).
        """
        F = np.zeros(3)  # as the loop: a component the law leaves unwritten is 0
        law, _ = self.laws()
        f64 = lambda a: np.ascontiguousarray(a, dtype=float)  # noqa: E731
        args = [
            float(t),
            f64(X),
            f64(V),
            f64(ref[0]),
            f64(ref[1]),
            f64(ref[2]),
            f64(terms.M),
            f64(terms.C),
            self.packed_gains(),
            F,
        ]
        if self.stateful:
            if state is None:
                raise ConfigError(f"controller {self.key()}: force() of a law with a state needs state=")
            args.append(np.array(state, dtype=float))
        law(*args)
        return F

    def potential_terms(self, e, ed) -> tuple[float, float]:
        """(P(e), dP/dt) of eq (39); NaN without a potential."""
        _, pot = self.laws()
        if pot is None:
            return float("nan"), float("nan")
        P, Pd = pot(np.ascontiguousarray(e, dtype=float), np.ascontiguousarray(ed, dtype=float), self.packed_gains())
        return float(P), float(Pd)

    def potential_value(self, e) -> float:
        """integral_0^e eta^T K_p(eta) d eta, eq (38)."""
        return self.potential_terms(e, np.zeros(3))[0]

    def potential_rate(self, e, ed) -> float:
        """d/dt of :meth:`potential_value`: e'^T K_p(e) e."""
        return self.potential_terms(e, ed)[1]

    def to_dict(self) -> dict:
        """{"name": key, **gains}."""
        return {"name": self.key(), **self.gains.to_dict()}


#: The registry of controllers, by name.
CONTROLLERS: dict[str, type[Controller]] = {}
#: The controllers ``par4 compare`` and ``par4 validate`` run when none are named: the paper's and its baselines
#: (the laws with memory, pid, adrc, joint_pd and joint_pid, are named to be run).
DEFAULT_CONTROLLERS = ("apd", "anpd", "nanpd", "napd", "ctc")


def _same_definition(a: type, b: type) -> bool:
    """Whether two classes are one definition: the same module re-imported, or one file imported under two
    module names (``examples.custom_controller`` and ``custom_controller`` with ``examples/`` on the path)."""
    if (a.__module__, a.__qualname__) == (b.__module__, b.__qualname__):
        return True
    try:
        fa, fb = inspect.getsourcefile(a), inspect.getsourcefile(b)
        return a.__qualname__ == b.__qualname__ and fa is not None and fb is not None and Path(fa).samefile(fb)
    except (TypeError, OSError):  # a class without a file (defined in an interpreter), a file gone
        return False


def register(cls: type[Controller]) -> type[Controller]:
    """Add a controller class to :data:`CONTROLLERS` under ``cls.name`` (usable as a decorator).

    Raises
    ------
    ConfigError
        If the class has no name or law, or the name is taken by another class.
    """
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ConfigError(f"register({cls!r}): expected a subclass of par4.control.Controller")
    if not cls.name or cls.laws()[0] is None:
        raise ConfigError(f"register({cls.__qualname__}): a controller needs a name and a law")
    if not isinstance(cls.name, str) or any(c in cls.name for c in ":., ") or cls.name != cls.name.strip():
        raise ConfigError(
            f"register({cls.__qualname__}): name {cls.name!r}: expected a plain word (letters, digits, _ or -); "
            "':' and '.' mean MODULE:CLASS"
        )
    old = CONTROLLERS.get(cls.name)
    if old is not None and old is not cls and not _same_definition(old, cls):
        raise ConfigError(f"controller name {cls.name!r} is already registered for {old.__module__}.{old.__qualname__}")
    CONTROLLERS[cls.name] = cls
    return cls


@register
@dataclass(frozen=True)
class APD(Controller):
    """Augmented PD, eq (49) with constant gains: F = M X_d'' + C X_d' + K_p e + K_d e'."""

    gains: LinearGains = field(default_factory=LinearGains)
    name: ClassVar[str] = "apd"
    compensates: ClassVar[bool] = True
    law: ClassVar = laws.apd_law
    potential: ClassVar = laws.linear_potential


@register
@dataclass(frozen=True)
class ANPD(Controller):
    """Augmented nonlinear PD, eq (49): F = M X_d'' + C X_d' + K_p(e) e + K_d(e') e'."""

    gains: NonlinearGains = field(default_factory=NonlinearGains)
    name: ClassVar[str] = "anpd"
    compensates: ClassVar[bool] = True
    law: ClassVar = laws.anpd_law
    potential: ClassVar = laws.fal_potential


@register
@dataclass(frozen=True)
class NANPD(Controller):
    """Non-augmented nonlinear PD, eq (50): F = K_p(e) e + K_d(e') e'."""

    gains: NonlinearGains = field(default_factory=NonlinearGains)
    name: ClassVar[str] = "nanpd"
    law: ClassVar = laws.nanpd_law
    potential: ClassVar = laws.fal_potential


@register
@dataclass(frozen=True)
class NAPD(Controller):
    """Plain PD, eq (50) with constant gains: F = K_p e + K_d e' (APD's gains)."""

    gains: LinearGains = field(default_factory=LinearGains)
    name: ClassVar[str] = "napd"
    law: ClassVar = laws.napd_law
    potential: ClassVar = laws.linear_potential


@register
@dataclass(frozen=True)
class CTC(Controller):
    """Computed torque: F = M (X_d'' + K_d e' + K_p e) + C X'.

    With the exact model the error obeys e'' + K_d e' + K_p e = 0 on every axis.
    Default gains: a critically damped 100 rad/s error response
    (K_p = 1e4 1/s^2, K_d = 200 1/s), not from the paper.
    """

    gains: LinearGains = field(default_factory=lambda: LinearGains(kp=1e4, kd=200.0))
    name: ClassVar[str] = "ctc"
    compensates: ClassVar[bool] = True
    law: ClassVar = laws.ctc_law
    potential: ClassVar = laws.linear_potential


@dataclass(frozen=True)
class PIDGains(Gains):
    """Gains of the task-space PID: APD's K_p and K_d, an integral gain and the anti-windup's time constant.

    Parameters
    ----------
    kp, kd : float or 3 floats
        As :class:`LinearGains` [N/m], [N s/m]; > 0.  Defaults: APD's.
    ki : float or 3 floats
        Integral gain [N/(m s)], >= 0 (0: APD).  Default 2e5: the integral's
        zero at ki / kp = 10 rad/s, a decade below the PD's corner.
    tt : float or 3 floats
        Anti-windup [s]: > 0 back-calculation with this tracking time
        constant (the force the saturation removed, divided by ki tt, bleeds
        the integral); 0 (default) conditional integration (the integral
        holds on a saturated sample unless the step unwinds it).
    """

    kp: Any = 2e4
    kd: Any = 150.0
    ki: Any = 2e5
    tt: Any = 0.0
    limits: ClassVar = {
        "kp": {"positive": True},
        "kd": {"positive": True},
        "ki": {"nonneg": True},
        "tt": {"nonneg": True},
    }

    def derived(self) -> list[tuple[float, float, float]]:
        """1 / (ki tt), the back-calculation's gain (0 where tt or ki is 0)."""
        inv = [1.0 / (k * t) if k > 0 and t > 0 else 0.0 for k, t in zip(self.ki, self.tt)]
        return [(inv[0], inv[1], inv[2])]


@register
@dataclass(frozen=True)
class PID(Controller):
    """Task-space PID with APD's feed-forward: F = M X_d'' + C X_d' + K_p e + K_d e' + K_i integral(e).

    State (3 entries): the integral of e per axis [m s], ``z_x, z_y, z_z``,
    from 0, advanced after each command by forward Euler, z += h e, with
    anti-windup (:class:`PIDGains`).
    """

    gains: PIDGains = field(default_factory=PIDGains)
    name: ClassVar[str] = "pid"
    compensates: ClassVar[bool] = True
    law: ClassVar = laws.pid_law
    potential: ClassVar = laws.linear_potential
    update: ClassVar = laws.pid_update
    update_order: ClassVar[str] = "after"

    def state_size(self, robot) -> int:
        """3: the integral of each axis's error."""
        return 3

    def state_labels(self, robot) -> list[str]:
        """``z_x``, ``z_y``, ``z_z``."""
        return ["z_x", "z_y", "z_z"]


def _flag(name: str, value: tuple) -> tuple:
    if not all(v in (0.0, 1.0) for v in value):
        raise ConfigError(f"gains.{name} = {list(value)!r}: expected 0 or 1")
    return value


@dataclass(frozen=True)
class ADRCGains(Gains):
    """Gains of Han's ADRC per plate axis: eq (20)'s fal error feedback, the ESO's bandwidth, the input gain.

    Parameters
    ----------
    kp, kd : float or 3 floats
        Error feedback on the observer's estimates, a = X_d'' + kp fal(X_d - z1, alpha1, delta1)
        + kd fal(X_d' - z2, alpha2, delta2) - z3 (accelerations: with alpha = 1, kp = wc^2
        [1/s^2] and kd = 2 wc [1/s] place both poles at -wc).  Defaults: wc = 100 rad/s.
    alpha1, alpha2, delta1, delta2 : float or 3 floats
        fal's exponents (0, 2] and linear regions [m], [m/s] (eq 20).  Defaults: alpha = 1,
        the linear feedback (delta then does not matter); the paper's nonlinear values are
        a tuning option.
    wo : float or 3 floats
        Observer bandwidth [rad/s], > 0: beta = (3 wo, 3 wo^2, wo^3), the ESO's poles all
        at -wo (Gao 2003).  Default 600 (6 wc).
    b0 : float or 3 floats
        Nominal inverse mass [1/kg] of the model-free ADRC (model = 0), > 0.  Default 0.25.
    model : 0 or 1
        1 (default): the model as the nominal input gain, F = M a + C X' and the ESO's input
        M^-1 (F - C X'); 0: the classic model-free ADRC, F = a / b0, input b0 F.  One value
        for the three axes.
    eso : 0 or 1 per axis
        0 (default): the linear ESO; 1: Han's nonlinear ESO, fal(e, 0.5, delta0) and
        fal(e, 0.25, delta0) in its second and third rows (scaled to be the linear one inside
        |e| <= delta0).
    delta0 : float or 3 floats
        The nonlinear ESO's linear region [m], > 0.  Default 1e-3.
    td : float or 3 floats
        The tracking differentiator's speed [rad/s], >= 0: 0 (default) none, the law sees the
        reference as it is; > 0, the reference through v1'' = -td^2 (v1 - X_d) - 2 td v1'
        (critically damped, both poles at -td, from the start pose at rest), whose v1, v1' and
        v1'' the feedback and the feed-forward use: a step of the reference becomes a smooth
        transition instead of a kick.
    """

    kp: Any = 1e4
    kd: Any = 200.0
    alpha1: Any = 1.0
    alpha2: Any = 1.0
    delta1: Any = 1e-3
    delta2: Any = 1e-2
    wo: Any = 600.0
    b0: Any = 0.25
    model: Any = 1.0
    eso: Any = 0.0
    delta0: Any = 1e-3
    td: Any = 0.0
    limits: ClassVar = {
        "kp": {"positive": True},
        "kd": {"positive": True},
        "alpha1": {"positive": True, "upper": 2.0},
        "alpha2": {"positive": True, "upper": 2.0},
        "delta1": {"nonneg": True},
        "delta2": {"nonneg": True},
        "wo": {"positive": True},
        "b0": {"positive": True},
        "delta0": {"positive": True},
        "td": {"nonneg": True},
    }

    def __post_init__(self) -> None:
        super().__post_init__()
        _flag("model", self.model)
        _flag("eso", self.eso)
        if len(set(self.model)) != 1:
            raise ConfigError(f"gains.model = {list(self.model)!r}: expected one value (0 or 1) for the three axes")

    def derived(self) -> list[tuple[float, float, float]]:
        """fal's slopes (feedback, nonlinear ESO), the ESO's beta1..3 and the nonlinear ESO's scales."""
        slope = _as_compiled(laws.fal_slope)
        return [
            tuple(slope(a, d) for a, d in zip(self.alpha1, self.delta1)),
            tuple(slope(a, d) for a, d in zip(self.alpha2, self.delta2)),
            tuple(3.0 * w for w in self.wo),
            tuple(3.0 * w * w for w in self.wo),
            tuple(w * w * w for w in self.wo),
            tuple(slope(0.5, d) for d in self.delta0),
            tuple(slope(0.25, d) for d in self.delta0),
            tuple(d**0.5 for d in self.delta0),
            tuple(d**0.75 for d in self.delta0),
        ]


@register
@dataclass(frozen=True)
class ADRC(Controller):
    """Han's active disturbance rejection control per plate axis, with an extended state observer (ESO).

    Each axis is X_i'' = z3_i + u_i: u the input's acceleration (through the model, or b0 F), z3 the
    total disturbance (model error, gravity, payload, friction) the ESO estimates and the law cancels;
    eq (20)'s fal feedback acts on the estimates (:class:`ADRCGains`).

    State (9 entries, the ESO's estimates): ``z1_x, z1_y, z1_z`` (position [m]), ``z2_x, z2_y, z2_z``
    (velocity [m/s]), ``z3_x, z3_y, z3_z`` (disturbance [m/s^2]); from (X0, X0', 0), advanced after each
    command by forward Euler.  With the tracking differentiator (``td`` > 0 on an axis) 6 more:
    ``v1_x .. v1_z`` and ``v2_x .. v2_z``, the reference as the law sees it, from (X0, X0').
    """

    gains: ADRCGains = field(default_factory=ADRCGains)
    name: ClassVar[str] = "adrc"
    law: ClassVar = laws.adrc_law
    update: ClassVar = laws.adrc_update
    update_order: ClassVar[str] = "after"

    @property
    def _has_td(self) -> bool:
        return any(v > 0 for v in self.gains.td)

    def state_size(self, robot) -> int:
        """9: z1, z2, z3 per axis; 15 with the tracking differentiator (v1, v2 per axis)."""
        return 15 if self._has_td else 9

    def initial_state(self, robot, X0, V0) -> np.ndarray:
        """z1 = X0, z2 = X0', z3 = 0 (and v1 = X0, v2 = X0')."""
        parts = [X0, V0, np.zeros(3)] + ([X0, V0] if self._has_td else [])
        return np.concatenate(parts).astype(float)

    def state_labels(self, robot) -> list[str]:
        """``z1_x`` ... ``z3_z`` (then ``v1_x`` ... ``v2_z``)."""
        z = [f"z{j}_{a}" for j in (1, 2, 3) for a in "xyz"]
        return z + ([f"v{j}_{a}" for j in (1, 2) for a in "xyz"] if self._has_td else [])


@dataclass(frozen=True)
class JointGains(Gains):
    """Gains of the decentralised joint laws: one value for every motor.

    Parameters
    ----------
    kp : float
        Angle stiffness [N m/rad], > 0.  Default 800: about APD's 2e4 N/m at
        the plate through J_m^T J_m (its eigenvalues 18-38 (rad/m)^2 at the
        paper's start).
    kd : float
        Damping [N m s/rad], > 0.  Default 6.
    ki : float
        Integral gain [N m/(rad s)], >= 0 (joint_pid only).  Default 8000
        (ki / kp = 10 rad/s).
    """

    kp: Any = 800.0
    kd: Any = 6.0
    ki: Any = 8000.0
    limits: ClassVar = {"kp": {"positive": True}, "kd": {"positive": True}, "ki": {"nonneg": True}}

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in fields(self):
            v = getattr(self, f.name)
            if len(set(v)) != 1:
                raise ConfigError(
                    f"gains.{f.name} = {list(v)!r}: expected one value, the same for every motor (a joint law's "
                    "gains are per motor, not per plate axis)"
                )


@register
@dataclass(frozen=True)
class JointPD(Controller):
    """Decentralised joint PD on the motor angles: tau_i = k_p (q_d,i - q_i) + k_d (q_d,i' - q_i').

    The reference angles and rates come from the inverse kinematics of the
    reference (eq 5); the law writes the motor torques, so the distribution
    (eq 18) is skipped (the run's message says so).  On a robot with gravity
    or friction, the loads are fed forward in motor torques: each motor's
    tau_L = w_e cos q_i + b q_i' + c sign(q_i') and the plate's weight
    distributed by eq (18), as an industrial joint PD with gravity
    feed-forward does (none on the paper's robot, which has neither).
    """

    gains: JointGains = field(default_factory=JointGains)
    name: ClassVar[str] = "joint_pd"
    compensates: ClassVar[bool] = True
    law: ClassVar = laws.joint_pd_law
    update: ClassVar = laws.no_joint_update
    output: ClassVar[str] = "torque"


@register
@dataclass(frozen=True)
class JointPID(Controller):
    """Decentralised joint PID: :class:`JointPD` plus k_i times the integral of each motor's angle error.

    State (robot.n entries): the integral of q_d,i - q_i per motor [rad s],
    ``z_1 .. z_n``, from 0, advanced after each command, held while the
    motor saturates unless the step unwinds it.
    """

    gains: JointGains = field(default_factory=JointGains)
    name: ClassVar[str] = "joint_pid"
    compensates: ClassVar[bool] = True
    law: ClassVar = laws.joint_pid_law
    update: ClassVar = laws.joint_pid_update
    output: ClassVar[str] = "torque"

    def state_size(self, robot) -> int:
        """robot.n: one integral per motor."""
        return int(robot.n)

    def state_labels(self, robot) -> list[str]:
        """``z_1`` .. ``z_n``."""
        return [f"z_{i + 1}" for i in range(robot.n)]


def resolve_controller(spec, where: str | None = None) -> type[Controller]:
    """A controller class from a registered name (case-insensitive), ``module:Class``, or a class.

    ``where`` names the input in the error message (a scenario key).

    Raises
    ------
    ConfigError
        Naming the spec and what exists, when it cannot be found or is not a controller.
    """
    if isinstance(spec, type):
        if issubclass(spec, Controller) and spec.laws()[0] is not None:
            return spec
        raise ConfigError(f"controller {spec!r}: expected a par4.control.Controller subclass with a law")
    key = str(spec).strip()
    if key.lower() in CONTROLLERS:
        return CONTROLLERS[key.lower()]
    if ":" not in key:
        choices = f"choose one of {', '.join(CONTROLLERS)} or give MODULE:CLASS (e.g. mypkg.laws:MyPD) for your own"
        if where is None:
            raise ConfigError(f"controller {spec!r}: unknown; {choices}")
        if where.startswith("controllers."):
            raise ConfigError(f"{where}: unknown controller; {choices}")
        raise ConfigError(f"{where}: {spec!r} is unknown; {choices}")
    mod, _, attr = key.partition(":")
    if str(Path.cwd()) not in sys.path and "" not in sys.path:
        sys.path.insert(0, str(Path.cwd()))
    try:
        module = importlib.import_module(mod)
    except Exception as exc:  # an import error in a user's module is their input error
        raise ConfigError(f"controller {spec!r}: cannot import module {mod!r}: {type(exc).__name__}: {exc}") from None
    obj: Any = module
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ConfigError(f"controller {spec!r}: module {mod!r} has no attribute {attr!r}")
    if not (isinstance(obj, type) and issubclass(obj, Controller)) or obj.laws()[0] is None:
        raise ConfigError(f"controller {spec!r}: {attr} is not a par4.control.Controller subclass with a law")
    return obj


def make_controller(name, gains: dict | None = None, *, table: str | None = None) -> Controller:
    """Build a controller, optionally overriding some of its gains.

    Parameters
    ----------
    name : str or Controller subclass
        A name in :data:`CONTROLLERS` (case-insensitive), ``module:Class``, or the class.
    gains : dict, optional
        Gain fields to override, e.g. ``{"kp": 3e4}``; a ``"preset"`` key with
        value ``"paper-literal"`` starts a nonlinear controller from Table 2 as
        printed (delta_y = 0).
    table : str, optional
        The name of the table the gains come from, for messages
        (``controllers.<table>.kp``; default: ``name``).
    """
    cls = resolve_controller(name)
    # the messages name the table as the file or the call does ([controllers."mod:Class"] for an import path)
    label = str(name) if isinstance(name, str) else cls.key()
    key = f'"{label}"' if any(c in label for c in ".: ") else label
    prefix = table if table is not None else f"controllers.{key}"  # a study's table names its label (anpd_lit)
    default = cls()
    if not gains:
        return default
    if not isinstance(gains, dict):
        raise ConfigError(f"{prefix} = {gains!r}: expected a table of gain overrides")
    gains = dict(gains)
    preset = gains.pop("preset", None)
    base = default.gains
    if preset is not None:
        if preset != "paper-literal" or not isinstance(base, NonlinearGains):
            raise ConfigError(
                f"{prefix}.preset = {preset!r}: the only preset is 'paper-literal', "
                "for the nonlinear controllers (anpd, nanpd)"
            )
        base = NonlinearGains.paper_literal()
    known = {f.name for f in fields(base)}
    for k in gains:
        if k not in known:
            raise ConfigError(f"{prefix}.{k}: unknown gain; {label} accepts {', '.join(sorted(known))}")
    try:
        new = replace(base, **gains)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("gains.", f"{prefix}.", 1)) from None
    return cls(gains=new)
