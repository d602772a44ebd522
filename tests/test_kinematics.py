"""Kinematics against independent truths: loop closure, round trips, finite differences."""

import warnings

import numpy as np
import pytest
from hypothesis import given

from conftest import poses, random_states, velocities
from par4.errors import (
    ForwardKinematicsError,
    SingularityWarning,
    SingularPoseError,
    UnreachablePoseError,
)
from par4.model import kinematics as k
from par4.model.robot import Robot


@given(poses())
def test_ik_closes_every_loop(X):
    r = Robot()
    q = k.inverse_kinematics(r, X)
    lengths = np.linalg.norm(k.plate_points(r, X) - k.elbow_points(r, q), axis=1)
    np.testing.assert_allclose(lengths, r.l_B, rtol=0, atol=1e-12)
    # elbows outward: each elbow is farther from the base axis than its shoulder
    PB = k.elbow_points(r, q)
    assert np.all(np.hypot(PB[:, 0], PB[:, 1]) > r.R_b)


@given(poses())
def test_ik_fk_round_trip(X):
    r = Robot()
    q = k.inverse_kinematics(r, X)
    np.testing.assert_allclose(k.forward_kinematics(r, q), X, atol=1e-11)


@given(poses())
def test_fk_ik_round_trip(X):
    r = Robot()
    q = k.inverse_kinematics(r, X)
    np.testing.assert_allclose(k.inverse_kinematics(r, k.forward_kinematics(r, q)), q, atol=1e-10)


def test_ik_vectorised_matches_single(robot):
    Xs = k.NominalWorkspace().samples(3, 6, 3)
    np.testing.assert_allclose(
        k.inverse_kinematics(robot, Xs), np.array([k.inverse_kinematics(robot, X) for X in Xs])
    )


def test_symmetry_of_default_robot(robot):
    # the 90-degree rotation about z permutes the arms
    X = np.array([0.1, 0.05, -0.56])
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    q = k.inverse_kinematics(robot, X)
    np.testing.assert_allclose(k.inverse_kinematics(robot, Rz @ X), np.roll(q, 1), atol=1e-14)
    # mirror y -> -y swaps arms 2 and 4
    Xm = X * np.array([1, -1, 1])
    np.testing.assert_allclose(k.inverse_kinematics(robot, Xm), q[[0, 3, 2, 1]], atol=1e-14)


def _fd(f, x, h=1e-6):
    cols = []
    for j in range(len(x)):
        e = np.zeros(len(x))
        e[j] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("X, Xd, _", random_states(25, seed=1))
