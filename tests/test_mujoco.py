"""The MuJoCo plant against the simplified model, its options, faults and pictures."""

from dataclasses import replace

import numpy as np
import pytest

from par4.control import make_controller
from par4.errors import ConfigError
from par4.model import dynamics
from par4.model.robot import Robot
from par4.plants.mujoco import MujocoOptions, MujocoPlant, build_mjcf, options_from_pairs
from par4.simulation import simulate
from par4.simulation.scenario import Scenario
from par4.paper.validation import open_loop_agreement, random_states

mujoco = pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def plant():
    return MujocoPlant(Robot())


def test_mjcf_is_generated_from_the_description():
    r = Robot(l_A=0.4, l_B=0.9, m_tp=0.7)
    xml = build_mjcf(r)
    assert 'fromto="0 0 0 0.4 0 0"' in xml and 'pos="0.9 0 0"' in xml
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.neq == 4 and m.nu == 4 and m.nv == 4 + 12 + 3
    plate = m.body("plate").id
    assert m.body_mass[plate] == pytest.approx(r.M_tot)
    # I_tot of eq (8) about each motor axis: armature + I_arm + (m_f/2) l_A^2
    arm = m.body("arm1").id
    assert m.dof_armature[m.joint("motor1").dofadr[0]] == pytest.approx(r.I_act)
    assert m.body_mass[arm] * r.l_A**2 + m.body_inertia[arm][1] + r.I_act == pytest.approx(r.I_tot)


def test_reset_closes_the_loops_and_matches_the_joint_angles(plant):
    from par4.model import kinematics

    for X, V, _ in random_states(10, seed=3):
        plant.reset(X, V)
        assert plant.violation() < 1e-12
        Xm, Vm, q, qd = plant.state()
        np.testing.assert_allclose(q, kinematics.inverse_kinematics(plant.robot, X), atol=1e-12)
        np.testing.assert_allclose(qd, kinematics.jacobian(plant.robot, X) @ V, atol=1e-12)


def test_positive_torque_raises_the_elbow(plant):
    plant.reset([0.0, 0.0, -0.55], [0.0, 0.0, 0.0])
    plant.data.ctrl[:] = [10.0, 0, 0, 0]
    mujoco.mj_forward(plant.model, plant.data)
    qdd0 = plant.data.qacc[plant.hinge_v]
    assert qdd0[0] > 0


def test_accelerations_agree_with_the_model(plant):
    rel = []
    for X, V, tau in random_states(40, seed=11):
        plant.reset(X, V)
        a_mj = plant.acceleration(tau)
        a_md = dynamics.forward_dynamics(plant.robot, X, V, tau)
        rel.append(np.linalg.norm(a_mj - a_md) / np.linalg.norm(a_md))
    # MuJoCo's softest-possible constraints (solimp 0.9999) cap agreement near 1e-4
    assert np.max(rel) < 1e-3 and np.median(rel) < 2e-4


def test_open_loop_trajectories_agree():
    ol = open_loop_agreement(duration=0.1)
    assert ol["travel"] > 0.07
    assert ol["max_diff"] < 1e-6  # over 7 cm of travel at 50 m/s^2
    assert ol["max_violation"] < 1e-8


@pytest.mark.parametrize("ctrl", ["apd", "nanpd", "napd", "ctc"])
def test_closed_loop_rmse_agrees_for_smooth_controllers(ctrl):
    sc = Scenario(controller=make_controller(ctrl)).replace(duration=0.3)
    a, b = simulate(sc), simulate(sc, plant="mujoco")
    assert b.status == "completed"
    assert b.metrics().rmse == pytest.approx(a.metrics().rmse, rel=0.01)
    assert np.max(b.constraint_violation) < 1e-8


