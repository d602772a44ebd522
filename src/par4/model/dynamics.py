"""Simplified dynamic model, eqs (7)-(18).

Assumptions of the paper (section 3): no friction, no gravity, forearm
inertia neglected with half of each forearm's mass at each end.  The kinetic
energy is then T = 1/2 M_tot |X'|^2 + 1/2 I_tot |q'|^2 with q' = J_m X', so

    M(X)      = M_tot I_3 + J_m^T I_tot J_m          (eq 15)
    C(X, X')  = J_m^T I_tot J_m'                      (eq 15)
    M X'' + C X' = J_m^T tau = F                      (eqs 14-16)

C is the Lagrangian Coriolis matrix of T, so T is conserved when tau = 0 and
M' - 2C is skew-symmetric (the property used in eq 46).

Beyond the paper, a robot may have gravity and motor friction
(:class:`par4.model.robot.Robot` ``gravity``, ``viscous``, ``coulomb``; all 0
by default).  Then, with U = g (m_g z + m_e l_A sum_i sin q_i) the potential
energy of the lumped masses and tau_f = b q' + c sign(q') per motor,

    M X'' + C X' + G(X) + J_m^T tau_f = J_m^T tau,    G = dU/dX = g m_g e_z + J_m^T (g m_e l_A cos q)

(:func:`gravity_force`, :func:`friction_torques`, :func:`potential_energy`;
the laws are :mod:`par4.model.terms`' ``joint_load`` and ``load_torques``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from par4.model import terms
from par4.model.kinematics import arm_at, check_vector3, joint_angles_at
from par4.model.robot import Robot

__all__ = [
    "mass_matrix",
    "coriolis_matrix",
    "mass_matrix_dot",
    "forward_dynamics",
    "inverse_dynamics",
    "torque_distribution",
    "distribute",
    "null_space",
    "kinetic_energy",
    "potential_energy",
    "gravity_force",
    "friction_torques",
    "load_force",
    "ModelState",
    "model_state",
]


@njit(cache=True, error_model="numpy")
def _state(geo, consts, X, V, q):
    n = geo.shape[0]
    J = np.empty((n, 3))
    Jd = np.empty((n, 3))
    qd = np.empty(n)
    M = np.empty((3, 3))
    C = np.empty((3, 3))
    for i in range(n):
        qd[i], _ = arm_at(geo, consts, i, X, V, q, J, Jd)
    terms.mass_coriolis(J, Jd, consts[4], consts[5], M, C)
    return J, Jd, qd, M, C


class ModelState(NamedTuple):
    """Everything the model gives at one plate state (X, X')."""

    q: np.ndarray  # (n,) joint angles [rad]
    qd: np.ndarray  # (n,) joint rates [rad/s]
    J: np.ndarray  # (n, 3) J_m
    Jd: np.ndarray  # (n, 3) J_m'
    M: np.ndarray  # (3, 3)
    C: np.ndarray  # (3, 3)


def model_state(robot: Robot, X, Xd=None, q=None) -> ModelState:
    """q, q', J_m, J_m', M and C at (X, X') (:func:`par4.model.terms.mass_coriolis`).

    q: the elbows-outward angles at X, solved when omitted and checked when
    given (:func:`par4.model.kinematics.joint_angles_at`); X' = 0 when omitted.
    """
    X = np.ascontiguousarray(X, dtype=float)
    Xd = np.zeros(3) if Xd is None else check_vector3(Xd, "Xd", "m/s")
    q = np.ascontiguousarray(joint_angles_at(robot, X, q))
    J, Jd, qd, M, C = _state(terms.geometry(robot), terms.constants(robot), X, Xd, q)
    return ModelState(q, qd, J, Jd, M, C)


def mass_matrix(robot: Robot, X, q=None) -> np.ndarray:
    """M(X) = M_tot I + I_tot J_m^T J_m, eq (15), shape (3, 3) [kg]."""
    return model_state(robot, X, None, q).M


def coriolis_matrix(robot: Robot, X, Xd, q=None) -> np.ndarray:
    """C(X, X') = I_tot J_m^T J_m', eq (15), shape (3, 3) [kg/s]."""
    return model_state(robot, X, Xd, q).C


def mass_matrix_dot(robot: Robot, X, Xd, q=None) -> np.ndarray:
    """M' = I_tot (J_m'^T J_m + J_m^T J_m') along the motion, shape (3, 3) [kg/s]."""
    ms = model_state(robot, X, Xd, q)
    return robot.I_tot * (ms.Jd.T @ ms.J + ms.J.T @ ms.Jd)


def kinetic_energy(robot: Robot, X, Xd, q=None) -> float:
    """T = 1/2 X'^T M X' [J]."""
    Xd = np.asarray(Xd, dtype=float)
    return 0.5 * float(Xd @ mass_matrix(robot, X, q) @ Xd)


def _load_consts(robot: Robot) -> np.ndarray:
    """``consts`` with the robot's load entries (terms.load_constants), as the loop packs them."""
    return np.concatenate([terms.constants(robot), [0.0, 0.0], terms.load_constants(robot)])


def load_force(robot: Robot, X, Xd, q=None) -> np.ndarray:
    """G(X) + J_m^T tau_f(q'): the plate force that holds gravity and friction at (X, X'), shape (3,) [N].

    Zero for a robot without gravity and friction.
    """
    out = np.zeros(3)
    if not robot.has_loads:
        return out
    ms = model_state(robot, X, Xd, q)
    X = np.ascontiguousarray(X, dtype=float)
    Xd = np.zeros(3) if Xd is None else np.ascontiguousarray(Xd, dtype=float)
    load = np.empty(robot.n)
    W = terms.load_torques_at(_load_consts(robot), X, Xd, ms.J, load)
    terms.add_load_force(ms.J, load, W, out)
    return out


def gravity_force(robot: Robot, X, q=None) -> np.ndarray:
    """G(X) = dU/dX = g m_g e_z + J_m^T (g m_e l_A cos q), shape (3,) [N] (:func:`potential_energy`)."""
    return load_force(robot, X, np.zeros(3), q)


def potential_energy(robot: Robot, X, q=None) -> float:
    """U = g (m_g z + m_e l_A sum_i sin q_i) [J]: the plate's and the elbows' weights (zero height at the base)."""
    X = check_vector3(X, "X", "m")
    q = np.asarray(joint_angles_at(robot, np.ascontiguousarray(X, dtype=float), q))
    m_g, m_e = robot.gravity_masses
    return float(robot.gravity * (m_g * X[2] + m_e * robot.l_A * np.sin(q).sum()))


def friction_torques(robot: Robot, qd) -> np.ndarray:
    """tau_f = b q' + c sign(q') per motor, shape (n,) [N m] (terms.friction_torque)."""
    qd = np.asarray(qd, dtype=float)
    if qd.shape != (robot.n,):
        raise ValueError(f"qd has shape {qd.shape}: expected ({robot.n},), one rate per motor [rad/s]")
    b, c = robot.per_motor("viscous"), robot.per_motor("coulomb")
    return np.array([terms.friction_torque(qd[i], b[i], c[i]) for i in range(robot.n)])


def forward_dynamics(robot: Robot, X, Xd, tau, q=None) -> np.ndarray:
    """Plate acceleration X'' = M^-1 (J_m^T tau - C X'), eq (14), shape (3,) [m/s^2].

    With the robot's gravity and friction: M^-1 (J_m^T (tau - tau_L) - C X' - g m_g e_z).
    """
    ms = model_state(robot, X, Xd, q)
    tau = np.ascontiguousarray(tau, dtype=float)
    if tau.shape != (robot.n,):
        raise ValueError(f"tau has shape {tau.shape}: expected ({robot.n},), one torque per motor [N m]")
    out = np.empty(3)
    Xd = np.ascontiguousarray(Xd, dtype=float)
    if robot.has_loads:
        load = np.empty(robot.n)
        W = terms.load_torques_at(_load_consts(robot), np.ascontiguousarray(X, dtype=float), Xd, ms.J, load)
        terms.loaded_plate_acceleration(ms.J, ms.M, ms.C, Xd, tau, load, W, np.empty(3), out)
        return out
    terms.plate_acceleration(ms.J, ms.M, ms.C, Xd, tau, np.empty(3), out)
    return out


def inverse_dynamics(robot: Robot, X, Xd, Xdd, q=None) -> np.ndarray:
    """Plate force F = M X'' + C X', eq (15), shape (3,) [N]; plus :func:`load_force` with gravity or friction."""
    ms = model_state(robot, X, Xd, q)
    F = ms.M @ check_vector3(Xdd, "Xdd", "m/s^2") + ms.C @ check_vector3(Xd, "Xd", "m/s")
    if robot.has_loads:
        F = F + load_force(robot, X, Xd, q)
    return F


@njit(cache=True, error_model="numpy")
def _pinv_columns(J):
    n = J.shape[0]
    H = np.empty((n, 3))
    e, tau = np.zeros(3), np.empty(n)
    for j in range(3):
        e[:] = 0.0
        e[j] = 1.0
        terms.pinv_torques(J, e, tau)
        H[:, j] = tau
    return H


@njit(cache=True, error_model="numpy")
def _pinv(J, F):
    tau = np.empty(J.shape[0])
    terms.pinv_torques(J, F, tau)
    return tau


def _check_J(J) -> np.ndarray:
    J = np.ascontiguousarray(J, dtype=float)
    if J.ndim != 2 or J.shape[1] != 3 or J.shape[0] < 3:
        raise ValueError(f"J has shape {J.shape}: expected (n, 3) with n >= 3 arms, J_m at a pose")
    if not np.all(np.isfinite(J)):
        raise ValueError("J has entries that are not finite: expected J_m at a reachable pose")
    if np.linalg.matrix_rank(J) < 3:
        raise ValueError("J has rank < 3: the motors cannot push the plate in every direction (a singular pose)")
    return J


def torque_distribution(J: np.ndarray) -> np.ndarray:
    """H^T = J_m (J_m^T J_m)^-1, the pseudo-inverse of J_m^T, shape (n, 3).

    Column j is the torque vector of :func:`par4.model.terms.pinv_torques`
    for a unit force along axis j, so J_m^T H^T = I and tau = H^T F is the
    smallest-norm torque that gives F (eq 18).  For n = 3, H^T = J_m^-T.
    """
    return _pinv_columns(_check_J(J))


def null_space(J: np.ndarray) -> np.ndarray:
    """An orthonormal basis (n, n - 3) of the internal torques J_m^T tau = 0, or the unit vector (n,) for n = 4.

    For n = 4 the null space is one-dimensional; its sign is fixed so that
    the largest-magnitude entry is positive.  For n = 3 it is empty (shape (3, 0)).
    """
    J = _check_J(J)
    _, _, vt = np.linalg.svd(J.T)
    N = vt[3:].T
    N = N * np.where(N[np.argmax(np.abs(N), axis=0), np.arange(N.shape[1])] > 0, 1.0, -1.0)
    return N[:, 0] if N.shape[1] == 1 else N


def distribute(J: np.ndarray, F, preload: float = 0.0) -> np.ndarray:
    """Motor torques tau = H^T F + preload * n, eq (18), shape (n,) [N m].

    Parameters
    ----------
    J : ndarray, shape (n, 3)
        J_m at the current pose.
    F : array_like, shape (3,)
        Plate force [N].
    preload : float
        Antagonistic torque [N m] along the unit null-space vector of J_m^T
        (n = 4 only); it changes no plate force.
    """
    J = _check_J(J)
    tau = _pinv(J, check_vector3(F, "F", "N"))
    if preload:
        N = null_space(J)
        if N.ndim != 1:
            raise ValueError(f"preload needs a one-dimensional null space (n = 4 arms); J_m has n = {J.shape[0]}")
        tau = tau + preload * N
    return tau
