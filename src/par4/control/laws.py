"""The control laws, written once: Han's fal (eq 20), the PD laws of eqs (49)-(50), CTC, their potentials.

Each law is a numba function of plain floats and small arrays.  The compiled
closed loop calls it directly; the NumPy API (:func:`fal`,
:meth:`par4.control.Controller.force`) calls the same function; the
interpreted engine runs its Python source.

A controller law has the signature (see ``docs/architecture.md``)::

    law(t, X, V, Xr, Vr, Ar, M, C, g, F) -> None

t [s]; X, V the measured plate position and velocity (3,); Xr, Vr, Ar the
reference position, velocity and acceleration at t (3,); M, C the model's
mass and Coriolis matrices at (X, V) (3, 3); g the gains, one row per field
of the gains dataclass (then its derived rows, constants of the gains such
as :func:`fal_slope`) and one column per axis (k, 3); F (3,) receives the
plate force [N].  A potential, for V(t) of eq (39), is::

    potential(e, ed, g) -> (P, dP/dt)

with e = Xr - X and ed = Vr - V (3,).  Sign convention of the paper:
e = X_d - X, e' = X_d' - X'.
"""

from __future__ import annotations

import math

from numba import njit, vectorize

from par4.compiling import scalar_law

__all__ = [
    "fal",
    "fal_integral",
    "nonlinear_gain",
    "fal_scalar",
    "fal_sloped",
    "fal_power",
    "fal_slope",
    "fal_corner",
    "fal_integral_scalar",
    "fal_integral_sloped",
    "nonlinear_gain_scalar",
    "apd_law",
    "napd_law",
    "anpd_law",
    "nanpd_law",
    "ctc_law",
    "linear_potential",
    "fal_potential",
]


@scalar_law
def fal_slope(alpha, delta):
    """delta^(alpha - 1), the slope of fal inside its linear region (0 for delta = 0): a constant of the gains.

    :class:`par4.control.NonlinearGains` packs it (and :func:`fal_corner`)
    with the gains, so the compiled laws do not raise delta to a power at
    every sample: the laws call :func:`fal_sloped` with it.
    """
    return delta ** (alpha - 1.0) if delta > 0 else 0.0


@scalar_law
def fal_corner(alpha, delta):
    """delta^(alpha + 1), twice the potential Phi at the edge of the linear region (0 for delta = 0)."""
    return delta ** (alpha + 1.0) if delta > 0 else 0.0


@scalar_law
def fal_power(ax, alpha):
    """ax^alpha for ax >= 0: libm's ``pow``, or the square root where alpha = 0.5.

    The square root is correctly rounded (``pow`` is within an ulp) and an
    instruction rather than a libm call; NumPy's ``power`` takes
    the same shortcut for that exponent.  alpha = 0.5 is the paper's alpha_2,
    so a saturated ANPD or NANPD run spends half its ``pow`` calls here.
    """
    return math.sqrt(ax) if alpha == 0.5 else ax**alpha


@scalar_law
def fal_sloped(x, alpha, delta, slope):
    """Han's fal of one number, eq (20), with the linear region's slope ``slope`` = :func:`fal_slope` given."""
    # |x|^alpha sign(x) outside the linear region, x delta^(alpha-1) inside
    ax = abs(x)
    if ax > delta:
        return fal_power(ax, alpha) * (1.0 if x > 0 else -1.0)
    if delta > 0:
        return x * slope
    return 0.0


@scalar_law
def fal_scalar(x, alpha, delta):
    """Han's fal of one number, eq (20) (:func:`fal_sloped`, the slope computed where it is needed)."""
    return fal_sloped(x, alpha, delta, fal_slope(alpha, delta) if abs(x) <= delta else 0.0)


@scalar_law
def fal_integral_sloped(x, alpha, delta, slope, corner):
    """integral_0^x fal(s) ds of one number, eq (38), given :func:`fal_slope` and :func:`fal_corner`.

    Inside delta: x^2 delta^(alpha-1) / 2; outside:
    delta^(alpha+1)/2 + (|x|^(alpha+1) - delta^(alpha+1)) / (alpha+1).
    """
    ax = abs(x)
    if ax > delta:
        return 0.5 * corner + (ax ** (alpha + 1.0) - corner) / (alpha + 1.0)
    if delta > 0:
        return 0.5 * ax * ax * slope
    return 0.0


@scalar_law
def fal_integral_scalar(x, alpha, delta):
    """integral_0^x fal(s) ds of one number, the potential of eq (38) (:func:`fal_integral_sloped`)."""
    return fal_integral_sloped(x, alpha, delta, fal_slope(alpha, delta), fal_corner(alpha, delta))


@scalar_law
def nonlinear_gain_scalar(x, k, alpha, delta):
    """K(x) of eqs (26)-(27) of one number: K(x) x = k fal(x); 0 at x = 0 when delta = 0."""
    ax = abs(x)
    if ax > delta:
        return k * ax ** (alpha - 1.0)
    if delta > 0:
        return k * delta ** (alpha - 1.0)
    return 0.0


# The ufuncs wrap the scalar laws (distinct functions: numba caches a function
# by its name, and a ufunc and an njit function of one name would collide).


@vectorize(cache=True)
def fal(x, alpha, delta):
    """Han's nonlinear function, eq (20), elementwise with NumPy broadcasting.

    fal(x) = |x|^alpha sign(x)       for |x| >  delta
             x delta^(alpha - 1)     for |x| <= delta

    The two branches meet at |x| = delta (both give delta^alpha sign x).  With
    delta = 0 the linear region shrinks to the point x = 0, where fal = 0: the
    pure power law, finite everywhere but, for alpha < 1, not Lipschitz at 0.

    Parameters
    ----------
    x : array_like
        Error or error rate.
    alpha, delta : array_like
        Broadcast against x; alpha > 0, delta >= 0.
    """
    return fal_scalar(x, alpha, delta)


