"""Kinematics of the Delta/Par4-like robot: eqs (1)-(6).

Conventions
-----------
* The base frame has its origin at the base centre, z up; the plate works
  below the base (z < 0).
* Arm i turns about the axis v_i through P_Ai = R_b u_i.  q_i is measured from
  the horizontal, positive upwards, so the elbow is
  P_Bi = P_Ai + l_A (cos q_i u_i + sin q_i e_z)  (eq 1).
* The plate only translates; forearm i ends at P_Ci = X + R_tp u_i.
* Loop closure for arm i: |P_Ci - P_Bi| = l_B.

Every function takes the :class:`~par4.model.robot.Robot` first and is pure.
Shapes: X is (3,), q is (n,), matrices are (n, 3) with one row per arm (n >= 3 arms).
The equations themselves are written once, in :mod:`par4.model.terms`;
this module is their NumPy interface.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from numba import njit

from par4.errors import (
    ForwardKinematicsError,
    SingularityWarning,
    SingularPoseError,
    UnreachablePoseError,
)
from par4.errors import fmt_vector as _fmt
from par4.model import terms
from par4.model.robot import Robot
from par4.model.terms import SINGULAR_JQ

__all__ = [
    "SINGULAR_JQ",
    "Q_TOLERANCE",
    "arm_at",
    "joint_angles_at",
    "COND_WARN",
    "inverse_kinematics",
    "reach_margin",
    "is_reachable",
    "forward_kinematics",
    "elbow_points",
    "plate_points",
    "joint_jacobians",
    "jacobian",
    "jacobian_dot",
    "joint_velocities",
    "condition_number",
    "check_singularity",
    "NominalWorkspace",
    "check_trajectory",
]

#: cond(J_m) above which :func:`check_singularity` warns.
COND_WARN = 100.0


@njit(cache=True, error_model="numpy")
def _closure_batch(geo, consts, X):
    """a, c, K, rho, rho^2 of every arm at every pose: X (P, 3) -> 5 arrays (P, n)."""
    P, n = X.shape[0], geo.shape[0]
    out = np.empty((5, P, n))
    for p in range(P):
        for i in range(n):
            _, _, a, K, rho2 = terms.closure(
                geo[i, 0],
                geo[i, 1],
                consts[0],
                consts[1],
                consts[2],
                consts[3],
                0.5 / consts[2],
                X[p, 0],
                X[p, 1],
                X[p, 2],
            )
            c = X[p, 2]  # d_z (terms.closure)
            out[0, p, i], out[1, p, i], out[2, p, i], out[3, p, i] = a, c, K, math.sqrt(rho2)
            out[4, p, i] = rho2
    return out


@njit(cache=True, error_model="numpy")
def _angles_batch(a, c, ratio):
    q = np.empty(a.shape)
    for p in range(a.shape[0]):
        for i in range(a.shape[1]):
            # clipped: where rho^2 - K^2 >= 0 (the engine's test) K / rho may round to 1 + 1 ulp
            q[p, i] = terms.elbows_out(a[p, i], c[p, i], min(max(ratio[p, i], -1.0), 1.0))
    return q


@njit(cache=True, error_model="numpy")
def arm_at(geo, consts, i, X, V, q, J, Jd):
    """Arm i's rows of J_m and J_m' at (X, X') written into J and Jd; returns (q_i', J_q,ii).

    q (n,) are the elbows-outward joint angles at X (:func:`inverse_kinematics`):
    :func:`par4.model.terms.arm_row` uses the closure's solution on that branch.
    """
    dx, dy, _, K, rho2 = terms.closure(
        geo[i, 0], geo[i, 1], consts[0], consts[1], consts[2], consts[3], 0.5 / consts[2], X[0], X[1], X[2]
    )
    w = math.sqrt(max(rho2 - K * K, 0.0))
    qdi, D, _ = terms.arm_terms(geo, i, consts[2], K, dx, dy, X, V, math.cos(q[i]), math.sin(q[i]), w, J, Jd)
    return qdi, D


@njit(cache=True, error_model="numpy")
def _rows(geo, consts, X, V, q):
    """J_m, J_m' (n, 3), q' and D = J_q,ii (n,) at (X, X') for the joint angles at X."""
    n = geo.shape[0]
    J = np.empty((n, 3))
    Jd = np.empty((n, 3))
    qd = np.empty(n)
    D = np.empty(n)
    for i in range(n):
        qd[i], D[i] = arm_at(geo, consts, i, X, V, q, J, Jd)
    return J, Jd, qd, D


@njit(cache=True, error_model="numpy")
def _elbows(geo, l_A, q):
    n = geo.shape[0]
    P = np.empty((n, 3))
    B = np.empty((n, 3))
    for i in range(n):
        ex, ey, ez, bx, by, bz = terms.arm_vectors(geo[i, 0], geo[i, 1], l_A, math.cos(q[i]), math.sin(q[i]))
        P[i, 0], P[i, 1], P[i, 2] = geo[i, 3] + ex, geo[i, 4] + ey, geo[i, 5] + ez
        B[i, 0], B[i, 1], B[i, 2] = bx, by, bz
    return P, B


def _closure_terms(robot: Robot, X: np.ndarray):
    """Loop closure a_i cos q_i + c_i sin q_i = K_i with rho_i = |(a_i, c_i)| (:func:`terms.closure`).

    X may have leading batch dimensions: (..., 3) -> five arrays (..., n): a, c, K, rho, rho^2.
    """
    X = np.asarray(X, dtype=float)
    flat = np.ascontiguousarray(X.reshape(-1, 3))
    out = _closure_batch(terms.geometry(robot), terms.constants(robot), flat)
    shape = X.shape[:-1] + (robot.n,)
    return tuple(o.reshape(shape) for o in out)


def _reaches(K, rho2, strict: bool = True):
    """The engine's reach tests: rho^2 - K^2 > 0 (the reference, :func:`par4.model.terms.first_unreachable`)
    or >= 0 (``strict=False``: the loop, :func:`par4.model.terms.model_terms`), and rho > 0."""
    disc = rho2 - K * K
    return ((disc > 0.0) if strict else (disc >= 0.0)) & (rho2 > 0.0)


def reach_margin(robot: Robot, X) -> np.ndarray:
    """How far inside its reach each arm is: 1 - |K_i| / rho_i, shape (..., n).

    Positive: reachable; 0: the arm is stretched or folded along the forearm
    (a singularity); negative: unreachable.  Its sign is the engine's test
    (rho^2 - K^2 > 0): within a rounding of the boundary the value is
    nudged to the side that test gives.
    """
    X = np.asarray(X, dtype=float)
    _, _, K, rho, rho2 = _closure_terms(robot, X)
    with np.errstate(divide="ignore", invalid="ignore"):
        m = 1.0 - np.abs(K) / rho
    ok = _reaches(K, rho2)
    tiny = np.finfo(float).tiny
    m = np.where(ok, np.maximum(m, tiny), np.minimum(m, 0.0))
    return np.where(rho > 0, m, -np.inf)


def is_reachable(robot: Robot, X) -> np.ndarray | bool:
    """Whether every arm reaches the pose (elementwise over leading dimensions)."""
    X = np.asarray(X, dtype=float)
    ok = np.all(reach_margin(robot, X) > 0, axis=-1) & np.all(np.isfinite(X), axis=-1)
    return bool(ok) if ok.ndim == 0 else ok


def check_vector3(v, name: str, unit: str) -> np.ndarray:
    """``v`` as a C-contiguous float (3,) array of finite numbers, or ValueError naming it (compiled code reads
    three entries whatever the length: a shorter array would be read past its end)."""
    a = np.ascontiguousarray(v, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} has shape {a.shape}: expected (3,) = (x, y, z) in {unit}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} = {a.tolist()}: expected finite numbers")
    return a


