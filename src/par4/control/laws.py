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
from par4.model.terms import cofactor_solve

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
    "pid_law",
    "pid_update",
    "adrc_law",
    "adrc_update",
    "joint_pd_law",
    "joint_pid_law",
    "joint_pid_update",
    "no_joint_update",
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


# ---- laws with a state (par4.control.Controller.update) ---------------------------------------------
# A stateful law reads its state s (a float64 vector) and an update writes it once per control sample:
#   law(t, X, V, Xr, Vr, Ar, M, C, g, F, s)   update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s)
# h is the control period [s]; F, tau_cmd and tau the sample's force, distributed and saturated torques.


@njit(cache=True, inline="always", error_model="numpy")
def _saturation_loss(J, tau_cmd, tau, r):
    # component r of J_m^T (tau - tau_cmd): the plate force the saturation took away (0 when nothing saturated;
    # the distributions give J_m^T tau_cmd = F, so J_m^T tau = F + this)
    f = 0.0
    for i in range(J.shape[0]):
        f += J[i, r] * (tau[i] - tau_cmd[i])
    return f


# PIDGains: kp, kd, ki, tt, then the derived row 1 / (ki tt) (0 where tt = 0 or ki = 0).
# State (3): the integral of e = X_d - X per axis [m s], s[0:3] = (x, y, z).


@njit(cache=True, error_model="numpy")
def pid_law(t, X, V, Xr, Vr, Ar, M, C, g, F, s):
    """Task-space PID with APD's feed-forward: F = M X_d'' + C X_d' + K_p e + K_d e' + K_i z, z = integral of e."""
    for i in range(3):
        F[i] = g[0, i] * (Xr[i] - X[i]) + g[1, i] * (Vr[i] - V[i]) + g[2, i] * s[i]
    _feedforward(Vr, Ar, M, C, F)


@njit(cache=True, error_model="numpy")
def pid_update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s):
    """The integral z of e by forward Euler over the sample, z += h e, with anti-windup under saturation.

    tt > 0 (row 3): back-calculation, z' = e + (J_m^T (tau - tau_cmd)) / (k_i tt), the saturation's lost force
    bleeding the integral with time constant tt.  tt = 0: conditional integration, z frozen on a sample whose
    torques saturated unless the step reduces |z|.
    """
    sat = False
    for i in range(tau.shape[0]):
        if tau[i] != tau_cmd[i]:
            sat = True
    for r in range(3):
        e = Xr[r] - X[r]
        if g[3, r] > 0.0:
            s[r] = s[r] + h * (e + _saturation_loss(J, tau_cmd, tau, r) * g[4, r])
        elif not sat or e * s[r] < 0.0:
            s[r] = s[r] + h * e


# ADRCGains: kp, kd, alpha1, alpha2, delta1, delta2, wo, b0, model, eso, delta0, td (rows 0-11), then derived
# rows 12 fal_slope(alpha1, delta1), 13 fal_slope(alpha2, delta2), 14-16 beta1..3 = 3 wo, 3 wo^2, wo^3,
# 17-18 fal_slope(0.5, delta0), fal_slope(0.25, delta0), 19-20 delta0^0.5, delta0^0.75.
# State (9): the extended state observer's estimates per axis: s[0:3] z1 ~ X, s[3:6] z2 ~ X', s[6:9] z3 ~ the
# total disturbance as a plate acceleration [m/s^2]; with the tracking differentiator (td > 0, 15): s[9:12]
# v1 ~ X_d and s[12:15] v2 ~ X_d', the reference as the law sees it.


@njit(cache=True, inline="always", error_model="numpy")
def _td_acceleration(xr, v1, v2, td):
    # the linear tracking differentiator, v1'' = -td^2 (v1 - x_d) - 2 td v1': critically damped at -td
    return -td * td * (v1 - xr) - 2.0 * td * v2


@njit(cache=True, inline="always", error_model="numpy")
def _adrc_acceleration(Xr, Vr, Ar, g, s, i):
    # eq (20)'s fal error feedback on the observer's estimates, the reference's acceleration fed forward and the
    # estimated disturbance z3 cancelled: a = X_d'' + k_p fal(X_d - z1) + k_d fal(X_d' - z2) - z3; with the
    # tracking differentiator the reference is its (v1, v2, v2')
    xr, vr, ar = Xr[i], Vr[i], Ar[i]
    td = g[11, i]
    if td > 0.0:
        xr, vr, ar = s[9 + i], s[12 + i], _td_acceleration(Xr[i], s[9 + i], s[12 + i], td)
    u0 = g[0, i] * fal_sloped(xr - s[i], g[2, i], g[4, i], g[12, i]) + g[1, i] * fal_sloped(
        vr - s[3 + i], g[3, i], g[5, i], g[13, i]
    )
    return ar + u0 - s[6 + i]


@njit(cache=True, error_model="numpy")
def adrc_law(t, X, V, Xr, Vr, Ar, M, C, g, F, s):
    """Han's ADRC per plate axis: the acceleration of :func:`_adrc_acceleration` through the nominal input gain.

    model = 1 (row 8): F = M a + C X' (the model as the nominal input gain); model = 0: F = a / b0 per axis
    (the classic model-free ADRC, b0 [1/kg] the nominal inverse mass).
    """
    a0 = _adrc_acceleration(Xr, Vr, Ar, g, s, 0)
    a1 = _adrc_acceleration(Xr, Vr, Ar, g, s, 1)
    a2 = _adrc_acceleration(Xr, Vr, Ar, g, s, 2)
    if g[8, 0] != 0.0:
        for r in range(3):
            F[r] = (M[r, 0] * a0 + C[r, 0] * V[0]) + (M[r, 1] * a1 + C[r, 1] * V[1]) + (M[r, 2] * a2 + C[r, 2] * V[2])
    else:
        F[0] = a0 / g[7, 0]
        F[1] = a1 / g[7, 1]
        F[2] = a2 / g[7, 2]