def test_anpd_agrees_to_the_plants_own_fidelity():
    # ANPD tracks to 2 nm, the size of MuJoCo's loop stretch: compare absolutely
    sc = Scenario(controller=make_controller("anpd")).replace(duration=0.3)
    a, b = simulate(sc), simulate(sc, plant="mujoco")
    assert abs(b.metrics().rmse - a.metrics().rmse) < 1e-10


def test_literal_delta_y_limit_cycle_statistics_agree():
    # not smooth: MuJoCo's 1e-16 m y rounding grows into a limit cycle; compare its statistics
    # with the model plant's, excited by a 1 nm y offset
    ctrl = make_controller("anpd", {"preset": "paper-literal"})
    sc = Scenario(controller=ctrl).replace(duration=0.3)
    b = simulate(sc, plant="mujoco")
    a = simulate(sc, start=(-0.15, 1e-9, -0.53))
    ma, mb = a.metrics(), b.metrics()
    assert ma.rmse_axis[1] > 1e-3 and mb.rmse_axis[1] > 1e-3
    assert mb.rmse_axis[1] == pytest.approx(ma.rmse_axis[1], rel=0.1)
    assert mb.saturated_fraction > 0.95 and ma.saturated_fraction > 0.95


def _run(ctrl, duration=0.2, **opts):
    sc = Scenario(controller=make_controller(ctrl)).replace(duration=duration, plant="mujoco")
    return simulate(replace(sc, mujoco=MujocoOptions(**opts)))