def _check_pose(X, name: str = "pose") -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.shape[-1:] != (3,):
        raise ValueError(f"{name} has shape {X.shape}: expected (..., 3) = (x, y, z) in metres")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} = {X.tolist()}: expected finite numbers")
    return X


def inverse_kinematics(robot: Robot, X) -> np.ndarray:
    """Joint angles q for plate position X on the elbows-outward branch.

    From a_i cos q_i + c_i sin q_i = K_i (:func:`par4.model.terms.closure`):
    q_i = atan2(c_i, a_i) + acos(K_i / rho_i) (:func:`par4.model.terms.elbows_out`).

    Parameters
    ----------
    X : array_like, shape (..., 3)
        Plate position [m].

    Returns
    -------
    q : ndarray, shape (..., n)
        Arm angles [rad] from the horizontal, positive upwards.

    Raises
    ------
    UnreachablePoseError
        If an arm cannot reach a pose; names the first such pose and arm.
    """
    X = _check_pose(X)
    a, c, K, rho, rho2 = _closure_terms(robot, X)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = K / rho
    bad = ~_reaches(K, rho2, strict=False)
    if np.any(bad):
        idx = np.argwhere(bad)[0]
        pose = X[tuple(idx[:-1])]
        arm = int(idx[-1]) + 1
        raise UnreachablePoseError(
            f"pose {_fmt(pose)} m is unreachable: arm {arm} cannot reach it "
            f"(needs |K/rho| <= 1, got {float(np.abs(ratio[tuple(idx)])):.6g})",
            pose=pose,
            arm=arm,
        )
    shape = a.shape
    return _angles_batch(a.reshape(-1, robot.n), c.reshape(-1, robot.n), ratio.reshape(-1, robot.n)).reshape(shape)