@vectorize(cache=True)
def fal_integral(x, alpha, delta):
    """Phi(x) = integral_0^x fal(s) ds, the potential of eq (38), >= 0, elementwise.

    Inside delta: x^2 delta^(alpha-1) / 2; outside:
    delta^(alpha+1)/2 + (|x|^(alpha+1) - delta^(alpha+1)) / (alpha+1).
    """
    return fal_integral_scalar(x, alpha, delta)


@vectorize(cache=True)
def nonlinear_gain(x, k, alpha, delta):
    """The gain K(x) of eqs (26)-(27), elementwise: k |x|^(alpha-1) outside delta, k delta^(alpha-1) inside.

    K(x) x = k fal(x, alpha, delta).  With delta = 0 the gain at x = 0 is
    unbounded for alpha < 1; it only ever multiplies x = 0 there, so par4
    returns 0 at that point (the force is 0 either way and stays finite).
    """
    return nonlinear_gain_scalar(x, k, alpha, delta)


# ---- controller laws: gains rows are the fields of the gains dataclass -----
# LinearGains: kp, kd.  NonlinearGains: kp, kd, alpha1, alpha2, delta1, delta2, then its
# derived rows: fal_slope(alpha1, delta1), fal_slope(alpha2, delta2), fal_corner(alpha1, delta1).


@njit(cache=True, inline="always", error_model="numpy")
def _pd(X, V, Xr, Vr, g, F):
    # F = K_p e + K_d e', eq (50) with constant gains (inlined into the laws that use it)
    for i in range(3):
        F[i] = g[0, i] * (Xr[i] - X[i]) + g[1, i] * (Vr[i] - V[i])


@njit(cache=True, inline="always", error_model="numpy")
def _nonlinear_pd(X, V, Xr, Vr, g, F):
    # F = k_p fal(e, alpha1, delta1) + k_d fal(e', alpha2, delta2), eq (50)
    for i in range(3):
        F[i] = g[0, i] * fal_sloped(Xr[i] - X[i], g[2, i], g[4, i], g[6, i]) + g[1, i] * fal_sloped(
            Vr[i] - V[i], g[3, i], g[5, i], g[7, i]
        )


@njit(cache=True, error_model="numpy")
def napd_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    """Plain PD, eq (50) with constant gains: F = K_p e + K_d e'."""
    _pd(X, V, Xr, Vr, g, F)


@njit(cache=True, inline="always", error_model="numpy")
def _feedforward(Vr, Ar, M, C, F):
    # dynamic compensation along the reference, eq (22): F += M X_d'' + C X_d'
    for r in range(3):
        f = 0.0
        for c in range(3):
            f += M[r, c] * Ar[c] + C[r, c] * Vr[c]
        F[r] = F[r] + f


@njit(cache=True, error_model="numpy")
def apd_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    """Augmented PD, eq (49) with constant gains: F = M X_d'' + C X_d' + K_p e + K_d e'."""
    _pd(X, V, Xr, Vr, g, F)
    _feedforward(Vr, Ar, M, C, F)


@njit(cache=True, error_model="numpy")
def nanpd_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    """Non-augmented nonlinear PD, eq (50): F = k_p fal(e, alpha1, delta1) + k_d fal(e', alpha2, delta2)."""
    _nonlinear_pd(X, V, Xr, Vr, g, F)


@njit(cache=True, error_model="numpy")
def anpd_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    """Augmented nonlinear PD, eq (49): F = M X_d'' + C X_d' + K_p(e) e + K_d(e') e' (eqs 23-27)."""
    _nonlinear_pd(X, V, Xr, Vr, g, F)
    _feedforward(Vr, Ar, M, C, F)


@njit(cache=True, error_model="numpy")
def ctc_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    """Computed torque: F = M (X_d'' + K_d e' + K_p e) + C X'.

    With the exact model the error obeys e'' + K_d e' + K_p e = 0 on every axis.
    """
    a0 = Ar[0] + g[1, 0] * (Vr[0] - V[0]) + g[0, 0] * (Xr[0] - X[0])
    a1 = Ar[1] + g[1, 1] * (Vr[1] - V[1]) + g[0, 1] * (Xr[1] - X[1])
    a2 = Ar[2] + g[1, 2] * (Vr[2] - V[2]) + g[0, 2] * (Xr[2] - X[2])
    for r in range(3):
        F[r] = 0.0 + (M[r, 0] * a0 + C[r, 0] * V[0]) + (M[r, 1] * a1 + C[r, 1] * V[1]) + (M[r, 2] * a2 + C[r, 2] * V[2])


@njit(cache=True, error_model="numpy")
def linear_potential(e, ed, g):
    """P = sum 1/2 k_p e^2 and dP/dt = sum k_p e e' (the potential of eq 39 with constant K_p)."""
    P = 0.0
    Pd = 0.0
    for r in range(3):
        P += 0.5 * g[0, r] * e[r] * e[r]
        Pd += g[0, r] * e[r] * ed[r]
    return P, Pd


@njit(cache=True, error_model="numpy")
def fal_potential(e, ed, g):
    """P = sum k_p Phi(e) (eq 38) and dP/dt = sum k_p fal(e) e' (the nonlinear potential of eq 39)."""
    P = 0.0
    Pd = 0.0
    for r in range(3):
        P += g[0, r] * fal_integral_sloped(e[r], g[2, r], g[4, r], g[6, r], g[8, r])
        Pd += g[0, r] * fal_sloped(e[r], g[2, r], g[4, r], g[6, r]) * ed[r]
    return P, Pd
