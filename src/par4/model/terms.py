"""The model's laws, written once: loop closure, joint Jacobians, M and C at a state.

Every model quantity par4 uses comes from the functions here: the NumPy API
of :mod:`par4.model.kinematics` and :mod:`par4.model.dynamics` calls them
one pose at a time, and the compiled closed loop composes them.  They are
numba functions over small preallocated arrays (one row per arm, any number
of arms n >= 3), so a step allocates nothing; each is also plain Python
(``f.py_func``), which is how the interpreted engine runs them.

The geometry of a robot is packed once into ``geo`` (n, 6): u_i (3) and
P_Ai (3) per arm, and ``consts``: R_tp, R_b, l_A, l_B, I_tot, M_tot, tau_max,
and the speed limit as a bound on the squared speed (:func:`constants`,
:func:`squared_speed_limit`).  par4's arms are horizontal with shoulders in
the base plane (u_i = (cos alpha_i, sin alpha_i, 0), P_Ai = R_b u_i, as
:class:`par4.model.robot.Robot` builds them), so the laws read u_x and u_y
only; the other columns serve the figures (:func:`par4.model.kinematics.elbow_points`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from par4.compiling import scalar_law

__all__ = [
    "SINGULAR_JQ",
    "NONFINITE",
    "geometry",
    "squared_speed_limit",
    "too_fast",
    "constants",
    "closure",
    "elbows_out",
    "elbows_out_cs",
    "joint_angle",
    "arm_vectors",
    "arm_row",
    "forearm",
    "arm_terms",
    "mass_coriolis",
    "mass_coriolis_add",
    "mass_coriolis_entries",
    "EQ15_ZERO",
    "model_terms",
    "checked_model_terms",
    "solve3",
    "cofactor_solve",
    "plate_acceleration",
    "held_acceleration",
    "mass_entries",
    "mass_alone",
    "pinv_torques",
    "gram_add",
    "gram_solve",
    "GRAM_ZERO",
    "first_unreachable",
    "LOADS_AT",
    "load_constants",
    "friction_torque",
    "joint_load",
    "load_torques",
    "load_torques_at",
    "loaded_plate_acceleration",
    "loaded_held_acceleration",
    "add_load_force",
]

#: Smallest accepted |J_q,ii| / (l_A l_B): the cosine of the angle between the
#: forearm and the direction the elbow moves.  At 0 the arm is stretched or
#: folded along the forearm and q_i' is unbounded for a finite X'.
SINGULAR_JQ = 1e-3
#: The "arm" recorded in ``info`` when the state is not finite (a speed stop records -1).
NONFINITE = -2


def geometry(robot) -> np.ndarray:
    """(n, 6) per arm: the radial unit vector u_i (3) and the shoulder P_Ai (3), eqs (1)-(3)."""
    g = np.zeros((robot.n, 6))
    g[:, :3] = robot.u
    g[:, 3:] = robot.P_A
    return g


def constants(robot, max_speed: float = math.inf) -> np.ndarray:
    """(8,): R_tp, R_b, l_A, l_B, I_tot, M_tot, tau_max, :func:`squared_speed_limit` (max_speed)."""
    return np.array(
        [
            robot.R_tp,
            robot.R_b,
            robot.l_A,
            robot.l_B,
            robot.I_tot,
            robot.M_tot,
            robot.tau_max,
            squared_speed_limit(max_speed),
        ]
    )


def squared_speed_limit(max_speed: float) -> float:
    """The largest double s2 with sqrt(s2) <= max_speed: then |X'| > max_speed exactly when |X'|^2 > s2.

    The square root is correctly rounded and never decreases, so the loop's
    speed check compares the squared speed with this bound and stops a run
    at the very step, and with the very value, that comparing sqrt(|X'|^2)
    with max_speed would: without a square root per check (one per RK4 stage
    and sample).  inf gives inf (no limit).
    """
    m = float(max_speed)
    if math.isnan(m) or m == math.inf:
        return m
    if m < 0.0:
        return -math.inf  # sqrt(s2) > m for every s2 >= 0
    s2 = m * m
    while math.sqrt(s2) > m:
        s2 = math.nextafter(s2, -math.inf)
    while math.sqrt(math.nextafter(s2, math.inf)) <= m:
        s2 = math.nextafter(s2, math.inf)
    return s2


@scalar_law
def closure(ux, uy, R_tp, R_b, l_A, l_B, inv_2lA, x, y, z):
    """Loop closure of one arm as a cos q + c sin q = K (eqs 1-3); returns (d_x, d_y, a, K, rho^2).

    par4's arms have horizontal axes, u = (cos alpha, sin alpha, 0), and
    shoulders in the base plane, P_A = R_b u (eq 3), so d = P_C - P_A =
    X + (R_tp - R_b) u has d_z = z; a = d . u, c = d_z = z; expanding
    |d - l_A (cos q u + sin q e_z)|^2 = l_B^2 gives K = (|d|^2 + l_A^2 - l_B^2) / (2 l_A);
    rho^2 = a^2 + c^2.  The arm reaches the pose when K^2 <= rho^2 (and rho > 0).
    ``inv_2lA`` = 0.5 / l_A (the same for every arm and step: a product, where
    a division would cost as much as the rest of the closure).
    """
    dx = x + (R_tp - R_b) * ux
    dy = y + (R_tp - R_b) * uy
    a = dx * ux + dy * uy
    K = (dx * dx + dy * dy + z * z + l_A * l_A - l_B * l_B) * inv_2lA
    return dx, dy, a, K, a * a + z * z


@scalar_law
def elbows_out(a, c, ratio):
    """The joint angle of the elbows-outward branch: q = atan2(c, a) + acos(K / rho).

    The + sign puts the elbow outside the shoulder (cos q > 0 near the
    nominal pose), the working mode of the paper's figures.
    """
    return math.atan2(c, a) + math.acos(ratio)


@scalar_law
def elbows_out_cs(a, c, K, inv_rho2, disc):
    """cos q, sin q and w of the elbows-outward branch without trigonometric functions, from one square root.

    With q = phi + beta, phi = atan2(c, a), cos beta = K / rho and
    sin beta = w / rho >= 0, w = sqrt(rho^2 - K^2) (the + branch of
    :func:`elbows_out`): cos q = (a K - c w) / rho^2 and sin q = (c K + a w) / rho^2.
    ``inv_rho2`` = 1 / rho^2 and ``disc`` = rho^2 - K^2 (>= 0 where the arm reaches).
    """
    # max(., 0) changes nothing where the arm reaches; it lets LLVM use the sqrt instruction (libm's sqrt
    # may set errno) and vectorise the lockstep kernel's arm loop, which runs on unreachable lanes too
    w = math.sqrt(max(disc, 0.0))
    return (a * K - c * w) * inv_rho2, (c * K + a * w) * inv_rho2, w


@scalar_law
def joint_angle(cq, sq):
    """q from its cosine and sine: atan2(sin q, cos q), in (-pi, pi] (only where q is recorded)."""
    return math.atan2(sq, cq)


@scalar_law
def arm_vectors(ux, uy, l_A, cq, sq):
    """ell = P_B - P_A = l_A (cos q u + sin q e_z) (eq 1) and b = dP_B/dq = l_A (-sin q u + cos q e_z)."""
    return l_A * cq * ux, l_A * cq * uy, l_A * sq, -l_A * sq * ux, -l_A * sq * uy, l_A * cq


@scalar_law
def forearm(ux, uy, l_A, dx, dy, z, cq, sq):
    """s = P_C - P_B = d - ell of one arm (eq 1: ell = l_A (cos q u + sin q e_z)), d from :func:`closure`."""
    return dx - l_A * cq * ux, dy - l_A * cq * uy, z - l_A * sq


@scalar_law
def arm_row(ux, uy, l_A, dx, dy, z, K, cq, sq, w, vx, vy, vz):
    """Row i of J_m and J_m' (eqs 4-6) of one arm, as numbers: (J (3), J' (3), q_i', D_i, J_m,i' X').

    The arm's axis (ux, uy), its closure (d_x, d_y, z, K: :func:`closure`),
    the joint angle's cosine cq, sine sq and w (:func:`elbows_out_cs`), the
    plate's velocity (vx, vy, vz).  With ell = P_B - P_A = l_A (cos q u +
    sin q e_z) (eq 1), b = dP_B/dq = l_A (-sin q u + cos q e_z) and
    s = P_C - P_B = d - ell, differentiating |s|^2 = l_B^2 gives
    s . X' = (s . b) q' (eq 4): row i of J_m is s / D with D = s . b (eq 5).
    The closure's solution makes D and its rate closed forms:

    * D = d . b - ell . b = l_A (c cos q - a sin q) = -l_A w (ell . b = 0,
      and c cos q - a sin q = -w from cos q, sin q above): the arm is
      singular exactly where the closure has a double root, w = 0;
    * with s' = X' - b q' and b' = -ell q', D' = s' . b - (s . ell) q', where
      s' . b = X' . b - l_A^2 q' and s . ell = d . ell - l_A^2 = l_A K - l_A^2
      (d . ell = l_A (a cos q + c sin q) = l_A K, eq 2), so D' = X' . b - l_A K q'.

    Then (s / D)' = (s' - s D' / D) / D (eq 6) and J_m,i' X' =
    (|X'|^2 - q' (X' . b + D')) / D, the row's product with X' that eq (14)
    needs under a held command.  One division, 1 / D, serves every quotient.
    """
    lc = l_A * cq
    ls = l_A * sq
    sx, sy, sz = forearm(ux, uy, l_A, dx, dy, z, cq, sq)
    D = -(l_A * w)
    iD = 1.0 / D
    bv = lc * vz - ls * (vx * ux + vy * uy)
    qdi = (sx * vx + sy * vy + sz * vz) * iD
    Dd = bv - l_A * K * qdi
    f = Dd * iD
    sdx = vx + ls * ux * qdi
    sdy = vy + ls * uy * qdi
    sdz = vz - lc * qdi
    jdv = (vx * vx + vy * vy + vz * vz - qdi * (bv + Dd)) * iD
    return (
        sx * iD,
        sy * iD,
        sz * iD,
        (sdx - sx * f) * iD,
        (sdy - sy * f) * iD,
        (sdz - sz * f) * iD,
        qdi,
        D,
        jdv,
    )


@njit(cache=True, inline="always", error_model="numpy")
def arm_terms(geo, i, l_A, K, dx, dy, X, V, cq, sq, w, J, Jd, rates=True):
    """Row i of J_m and J_m' (:func:`arm_row`) written into J and Jd (J alone with ``rates`` False).

    Returns (q_i', D_i, J_m,i' X').
    """
    j0, j1, j2, d0, d1, d2, qdi, D, jdv = arm_row(
        geo[i, 0], geo[i, 1], l_A, dx, dy, X[2], K, cq, sq, w, V[0], V[1], V[2]
    )
    J[i, 0], J[i, 1], J[i, 2] = j0, j1, j2
    if rates:
        Jd[i, 0], Jd[i, 1], Jd[i, 2] = d0, d1, d2
    return qdi, D, jdv


@njit(cache=True, inline="always", error_model="numpy")
def model_terms(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, X, V, q, qd, jdv, J, Jd, M, C, jqn, info, coriolis=True):
    """cos q, sin q, q', J_m' X', J_m, J_m', M and C at the plate state (X, X').  Returns 0 or a status code.

    Inverse kinematics on the elbows-outward branch, q = atan2(c, a) + acos(K / rho),
    solved trig-free from one square root (:func:`elbows_out_cs`): ``q`` (2, n) receives cos q (row 0)
    and sin q (row 1); :func:`joint_angle` gives q where it is recorded; ``jdv`` (n,) the rows of
    J_m' times X' (:func:`arm_row`, for :func:`held_acceleration`);
    then M = M_tot I + I_tot J_m^T J_m and C = I_tot J_m^T J_m' (eq 15).
    Codes: 1 the state is not finite, 2 an arm cannot reach X (value
    (K / rho)^2: at least 1 up to rounding, inf or NaN for rho = 0), 3 an
    arm is singular (|J_q,ii| / (l_A l_B) < :data:`SINGULAR_JQ`); ``info``
    gets (arm, value) on a stop.  With ``coriolis`` False (a Runge-Kutta
    stage under a held command, :func:`held_acceleration`) J_m' and C are
    not written: J_m, M, q' and J_m' X' are.

    Inlined at numba's IR level: called as a function, its 18 array arguments
    would make each call a large share of a step.
    """
    n = geo.shape[0]
    inv_lab = 1.0 / (l_A * l_B)
    inv_2lA = 0.5 / l_A
    for i in range(3):
        if not (math.isfinite(X[i]) and math.isfinite(V[i])):
            info[0] = NONFINITE
            info[1] = 0.0
            return 1
    for i in range(n):
        dx, dy, a, K, rho2 = closure(geo[i, 0], geo[i, 1], R_tp, R_b, l_A, l_B, inv_2lA, X[0], X[1], X[2])
        inv_rho2 = 1.0 / rho2
        disc = rho2 - K * K
        if not (disc >= 0.0 and rho2 > 0.0):
            info[0] = i + 1
            info[1] = K * K * inv_rho2
            return 2
        cq, sq, w = elbows_out_cs(a, X[2], K, inv_rho2, disc)
        q[0, i] = cq
        q[1, i] = sq
        qdi, D, jdv[i] = arm_terms(geo, i, l_A, K, dx, dy, X, V, cq, sq, w, J, Jd, coriolis)
        qd[i] = qdi
        jqn[i] = abs(D) * inv_lab
    worst = 0
    for i in range(1, n):
        if jqn[i] < jqn[worst]:
            worst = i
    if jqn[worst] < SINGULAR_JQ:
        info[0] = worst + 1
        info[1] = jqn[worst]
        return 3
    if coriolis:
        mass_coriolis(J, Jd, I_tot, M_tot, M, C)
    else:
        mass_alone(J, I_tot, M_tot, M)
    return 0


#: The 15 sums of eq (15) before any arm: J^T J (upper triangle: 00 01 02 11 12 22), then J^T J' (row-major).
EQ15_ZERO = (0.0,) * 15


@scalar_law
def mass_coriolis_add(s, j0, j1, j2, d0, d1, d2):
    """The sums of eq (15) (a 15-tuple, :data:`EQ15_ZERO` to start) with one arm's row of J_m (j) and J_m' (d) added."""
    return (
        s[0] + j0 * j0,
        s[1] + j0 * j1,
        s[2] + j0 * j2,
        s[3] + j1 * j1,
        s[4] + j1 * j2,
        s[5] + j2 * j2,
        s[6] + j0 * d0,
        s[7] + j0 * d1,
        s[8] + j0 * d2,
        s[9] + j1 * d0,
        s[10] + j1 * d1,
        s[11] + j1 * d2,
        s[12] + j2 * d0,
        s[13] + j2 * d1,
        s[14] + j2 * d2,
    )


@scalar_law
def mass_entries(g, I_tot, M_tot):
    """M = M_tot I + I_tot J_m^T J_m (eq 15), its upper triangle (00 01 02 11 12 22), from J_m^T J_m's sums ``g``.

    M is symmetric exactly (J_ir J_ic = J_ic J_ir in floating point too), so
    its lower triangle is the upper one.
    """
    return (
        I_tot * g[0] + M_tot,
        I_tot * g[1] + 0.0,
        I_tot * g[2] + 0.0,
        I_tot * g[3] + M_tot,
        I_tot * g[4] + 0.0,
        I_tot * g[5] + M_tot,
    )


@scalar_law
def mass_coriolis_entries(s, I_tot, M_tot):
    """M (its upper triangle, 6: :func:`mass_entries`) and C = I_tot J_m^T J_m' (9, row-major), eq (15)."""
    m = mass_entries(s, I_tot, M_tot)
    return (
        m[0],
        m[1],
        m[2],
        m[3],
        m[4],
        m[5],
        I_tot * s[6],
        I_tot * s[7],
        I_tot * s[8],
        I_tot * s[9],
        I_tot * s[10],
        I_tot * s[11],
        I_tot * s[12],
        I_tot * s[13],
        I_tot * s[14],
    )


@njit(cache=True, inline="always", error_model="numpy")
def mass_alone(J, I_tot, M_tot, M):
    """M = M_tot I + I_tot J_m^T J_m (eq 15) alone: the same sums in the same order as :func:`mass_coriolis`."""
    g = GRAM_ZERO
    for i in range(J.shape[0]):
        g = gram_add(g, J[i, 0], J[i, 1], J[i, 2])
    e = mass_entries(g, I_tot, M_tot)
    M[0, 0], M[0, 1], M[0, 2], M[1, 1], M[1, 2], M[2, 2] = e[0], e[1], e[2], e[3], e[4], e[5]
    M[1, 0], M[2, 0], M[2, 1] = e[1], e[2], e[4]


@njit(cache=True, inline="always", error_model="numpy")
def mass_coriolis(J, Jd, I_tot, M_tot, M, C):
    """M = M_tot I + I_tot J_m^T J_m and C = I_tot J_m^T J_m' (eq 15), summed over the arms in order."""
    s = EQ15_ZERO
    for i in range(J.shape[0]):
        s = mass_coriolis_add(s, J[i, 0], J[i, 1], J[i, 2], Jd[i, 0], Jd[i, 1], Jd[i, 2])
    e = mass_coriolis_entries(s, I_tot, M_tot)
    M[0, 0], M[0, 1], M[0, 2], M[1, 1], M[1, 2], M[2, 2] = e[0], e[1], e[2], e[3], e[4], e[5]
    M[1, 0], M[2, 0], M[2, 1] = e[1], e[2], e[4]
    C[0, 0], C[0, 1], C[0, 2] = e[6], e[7], e[8]
    C[1, 0], C[1, 1], C[1, 2] = e[9], e[10], e[11]
    C[2, 0], C[2, 1], C[2, 2] = e[12], e[13], e[14]


@njit(cache=True, inline="always", error_model="numpy")
def checked_model_terms(geo, consts, X, V, q, qd, jdv, J, Jd, M, C, jqn, info, coriolis=True):
    """:func:`model_terms` plus the speed limit (consts[7], squared): 0 or a status code (info: arm or -1, value)."""
    code = model_terms(
        geo,
        consts[0],
        consts[1],
        consts[2],
        consts[3],
        consts[4],
        consts[5],
        X,
        V,
        q,
        qd,
        jdv,
        J,
        Jd,
        M,
        C,
        jqn,
        info,
        coriolis,
    )
    if code == 0:
        fast, sp2 = too_fast(V[0], V[1], V[2], consts[7])
        if fast:
            info[0] = -1.0
            info[1] = math.sqrt(sp2)
            return 1
    return code


@njit(cache=True, inline="always", error_model="numpy")
def held_checked_terms(geo, consts, X, V, q, qd, jdv, J, Jd, M, C, jqn, info):
    """:func:`checked_model_terms` at a stage under a held command: J_m, M, q' and J_m' X', no J_m' and no C."""
    return checked_model_terms(geo, consts, X, V, q, qd, jdv, J, Jd, M, C, jqn, info, False)


@scalar_law
def too_fast(vx, vy, vz, speed2_limit):
    """The speed check: (|X'| > max_speed, |X'|^2), with ``speed2_limit`` = :func:`squared_speed_limit` (max_speed)."""
    sp2 = vx * vx + vy * vy + vz * vz
    return sp2 > speed2_limit, sp2


@njit(cache=True, inline="always", error_model="numpy")
def solve3(A, b, out):
    """out = A^-1 b for a 3x3 matrix (A is SPD wherever par4 calls it), by :func:`cofactor_solve`."""
    out[0], out[1], out[2] = cofactor_solve(
        A[0, 0], A[0, 1], A[0, 2], A[1, 0], A[1, 1], A[1, 2], A[2, 0], A[2, 1], A[2, 2], b[0], b[1], b[2]
    )


@scalar_law
def cofactor_solve(a00, a01, a02, a10, a11, a12, a20, a21, a22, b0, b1, b2):
    """(y0, y1, y2) = A^-1 b for a 3x3 matrix given by its entries, by cofactors; one division, 1 / det."""
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    c10 = a02 * a21 - a01 * a22
    c11 = a00 * a22 - a02 * a20
    c12 = a01 * a20 - a00 * a21
    c20 = a01 * a12 - a02 * a11
    c21 = a02 * a10 - a00 * a12
    c22 = a00 * a11 - a01 * a10
    idet = 1.0 / det
    return (
        (c00 * b0 + c10 * b1 + c20 * b2) * idet,
        (c01 * b0 + c11 * b1 + c21 * b2) * idet,
        (c02 * b0 + c12 * b1 + c22 * b2) * idet,
    )


@njit(cache=True, inline="always", error_model="numpy")
def plate_acceleration(J, M, C, V, tau, rhs, out):
    """X'' = M^-1 (J_m^T tau - C X'), eq (14); rhs is a (3,) work buffer."""
    n = J.shape[0]
    for r in range(3):
        f = 0.0
        for i in range(n):
            f += J[i, r] * tau[i]
        rhs[r] = f - (C[r, 0] * V[0] + C[r, 1] * V[1] + C[r, 2] * V[2])
    solve3(M, rhs, out)


@njit(cache=True, inline="always", error_model="numpy")
def held_acceleration(J, M, jdv, I_tot, tau, rhs, out):
    """X'' = M^-1 J_m^T (tau - I_tot J_m' X'), eq (14) with C X' of eq (15) regrouped; rhs is a (3,) work buffer.

    C X' = I_tot J_m^T (J_m' X'), and J_m' X' (``jdv``, one number per arm)
    has a closed form (:func:`arm_row`), so a stage under a held command
    needs neither J_m' nor C: the lockstep kernel's held stages compute only
    this (``lockstep.lane_stage``), and the single run's use it too, so the
    two agree bit for bit.
    """
    n = J.shape[0]
    for r in range(3):
        f = 0.0
        for i in range(n):
            f += J[i, r] * (tau[i] - I_tot * jdv[i])
        rhs[r] = f
    solve3(M, rhs, out)


#: The sums of G = J_m^T J_m before any arm (upper triangle: 00 01 02 11 12 22).
GRAM_ZERO = (0.0,) * 6


@scalar_law
def gram_add(a, j0, j1, j2):
    """G = J_m^T J_m's upper triangle (a 6-tuple, :data:`GRAM_ZERO` to start) with one arm's row j added."""
    return (a[0] + j0 * j0, a[1] + j0 * j1, a[2] + j0 * j2, a[3] + j1 * j1, a[4] + j1 * j2, a[5] + j2 * j2)


@scalar_law
def gram_solve(a, f0, f1, f2):
    """y = G^-1 F for G given by :func:`gram_add`'s sums (G is symmetric, and a b = b a exactly)."""
    return cofactor_solve(a[0], a[1], a[2], a[1], a[3], a[4], a[2], a[4], a[5], f0, f1, f2)


@njit(cache=True, inline="always", error_model="numpy")
def pinv_torques(J, F, tau):
    """tau = H^T F = J_m (J_m^T J_m)^-1 F, eq (18): the smallest-norm torques with J_m^T tau = F.

    Eq (17) as printed, (J_m J_m^T)^-1 J_m, cannot be formed (J_m J_m^T is
    n x n of rank 3); this is the Moore-Penrose inverse of J_m^T.  G = J_m^T J_m
    (:func:`gram_add`) is solved by :func:`gram_solve`.
    """
    n = J.shape[0]
    a = GRAM_ZERO
    for i in range(n):
        a = gram_add(a, J[i, 0], J[i, 1], J[i, 2])
    y0, y1, y2 = gram_solve(a, F[0], F[1], F[2])
    for i in range(n):
        tau[i] = J[i, 0] * y0 + J[i, 1] * y1 + J[i, 2] * y2


@njit(cache=True, error_model="numpy")
def first_unreachable(geo, consts, ref, n):
    """Index of the first grid sample (rows 0, 2, ..., 2n of ``ref``) the robot cannot serve, or -1.

    A sample fails when it is not finite, when an arm cannot reach it, or when
    J_m is numerically rank-deficient there: the forearm directions s_i
    (rows of J_x, eq 4, each of length l_B) leave a direction without motor
    authority, det(S^T S) / (trace / 3)^3 < 1e-12.
    """
    R_tp, R_b, l_A, l_B = consts[0], consts[1], consts[2], consts[3]
    inv_2lA = 0.5 / l_A
    m = geo.shape[0]
    for k in range(n + 1):
        x, y, z = ref[2 * k, 0], ref[2 * k, 1], ref[2 * k, 2]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return k
        g00 = g01 = g02 = g11 = g12 = g22 = 0.0
        for i in range(m):
            ux, uy = geo[i, 0], geo[i, 1]
            dx, dy, a, K, rho2 = closure(ux, uy, R_tp, R_b, l_A, l_B, inv_2lA, x, y, z)
            disc = rho2 - K * K
            if not (rho2 > 0.0 and disc > 0.0):
                return k
            cq, sq, _ = elbows_out_cs(a, z, K, 1.0 / rho2, disc)
            sx, sy, sz = forearm(ux, uy, l_A, dx, dy, z, cq, sq)
            g00 += sx * sx
            g01 += sx * sy
            g02 += sx * sz
            g11 += sy * sy
            g12 += sy * sz
            g22 += sz * sz
        tr = (g00 + g11 + g22) / 3.0
        det = g00 * (g11 * g22 - g12 * g12) - g01 * (g01 * g22 - g12 * g02) + g02 * (g01 * g12 - g11 * g02)
        if not (det > 1e-12 * tr * tr * tr):
            return k
    return -1


# ---- gravity and friction ---------------------------------------------------
#
# With gravity g along -z and motor friction the plate's equation (eq 14) becomes
#
#     M X'' + C X' + W e_z = J_m^T (tau - tau_L),   tau_L,i = w_e cos q_i + b_i q_i' + c_i sign(q_i'),
#
# W = g m_g the weight on the plate (m_g = M_tot by default, the lumping of eq 10) and w_e = g m_e l_A
# the moment of the weight m_e (m_f / 2 by default) at each elbow, whose height is l_A sin q_i (eq 1).
# G(X) = W e_z + J_m^T (w_e cos q) is the plate force of gravity.  The loads sit in ``consts`` after
# the loop's ten entries, only for a robot that has them (:func:`load_constants`): a robot without
# gravity and friction runs exactly the arithmetic it ran before they existed.

#: Index in ``consts`` of the first load entry: 1 (loads on), W, w_e, 1 if the law compensates them
#: (0 otherwise), then per arm i at LOADS_AT + 4 + 4 i: u_x, u_y, viscous b_i, Coulomb c_i.
LOADS_AT = 10


def load_constants(robot, compensate: bool = False) -> np.ndarray:
    """The load entries of ``consts`` (4 + 4 n; none for a robot without gravity and friction)."""
    if not robot.has_loads:
        return np.zeros(0)
    m_g, m_e = robot.gravity_masses
    b, c = robot.per_motor("viscous"), robot.per_motor("coulomb")
    arms = np.column_stack([robot.u[:, 0], robot.u[:, 1], b, c]).ravel()
    head = [1.0, robot.gravity * m_g, robot.gravity * m_e * robot.l_A, 1.0 if compensate else 0.0]
    return np.concatenate([head, arms])


@scalar_law
def friction_torque(qd, viscous, coulomb):
    """Motor friction b q' + c sign(q') [N m], sign(0) = 0."""
    return viscous * qd + (coulomb if qd > 0.0 else (-coulomb if qd < 0.0 else 0.0))


@scalar_law
def joint_load(w_e, cq, qd, viscous, coulomb):
    """One motor's load tau_L = w_e cos q + b q' + c sign(q'): the elbow's weight moment and friction."""
    return w_e * cq + friction_torque(qd, viscous, coulomb)


@njit(cache=True, inline="always", error_model="numpy")
def load_torques(consts, q, qd, out):
    """tau_L (n) into ``out`` from cos q (row 0 of ``q``, :func:`model_terms`) and q'; returns W."""
    L = LOADS_AT
    for i in range(qd.shape[0]):
        j = L + 4 + 4 * i
        out[i] = joint_load(consts[L + 2], q[0, i], qd[i], consts[j + 2], consts[j + 3])
    return consts[L + 1]


@njit(cache=True, inline="always", error_model="numpy")
def load_torques_at(consts, X, V, J, out):
    """tau_L (n) into ``out`` at the plate state (X, X'): cos q by the closure (eqs 1-3), q' = J_m X' (eq 5).

    Returns W.  For callers that hold J_m at X but not the joint angles (the
    laws' feed-forward, the plant's acceleration at a sample).
    """
    L = LOADS_AT
    R_tp, R_b, l_A, l_B = consts[0], consts[1], consts[2], consts[3]
    inv_2lA = 0.5 / l_A
    for i in range(J.shape[0]):
        j = L + 4 + 4 * i
        dx, dy, a, K, rho2 = closure(consts[j], consts[j + 1], R_tp, R_b, l_A, l_B, inv_2lA, X[0], X[1], X[2])
        inv_rho2 = 1.0 / rho2
        cq, sq, w = elbows_out_cs(a, X[2], K, inv_rho2, max(rho2 - K * K, 0.0))
        qdi = J[i, 0] * V[0] + J[i, 1] * V[1] + J[i, 2] * V[2]
        out[i] = joint_load(consts[L + 2], cq, qdi, consts[j + 2], consts[j + 3])
    return consts[L + 1]


@njit(cache=True, inline="always", error_model="numpy")
def loaded_plate_acceleration(J, M, C, V, tau, load, W, rhs, out):
    """X'' = M^-1 (J_m^T (tau - tau_L) - C X' - W e_z): eq (14) with gravity and friction."""
    n = J.shape[0]
    for r in range(3):
        f = 0.0
        for i in range(n):
            f += J[i, r] * (tau[i] - load[i])
        rhs[r] = f - (C[r, 0] * V[0] + C[r, 1] * V[1] + C[r, 2] * V[2])
    rhs[2] -= W
    solve3(M, rhs, out)


@njit(cache=True, inline="always", error_model="numpy")
def loaded_held_acceleration(J, M, jdv, I_tot, tau, load, W, rhs, out):
    """:func:`held_acceleration` with gravity and friction: M^-1 (J_m^T (tau - tau_L - I_tot J_m' X') - W e_z)."""
    n = J.shape[0]
    for r in range(3):
        f = 0.0
        for i in range(n):
            f += J[i, r] * (tau[i] - load[i] - I_tot * jdv[i])
        rhs[r] = f
    rhs[2] -= W
    solve3(M, rhs, out)


@njit(cache=True, inline="always", error_model="numpy")
def add_load_force(J, load, W, F):
    """F += G(X) + J_m^T tau_f = J_m^T tau_L + W e_z: the feed-forward of the loads (a model-based law's)."""
    n = J.shape[0]
    for r in range(3):
        f = 0.0
        for i in range(n):
            f += J[i, r] * load[i]
        F[r] += f
    F[2] += W
