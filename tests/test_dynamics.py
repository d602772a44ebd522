"""The simplified model: structure, energy, and the torque distribution."""

import numpy as np
import pytest
from hypothesis import given
from scipy.integrate import solve_ivp

from conftest import poses, random_states, velocities
from par4.model import dynamics as d
from par4.model import kinematics as k
from par4.model.robot import Robot


@given(poses())
def test_mass_matrix_symmetric_positive_definite(X):
    r = Robot()
    M = d.mass_matrix(r, X)
    np.testing.assert_allclose(M, M.T, atol=1e-14)
    # M >= M_tot I: the arm inertia only adds
    assert np.linalg.eigvalsh(M).min() >= r.M_tot - 1e-12


@given(poses(), velocities())
def test_mdot_minus_2c_is_skew(X, Xd):
    r = Robot()
    S = d.mass_matrix_dot(r, X, Xd) - 2 * d.coriolis_matrix(r, X, Xd)
    np.testing.assert_allclose(S, -S.T, atol=1e-10)


@pytest.mark.parametrize("X, Xd, _", random_states(15, seed=4))
def test_mdot_against_finite_differences(robot, X, Xd, _):
    h = 1e-6
    fd = (d.mass_matrix(robot, X + h * Xd) - d.mass_matrix(robot, X - h * Xd)) / (2 * h)
    np.testing.assert_allclose(d.mass_matrix_dot(robot, X, Xd), fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("X, Xd, _", random_states(10, seed=5))
def test_coriolis_is_the_lagrangian_one(robot, X, Xd, _):
    # Euler-Lagrange on T = 1/2 X'^T M(X) X': C X' = M' X' - 1/2 d/dX (X'^T M X')
    h = 1e-6
    grad = np.array(
        [
            (d.kinetic_energy(robot, X + h * e, Xd) - d.kinetic_energy(robot, X - h * e, Xd)) / (2 * h)
            for e in np.eye(3)
        ]
    )
    lhs = d.coriolis_matrix(robot, X, Xd) @ Xd
    rhs = d.mass_matrix_dot(robot, X, Xd) @ Xd - grad
    np.testing.assert_allclose(lhs, rhs, rtol=1e-6, atol=1e-6)


def test_forward_inverse_dynamics_round_trip(robot):
    for X, Xd, tau in random_states(20, seed=6):
        Xdd = d.forward_dynamics(robot, X, Xd, tau)
        F = d.inverse_dynamics(robot, X, Xd, Xdd)
        J = k.jacobian(robot, X)
        np.testing.assert_allclose(F, J.T @ tau, rtol=1e-10, atol=1e-9)


def test_kinetic_energy_conserved_without_torque(robot):
    X0, V0 = np.array([0.05, -0.1, -0.56]), np.array([1.5, 0.8, -0.6])

    def rhs(t, y):
        return np.concatenate([y[3:], d.forward_dynamics(robot, y[:3], y[3:], np.zeros(4))])

    sol = solve_ivp(rhs, (0, 0.08), np.concatenate([X0, V0]), method="DOP853", rtol=1e-12, atol=1e-13)
    assert sol.success
    T = [d.kinetic_energy(robot, y[:3], y[3:]) for y in sol.y.T]
    assert np.ptp(T) / T[0] < 1e-9
    # and the motion is not trivial: the plate moved over 5 cm
    assert np.linalg.norm(sol.y[:3, -1] - X0) > 0.05


def test_power_balance(robot):
    # dT/dt = tau . q' for any torque (the model is conservative)
    for X, Xd, tau in random_states(10, seed=7):
        Xdd = d.forward_dynamics(robot, X, Xd, tau)
        M = d.mass_matrix(robot, X)
        dT = Xd @ M @ Xdd + 0.5 * Xd @ d.mass_matrix_dot(robot, X, Xd) @ Xd
        assert dT == pytest.approx(tau @ (k.jacobian(robot, X) @ Xd), rel=1e-9, abs=1e-9)


@given(poses())
def test_pseudo_inverse_and_null_space(X):
    r = Robot()
    J = k.jacobian(r, X)
    H = d.torque_distribution(J)
    np.testing.assert_allclose(J.T @ H, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(H, np.linalg.pinv(J.T), atol=1e-10)
    n = d.null_space(J)
    np.testing.assert_allclose(J.T @ n, 0, atol=1e-12)
    assert np.linalg.norm(n) == pytest.approx(1.0)
    # preload changes the torques, not the force
    F = np.array([10.0, -20.0, 30.0])
    t0, t1 = d.distribute(J, F), d.distribute(J, F, preload=5.0)
    np.testing.assert_allclose(J.T @ t1, F, atol=1e-10)
    assert np.linalg.norm(t1 - t0) == pytest.approx(5.0)
    # minimum norm: the preloaded torque is larger
    assert np.linalg.norm(t1) > np.linalg.norm(t0)


def test_derived_inertias(robot):
    assert robot.I_tot == pytest.approx(0.003 + 0.071 + 0.3 * 0.35**2 / 2)
    assert robot.M_tot == pytest.approx(0.6 + 4 * 0.3 / 2)


def test_the_numpy_api_refuses_vectors_of_the_wrong_length():
    # compiled code reads three entries whatever the length: a (2,) force was read past its end
    import numpy as np

    from par4 import Robot
    from par4.model import dynamics as d
    from par4.model import kinematics as k

    r, X = Robot(), np.array([-0.15, 0.0, -0.53])
    J = k.jacobian(r, X)
    cases = [(lambda: d.distribute(J, [0.0, 1.0]), r"F has shape \(2,\)"),
             (lambda: d.forward_dynamics(r, X, [0.0, 1.0], np.zeros(4)), r"Xd has shape \(2,\)"),
             (lambda: k.jacobian_dot(r, X, [1.0, 2.0]), r"Xd has shape \(2,\)"),
             (lambda: d.inverse_dynamics(r, X, np.zeros(3), [1.0]), r"Xdd has shape \(1,\)"),
             (lambda: d.distribute(np.zeros((4, 3)), [0.0, 0.0, 1.0]), "rank < 3")]
    for call, words in cases:
        with pytest.raises(ValueError, match=words):
            call()
