"""Controllers: Han's fal gain (eq 20), APD/ANPD (eq 49), NANPD (eq 50) and baselines.

A controller is a frozen dataclass of gains with one method,
``force(t, X, V, ref, terms) -> F``: the plate force [N] wanted at time t for
plate position X and velocity V, given the reference ``ref = (X_d, X_d', X_d'')``
and the model terms at the current state (``terms.M``, ``terms.C``).  The
shared torque distribution (eq 18) and saturation turn F into motor torques;
the controller knows nothing of the motors.

Sign convention of the paper: e = X_d - X, e' = X_d' - X'.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, ClassVar, NamedTuple

import numpy as np

from par4.errors import ConfigError

__all__ = [
    "fal",
    "fal_integral",
    "nonlinear_gain",
    "LinearGains",
    "NonlinearGains",
    "ModelTerms",
    "APD",
    "ANPD",
    "NANPD",
    "NAPD",
    "CTC",
    "CONTROLLERS",
    "make_controller",
    "SATURATION_MODES",
    "saturate",
]


# ---- Han's nonlinear function ---------------------------------------------


def fal(x, alpha, delta):
    """Han's nonlinear function, eq (20).

    fal(x) = |x|^alpha sign(x)       for |x| >  delta
             x delta^(alpha - 1)     for |x| <= delta

    The two branches meet at |x| = delta (both give delta^alpha sign x).
    With delta = 0 the linear region shrinks to the point x = 0, where
    fal = 0: the pure power law, finite everywhere but, for alpha < 1, not
    Lipschitz at 0 (its slope there is infinite).

    Parameters
    ----------
    x : array_like
        Error or error rate.
    alpha, delta : array_like
        Broadcast against x; alpha > 0, delta >= 0.
    """
    x, alpha, delta = np.broadcast_arrays(
        np.asarray(x, dtype=float), np.asarray(alpha, dtype=float), np.asarray(delta, dtype=float)
    )
    ax = np.abs(x)
    outer = ax > delta
    with np.errstate(divide="ignore", invalid="ignore"):
        nonlin = np.power(ax, alpha) * np.sign(x)
        lin = x * np.power(np.where(delta > 0, delta, 1.0), alpha - 1.0)
    out = np.where(outer, nonlin, np.where(delta > 0, lin, 0.0))
    return out[()] if out.ndim == 0 else out


def nonlinear_gain(x, k, alpha, delta):
    """The gain K(x) of eqs (26)-(27): k |x|^(alpha-1) outside delta, k delta^(alpha-1) inside.

    K(x) x = k fal(x, alpha, delta).  With delta = 0 the gain at x = 0 is
    unbounded for alpha < 1; it only ever multiplies x = 0 there, so par4
    returns 0 at that point rather than inf (the product, the force, is 0
    either way and stays finite).
    """
    x, k, alpha, delta = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, k, alpha, delta)))
    ax = np.abs(x)
    with np.errstate(divide="ignore", invalid="ignore"):
        outer = k * np.power(ax, alpha - 1.0)
        inner = k * np.power(np.where(delta > 0, delta, 1.0), alpha - 1.0)
    out = np.where(ax > delta, outer, np.where(delta > 0, inner, 0.0))
    return out[()] if out.ndim == 0 else out


def fal_integral(x, alpha, delta):
    """Phi(x) = integral_0^x fal(s) ds, the potential of eq (38), >= 0.

    Inside delta: x^2 delta^(alpha-1) / 2; outside:
    delta^(alpha+1)/2 + (|x|^(alpha+1) - delta^(alpha+1)) / (alpha+1).
    """
    x, alpha, delta = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, alpha, delta)))
    ax = np.abs(x)
    with np.errstate(divide="ignore", invalid="ignore"):
        dpos = np.where(delta > 0, delta, 1.0)
        inner = 0.5 * ax * ax * np.power(dpos, alpha - 1.0)
        d1 = np.where(delta > 0, np.power(dpos, alpha + 1.0), 0.0)
        outer = 0.5 * d1 + (np.power(ax, alpha + 1.0) - d1) / (alpha + 1.0)
    out = np.where(ax > delta, outer, np.where(delta > 0, inner, 0.0))
    return out[()] if out.ndim == 0 else out


# ---- gains ----------------------------------------------------------------


def _vec3(name: str, value, *, positive: bool = False, nonneg: bool = False, upper=None) -> tuple:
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


class _Gains:
    """Shared helpers: per-axis vectors, validated on construction."""

    _spec: ClassVar[dict[str, dict]] = {}

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _vec3(f"gains.{f.name}", getattr(self, f.name), **self._spec[f.name]))

    def array(self, name: str) -> np.ndarray:
        return np.array(getattr(self, name))

    def to_dict(self) -> dict[str, list[float]]:
        return {f.name: list(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class LinearGains(_Gains):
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
    _spec: ClassVar = {"kp": {"positive": True}, "kd": {"positive": True}}


@dataclass(frozen=True)
class NonlinearGains(_Gains):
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
    _spec: ClassVar = {
        "kp": {"positive": True},
        "kd": {"positive": True},
        "alpha1": {"positive": True, "upper": 2.0},
        "alpha2": {"positive": True, "upper": 2.0},
        "delta1": {"nonneg": True},
        "delta2": {"nonneg": True},
    }

    @classmethod
    def paper_literal(cls) -> "NonlinearGains":
        """Table 2 exactly as printed, delta_y = 0 included."""
        return cls(delta1=(9e-4, 0.0, 3e-4), delta2=(416e-4, 0.0, 324e-4))


# ---- controllers ----------------------------------------------------------


class ModelTerms(NamedTuple):
    """Model quantities at the controller's sample of the state."""

    M: np.ndarray  # (3, 3) mass matrix [kg]
    C: np.ndarray  # (3, 3) Coriolis matrix [kg/s]


