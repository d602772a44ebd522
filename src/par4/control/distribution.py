"""Torque distribution strategies: how n motors share one plate force.

The plate force F (3,) is produced by any torque tau (n,) with J_m^T tau = F
(eq 16).  For n = 3 the solution is unique; for n = 4 (the paper's robot) the
solutions form a line tau = H^T F + lambda n, where H^T = J_m (J_m^T J_m)^-1
is the pseudo-inverse of eq (17)-(18) and n the unit vector of the null space
of J_m^T (internal torques that move nothing).  A strategy chooses lambda.

The one signature
-----------------
Every strategy in :data:`DISTRIBUTIONS` is a ``numba.njit`` function with

    ``strategy(J, F, tau_max, setting, tau_out) -> s``

J : ndarray, shape (n, 3), float64
    J_m at the current pose [rad/m] (eq 5), one row per motor.
F : ndarray, shape (3,), float64
    Commanded plate force [N].
tau_max : float
    Torque limit of every motor [N m] (only ``saturation_aware`` uses it).
setting : float
    The strategy's one setting: the preload [N m] for ``preload``; ignored
    (pass 0.0) by the others.
tau_out : ndarray, shape (n,), float64
    Written with the motor torques [N m]; nothing else is written and
    nothing is allocated.
s : float (returned)
    The fraction of F the torques produce: J_m^T tau_out = s F.  1.0 for
    ``pinv``, ``minmax`` and ``preload`` (they always give F exactly and may
    exceed tau_max, which the loop's saturation then handles);
    in [0, 1] for ``saturation_aware``.

Each is callable from Python with NumPy arrays (compiled) and as
``strategy.py_func`` (interpreted, same result).  Inside another numba kernel
call either a registered function directly or :func:`distribute_code` with
the integer from :data:`DISTRIBUTION_CODES`.

Example, inside a kernel (the strategy passed as a first-class function,
or dispatched by code)::

    @njit
    def step(f, J, F, tau_max, setting, tau):
        s = f(J, F, tau_max, setting, tau)          # f = DISTRIBUTIONS["minmax"]
        # or: distribute_code(DISTRIBUTION_CODES["minmax"], J, F, tau_max, setting, tau)

Strategies
----------
``pinv``
    tau = H^T F, eq (18): the smallest 2-norm torque.
``minmax``
    The same F with the largest |tau_i| as small as possible
    (min over lambda of max_i |t_i + lambda n_i|, t = H^T F), exact closed form.
``preload``
    tau = H^T F + setting * n: a constant antagonistic internal torque of
    2-norm ``setting`` [N m] along the unit null vector, the usual way to take
    up gear backlash; it changes no plate force.
``saturation_aware``
    ``pinv`` while it is within tau_max; otherwise the exact F with the
    feasible lambda closest to 0 (smallest 2-norm within the limits); and if
    no lambda is feasible, the largest force s F along the commanded
    direction that the motors can give with the null space (s < 1), which is
    the ``minmax`` torque scaled by tau_max / max|tau_minmax|.  It is
    continuous in F.  Compare the loop's ``clip`` (per-motor clipping: the
    force direction bends) and ``scale`` (pinv scaled down: the direction is
    kept but the null space is not used, so s is smaller).

Number of motors
----------------
* n = 3: J_m is square, the distribution is unique.  ``minmax`` equals
  ``pinv`` by construction; ``saturation_aware`` equals ``pinv`` followed by
  ``scale`` saturation (the largest force along the direction, no null space
  to use); ``preload`` is refused (ConfigError from :func:`check_distribution`,
  ValueError from the compiled function) unless its setting is 0, where it is
  ``pinv``.
* n = 4: one-dimensional null space, every strategy exact and closed form.
* n >= 5: only ``pinv`` is compiled (the null space has dimension n - 3 > 1,
  where ``minmax`` is a small LP: :func:`minmax_lp` solves it in Python with
  scipy); the others raise.

Sign of the null vector
-----------------------
n is the normalised generalised cross product of the three columns of J_m
(n_i = (-1)^i det of J_m without row i, 0-based), a polynomial in J_m and so
continuous along a motion: a preload never flips sign between samples.  (It
may differ in sign from :func:`par4.model.dynamics.null_space`, which fixes
the sign by the largest entry.)  For the default robot at the centre of the
workspace n = (1, -1, 1, -1)/2 up to sign: opposite arms 1, 3 against 2, 4.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from par4.errors import ConfigError
from par4.model.terms import pinv_torques

__all__ = [
    "DISTRIBUTIONS",
    "DISTRIBUTION_CODES",
    "apply_distribution",
    "check_distribution",
    "distribute_code",
    "minmax",
    "minmax_lp",
    "null_vector",
    "pinv",
    "preload",
    "saturation_aware",
]


# ---- small compiled helpers (scalar loops, no allocation) -----------------


@njit(cache=True, inline="always")
def _det3_without(J, skip):
    """Determinant of the 3x3 matrix of the rows of J (4, 3) other than ``skip``."""
    a = 0 if skip != 0 else 1
    b = a + 1 if a + 1 != skip else a + 2
    c = b + 1 if b + 1 != skip else b + 2
    return (
        J[a, 0] * (J[b, 1] * J[c, 2] - J[b, 2] * J[c, 1])
        - J[a, 1] * (J[b, 0] * J[c, 2] - J[b, 2] * J[c, 0])
        + J[a, 2] * (J[b, 0] * J[c, 1] - J[b, 1] * J[c, 0])
    )


@njit(cache=True, inline="always")
def _null4(J):
    """Unit null vector of J^T for J (4, 3), as a 4-tuple (see the module notes)."""
    n0 = _det3_without(J, 0)
    n1 = -_det3_without(J, 1)
    n2 = _det3_without(J, 2)
    n3 = -_det3_without(J, 3)
    r = 1.0 / math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    return (n0 * r, n1 * r, n2 * r, n3 * r)


@njit(cache=True, inline="always")
def _minmax_lambda(t, nv):
    """lambda minimising max_i |t_i + lambda n_i| over a 1-D null space, and that minimum.

    With w_i = |n_i| and r_i = -t_i / n_i the objective is
    max_i w_i |lambda - r_i| (plus the constant |t_i| of any n_i = 0).  In one
    dimension the minimum of a maximum of convex V-shapes is attained by a
    pair (Helly): the pair (i, j) with the largest
    v_ij = w_i w_j |r_i - r_j| / (w_i + w_j) = |t_i n_j - t_j n_i| / (|n_i| + |n_j|),
    at lambda = (w_i r_i + w_j r_j) / (w_i + w_j)
    = -(sign(n_i) t_i + sign(n_j) t_j) / (|n_i| + |n_j|).
    The pairs are compared by cross-multiplication: one division in all.
    """
    n = t.shape[0]
    bnum = -1.0
    bden = 1.0
    bi = -1
    bj = -1
    for i in range(n):
        wi = abs(nv[i])
        if wi < 1e-300:
            continue
        for j in range(i + 1, n):
            wj = abs(nv[j])
            if wj < 1e-300:
                continue
            num = abs(t[i] * nv[j] - t[j] * nv[i])
            den = wi + wj
            if num * bden > bnum * den:
                bnum = num
                bden = den
                bi = i
                bj = j
    lam = 0.0
    if bi >= 0:
        si = 1.0 if nv[bi] > 0 else -1.0
        sj = 1.0 if nv[bj] > 0 else -1.0
        lam = -(si * t[bi] + sj * t[bj]) / bden
    else:  # at most one non-zero n_i: zero that torque
        for i in range(n):
            if abs(nv[i]) >= 1e-300:
                lam = -t[i] / nv[i]
    peak = 0.0
    for i in range(n):
        peak = max(peak, abs(t[i] + lam * nv[i]))
    return lam, peak


# ---- the strategies --------------------------------------------------------


@njit(cache=True, error_model="numpy")
def pinv(J, F, tau_max, setting, tau_out):
    """Minimum-norm distribution, eq (18): tau = J_m (J_m^T J_m)^-1 F.

    Parameters
    ----------
    J : ndarray, shape (n, 3)
        J_m [rad/m], n >= 3.
    F : ndarray, shape (3,)
        Plate force [N].
    tau_max : float
        Unused [N m].
    setting : float
        Unused.
    tau_out : ndarray, shape (n,)
        Written: motor torques [N m].

    Returns
    -------
    s : float
        1.0 (the force is given exactly).
    """
    pinv_torques(J, F, tau_out)
    return 1.0


@njit(cache=True, error_model="numpy")
def minmax(J, F, tau_max, setting, tau_out):
    """The plate force F with the largest |tau_i| as small as possible.

    For n = 4, tau = H^T F + lambda n with lambda from the exact pairwise
    formula of the one-dimensional problem (see :func:`_minmax_lambda`); for
    n = 3 it is ``pinv`` (unique).  Signature and arguments as :func:`pinv`;
    returns 1.0.

    Raises
    ------
    ValueError
        n >= 5 (use :func:`minmax_lp`).
    """
    n = J.shape[0]
    pinv_torques(J, F, tau_out)
    if n == 3:
        return 1.0
    if n != 4:
        raise ValueError("minmax: the compiled strategy handles n = 3 or 4 motors; use minmax_lp")
    nv = _null4(J)
    lam, _ = _minmax_lambda(tau_out, nv)
    for i in range(4):
        tau_out[i] += lam * nv[i]
    return 1.0


@njit(cache=True, error_model="numpy")
def preload(J, F, tau_max, setting, tau_out):
    """tau = H^T F + setting * n: a constant internal (antagonistic) torque.

    ``setting`` is the preload [N m], the 2-norm of the internal torque; its
    sign follows the continuous null vector of the module notes.  Signature
    otherwise as :func:`pinv`; returns 1.0.

    Raises
    ------
    ValueError
        n = 3 with setting != 0 (no null space), or n >= 5.
    """
    n = J.shape[0]
    pinv_torques(J, F, tau_out)
    if setting == 0.0:
        return 1.0
    if n == 3:
        raise ValueError("preload: a 3-motor robot has no null space to preload along")
    if n != 4:
        raise ValueError("preload: the compiled strategy handles n = 3 or 4 motors")
    nv = _null4(J)
    for i in range(4):
        tau_out[i] += setting * nv[i]
    return 1.0


@njit(cache=True, error_model="numpy")
def saturation_aware(J, F, tau_max, setting, tau_out):
    """Within the limits if at all possible, along the commanded direction always.

    1. ``pinv`` if max|tau_i| <= tau_max;
    2. else the exact F with the feasible null-space multiple closest to 0
       (the intersection of the intervals |t_i + lambda n_i| <= tau_max);
    3. else (F is outside the force polytope) the largest s F, s < 1: the
       scale-factor LP max s s.t. |s t_i + lambda n_i| <= tau_max has the
       closed form s = tau_max / m(F), m(F) the ``minmax`` peak, because the
       feasible set is a cone in (s, lambda).

    Signature as :func:`pinv`.  Returns s (1.0 in cases 1-2).

    Raises
    ------
    ValueError
        n >= 5.
    """
    n = J.shape[0]
    pinv_torques(J, F, tau_out)
    peak = 0.0
    for i in range(n):
        a = abs(tau_out[i])
        peak = max(peak, a)
    if peak <= tau_max:
        return 1.0
    if n == 3:
        s = tau_max / peak
        for i in range(3):
            tau_out[i] *= s
        return s
    if n != 4:
        raise ValueError("saturation_aware: the compiled strategy handles n = 3 or 4 motors")
    nv = _null4(J)
    lo = -math.inf
    hi = math.inf
    for i in range(4):
        ni = nv[i]
        if abs(ni) < 1e-300:
            continue
        a = (-tau_max - tau_out[i]) / ni
        b = (tau_max - tau_out[i]) / ni
        if a > b:
            a, b = b, a
        lo = max(lo, a)
        hi = min(hi, b)
    if lo <= hi:  # F is feasible: the multiple closest to 0
        lam = 0.0 if lo <= 0.0 <= hi else (lo if lo > 0.0 else hi)
        for i in range(4):
            tau_out[i] += lam * nv[i]
        return 1.0
    lam, m = _minmax_lambda(tau_out, nv)
    s = tau_max / m
    for i in range(4):
        tau_out[i] = s * (tau_out[i] + lam * nv[i])
    return s


#: The registry of strategies, by name; every entry has the signature of the module notes.
DISTRIBUTIONS = {"pinv": pinv, "minmax": minmax, "preload": preload, "saturation_aware": saturation_aware}
#: Integer code of each strategy for :func:`distribute_code`.
DISTRIBUTION_CODES = {name: k for k, name in enumerate(DISTRIBUTIONS)}


@njit(cache=True, error_model="numpy")
def distribute_code(code, J, F, tau_max, setting, tau_out):
    """Dispatch on an integer code (:data:`DISTRIBUTION_CODES`) inside a kernel.

    Same arguments and return value as the strategies, after ``code``.
    """
    if code == 1:
        return minmax(J, F, tau_max, setting, tau_out)
    if code == 2:
        return preload(J, F, tau_max, setting, tau_out)
    if code == 3:
        return saturation_aware(J, F, tau_max, setting, tau_out)
    return pinv(J, F, tau_max, setting, tau_out)


# ---- Python-side helpers ---------------------------------------------------


def check_distribution(name: str, n: int = 4, setting: float = 0.0, where: str = "distribution") -> str:
    """Validate a strategy name for an n-motor robot; return the canonical name.

    Raises
    ------
    ConfigError
        Unknown name (the accepted ones listed), a negative or non-finite
        setting, ``preload`` with a non-zero setting on a 3-motor robot, or a
        null-space strategy on n >= 5 motors.
    """
    key = str(name).lower().replace("-", "_")
    if key not in DISTRIBUTIONS:
        raise ConfigError(f"{where} = {name!r}: unknown; choose one of {', '.join(DISTRIBUTIONS)}")
    if isinstance(setting, bool) or not isinstance(setting, (int, float)) or not math.isfinite(setting):
        raise ConfigError(f"{where}.setting = {setting!r}: expected a finite number [N m]")
    if n < 3:
        raise ConfigError(f"{where}: n = {n} motors; a translating plate needs n >= 3")
    if key == "preload" and n == 3 and setting != 0:
        raise ConfigError(
            f"{where} = 'preload' with setting {setting!r} N m: a 3-motor robot has no null space "
            "(the distribution is unique); use setting 0 or pinv"
        )
    if key != "pinv" and n > 4:
        raise ConfigError(
            f"{where} = {name!r}: compiled for n = 3 or 4 motors, got n = {n}; use pinv (or minmax_lp in Python)"
        )
    return key


def null_vector(J) -> np.ndarray:
    """Unit null vector of J_m^T for n = 4, with the continuous sign of the module notes, shape (4,)."""
    J = np.ascontiguousarray(J, dtype=float)
    if J.shape != (4, 3):
        raise ConfigError(f"J has shape {J.shape}: null_vector expects (4, 3)")
    return np.array(_null4(J))


def apply_distribution(name: str, J, F, tau_max: float = math.inf, setting: float = 0.0):
    """Allocate and run a strategy by name: returns (tau (n,) [N m], s).

    A convenience for analysis code; the loop calls the compiled strategies
    with its own buffers.
    """
    J = np.ascontiguousarray(J, dtype=float)
    F = np.ascontiguousarray(F, dtype=float)
    key = check_distribution(name, J.shape[0], setting)
    tau = np.empty(J.shape[0])
    s = DISTRIBUTIONS[key](J, F, float(tau_max), float(setting), tau)
    return tau, float(s)


def minmax_lp(J, F) -> np.ndarray:
    """``minmax`` for any n >= 3 by linear programming (scipy), shape (n,) [N m].

    min_{tau, r} r  s.t.  J_m^T tau = F,  -r <= tau_i <= r.
    """
    from scipy.optimize import linprog

    J = np.asarray(J, dtype=float)
    n = J.shape[0]
    c = np.zeros(n + 1)
    c[-1] = 1.0
    eye = np.eye(n)
    A_ub = np.block([[eye, -np.ones((n, 1))], [-eye, -np.ones((n, 1))]])
    A_eq = np.hstack([J.T, np.zeros((3, 1))])
    res = linprog(
        c,
        A_ub=A_ub,
        b_ub=np.zeros(2 * n),
        A_eq=A_eq,
        b_eq=np.asarray(F, dtype=float),
        bounds=[(None, None)] * n + [(0, None)],
        method="highs",
    )
    if res.status != 0:
        raise RuntimeError(f"minmax_lp: linprog failed ({res.message})")
    return res.x[:n]