@njit(cache=True, inline="always", error_model="numpy")
def _eso_step(h, y, u, Xr, g, s, i):
    # one forward-Euler step of axis i's third-order ESO, y'' = z3 + u:
    #   e = z1 - y;  z1 += h (z2 - beta1 e);  z2 += h (z3 - beta2 f2(e) + u);  z3 += -h beta3 f3(e)
    # linear (eso = 0): f2 = f3 = e, poles at -wo (Gao 2003); nonlinear (eso = 1, Han): f2 = delta0^0.5 fal(e,
    # 0.5, delta0), f3 = delta0^0.75 fal(e, 0.25, delta0): the linear ESO inside |e| <= delta0
    e = s[i] - y
    if g[9, i] != 0.0:
        f2 = g[19, i] * fal_sloped(e, 0.5, g[10, i], g[17, i])
        f3 = g[20, i] * fal_sloped(e, 0.25, g[10, i], g[18, i])
    else:
        f2 = e
        f3 = e
    z1, z2, z3 = s[i], s[3 + i], s[6 + i]
    s[i] = z1 + h * (z2 - g[14, i] * e)
    s[3 + i] = z2 + h * (z3 - g[15, i] * f2 + u)
    s[6 + i] = z3 - h * g[16, i] * f3
    td = g[11, i]
    if td > 0.0:  # the tracking differentiator, forward Euler, toward this sample's reference
        v1, v2 = s[9 + i], s[12 + i]
        s[9 + i] = v1 + h * v2
        s[12 + i] = v2 + h * _td_acceleration(Xr, v1, v2, td)


@njit(cache=True, error_model="numpy")
def adrc_update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s):
    """The ESO after the command: each axis's estimates advanced by the measured X and the applied input.

    The input is the plate acceleration the applied force Fa = F + J_m^T (tau - tau_cmd) gives: M^-1 (Fa - C X')
    with the model (model = 1), b0 Fa without it.
    """
    f0 = F[0] + _saturation_loss(J, tau_cmd, tau, 0)
    f1 = F[1] + _saturation_loss(J, tau_cmd, tau, 1)
    f2 = F[2] + _saturation_loss(J, tau_cmd, tau, 2)
    if g[8, 0] != 0.0:
        u0, u1, u2 = cofactor_solve(
            M[0, 0],
            M[0, 1],
            M[0, 2],
            M[1, 0],
            M[1, 1],
            M[1, 2],
            M[2, 0],
            M[2, 1],
            M[2, 2],
            f0 - (C[0, 0] * V[0] + C[0, 1] * V[1] + C[0, 2] * V[2]),
            f1 - (C[1, 0] * V[0] + C[1, 1] * V[1] + C[1, 2] * V[2]),
            f2 - (C[2, 0] * V[0] + C[2, 1] * V[1] + C[2, 2] * V[2]),
        )
    else:
        u0, u1, u2 = g[7, 0] * f0, g[7, 1] * f1, g[7, 2] * f2
    _eso_step(h, X[0], u0, Xr[0], g, s, 0)
    _eso_step(h, X[1], u1, Xr[1], g, s, 1)
    _eso_step(h, X[2], u2, Xr[2], g, s, 2)


# ---- laws on the motor angles (Controller.output = "torque"): the distribution skipped -------------------------
#   law(t, q, qd, qr, qdr, g, tau, s)   update(t, h, q, qd, qr, qdr, g, tau_cmd, tau, s)
# q, qd the motor angles [rad] and rates [rad/s] at the controller's state, qr, qdr the reference's (inverse
# kinematics, eq 5), (m,); tau (m,) receives the motor torques [N m].  JointGains: kp, kd, ki (one value for
# every motor: column 0).  State of joint_pid (m): the integral of each motor's angle error [rad s].


@njit(cache=True, error_model="numpy")
def no_joint_update(t, h, q, qd, qr, qdr, g, tau_cmd, tau, s):
    """The update of a law on the motor angles that has no state (joint_pd): nothing."""
    return None


@njit(cache=True, error_model="numpy")
def joint_pd_law(t, q, qd, qr, qdr, g, tau, s):
    """Decentralised joint PD: tau_i = k_p (q_d,i - q_i) + k_d (q_d,i' - q_i'), motor by motor."""
    for i in range(q.shape[0]):
        tau[i] = g[0, 0] * (qr[i] - q[i]) + g[1, 0] * (qdr[i] - qd[i])


@njit(cache=True, error_model="numpy")
def joint_pid_law(t, q, qd, qr, qdr, g, tau, s):
    """Decentralised joint PID: tau_i = k_p (q_d,i - q_i) + k_d (q_d,i' - q_i') + k_i z_i, z_i the integral."""
    for i in range(q.shape[0]):
        tau[i] = g[0, 0] * (qr[i] - q[i]) + g[1, 0] * (qdr[i] - qd[i]) + g[2, 0] * s[i]


@njit(cache=True, error_model="numpy")
def joint_pid_update(t, h, q, qd, qr, qdr, g, tau_cmd, tau, s):
    """z_i += h (q_d,i - q_i), held while motor i saturates unless the step unwinds it (conditional integration)."""
    for i in range(q.shape[0]):
        e = qr[i] - q[i]
        if tau[i] == tau_cmd[i] or e * s[i] < 0.0:
            s[i] = s[i] + h * e
