"""Gravity and motor friction in the model: G = dU/dX, the energy balance of the model plant, the laws' feed-forward."""

from __future__ import annotations

import numpy as np
import pytest

from par4.control import make_controller
from par4.errors import ConfigError
from par4.model import dynamics
from par4.model.robot import Robot
from par4.simulation import Scenario, simulate
from par4.trajectories import PointToPoint

POINTS = [(-0.1, 0.05, -0.55), (0.12, -0.08, -0.6), (0.0, 0.0, -0.5)]


def _random_robot(rng) -> Robot:
    return Robot(
        gravity=float(rng.uniform(1.0, 12.0)),
        m_g=float(rng.uniform(0.5, 3.0)),
        m_e=float(rng.uniform(0.05, 0.5)),
        viscous=tuple(rng.uniform(0.0, 0.2, 4)),
        coulomb=tuple(rng.uniform(0.0, 0.3, 4)),
    )


@pytest.mark.parametrize("X", POINTS)
def test_gravity_is_the_gradient_of_the_potential(X):
    rng = np.random.default_rng()
    robot = _random_robot(rng)
    G = dynamics.gravity_force(robot, X)
    h = 1e-6
    fd = np.empty(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        U = dynamics.potential_energy
        fd[i] = (U(robot, np.add(X, e)) - U(robot, np.subtract(X, e))) / (2 * h)
    np.testing.assert_allclose(G, fd, rtol=1e-6, atol=1e-7)


def test_default_robot_has_no_loads_and_lumping_defaults():
    r = Robot()
    assert not r.has_loads
    assert r.gravity_masses == (r.M_tot, r.m_f / 2)
    np.testing.assert_array_equal(dynamics.gravity_force(r, POINTS[0]), 0.0)
    assert "m_g" not in r.to_dict() and r.to_dict()["gravity"] == 0.0


def test_robot_file_round_trip_with_loads(tmp_path):
    rng = np.random.default_rng()
    robot = _random_robot(rng)
    robot.save(tmp_path / "robot.toml")
    assert Robot.load(tmp_path / "robot.toml") == robot


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"viscous": (0.1, 0.2)}, "robot.viscous"),
        ({"coulomb": -1.0}, "robot.coulomb"),
        ({"gravity": float("nan")}, "robot.gravity"),
        ({"m_g": -2.0}, "robot.m_g"),
    ],
)
def test_bad_loads_are_refused(kw, words):
    with pytest.raises(ConfigError, match=words):
        Robot(**kw)


def test_friction_torques_law():
    r = Robot(viscous=(0.1, 0.2, 0.3, 0.4), coulomb=0.5)
    qd = np.array([1.0, -2.0, 0.0, 3.0])
    np.testing.assert_allclose(dynamics.friction_torques(r, qd), [0.6, -0.9, 0.0, 1.7])


def test_energy_balance_with_gravity_and_viscous_friction():
    """E = T + U changes by the motors' work minus the friction's dissipation, sum b q'^2, over the run."""
    rng = np.random.default_rng()
    b = rng.uniform(0.02, 0.1, 4)
    robot = Robot(gravity=float(rng.uniform(5, 10)), viscous=tuple(b))
    traj = PointToPoint(start=(-0.1, 0.0, -0.55), end=(0.1, 0.05, -0.6), move_time=0.15)
    r = simulate(Scenario(robot=robot, trajectory=traj, controller=make_controller("apd")), duration=0.2, dt=1e-4)
    assert r.status == "completed"
    E = np.array([dynamics.kinetic_energy(robot, X, V) + dynamics.potential_energy(robot, X) for X, V in zip(r.X, r.V)])
    # tau is held over each step (zero-order hold), so its work there is tau_k . (q_k+1 - q_k) exactly;
    # the dissipation sum b q'^2 by the trapezoid (O(dt^2))
    work = np.cumsum(np.einsum("ki,ki->k", r.tau[:-1], np.diff(r.q, axis=0)))
    p_f = (b * r.qd**2).sum(axis=1)
    dissipated = np.cumsum(0.5 * (p_f[1:] + p_f[:-1]) * np.diff(r.t))
    dE = E[1:] - E[0]
    scale = np.abs(work).max()
    assert dissipated[-1] > 1e-3 * scale  # the friction did dissipate
    np.testing.assert_allclose(dE, work - dissipated, atol=1e-4 * scale)
    # without the dissipation term the balance fails: the test can tell
    assert np.abs(dE - work).max() > 5 * np.abs(dE - (work - dissipated)).max()