#: How far [rad] a given q may be from the elbows-outward solution at X (:func:`joint_angles_at`).
Q_TOLERANCE = 1e-9


def joint_angles_at(robot: Robot, X, q=None) -> np.ndarray:
    """The elbows-outward joint angles at X: :func:`inverse_kinematics`, or a given ``q`` checked against it.

    The model's rows of J_m and J_m' (:func:`par4.model.terms.arm_row`) use
    the closure's solution on that branch, so a q from the other branch (the
    elbows inward, which closes the loops too) or a q that does not close
    them is refused rather than given a wrong Jacobian.
    """
    X = np.asarray(X, dtype=float)
    solved = inverse_kinematics(robot, X)
    if q is None:
        return solved
    q = np.asarray(q, dtype=float)
    if q.shape != (robot.n,):
        raise ValueError(f"q has shape {q.shape}: expected ({robot.n},), one angle per arm [rad]")
    off = np.abs(np.angle(np.exp(1j * (q - solved))))
    if not np.all(off <= Q_TOLERANCE):
        i = int(np.nanargmax(np.where(np.isfinite(off), off, np.inf)))
        raise ValueError(
            f"q = {_fmt(q)} rad is not the elbows-outward solution at X = {_fmt(X)} m: arm {i + 1} is "
            f"{off[i]:.3g} rad from {solved[i]:.6g} rad (accepted: within {Q_TOLERANCE:g} rad; "
            "pass q=None to solve it)"
        )
    return q


def _terms_at(robot: Robot, X, Xd, q):
    X = np.ascontiguousarray(X, dtype=float)
    Xd = np.zeros(3) if Xd is None else check_vector3(Xd, "Xd", "m/s")
    q = joint_angles_at(robot, X, q)
    return _rows(terms.geometry(robot), terms.constants(robot), X, Xd, np.ascontiguousarray(q))


def elbow_points(robot: Robot, q) -> np.ndarray:
    """Elbow positions P_Bi = P_Ai + l_A (cos q_i u_i + sin q_i e_z), eq (1), shape (n, 3) [m]."""
    q = np.ascontiguousarray(q, dtype=float)
    return _elbows(terms.geometry(robot), robot.l_A, q)[0]


def plate_points(robot: Robot, X) -> np.ndarray:
    """Forearm attachments on the plate P_Ci = X + R_tp u_i, eq (1), shape (n, 3) [m]."""
    return np.asarray(X, dtype=float) + robot.R_tp * robot.u