def _errors(X, V, ref):
    Xr, Vr, _ = ref
    return Xr - X, Vr - V


@dataclass(frozen=True)
class _PD:
    """Common parts: the feedback law and the potential of eq (39)."""

    name: ClassVar[str] = ""
    augmented: ClassVar[bool] = False
    nonlinear: ClassVar[bool] = False

    def feedback(self, e, ed) -> np.ndarray:
        g = self.gains
        if self.nonlinear:
            # K_p(e) e + K_d(e') e' = k_p fal(e) + k_d fal(e'), eqs (23)-(27)
            return g.array("kp") * fal(e, g.array("alpha1"), g.array("delta1")) + g.array("kd") * fal(
                ed, g.array("alpha2"), g.array("delta2")
            )
        return g.array("kp") * e + g.array("kd") * ed

    def force(self, t, X, V, ref, terms: ModelTerms) -> np.ndarray:
        e, ed = _errors(X, V, ref)
        F = self.feedback(e, ed)
        if self.augmented:
            # dynamic compensation along the reference, eq (22)
            F = F + terms.M @ ref[2] + terms.C @ ref[1]
        return F

    def potential(self, e) -> float:
        """integral_0^e eta^T K_p(eta) d eta, eq (38)."""
        g = self.gains
        if self.nonlinear:
            return float(np.sum(g.array("kp") * fal_integral(e, g.array("alpha1"), g.array("delta1"))))
        return float(0.5 * np.sum(g.array("kp") * e * e))

    def potential_rate(self, e, ed) -> float:
        """d/dt of :meth:`potential`: e'^T K_p(e) e."""
        g = self.gains
        if self.nonlinear:
            return float(np.sum(g.array("kp") * fal(e, g.array("alpha1"), g.array("delta1")) * ed))
        return float(np.sum(g.array("kp") * e * ed))

    def to_dict(self) -> dict:
        return {"name": self.name, **self.gains.to_dict()}


@dataclass(frozen=True)
class APD(_PD):
    """Augmented PD, eq (49) with constant gains: F = M X_d'' + C X_d' + K_p e + K_d e'."""

    gains: LinearGains = field(default_factory=LinearGains)
    name: ClassVar[str] = "apd"
    augmented: ClassVar[bool] = True


