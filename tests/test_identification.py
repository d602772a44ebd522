"""Identification: recovery of drawn parameters from model-plant logs, the log checks, the CLI's outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from par4.cli import main
from par4.control import make_controller
from par4.identification import Log, LogError, identify, read_log
from par4.identification.core import batch_forward_kinematics, batch_jacobian, nominal_parameters
from par4.identification.excite import excite, fourier_path
from par4.model import dynamics, kinematics
from par4.model.robot import DEFAULT_ROBOT, Robot
from par4.simulation import Scenario, simulate
from par4.trajectories import Custom, FileTrajectory

COEF = np.zeros((3, 3, 2))
COEF[0, 0] = (0.06, 0.02)
COEF[0, 2] = (0.03, 0.0)
COEF[1, 0] = (0.0, 0.05)
COEF[1, 1] = (0.03, 0.02)
COEF[2, 1] = (0.03, 0.01)
COEF[2, 2] = (0.0, 0.02)


def _motion(duration=3.0, period=1.5):
    def f(k):
        return lambda t: fourier_path(COEF, (0, 0, -0.58), period, duration, 0.3, np.atleast_1d(t))[k].reshape(
            np.shape(t) + (3,)
        )

    return Custom(f(0), f(1), f(2))


def _drawn_robot(rng) -> Robot:
    return Robot(
        gravity=9.81,
        m_tp=0.6 + float(rng.uniform(0.1, 1.0)),
        viscous=tuple(rng.uniform(0.02, 0.08, 4)),
        coulomb=tuple(rng.uniform(0.05, 0.3, 4)),
    )


def _log(robot, duration=3.0) -> Log:
    sc = Scenario(robot=robot, trajectory=_motion(duration), controller=make_controller("apd"))
    r = simulate(sc, duration=duration)
    assert r.status == "completed"
    return Log(r.t, r.q, r.tau, "model-log")


def test_recovers_drawn_parameters_from_a_model_plant_log():
    rng = np.random.default_rng()
    truth = _drawn_robot(rng)
    ident = identify(_log(truth), DEFAULT_ROBOT, gravity=9.81)
    want = nominal_parameters(truth)
    got = dict(zip(ident.names, ident.value))
    np.testing.assert_allclose(ident.value[:4], want[:4], rtol=0.02)
    np.testing.assert_allclose(ident.value[4:], want[4:], rtol=0.15, atol=0.005)
    assert got["M_tot"] == pytest.approx(truth.M_tot, rel=0.02)
    # the identified robot file carries them: the same gravity force and friction
    r = ident.robot
    np.testing.assert_allclose(
        dynamics.gravity_force(r, (0.05, 0.02, -0.58)), dynamics.gravity_force(truth, (0.05, 0.02, -0.58)), rtol=0.02
    )
    assert ident.condition_number > 1 and np.all(ident.std > 0)
    assert ident.parameters()["payload"]["value"] == pytest.approx(truth.M_tot - DEFAULT_ROBOT.M_tot, abs=0.03)


def test_validation_prefers_the_identified_model():
    rng = np.random.default_rng()
    truth = _drawn_robot(rng)
    ident = identify(_log(truth), DEFAULT_ROBOT, validate=_log(truth, 2.5))
    row = ident.validation["logs"][0]
    assert row["torque_ratio"] > 5  # Table 1's model knows neither the gravity, payload nor friction


def test_batch_kinematics_match_the_model():
    rng = np.random.default_rng()
    X = np.column_stack([rng.uniform(-0.15, 0.15, 5), rng.uniform(-0.15, 0.15, 5), rng.uniform(-0.65, -0.5, 5)])
    q = np.array([kinematics.inverse_kinematics(DEFAULT_ROBOT, x) for x in X])
    np.testing.assert_allclose(batch_forward_kinematics(DEFAULT_ROBOT, q), X, atol=1e-12)
    J = batch_jacobian(DEFAULT_ROBOT, X, q)
    for k in range(5):
        np.testing.assert_allclose(J[k], dynamics.model_state(DEFAULT_ROBOT, X[k]).J, rtol=1e-10)


def _write_csv(path, t, q, tau, units=False):
    u = " [rad]" if units else ""
    head = ["t"] + [f"q_{i + 1}{u}" for i in range(q.shape[1])] + [f"tau_{i + 1}" for i in range(tau.shape[1])]
    np.savetxt(path, np.column_stack([t, q, tau]), delimiter=",", header=",".join(head), comments="")
    return path


def test_bad_logs_are_refused(tmp_path):
    lg = _log(DEFAULT_ROBOT.replace(gravity=9.81), 1.0)
    t, q, tau = lg.t, lg.q, lg.tau
    p = _write_csv(tmp_path / "ok.csv", t, q, tau, units=True)
    assert read_log(p, 4).q.shape == q.shape  # headers with units are read
    (tmp_path / "miss.csv").write_text("t,q_1,q_2\n0,0,0\n")
    with pytest.raises(LogError, match="missing column.*q_3"):
        read_log(tmp_path / "miss.csv", 4)
    t2 = t.copy()
    t2[50] = t2[49]
    with pytest.raises(LogError, match="does not increase at row 51"):
        read_log(_write_csv(tmp_path / "mono.csv", t2, q, tau), 4)
    q2 = q.copy()
    q2[7, 2] = np.nan
    with pytest.raises(LogError, match="q is not finite at row 8"):
        read_log(_write_csv(tmp_path / "nan.csv", t, q2, tau), 4)
    with pytest.raises(LogError, match="expected at least"):
        read_log(_write_csv(tmp_path / "few.csv", t[:50], q[:50], tau[:50]), 4)
    # a robot held still excites no friction: the parameters are named
    rest = np.tile(q[0], (t.size, 1))
    still = Log(t, rest, np.tile(tau[0], (t.size, 1)), "still")
    with pytest.raises(LogError, match="do not excite.*viscous_1"):
        identify(still, DEFAULT_ROBOT)
    # the CLI: a clear error and nothing written
    out = tmp_path / "ID"
    assert main(["identify", str(tmp_path / "mono.csv"), "--out", str(out)]) == 2
    assert not out.exists()


def test_cli_identify_writes_a_robot_every_command_accepts(tmp_path, capsys):
    rng = np.random.default_rng()
    truth = _drawn_robot(rng)
    r = simulate(Scenario(robot=truth, trajectory=_motion(), controller=make_controller("apd")), duration=3.0)
    r.save(tmp_path / "log")
    out = tmp_path / "ID"
    assert main(["identify", str(tmp_path / "log"), "--robot", "par4", "--out", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    for key in ("M_tot", "payload", "gravity", "viscous_1", "coulomb_4"):
        assert set(d["parameters"][key]) >= {"value", "std"}
    assert d["condition_number"] > 1 and set(d["residual_rms"]) == {"x", "y", "z"}
    assert json.loads((out / "identification.json").read_text())["parameters"]["M_tot"]["value"] == pytest.approx(
        truth.M_tot, rel=0.02
    )
    html = (out / "identification.html").read_text()
    assert "Plotly.newPlot" in html and "https://" not in html.split("<script>")[0]
    assert Robot.load(out / "robot.toml").gravity == pytest.approx(9.80665)
    assert main(["simulate", "--robot", str(out / "robot.toml"), "--duration", "0.05", "--controller", "ctc"]) == 0


def test_excite_stays_within_limits_and_runs(tmp_path):
    e = excite(DEFAULT_ROBOT, duration=3.0, harmonics=2, evaluations=60, samples=80)
    assert e.peak_torque <= 0.8 * DEFAULT_ROBOT.tau_max and e.peak_speed <= 1.5 and e.min_jq >= 0.2
    assert np.isfinite(e.condition_number) and e.condition_number >= 1
    e.save(tmp_path / "x.csv")
    tr = FileTrajectory(path=str(tmp_path / "x.csv"))
    X, V, _ = tr.evaluate(np.array([0.0, 3.0]))
    np.testing.assert_allclose(X, [e.centre, e.centre], atol=1e-12)  # starts and ends at rest at the centre
    np.testing.assert_allclose(V, 0.0, atol=1e-9)
    run = simulate(Scenario(trajectory=tr, controller=make_controller("apd")), duration=0.5)
    assert run.status == "completed"


@pytest.mark.slow
def test_mujoco_plant_payload_and_friction_recovered():
    """The MuJoCo plant with drawn payload and friction, its encoders quantised and noisy: the fit recovers them."""
    from par4.plants.mujoco import MujocoOptions

    rng = np.random.default_rng()
    payload, viscous = float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.02, 0.06))
    opts = MujocoOptions(gravity=9.81, payload=payload, viscous=viscous, encoder_counts=2**16, noise_std=1e-5)
    sc = Scenario(trajectory=_motion(2.5), controller=make_controller("apd"), mujoco=opts)
    r = simulate(sc, duration=2.5, plant="mujoco")
    assert r.status == "completed"
    res = 2 * np.pi / opts.encoder_counts
    q = np.round((r.q + rng.normal(scale=opts.noise_std, size=r.q.shape)) / res) * res
    ident = identify(Log(r.t, q, r.tau, "mujoco"), DEFAULT_ROBOT, gravity=9.81)
    p = ident.parameters()
    assert p["payload"]["value"] == pytest.approx(payload, rel=0.05)
    for i in range(4):
        assert p[f"viscous_{i + 1}"]["value"] == pytest.approx(viscous, rel=0.15)
    assert p["gravity"]["value"] == pytest.approx(9.81 * (DEFAULT_ROBOT.M_tot + payload), rel=0.02)


def test_a_log_with_the_encoders_angles_is_read_from_them(tmp_path):
    """q_meas_i (what the controller saw: encoders, noise) is the log's angles where saved; q_i otherwise."""
    t = np.arange(400) * 1e-3
    q = np.tile([0.3, 0.31, 0.32, 0.33], (t.size, 1)) + 1e-3 * np.sin(t)[:, None]
    qm = np.round(q * 1e4) / 1e4  # encoder counts
    tau = np.ones((t.size, 4))
    cols = ["t"] + [f"q_{i} [rad]" for i in range(1, 5)] + [f"tau_{i} [N m]" for i in range(1, 5)]
    np.savetxt(tmp_path / "a.csv", np.c_[t, q, tau], delimiter=",", header=",".join(cols), comments="")
    np.testing.assert_array_equal(read_log(tmp_path / "a.csv", 4).q, q)
    cols += [f"q_meas_{i} [rad]" for i in range(1, 5)]
    np.savetxt(tmp_path / "b.csv", np.c_[t, q, tau, qm], delimiter=",", header=",".join(cols), comments="")
    np.testing.assert_array_equal(read_log(tmp_path / "b.csv", 4).q, qm)
    np.savez(tmp_path / "c.npz", t=t, q=q, tau=tau, q_meas=qm)
    np.testing.assert_array_equal(read_log(tmp_path / "c.npz", 4).q, qm)
