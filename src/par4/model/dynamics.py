"""Simplified dynamic model, eqs (7)-(18).

Assumptions of the paper (section 3): no friction, no gravity, forearm
inertia neglected with half of each forearm's mass at each end.  The kinetic
energy is then T = 1/2 M_tot |X'|^2 + 1/2 I_tot |q'|^2 with q' = J_m X', so

    M(X)      = M_tot I_3 + J_m^T I_tot J_m          (eq 15)
    C(X, X')  = J_m^T I_tot J_m'                      (eq 15)
    M X'' + C X' = J_m^T tau = F                      (eqs 14-16)

C is the Lagrangian Coriolis matrix of T, so T is conserved when tau = 0 and
M' - 2C is skew-symmetric (the property used in eq 46).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from par4.model.kinematics import inverse_kinematics, jacobian, jacobian_dot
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
    "ModelState",
    "model_state",
]


def mass_matrix(robot: Robot, X, q=None) -> np.ndarray:
    """M(X) = M_tot I + I_tot J_m^T J_m, eq (15), shape (3, 3) [kg]."""
    J = jacobian(robot, X, q)
    return robot.M_tot * np.eye(3) + robot.I_tot * (J.T @ J)


def coriolis_matrix(robot: Robot, X, Xd, q=None) -> np.ndarray:
    """C(X, X') = I_tot J_m^T J_m', eq (15), shape (3, 3) [kg/s]."""
    J = jacobian(robot, X, q)
    return robot.I_tot * (J.T @ jacobian_dot(robot, X, Xd, q))


def mass_matrix_dot(robot: Robot, X, Xd, q=None) -> np.ndarray:
    """M' = I_tot (J_m'^T J_m + J_m^T J_m') along the motion, shape (3, 3) [kg/s]."""
    J = jacobian(robot, X, q)
    Jd = jacobian_dot(robot, X, Xd, q)
    return robot.I_tot * (Jd.T @ J + J.T @ Jd)


def kinetic_energy(robot: Robot, X, Xd, q=None) -> float:
    """T = 1/2 X'^T M X' [J]."""
    Xd = np.asarray(Xd, dtype=float)
    return 0.5 * float(Xd @ mass_matrix(robot, X, q) @ Xd)


def forward_dynamics(robot: Robot, X, Xd, tau, q=None) -> np.ndarray:
    """Plate acceleration X'' = M^-1 (J_m^T tau - C X'), eq (14), shape (3,) [m/s^2]."""
    X = np.asarray(X, dtype=float)
    Xd = np.asarray(Xd, dtype=float)
    if q is None:
        q = inverse_kinematics(robot, X)
    J = jacobian(robot, X, q)
    Jd = jacobian_dot(robot, X, Xd, q)
    M = robot.M_tot * np.eye(3) + robot.I_tot * (J.T @ J)
    C = robot.I_tot * (J.T @ Jd)
    return np.linalg.solve(M, J.T @ np.asarray(tau, dtype=float) - C @ Xd)


def inverse_dynamics(robot: Robot, X, Xd, Xdd, q=None) -> np.ndarray:
    """Plate force F = M X'' + C X', eq (15), shape (3,) [N]."""
    Xd = np.asarray(Xd, dtype=float)
    return mass_matrix(robot, X, q) @ np.asarray(Xdd, dtype=float) + coriolis_matrix(
        robot, X, Xd, q
    ) @ Xd


def torque_distribution(J: np.ndarray) -> np.ndarray:
    """H^T = J_m (J_m^T J_m)^-1, the pseudo-inverse of J_m^T, shape (4, 3).

    Eq (17) as printed, (J_m J_m^T)^-1 J_m, cannot be formed (J_m J_m^T is
    4x4 of rank 3); this is the Moore-Penrose inverse of J_m^T, so
    J_m^T H^T = I and tau = H^T F is the smallest-norm torque that gives F.
    """
    return J @ np.linalg.inv(J.T @ J)


def null_space(J: np.ndarray) -> np.ndarray:
    """Unit vector n (4,) with J_m^T n = 0: internal torques that move nothing.

    The sign is fixed so that the largest-magnitude entry is positive.
    """
    _, _, vt = np.linalg.svd(J.T)
    n = vt[-1]
    return n if n[np.argmax(np.abs(n))] > 0 else -n


def distribute(J: np.ndarray, F, preload: float = 0.0) -> np.ndarray:
    """Motor torques tau = H^T F + preload * n, eq (18), shape (4,) [N m].

    Parameters
    ----------
    J : ndarray, shape (4, 3)
        J_m at the current pose.
    F : array_like, shape (3,)
        Plate force [N].
    preload : float
        Antagonistic torque [N m] along the unit null-space vector of J_m^T;
        it changes no plate force.
    """
    tau = torque_distribution(J) @ np.asarray(F, dtype=float)
    if preload:
        tau = tau + preload * null_space(J)
    return tau


class ModelState(NamedTuple):
    """Everything the model gives at one plate state (X, X')."""

    q: np.ndarray  # (4,) joint angles [rad]
    qd: np.ndarray  # (4,) joint rates [rad/s]
    J: np.ndarray  # (4, 3) J_m
    Jd: np.ndarray  # (4, 3) J_m'
    M: np.ndarray  # (3, 3)
    C: np.ndarray  # (3, 3)


def model_state(robot: Robot, X, Xd) -> ModelState:
    """q, q', J_m, J_m', M and C at (X, X') with one inverse-kinematics solve."""
    X = np.asarray(X, dtype=float)
    Xd = np.asarray(Xd, dtype=float)
    q = inverse_kinematics(robot, X)
    J = jacobian(robot, X, q)
    Jd = jacobian_dot(robot, X, Xd, q)
    M = robot.M_tot * np.eye(3) + robot.I_tot * (J.T @ J)
    C = robot.I_tot * (J.T @ Jd)
    return ModelState(q, J @ Xd, J, Jd, M, C)