def test_jm_against_finite_differences_of_ik(robot, X, Xd, _):
    J_fd = _fd(lambda x: k.inverse_kinematics(robot, x), X)
    np.testing.assert_allclose(k.jacobian(robot, X), J_fd, rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("X, Xd, _", random_states(25, seed=2))
def test_jx_jq_against_finite_differences_of_closure(robot, X, Xd, _):
    # g_i(q, X) = 1/2 |P_C - P_B|^2 ; J_x = dg/dX, -J_q = dg/dq on the closure
    def g(x, q):
        d = k.plate_points(robot, x) - k.elbow_points(robot, q)
        return 0.5 * np.sum(d * d, axis=1)

    q = k.inverse_kinematics(robot, X)
    Jx, jq = k.joint_jacobians(robot, X, q)
    np.testing.assert_allclose(Jx, _fd(lambda x: g(x, q), X), atol=1e-8)
    np.testing.assert_allclose(-np.diag(jq), _fd(lambda qq: g(X, qq), q), atol=1e-8)


@pytest.mark.parametrize("X, Xd, _", random_states(25, seed=3))
def test_jm_dot_against_finite_differences_in_time(robot, X, Xd, _):
    h = 1e-6
    Jp = k.jacobian(robot, X + h * Xd)
    Jm = k.jacobian(robot, X - h * Xd)
    np.testing.assert_allclose(k.jacobian_dot(robot, X, Xd), (Jp - Jm) / (2 * h), rtol=1e-6, atol=1e-6)


@given(poses(), velocities())
def test_second_derivative_identity(X, Xd):
    # q'' = J_m X'' + J_m' X' (eq 6): compare with d/dt of q' along X(t) = X + X' t + A t^2/2
    r = Robot()
    A = np.array([1.0, -2.0, 0.5])
    h = 1e-5

    def qdot(t):
        x = X + Xd * t + 0.5 * A * t * t
        return k.jacobian(r, x) @ (Xd + A * t)

    qdd_fd = (qdot(h) - qdot(-h)) / (2 * h)
    qdd = k.jacobian(r, X) @ A + k.jacobian_dot(r, X, Xd) @ Xd
    np.testing.assert_allclose(qdd, qdd_fd, rtol=1e-5, atol=1e-5)


def test_unreachable_pose_names_pose_and_arm(robot):
    with pytest.raises(UnreachablePoseError, match=r"pose \(0, 0, 0\) m is unreachable: arm 1") as ei:
        k.inverse_kinematics(robot, [0.0, 0.0, 0.0])
    assert isinstance(ei.value, ValueError)
    assert ei.value.arm == 1
    # far out along x the side arms (2 and 4) stretch first
    with pytest.raises(UnreachablePoseError, match="arm 1 cannot reach"):
        k.inverse_kinematics(robot, [-0.8, 0.0, -0.5])
    with pytest.raises(UnreachablePoseError, match="arm 2 cannot reach"):
        k.inverse_kinematics(robot, [0.78, 0.0, -0.5])


def test_bad_pose_shape_and_nan(robot):
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        k.inverse_kinematics(robot, [0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        k.inverse_kinematics(robot, [0.0, np.nan, -0.5])


def _reach_edge(robot):
    """x at which arms 2 and 4 stretch out, for the plate at y = 0, z = -0.5 (bisection)."""
    lo, hi = 0.5, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if k.is_reachable(robot, (mid, 0, -0.5)) else (lo, mid)
    return lo


def test_singular_pose_raises_with_condition(robot):
    x = _reach_edge(robot)
    with pytest.raises(SingularPoseError, match=r"arm 2 has .* cond\(J_m\) = ") as ei:
        k.check_singularity(robot, [x - 1e-8, 0, -0.5])
    assert ei.value.condition > 1000


def test_ill_conditioned_pose_warns(robot):
    x = _reach_edge(robot)
    with pytest.warns(SingularityWarning, match=r"cond\(J_m\) = "):
        cond = k.check_singularity(robot, [x - 1e-5, 0, -0.5])
    assert k.COND_WARN < cond < 1000
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert k.check_singularity(robot, [-0.15, 0, -0.53]) < 2


def test_fk_refuses_inconsistent_and_bad_angles(robot):
    q = k.inverse_kinematics(robot, [0.0, 0.0, -0.55])
    with pytest.raises(ForwardKinematicsError, match="no plate pose closes all the loops"):
        k.forward_kinematics(robot, q + np.array([0.3, 0, 0, 0]))
    with pytest.raises(ForwardKinematicsError, match="4 finite joint angles"):
        k.forward_kinematics(robot, [0.0, np.inf, 0.0, 0.0])


def test_nominal_workspace_is_reachable_and_well_conditioned(robot):
    ws = k.NominalWorkspace()
    S = ws.samples()
    assert np.all(ws.contains(S))
    assert np.all(k.is_reachable(robot, S))
    assert max(k.condition_number(k.jacobian(robot, X)) for X in S) < 1.7  # docs/model.md's figures
    assert min(np.min(k.reach_margin(robot, X)) for X in S) > 0.36
    assert not ws.contains([0.0, 0.31, -0.55]) and not ws.contains([0, 0, -0.52])


def test_check_trajectory_names_first_failure(robot):
    t = np.linspace(0, 1, 11)
    X = np.tile([0.0, 0.0, -0.55], (11, 1))
    k.check_trajectory(robot, t, X)
    X[4:, 2] = 0.0
    with pytest.raises(UnreachablePoseError, match=r"t = 0.4 s: pose \(0, 0, 0\) m is unreachable by arm 1"):
        k.check_trajectory(robot, t, X)


def test_numpy_reach_test_is_the_engines_at_the_boundary():
    """is_reachable, reach_margin's sign and inverse_kinematics accept exactly the poses the engine accepts."""
    from par4.model.robot import Robot
    from par4.model.terms import constants, first_unreachable, geometry

    for robot in (Robot(), Robot(alpha=(0.0, 2.0943951023931953, 4.1887902047863905))):
        geo, cs = geometry(robot), constants(robot)

        def engine_ok(X):
            table = np.zeros((3, 9))
            table[0, :3] = X
            return first_unreachable(geo, cs, table, 0) < 0

        for ang in np.linspace(0.1, 2 * np.pi, 5):
            d = np.array([np.cos(ang), np.sin(ang), 0.0])
            lo, hi = 0.0, 2.0
            for _ in range(80):  # bisect the engine's boundary along the ray
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if engine_ok(mid * d + [0, 0, -0.53]) else (lo, mid)
            for s in lo + np.arange(-60, 60) * 1e-16:
                X = s * d + [0, 0, -0.53]
                ok = engine_ok(X)
                assert bool(k.is_reachable(robot, X)) == ok
                assert (np.min(k.reach_margin(robot, X)) > 0) == ok
                if ok:
                    assert np.all(np.isfinite(k.inverse_kinematics(robot, X)))


def test_a_given_q_must_be_the_elbows_outward_solution():
    """The closed-form rows hold on the elbows-outward branch: another q is refused, naming q and the arm."""
    from par4.model import dynamics, kinematics

    robot = Robot()
    X = np.array([-0.12, 0.03, -0.55])
    q = kinematics.inverse_kinematics(robot, X)
    np.testing.assert_array_equal(kinematics.jacobian(robot, X, q), kinematics.jacobian(robot, X))
    np.testing.assert_array_equal(dynamics.mass_matrix(robot, X, q), dynamics.mass_matrix(robot, X))
    # the elbows-inward solution closes every loop too: q_in = 2 atan2(c, a) - q_out
    a, c, _ = _closure_parts(robot, X)
    q_in = 2 * np.arctan2(c, a) - q
    for bad, arm in ((q_in, None), (q + np.r_[0.0, 1e-3, 0.0, 0.0], 2)):
        with pytest.raises(ValueError, match="elbows-outward") as e:
            kinematics.jacobian(robot, X, bad)
        assert "q = (" in str(e.value) and ("arm" in str(e.value))
        if arm:
            assert f"arm {arm} is 0.001 rad" in str(e.value)
        with pytest.raises(ValueError, match="elbows-outward"):
            dynamics.model_state(robot, X, None, bad)
    q_wrapped = q + 2 * np.pi  # the same angles
    np.testing.assert_allclose(kinematics.jacobian(robot, X, q_wrapped), kinematics.jacobian(robot, X), rtol=1e-12)


def _closure_parts(robot, X):
    from par4.model import terms

    a, c, K = [], [], []
    for u in robot.u:
        _, _, ai, Ki, _ = terms.closure(
            u[0], u[1], robot.R_tp, robot.R_b, robot.l_A, robot.l_B, 0.5 / robot.l_A, X[0], X[1], X[2]
        )
        a.append(ai)
        c.append(X[2])
        K.append(Ki)
    return np.array(a), np.array(c), np.array(K)