@dataclass(frozen=True)
class ANPD(_PD):
    """Augmented nonlinear PD, eq (49): F = M X_d'' + C X_d' + K_p(e) e + K_d(e') e'."""

    gains: NonlinearGains = field(default_factory=NonlinearGains)
    name: ClassVar[str] = "anpd"
    augmented: ClassVar[bool] = True
    nonlinear: ClassVar[bool] = True


@dataclass(frozen=True)
class NANPD(_PD):
    """Non-augmented nonlinear PD, eq (50): F = K_p(e) e + K_d(e') e'."""

    gains: NonlinearGains = field(default_factory=NonlinearGains)
    name: ClassVar[str] = "nanpd"
    nonlinear: ClassVar[bool] = True


@dataclass(frozen=True)
class NAPD(_PD):
    """Plain PD, eq (50) with constant gains: F = K_p e + K_d e' (APD's gains)."""

    gains: LinearGains = field(default_factory=LinearGains)
    name: ClassVar[str] = "napd"


@dataclass(frozen=True)
class CTC(_PD):
    """Computed torque: F = M (X_d'' + K_d e' + K_p e) + C X'.

    With the exact model the error obeys e'' + K_d e' + K_p e = 0 on every axis.
    Default gains: a critically damped 100 rad/s error response
    (K_p = 1e4 1/s^2, K_d = 200 1/s), not from the paper.
    """

    gains: LinearGains = field(default_factory=lambda: LinearGains(kp=1e4, kd=200.0))
    name: ClassVar[str] = "ctc"

    def force(self, t, X, V, ref, terms: ModelTerms) -> np.ndarray:
        e, ed = _errors(X, V, ref)
        g = self.gains
        return terms.M @ (ref[2] + g.array("kd") * ed + g.array("kp") * e) + terms.C @ V


#: The registry of controllers, by name.
CONTROLLERS: dict[str, type[_PD]] = {c.name: c for c in (APD, ANPD, NANPD, NAPD, CTC)}


def make_controller(name: str, gains: dict | None = None):
    """Build a registered controller, optionally overriding some of its gains.

    Parameters
    ----------
    name : str
        One of :data:`CONTROLLERS` (case-insensitive).
    gains : dict, optional
        Gain fields to override, e.g. ``{"kp": 3e4}``; a ``"preset"`` key with
        value ``"paper-literal"`` starts a nonlinear controller from Table 2 as
        printed (delta_y = 0).
    """
    key = str(name).lower()
    if key not in CONTROLLERS:
        raise ConfigError(f"controller {name!r}: unknown; choose one of {', '.join(CONTROLLERS)}")
    cls = CONTROLLERS[key]
    default = cls()
    if not gains:
        return default
    gains = dict(gains)
    preset = gains.pop("preset", None)
    base = default.gains
    if preset is not None:
        if preset != "paper-literal" or not cls.nonlinear:
            raise ConfigError(
                f"controllers.{key}.preset = {preset!r}: the only preset is 'paper-literal', "
                "for the nonlinear controllers (anpd, nanpd)"
            )
        base = NonlinearGains.paper_literal()
    known = {f.name for f in fields(base)}
    for k in gains:
        if k not in known:
            raise ConfigError(
                f"controllers.{key}.{k}: unknown gain; {key} accepts {', '.join(sorted(known))}"
            )
    try:
        new = replace(base, **gains)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("gains.", f"controllers.{key}.", 1)) from None
    return cls(gains=new)


# ---- saturation -----------------------------------------------------------

#: How commanded torques are limited to tau_max.
SATURATION_MODES = ("clip", "scale", "none")


def saturate(tau: np.ndarray, tau_max: float, mode: str) -> np.ndarray:
    """Apply the torque limit.

    ``clip``: each motor clipped to [-tau_max, tau_max] (a saturation block per
    motor; the direction of the plate force may change).  ``scale``: all four
    scaled by one factor so the largest hits the limit (the force direction is
    kept).  ``none``: unchanged.
    """
    if mode == "clip":
        return np.clip(tau, -tau_max, tau_max)
    if mode == "scale":
        peak = float(np.max(np.abs(tau)))
        return tau * (tau_max / peak) if peak > tau_max else tau
    if mode == "none":
        return tau
    raise ConfigError(f"saturation {mode!r}: unknown; choose one of {', '.join(SATURATION_MODES)}")