def joint_jacobians(robot: Robot, X, q=None) -> tuple[np.ndarray, np.ndarray]:
    """J_x (n, 3) and the diagonal of J_q (n,) of eq (4): J_q q' = J_x X'.

    Differentiating |P_Ci - P_Bi|^2 = l_B^2 in time gives
    s_i . X' = (s_i . b_i) q_i' with s_i = P_Ci - P_Bi and b_i = dP_Bi/dq_i:
    row i of J_x is s_i, and J_q,ii = s_i . b_i (:func:`par4.model.terms.arm_terms`).
    """
    J, _, _, D = _terms_at(robot, X, None, q)
    return J * D[:, None], D


def jacobian(robot: Robot, X, q=None) -> np.ndarray:
    """J_m = J_q^-1 J_x, eq (5): q' = J_m X'.  Shape (n, 3) [rad/m]."""
    return _terms_at(robot, X, None, q)[0]


def joint_velocities(robot: Robot, X, Xd, q=None) -> np.ndarray:
    """q' = J_m X', eq (5), shape (n,) [rad/s]."""
    return _terms_at(robot, X, Xd, q)[2]


def jacobian_dot(robot: Robot, X, Xd, q=None) -> np.ndarray:
    """Time derivative J_m'(X, X') in closed form (:func:`par4.model.terms.arm_terms`), shape (n, 3)."""
    return _terms_at(robot, X, Xd, q)[1]