@pytest.mark.parametrize("name", ["apd", "ctc", "pid", "joint_pd", "joint_pid"])
def test_model_based_laws_hold_a_point_against_gravity(name):
    point = (0.05, -0.03, -0.56)
    traj = PointToPoint(start=point, end=point, move_time=1.0)
    # no Coulomb friction here: at rest its sign(q') switches on rounding-level rates between a held command's
    # samples, a real stick-slip chatter of the model (0.1 N m against a 0 feed-forward), not a feed-forward error
    robot = Robot(gravity=9.81, viscous=0.05)
    run = simulate(Scenario(robot=robot, trajectory=traj, controller=make_controller(name)), duration=0.1)
    assert run.status == "completed"
    assert np.abs(run.X - point).max() < 1e-9
    # the torques do hold the weight: J^T tau = G at rest
    G = dynamics.gravity_force(robot, point)
    J = dynamics.model_state(robot, point).J
    np.testing.assert_allclose(J.T @ run.tau[-1], G, rtol=1e-6)
    # a law that does not feed the model forward sags under the same gravity
    sag = simulate(Scenario(robot=robot, trajectory=traj, controller=make_controller("napd")), duration=0.1)
    assert np.abs(sag.X[-1] - point).max() > 1e-4
    if name in ("pid", "joint_pd", "joint_pid"):  # the feed-forward of a law with a state, on both engines
        sc = Scenario(robot=robot, trajectory=PointToPoint(start=point, move_time=0.05), controller=make_controller(name))
        a, b = simulate(sc, duration=0.02), simulate(sc, duration=0.02, engine="reference")
        np.testing.assert_allclose(a.tau, b.tau, rtol=1e-10, atol=1e-10)


def test_cycle_gravity_is_the_models(tmp_path, capsys):
    """cycle's plate force of gravity is the model's G(X); --write-scenario with --gravity gives the robot gravity."""
    import json

    from par4.analysis.arms import resolve_robot
    from par4.analysis.cycle import cycle_loads
    from par4.cli import main
    from par4.simulation.scenario import load_scenario_file
    from par4.trajectories import make_trajectory

    g = float(np.random.default_rng().uniform(5, 12))
    arms = resolve_robot("par4", payload=0.3)
    loads = cycle_loads(arms, make_trajectory("pick_and_place"), g, n_samples=20)
    robot = Robot(m_tp=0.9, gravity=g)
    for k in (0, 7, 13):
        np.testing.assert_allclose(loads.F_grav[k], dynamics.gravity_force(robot, loads.X[k]), rtol=1e-12)
    path = tmp_path / "sc.toml"
    assert main(["cycle", "--gravity", str(g), "--samples", "200", "--write-scenario", str(path), "--json"]) == 0
    json.loads(capsys.readouterr().out)
    assert load_scenario_file(path)["robot"].gravity == g


@pytest.mark.parametrize("name", ["apd", "ctc", "pid", "joint_pd", "joint_pid"])
def test_the_feed_forward_is_the_models_load_force_while_moving(name):
    """On the circle (moving from the first sample), the loaded robot's command less the unloaded one's is
    G(X) + J_m^T tau_f(q') of the NumPy API, friction's sign included, for each law that compensates."""
    from par4.trajectories import Circle

    loaded = Robot(gravity=9.81, viscous=0.05, coulomb=0.1)
    a, b = (
        simulate(Scenario(robot=r, trajectory=Circle(), controller=make_controller(name)), duration=0.001, start=None)
        for r in (loaded, Robot())
    )
    X0, V0 = a.X[0], a.V[0]
    assert np.linalg.norm(V0) > 1.0 and np.array_equal(X0, b.X[0])
    J = dynamics.model_state(loaded, X0, V0).J
    expected = dynamics.load_force(loaded, X0, V0)
    assert np.sort(np.abs(J @ V0))[-2] > 0.1  # two motors move (the circle starts along y): Coulomb +-c there
    np.testing.assert_allclose(J.T @ (a.tau_cmd[0] - b.tau_cmd[0]), expected, rtol=1e-9, atol=1e-9)