def test_gravity_gives_apd_a_steady_z_error_and_anpd_little():
    base, grav = _run("apd"), _run("apd", gravity=9.81)
    ez = grav.error[len(grav.t) // 2 :, 2]
    assert np.mean(ez) > 1e-4  # the plate sags: e_z = z_d - z > 0
    assert abs(np.mean(base.error[:, 2])) < 1e-5
    anpd = _run("anpd", gravity=9.81)
    assert np.max(np.abs(anpd.error[:, 2])) < 0.01 * np.max(np.abs(grav.error[:, 2]))


@pytest.mark.parametrize(
    "opts",
    [{"payload": 0.5}, {"viscous": 0.1}, {"coulomb": 0.5}, {"forearm_inertia": True}, {"delay": 2},
     {"encoder_counts": 2**16}],
)
def test_unmodelled_effects_increase_the_apd_error(opts):
    base = _run("apd").metrics().rmse
    assert _run("apd", **opts).metrics().rmse > 2 * base


def test_payload_raises_the_torque():
    assert _run("apd", payload=1.0).metrics().peak_torque > 1.1 * _run("apd").metrics().peak_torque


def test_noise_is_seeded():
    a = _run("apd", duration=0.05, noise_std=1e-5, seed=3)
    b = _run("apd", duration=0.05, noise_std=1e-5, seed=3)
    c = _run("apd", duration=0.05, noise_std=1e-5, seed=4)
    np.testing.assert_array_equal(a.X, b.X)
    assert not np.array_equal(a.X, c.X)


def test_constraint_violation_stops_the_run():
    res = _run("apd", duration=0.1, max_violation=1e-10)
    assert res.status == "constraint_violated"
    assert "exceeded max_violation = 1e-10 m" in res.message
    assert len(res.t) == len(res.constraint_violation) > 0


def test_plant_errors_and_workspace_exits_keep_the_data():
    # saturated ANPD from the centre loses the plate on this plant too: the real
    # mechanism cannot leave its workspace, so an arm stretches out (singular)
    sc = Scenario(controller=make_controller("anpd")).replace(plant="mujoco", start=(0.0, 0.0, -0.53), duration=0.2)
    res = simulate(sc)
    assert res.status == "singular", res.message
    assert "arm 1 reached a singularity at t = 0.123" in res.message
    assert 0 < len(res.t) < 2001 and np.all(np.isfinite(res.X))


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"gravity": -9.81}, r"mujoco.gravity = -9.81: expected a finite number >= 0"),
        ({"delay": 1.5}, r"mujoco.delay = 1.5: expected an integer >= 0"),
        ({"encoder_counts": 8}, r"mujoco.encoder_counts = 8: expected 0 \(exact\) or >= 16"),
        ({"noise_std": float("nan")}, r"mujoco.noise_std = nan"),
        ({"forearm_inertia": "yes"}, r"mujoco.forearm_inertia = 'yes': expected true or false"),
        ({"timeconst": 0.0}, r"mujoco.timeconst = 0.0: expected a finite number > 0"),
    ],
)
def test_bad_options(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        MujocoOptions(**kwargs)


def test_options_the_plant_cannot_honour():
    sc = Scenario().replace(plant="mujoco", duration=0.01)
    with pytest.raises(ConfigError, match=r"control_dt = 0: the MuJoCo plant needs sampled control"):
        simulate(sc, control_dt=0.0)
    with pytest.raises(ConfigError, match=r"method = 'DOP853': the MuJoCo plant steps with its own RK4"):
        simulate(sc, method="DOP853")
    with pytest.raises(ConfigError, match=r"--mujoco 'wind=3'"):
        options_from_pairs(["wind=3"])
    assert options_from_pairs(["gravity=9.81", "forearm_inertia=true", "delay=2"]) == MujocoOptions(
        gravity=9.81, forearm_inertia=True, delay=2
    )


def test_engines_agree_on_the_mujoco_plant():
    sc = Scenario(controller=make_controller("apd")).replace(plant="mujoco", duration=0.05)
    a, b = simulate(sc), simulate(sc, engine="reference")
    np.testing.assert_allclose(a.X, b.X, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.lyapunov, b.lyapunov, rtol=1e-8, atol=1e-14)


def test_cli_mujoco(tmp_path, capsys):
    import json

    from par4.cli import main

    rc = main(["simulate", "--controller", "apd", "--plant", "mujoco", "--duration", "0.02",
               "--mujoco", "gravity=9.81", "--json", "--out", str(tmp_path)])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["config"]["mujoco"]["gravity"] == 9.81
    from par4.simulation.results import SimulationResult

    assert SimulationResult.load(tmp_path).constraint_violation.shape == (201,)


def test_rendering_is_not_blank(tmp_path):
    from par4.viz.render import render_frames, render_still

    try:
        p = render_still(tmp_path / "still.png")
    except Exception as exc:  # no OpenGL back-end at all: say so rather than pass silently
        pytest.fail(f"offscreen rendering failed: {exc!r}")
    import matplotlib.image as mpimg

    img = mpimg.imread(p)
    assert img.shape[0] == 480 and img.shape[1] == 640
    assert img[..., :3].std() > 0.02  # not one flat colour
    res = simulate(Scenario(controller=make_controller("apd")), duration=0.1)
    frames = render_frames(res, tmp_path / "frames", n_frames=3, width=160, height=120)
    imgs = [mpimg.imread(f) for f in frames]
    assert len(frames) == 3 and not np.array_equal(imgs[0], imgs[2])  # the plate moved


def test_a_mujoco_warning_stops_the_run_with_plant_error(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory
    # loop constraints 100x too stiff for the step: MuJoCo's accelerations blow up
    sc = Scenario(controller=make_controller("apd")).replace(plant="mujoco", duration=0.05, max_speed=1e300)
    res = simulate(replace(sc, mujoco=MujocoOptions(timeconst=1e-6, max_violation=1e300)))
    assert res.status == "plant_error"
    assert "MuJoCo warned mjWARN_BADQACC during the step from t = " in res.message
    assert len(res.t) >= 1 and len(res.constraint_violation) == len(res.t)


def test_the_acceleration_check_runs_for_a_three_arm_robot():
    from par4.model.robot import ROBOTS
    from par4.paper.validation import acceleration_agreement

    rel = acceleration_agreement(10, seed=3, robot=ROBOTS["delta3"])  # one torque per motor (was always four)
    assert rel.shape == (10,) and np.median(rel) < 2e-4