def condition_number(J: np.ndarray) -> float:
    """2-norm condition number: largest over smallest singular value."""
    sv = np.linalg.svd(J, compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf


def check_singularity(robot: Robot, X, q=None, *, warn: bool = True) -> float:
    """Refuse a pose at a singularity; warn near one.  Returns cond(J_m).

    Raises
    ------
    SingularPoseError
        If an arm's normalised J_q entry is below :data:`SINGULAR_JQ`.
    Warns
    -----
    SingularityWarning
        If cond(J_m) exceeds :data:`COND_WARN`.
    """
    X = _check_pose(X)
    J, _, _, jq = _terms_at(robot, X, None, q)
    norm = np.abs(jq) / (robot.l_A * robot.l_B)
    cond = condition_number(J) if np.all(np.isfinite(J)) else math.inf
    i = int(np.argmin(norm))
    if norm[i] < SINGULAR_JQ:
        raise SingularPoseError(
            f"pose {_fmt(X)} m is singular: arm {i + 1} has |J_q| / (l_A l_B) = {norm[i]:.3g} "
            f"< {SINGULAR_JQ:g} (stretched or folded arm); cond(J_m) = {cond:.3g}",
            pose=X,
            condition=cond,
        )
    if warn and cond > COND_WARN:
        warnings.warn(
            f"pose {_fmt(X)} m is near a singularity: cond(J_m) = {cond:.3g} > {COND_WARN:g}",
            SingularityWarning,
            stacklevel=2,
        )
    return cond


def forward_kinematics(
    robot: Robot, q, X0=None, *, tol: float = 1e-13, max_iter: int = 50, max_residual: float = 1e-9
) -> np.ndarray:
    """Plate position X for joint angles q (Gauss-Newton on the n closures).

    The plate attachment of arm i, shifted by -R_tp u_i, lies on a sphere of
    radius l_B about c_i = P_Bi - R_tp u_i; X is the common point of the n
    spheres below the elbows.  Newton starts below the sphere centres, so it
    converges to the lower (working) intersection.

    Raises
    ------
    ForwardKinematicsError
        If q is not finite, the spheres have no common point within
        ``max_residual`` [m] (q inconsistent with a rigid plate), or the
        iteration does not converge.  Measured (quantised, noisy) angles are
        never exactly consistent: pass a larger ``max_residual`` to get their
        least-squares pose.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (robot.n,) or not np.all(np.isfinite(q)):
        raise ForwardKinematicsError(f"q = {q.tolist()}: expected {robot.n} finite joint angles [rad]")
    centres = elbow_points(robot, q) - robot.R_tp * robot.u
    if X0 is None:
        X = centres.mean(axis=0) - np.array([0.0, 0.0, 0.9 * robot.l_B])
    else:
        X = np.array(X0, dtype=float)
    res = np.inf
    for _ in range(max_iter):
        r = X - centres
        f = 0.5 * (np.einsum("ij,ij->i", r, r) - robot.l_B**2) / robot.l_B
        # Gauss-Newton step on f_i(X) = 0; rows of the Jacobian are r_i / l_B.
        step, *_ = np.linalg.lstsq(r / robot.l_B, -f, rcond=None)
        X = X + step
        res = float(np.max(np.abs(f)))
        if np.max(np.abs(step)) < tol:
            break
    r = X - centres
    res = float(np.max(np.abs(np.sqrt(np.einsum("ij,ij->i", r, r)) - robot.l_B)))
    if not np.all(np.isfinite(X)) or not res <= max_residual:
        raise ForwardKinematicsError(
            f"q = {_fmt(q)} rad: no plate pose closes all the loops "
            f"(largest forearm length error {res:.3g} m after {max_iter} Gauss-Newton steps)"
        )
    if np.any(X[2] >= centres[:, 2]):
        raise ForwardKinematicsError(f"q = {_fmt(q)} rad: the only solution found has the plate above an elbow")
    return X


@dataclass(frozen=True)
class NominalWorkspace:
    """The paper's nominal workspace: a vertical cylinder (section 1, section 6).

    par4 centres it on the base axis with its top face at z = -0.53 m, the
    plane of the paper's reference trajectory (eq 51), so it spans
    z in [-0.63, -0.53] m.  It lies entirely in the reachable set of the
    default robot, with reach margins above 0.36 and cond(J_m) below 1.7 at
    :meth:`samples` (tested).

    Parameters
    ----------
    radius : float
        Cylinder radius [m] (0.3).
    height : float
        Cylinder height [m] (0.1).
    z_top : float
        Height of the top face [m] (-0.53).
    """

    radius: float = 0.3
    height: float = 0.1
    z_top: float = -0.53

    def contains(self, X, tol: float = 1e-12) -> np.ndarray | bool:
        """Whether X (..., 3) lies in the closed cylinder."""
        X = np.asarray(X, dtype=float)
        rr = np.hypot(X[..., 0], X[..., 1])
        ok = (rr <= self.radius + tol) & (X[..., 2] <= self.z_top + tol) & (X[..., 2] >= self.z_top - self.height - tol)
        return bool(ok) if np.ndim(ok) == 0 else ok

    def samples(self, n_r: int = 7, n_theta: int = 24, n_z: int = 5) -> np.ndarray:
        """Points filling the cylinder and its boundary, shape (N, 3)."""
        pts = [np.array([0.0, 0.0, z]) for z in np.linspace(self.z_top - self.height, self.z_top, n_z)]
        for r in np.linspace(self.radius / (n_r - 1), self.radius, n_r - 1):
            for th in np.linspace(0, 2 * np.pi, n_theta, endpoint=False):
                for z in np.linspace(self.z_top - self.height, self.z_top, n_z):
                    pts.append(np.array([r * np.cos(th), r * np.sin(th), z]))
        return np.array(pts)


def check_trajectory(robot: Robot, t, X, *, min_margin: float = 0.0) -> None:
    """Refuse a sampled trajectory that leaves the reachable set.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times [s].
    X : array_like, shape (N, 3)
        Positions [m].

    Raises
    ------
    UnreachablePoseError
        Naming the first time and pose that fail and the arm.
    """
    X = np.asarray(X, dtype=float)
    t = np.asarray(t, dtype=float)
    finite = np.all(np.isfinite(X), axis=-1)
    margin = reach_margin(robot, np.where(finite[:, None], X, 0.0))
    bad = ~finite | np.any(~(margin > min_margin), axis=-1)
    if np.any(bad):
        k = int(np.argmax(bad))
        arm = int(np.argmin(margin[k])) + 1
        why = "is not finite" if not finite[k] else f"is unreachable by arm {arm}"
        raise UnreachablePoseError(
            f"reference at t = {t[k]:.6g} s: pose {_fmt(X[k])} m {why}",
            pose=X[k],
            arm=arm,
        )
