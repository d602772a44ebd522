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
    "CONTROLLERS",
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
    """

    gains: Gains = field(default_factory=Gains)
    name: ClassVar[str] = ""
    law: ClassVar[Any] = None
    potential: ClassVar[Any] = None
    #: Whether the loop adds the robot's gravity and friction to the law's force, G(X) + J_m^T tau_f
    #: (par4.model.terms.add_load_force): True for the model-based laws, which feed the model forward.
    compensates: ClassVar[bool] = False

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        law = _static(cls, "law")
        if law is None:
            return
        cls.law = staticmethod(_compiled(law, f"{cls.__qualname__}.law"))  # type: ignore[assignment]
        pot = _static(cls, "potential")
        cls.potential = staticmethod(_compiled(pot, f"{cls.__qualname__}.potential", "potential"))  # type: ignore[assignment]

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
    def law_fingerprint(cls) -> str:
        """A hash of the source files of the law and the potential (names a compiled kernel in the cache)."""
        h = hashlib.sha1()
        for f in cls.laws():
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

    def force(self, t, X, V, ref, terms) -> np.ndarray:
        """The plate force [N] of the law at (t, X, V), reference (X_d, X_d', X_d''), model terms (.M, .C)."""
        F = np.zeros(3)  # as the loop: a component the law leaves unwritten is 0
        law, _ = self.laws()
        f64 = lambda a: np.ascontiguousarray(a, dtype=float)  # noqa: E731
        law(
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
        )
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
    if old is not None and old is not cls and old.key() != f"{cls.__module__}:{cls.__qualname__}":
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
