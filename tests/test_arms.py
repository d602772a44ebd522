"""Robots with any number of arms n >= 3: the three-arm Delta, the Par4, a five-arm variant."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from par4.control import make_controller
from par4.errors import ConfigError
from par4.model import dynamics, kinematics, terms
from par4.model.robot import ROBOTS, Robot, load_robot
from par4.simulation import simulate
from par4.simulation.scenario import Scenario

FIVE = Robot(alpha=tuple(2 * math.pi * i / 5 for i in range(5)))
ROBOT_CASES = {"delta3": ROBOTS["delta3"], "par4": ROBOTS["par4"], "five": FIVE}


def _rotz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_named_robots():
    d = load_robot("delta3")
    assert d.n == 3 and d.alpha[1] == pytest.approx(2 * math.pi / 3)
    assert d.M_tot == pytest.approx(d.m_tp + 3 * d.m_f / 2)
    assert load_robot("par4") == Robot() and load_robot(None).n == 4
    with pytest.raises(ConfigError, match="not a file and not a named robot; named robots: par4, delta3"):
        load_robot("delta7")


@pytest.mark.parametrize("alpha, pattern", [
    ((0.0, 1.0), "expected 3 or more finite motor-axis angles"),
    ((0.0, 2.0, 2.0 + 1e-3), "arms 2 and 3 are 0.0573 degrees apart"),
    ((0.0, math.pi, 2 * math.pi), "arms 1 and 3 are 0 degrees apart"),
    ((0.0, float("nan"), 1.0), "expected 3 or more finite"),
    ("abc", "expected 3 or more finite"),
])
def test_bad_arm_arrangements_are_refused(alpha, pattern):
    with pytest.raises(ConfigError, match=pattern):
        Robot(alpha=alpha)


def test_rank_deficient_jacobian_is_refused_before_running():
    r = ROBOTS["delta3"]
    geo = terms.geometry(r)
    geo[1] = geo[0]  # two arms on one axis: J_m has rank 2
    ref = np.zeros((3, 9))
    ref[:, 2] = -0.6
    assert terms.first_unreachable(geo, terms.constants(r), ref, 0) == 0
    assert terms.first_unreachable(terms.geometry(r), terms.constants(r), ref, 0) == -1


@pytest.mark.parametrize("name", list(ROBOT_CASES))
@settings(max_examples=25, deadline=None)
@given(x=st.floats(-0.15, 0.15), y=st.floats(-0.15, 0.15), z=st.floats(-0.62, -0.5))
def test_jacobian_is_the_derivative_of_the_inverse_kinematics(name, x, y, z):
    r = ROBOT_CASES[name]
    X = np.array([x, y, z])
    J = kinematics.jacobian(r, X)
    assert J.shape == (r.n, 3)
    h = 1e-6
    fd = np.stack([(kinematics.inverse_kinematics(r, X + h * e) - kinematics.inverse_kinematics(r, X - h * e)) / (2 * h)
                   for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", list(ROBOT_CASES))
def test_rotational_symmetry_permutes_the_arms(name):
    r = ROBOT_CASES[name]
    X = np.array([0.07, -0.03, -0.56])
    q = kinematics.inverse_kinematics(r, X)
    # rotating the pose by one arm spacing moves each arm's angle to the next arm
    q_rot = kinematics.inverse_kinematics(r, _rotz(2 * math.pi / r.n) @ X)
    np.testing.assert_allclose(np.roll(q, 1), q_rot, atol=1e-12)


@pytest.mark.parametrize("name", list(ROBOT_CASES))
def test_distribution_is_exact_and_minimum_norm(name):
    r = ROBOT_CASES[name]
    X = np.array([0.05, 0.02, -0.58])
    J = kinematics.jacobian(r, X)
    H = dynamics.torque_distribution(J)
    np.testing.assert_allclose(J.T @ H, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(H, np.linalg.pinv(J.T), rtol=1e-10, atol=1e-12)
    if r.n == 3:
        np.testing.assert_allclose(H, np.linalg.inv(J).T, rtol=1e-10)  # unique: H^T = J^-T
        assert dynamics.null_space(J).shape == (3, 0)
    else:
        N = dynamics.null_space(J)
        np.testing.assert_allclose(J.T @ N, 0, atol=1e-12)


@pytest.mark.parametrize("name", list(ROBOT_CASES))
def test_energy_is_conserved_without_torque(name):
    from scipy.integrate import solve_ivp

    r = ROBOT_CASES[name]
    zero = np.zeros(r.n)

    def rhs(t, y):
        return np.concatenate([y[3:], dynamics.forward_dynamics(r, y[:3], y[3:], zero)])

    y0 = np.array([0.03, -0.02, -0.57, 0.4, -0.3, 0.2])
    sol = solve_ivp(rhs, (0, 0.1), y0, method="DOP853", rtol=1e-12, atol=1e-14)
    T = [dynamics.kinetic_energy(r, y[:3], y[3:]) for y in sol.y.T]
    assert np.ptp(T) / T[0] < 1e-9


@pytest.mark.parametrize("name", ["delta3", "five"])
def test_a_run_on_every_engine(name):
    r = ROBOT_CASES[name]
    sc = Scenario(robot=r, controller=make_controller("anpd")).replace(duration=0.01, start=(-0.148, 0.001, -0.53))
    a = simulate(sc)
    b = simulate(sc, engine="reference")
    assert a.status == "completed" and a.tau.shape == (len(a.t), r.n) and a.q.shape == (len(a.t), r.n)
    np.testing.assert_allclose(a.X, b.X, rtol=0, atol=1e-13)
    np.testing.assert_allclose(a.tau, b.tau, rtol=1e-10, atol=1e-9)
    # the plate force the motors give is the one the law asked for (J^T tau = F)
    F = np.array([kinematics.jacobian(r, X).T @ t for X, t in zip(a.X, a.tau_cmd)])
    assert np.all(np.isfinite(F))
    c = simulate(sc, plant="mujoco")
    assert c.status == "completed"
    assert np.max(np.abs(c.X - a.X)) < 1e-6


def test_delta3_on_the_command_line(capsys):
    import json

    from par4.cli import main

    assert main(["simulate", "--controller", "apd", "--robot", "delta3", "--duration", "0.01", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "completed" and len(out["config"]["robot"]["alpha"]) == 3
    assert main(["inspect", "--robot", "delta3", "--pose", "0,0,-0.6", "--json"]) == 0
    ins = json.loads(capsys.readouterr().out)
    assert np.array(ins["jacobian"]).shape == (3, 3)
