"""Torque distribution strategies: exact force, limits, LP optimality, n = 3, compiled = interpreted."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conftest import poses
from par4.analysis.arms import arm_set
from par4.analysis.capability import max_force_lp
from par4.control.distribution import (
    DISTRIBUTION_CODES,
    DISTRIBUTIONS,
    check_distribution,
    distribute_code,
    minmax_lp,
    null_vector,
)
from par4.errors import ConfigError
from par4.model import dynamics, kinematics

TAU = 90.0
forces = st.tuples(*[st.floats(-3000, 3000)] * 3).map(np.array).filter(lambda F: np.linalg.norm(F) > 1e-3)


def run(name, J, F, tau_max=TAU, setting=0.0, interpreted=False):
    f = DISTRIBUTIONS[name]
    f = f.py_func if interpreted else f
    tau = np.empty(J.shape[0])
    s = f(np.ascontiguousarray(J), np.asarray(F, float), tau_max, setting, tau)
    return tau, s


def J4(robot, X):
    return kinematics.jacobian(robot, X)


def exact(J, tau, s, F):
    """J^T tau = s F to 1e-12 relative."""
    return np.linalg.norm(J.T @ tau - s * F) <= 1e-12 * max(np.linalg.norm(F), 1.0) * (1 + np.abs(J).max())


@given(poses(), forces, st.floats(0, 50))
def test_every_strategy_gives_the_commanded_force(robot, X, F, pre):
    J = J4(robot, X)
    for name in DISTRIBUTIONS:
        tau, s = run(name, J, F, setting=pre if name == "preload" else 0.0)
        assert exact(J, tau, s, F), name
        if name != "saturation_aware":
            assert s == 1.0


@given(poses(), forces)
def test_minmax_is_the_lp_optimum_and_never_above_pinv(robot, X, F):
    J = J4(robot, X)
    tp, _ = run("pinv", J, F)
    tm, _ = run("minmax", J, F)
    lp = minmax_lp(J, F)
    assert np.max(np.abs(tm)) <= np.max(np.abs(tp)) * (1 + 1e-12)
    assert np.max(np.abs(tm)) == pytest.approx(np.max(np.abs(lp)), rel=1e-8)


@given(poses(), forces)
def test_saturation_aware_is_the_largest_feasible_force_along_the_command(robot, X, F):
    J = J4(robot, X)
    tau, s = run("saturation_aware", J, F)
    assert np.max(np.abs(tau)) <= TAU * (1 + 1e-12)
    # LP: max s' with J^T tau = s' F, |tau_i| <= tau_max
    s_lp = max_force_lp(J, F, TAU) / np.linalg.norm(F)
    assert s == pytest.approx(min(1.0, s_lp), rel=1e-8)
    tp, _ = run("pinv", J, F)
    if np.max(np.abs(tp)) <= TAU:
        np.testing.assert_array_equal(tau, tp)  # pinv untouched while it is feasible


def test_saturation_aware_beats_scaling_pinv(robot):
    X = np.array([0.1, -0.05, -0.56])
    J = J4(robot, X)
    F = np.array([3000.0, -2000.0, 5000.0])
    tp, _ = run("pinv", J, F)
    _, s = run("saturation_aware", J, F)
    assert s > TAU / np.max(np.abs(tp))  # 'scale' saturation's factor


@given(poses(), forces, st.floats(-40, 40))
def test_preload_adds_an_internal_torque_of_the_given_size(robot, X, F, pre):
    J = J4(robot, X)
    tau, _ = run("preload", J, F, setting=pre)
    tp, _ = run("pinv", J, F)
    n = null_vector(J)
    np.testing.assert_allclose(tau - tp, pre * n, atol=1e-9)
    assert np.linalg.norm(J.T @ n) < 1e-12 * np.abs(J).max()
    assert np.linalg.norm(n) == pytest.approx(1.0)
    ref = dynamics.null_space(J)
    assert abs(abs(n @ ref) - 1) < 1e-12


def test_null_vector_sign_is_continuous_along_a_path(robot):
    prev = None
    for th in np.linspace(0, 2 * np.pi, 400):
        X = np.array([0.25 * np.cos(th), 0.25 * np.sin(th), -0.58 + 0.04 * np.sin(3 * th)])
        n = null_vector(J4(robot, X))
        if prev is not None:
            assert n @ prev > 0.99
        prev = n
    n0 = null_vector(J4(robot, np.array([0.0, 0.0, -0.58])))
    np.testing.assert_allclose(np.abs(n0), 0.5, atol=1e-12)


@given(poses(), forces, st.floats(0, 50), st.floats(20, 200))
def test_compiled_equals_interpreted(robot, X, F, pre, tau_max):
    J = J4(robot, X)
    for name in DISTRIBUTIONS:
        a, sa = run(name, J, F, tau_max, pre)
        b, sb = run(name, J, F, tau_max, pre, interpreted=True)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
        assert sa == pytest.approx(sb, rel=1e-12)
        c = np.empty(4)
        sc = distribute_code(DISTRIBUTION_CODES[name], J, F, tau_max, pre, c)
        np.testing.assert_array_equal(a, c)
        assert sa == sc


def three_motor_jacobians(robot, X):
    """One motor removed (drop row 4 of the 4-arm J_m) and the 120-degree Delta."""
    return [J4(robot, X)[:3], arm_set("delta3").motor_jacobian(X)]


@given(poses(), forces)
def test_three_motors_every_strategy_is_the_unique_distribution(robot, X, F):
    for J in three_motor_jacobians(robot, X):
        unique = np.linalg.solve(J.T, F)
        for name in ("pinv", "minmax", "preload"):
            tau, s = run(name, J, F)
            np.testing.assert_allclose(tau, unique, rtol=1e-9, atol=1e-9 * np.abs(unique).max())
        tau, s = run("saturation_aware", J, F)
        peak = np.max(np.abs(unique))
        assert s == pytest.approx(min(1.0, TAU / peak), rel=1e-12)
        np.testing.assert_allclose(tau, s * unique, rtol=1e-9, atol=1e-9 * peak)


def test_refusals(robot):
    J3 = J4(robot, np.array([0.0, 0.0, -0.58]))[:3]
    with pytest.raises(ValueError, match="no null space"):
        run("preload", J3, np.ones(3), setting=5.0)
    with pytest.raises(ConfigError, match="no null space"):
        check_distribution("preload", 3, 5.0)
    assert check_distribution("preload", 3, 0.0) == "preload"
    with pytest.raises(ConfigError, match="pinv, minmax, preload, saturation_aware"):
        check_distribution("bogus")
    with pytest.raises(ConfigError, match="n = 5"):
        check_distribution("minmax", 5)
    with pytest.raises(ConfigError, match="finite"):
        check_distribution("preload", 4, math.nan)
    J5 = np.vstack([J4(robot, np.array([0.0, 0.0, -0.58])), [[1.0, 2.0, 3.0]]])
    with pytest.raises(ValueError, match="minmax_lp"):
        run("minmax", J5, np.ones(3))
    tau, _ = run("pinv", J5, np.ones(3))  # pinv works for any n
    assert np.allclose(J5.T @ tau, 1.0)
    assert np.max(np.abs(minmax_lp(J5, np.ones(3)))) <= np.max(np.abs(tau)) + 1e-9


@given(poses(), forces)
def test_saturation_aware_is_continuous_along_a_ray(robot, X, F):
    J = J4(robot, X)
    d = F / np.linalg.norm(F)
    prev = None
    steps = []
    for s in np.linspace(0.0, 3000.0, 1201):  # through the polytope's boundary, 2.5 N steps
        tau, _ = run("saturation_aware", J, s * d)
        if prev is not None:
            steps.append(np.max(np.abs(tau - prev)))
        prev = tau
    # piecewise linear with slope of order |H^T| ~ 0.4 N m / N: about 1 N m per step; a jump would be tens
    assert max(steps) < 5.0


def test_callable_from_another_kernel(robot):
    from numba import njit

    @njit
    def kernel(f, J, F, out):
        return f(J, F, 90.0, 0.0, out)

    J = J4(robot, np.array([0.05, 0.1, -0.6]))
    F = np.array([100.0, -50.0, 300.0])
    for f in DISTRIBUTIONS.values():
        a, b = np.empty(4), np.empty(4)
        assert kernel(f, J, F, a) == f(J, F, 90.0, 0.0, b)
        np.testing.assert_array_equal(a, b)
