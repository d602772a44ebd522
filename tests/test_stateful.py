"""Laws with a state: the loop's state, PID and ADRC against closed forms, lockstep and engines bit for bit."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import pytest
from numba import njit
from scipy.linalg import expm

from par4.control import (
    ADRC,
    APD,
    PID,
    ADRCGains,
    Controller,
    JointPD,
    JointPID,
    LinearGains,
    PIDGains,
    laws,
    make_controller,
)
from par4.errors import ConfigError
from par4.model.dynamics import mass_matrix
from par4.model.kinematics import inverse_kinematics, jacobian
from par4.model.robot import Robot
from par4.simulation import Scenario, simulate
from par4.simulation.ensemble import run_ensemble
from par4.trajectories import Sinusoid

HOLD = (0.05, 0.02, -0.55)  # a point the plate holds (the reference at rest there)
POINT = Sinusoid(amplitude=0.0, centre=HOLD)
D = (2.0, -1.5, 3.0)  # a constant force on the plate [N] the laws are not told of


# ---- a constant disturbance: the law's force plus D, which the update (an observer) does not see --------


@njit(cache=True)
def _add_d(F, sign):
    for i in range(3):
        F[i] += sign * D[i]


@njit(cache=True)
def biased_apd_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    laws.apd_law(t, X, V, Xr, Vr, Ar, M, C, g, F)
    _add_d(F, 1.0)


@njit(cache=True)
def biased_pid_law(t, X, V, Xr, Vr, Ar, M, C, g, F, s):
    laws.pid_law(t, X, V, Xr, Vr, Ar, M, C, g, F, s)
    _add_d(F, 1.0)


@njit(cache=True)
def biased_adrc_law(t, X, V, Xr, Vr, Ar, M, C, g, F, s):
    laws.adrc_law(t, X, V, Xr, Vr, Ar, M, C, g, F, s)
    _add_d(F, 1.0)


@njit(cache=True)
def biased_adrc_update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s):
    Fl = F.copy()  # the observer's input is the law's own force, not the disturbance
    _add_d(Fl, -1.0)
    laws.adrc_update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, Fl, tau_cmd, tau, s)


@dataclass(frozen=True)
class BiasedAPD(Controller):
    gains: LinearGains = field(default_factory=LinearGains)
    name: ClassVar[str] = "biased_apd"
    law: ClassVar = biased_apd_law


@dataclass(frozen=True)
class BiasedPID(PID):
    name: ClassVar[str] = "biased_pid"
    law: ClassVar = biased_pid_law


@dataclass(frozen=True)
class BiasedADRC(ADRC):
    name: ClassVar[str] = "biased_adrc"
    law: ClassVar = biased_adrc_law
    update: ClassVar = biased_adrc_update


def _hold(ctrl, duration, **kw):
    kw.setdefault("start", HOLD)
    return simulate(Scenario(controller=ctrl, trajectory=POINT), duration=duration, **kw)


def test_pid_removes_a_constant_disturbance_where_apd_keeps_the_offset_d_over_kp():
    apd = _hold(BiasedAPD(), 0.6)
    # APD at rest: K_p e + D = 0 (eq 49 with X_d' = X_d'' = 0), the closed form of its offset
    np.testing.assert_allclose(apd.error[-1], -np.array(D) / 2e4, rtol=1e-4)
    pid = _hold(BiasedPID(), 1.2, record_state=True)
    assert np.max(np.abs(pid.error[-1])) < 1e-3 * np.max(np.abs(apd.error[-1]))
    # and its integral holds the disturbance: K_i z -> -D
    np.testing.assert_allclose(2e5 * pid.state[-1], -np.array(D), rtol=1e-3)


def test_pid_follows_the_closed_form_of_its_linearised_loop():
    off = np.array([1e-3, -5e-4, 8e-4])
    start = tuple(np.array(HOLD) + off)
    g = PIDGains()
    r = _hold(BiasedPID(g), 0.15, start=start)
    # M0 e'' = -(K_p e + K_d e' + K_i z + D), z' = e, e = X_d - X; (e, e', z, 1) by the matrix exponential
    Mi = np.linalg.inv(mass_matrix(Robot(), np.array(HOLD)))
    A = np.zeros((10, 10))
    A[0:3, 3:6] = np.eye(3)
    A[3:6, 0:3] = -Mi * np.array(g.kp)
    A[3:6, 3:6] = -Mi * np.array(g.kd)
    A[3:6, 6:9] = -Mi * np.array(g.ki)
    A[3:6, 9] = -Mi @ np.array(D)
    A[6:9, 0:3] = np.eye(3)
    w0 = np.concatenate([-off, np.zeros(6), [1.0]])
    for k in (50, 200, 500, 1000, 1500):
        e = (expm(A * r.t[k]) @ w0)[0:3]
        np.testing.assert_allclose(r.error[k], e, atol=2e-2 * np.abs(off).max())


@pytest.mark.parametrize("wo", [150.0, 400.0])
def test_eso_estimate_converges_to_a_constant_disturbance_at_its_bandwidth(wo):
    r = _hold(BiasedADRC(ADRCGains(wo=wo)), 12.0 / wo + 0.01, record_state=True)
    f = np.linalg.solve(mass_matrix(Robot(), np.array(HOLD)), np.array(D))  # the disturbance as an acceleration
    # observer error eps = (X, X', f) - z: eps' = A eps, the poles of A all at -wo (bandwidth parameterisation)
    A = np.array([[-3 * wo, 1.0, 0.0], [-3 * wo**2, 0.0, 1.0], [-(wo**3), 0.0, 0.0]])
    assert np.allclose(np.sort(np.linalg.eigvals(A).real), -wo, rtol=1e-3)
    h = 1e-4
    for k in (int(1 / (wo * h)), int(3 / (wo * h)), int(6 / (wo * h)), int(10 / (wo * h))):
        t = (k + 1) * h  # the state after sample k's update is the estimate at t_{k+1}
        eps3 = (expm(A * t) @ np.array([0.0, 0.0, 1.0]))[2]
        np.testing.assert_allclose(r.state[k, 6:9], f * (1 - eps3), atol=0.03 * np.abs(f).max())
    np.testing.assert_allclose(r.state[-1, 6:9], f, rtol=1e-3)
    assert np.abs(r.error[-1]).max() < 1e-5  # the estimate cancelled: a tenth of APD's offset, and falling


def test_nonlinear_eso_and_model_free_adrc_also_remove_the_disturbance():
    for gains in (ADRCGains(eso=1.0), ADRCGains(model=0.0, b0=1.0 / 1.5, kp=2500.0, kd=100.0, wo=300.0)):
        r = _hold(BiasedADRC(gains), 0.5)
        assert r.success
        assert np.abs(r.error[-1]).max() < 1e-6, gains


def _lockstep_agrees(ctrls, **kw):
    scs = [
        Scenario(controller=c).replace(duration=0.03, start=(-0.145, 0.0, -0.53 + 0.002 * i), **kw)
        for i, c in enumerate(ctrls)
    ]
    outs = run_ensemble(scs, kernel="lockstep")
    for sc, o in zip(scs, outs):
        r = simulate(sc)
        assert o.samples == len(r.t)
        from par4.simulation.engine import run_arrays

        np.testing.assert_array_equal(o.metrics, run_arrays(sc).metrics)


def test_every_lockstep_sample_is_its_single_run_bit_for_bit():
    saturating = make_controller("pid", {"kp": 4e5, "ki": 4e6})  # saturates at the start: anti-windup acts
    _lockstep_agrees(
        [PID(), make_controller("pid", {"tt": 0.01}), saturating, make_controller("pid", {"kp": 3e4, "tt": 0.02})]
    )
    _lockstep_agrees([ADRC(), make_controller("adrc", {"eso": 1.0}), make_controller("adrc", {"model": 0.0}), ADRC()])
    td = make_controller("adrc", {"td": 80.0})
    _lockstep_agrees([td, make_controller("adrc", {"td": 80.0, "eso": 1.0}), td, td])
    _lockstep_agrees([PID(), saturating, PID(), make_controller("pid", {"ki": 1e5})], control_dt=3e-4)


@pytest.mark.parametrize("name", ["pid", "adrc"])
def test_compiled_and_interpreted_engines_agree_bit_for_bit(name):
    sc = Scenario(controller=make_controller(name)).replace(duration=0.02, start=(-0.145, 0.0, -0.53))
    a = simulate(sc, record_state=True)
    b = simulate(sc, record_state=True, engine="reference")
    for k in ("X", "V", "tau", "tau_cmd", "state"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))


def test_anti_windup_updates_against_hand_computed_steps():
    g = PIDGains(tt=(0.0, 0.01, 0.0)).packed()
    s = np.array([1e-3, 2e-3, -1e-3])
    X, Xr = np.zeros(3), np.array([1e-2, -1e-2, 1e-2])
    J = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0]])
    tau_cmd, tau = np.array([100.0, -100.0, 5.0, 0.0]), np.array([90.0, -90.0, 5.0, 0.0])
    z3, F = np.zeros(3), np.zeros(3)
    laws.pid_update(0.0, 1e-3, X, z3, Xr, z3, z3, np.eye(3), np.eye(3), J, g, F, tau_cmd, tau, s)
    # x: saturated and e z > 0 -> held; y: back-calculation z += h (e + (J^T (tau - tau_cmd))_y / (ki tt));
    # z: saturated but e z < 0 -> integrates
    assert s[0] == 1e-3
    assert s[1] == pytest.approx(2e-3 + 1e-3 * (-1e-2 + 10.0 / (2e5 * 0.01)), rel=1e-14)
    assert s[2] == pytest.approx(-1e-3 + 1e-3 * 1e-2, rel=1e-14)


@njit(cache=True)
def blowup_update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s):
    s[0] = s[0] + h
    if t >= 0.0105:
        s[1] = np.inf


@dataclass(frozen=True)
class BlowUp(PID):
    name: ClassVar[str] = "blowup"
    update: ClassVar = blowup_update


def test_a_state_that_becomes_non_finite_stops_the_run_with_the_law_and_the_time():
    sc = Scenario(controller=BlowUp()).replace(duration=0.05, start=(-0.145, 0.0, -0.53))
    r = simulate(sc)
    assert r.status == "diverged"
    assert "BlowUp" in r.message and "t = 0.0105 s" in r.message and "z_y" in r.message
    assert len(r.t) == 105
    o = run_ensemble([sc] * 4, kernel="lockstep")
    assert all(x.status == "diverged" and x.samples == 105 and x.message == r.message for x in o)


def test_a_law_with_a_state_refuses_continuous_control_and_a_bad_interface():
    with pytest.raises(ConfigError, match="control_dt = 0.*has a state"):
        simulate(Scenario(controller=PID()), duration=0.01, control_dt=0.0)
    with pytest.raises(ConfigError, match="update_order"):

        @dataclass(frozen=True)
        class Bad(PID):
            update_order: ClassVar[str] = "during"

    with pytest.raises(ConfigError, match=r"law\(t, X, V, Xr, Vr, Ar, M, C, g, F, s\)"):

        @dataclass(frozen=True)
        class TenArgs(PID):
            law: ClassVar = laws.apd_law


def test_user_stateful_law_by_import_path_runs_compiled_with_its_state(monkeypatch):
    import sys
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    sys.modules.pop("examples.custom_stateful", None)
    ctrl = make_controller("examples.custom_stateful:ClampedPID")
    r = _hold(ctrl, 0.3, record_state=True)
    assert r.state.shape == (len(r.t), 3) and r.state_labels == ("z_x", "z_y", "z_z")
    ref = _hold(ctrl, 0.3, record_state=True, engine="reference")
    np.testing.assert_array_equal(r.state, ref.state)
    # the recorded integral is the sum of h e over the samples before (no saturation at a hold)
    np.testing.assert_allclose(r.state[:, 0], np.cumsum(1e-4 * r.error[:, 0]), rtol=1e-9, atol=1e-15)


def test_stateless_laws_have_no_state_and_record_none():
    r = simulate(Scenario(controller=APD()), duration=0.01, record_state=True)
    assert r.state is None and not APD().stateful
    assert "record_state" not in Scenario().to_dict()["simulation"]


# ---- the joint laws: motor torques from the motor angles, no distribution -----------------------------------

DTAU = (1.0, -0.5, 0.8, 0.3)  # a constant torque on each motor [N m] the joint laws are not told of


@njit(cache=True)
def biased_joint_pd_law(t, q, qd, qr, qdr, g, tau, s):
    laws.joint_pd_law(t, q, qd, qr, qdr, g, tau, s)
    for i in range(4):
        tau[i] += DTAU[i]


@njit(cache=True)
def biased_joint_pid_law(t, q, qd, qr, qdr, g, tau, s):
    laws.joint_pid_law(t, q, qd, qr, qdr, g, tau, s)
    for i in range(4):
        tau[i] += DTAU[i]


@dataclass(frozen=True)
class BiasedJointPD(JointPD):
    name: ClassVar[str] = "biased_joint_pd"
    law: ClassVar = biased_joint_pd_law


@dataclass(frozen=True)
class BiasedJointPID(JointPID):
    name: ClassVar[str] = "biased_joint_pid"
    law: ClassVar = biased_joint_pid_law


def test_joint_pd_offset_is_the_closed_form_and_joint_pid_removes_it():
    pd = _hold(BiasedJointPD(), 0.6)
    assert "no force distribution" in pd.message
    # at rest J_m^T (k_p (q_d - q) + d) = 0 with q - q_d = J_m (X - X_d): X - X_d = (J^T J)^-1 J^T d / k_p
    J = jacobian(Robot(), np.array(HOLD))
    off = np.linalg.solve(J.T @ J, J.T @ np.array(DTAU)) / 800.0
    np.testing.assert_allclose(pd.X[-1] - np.array(HOLD), off, rtol=2e-3)
    pid = _hold(BiasedJointPID(), 1.5)
    assert np.abs(pid.error[-1]).max() < 1e-3 * np.abs(off).max()


def test_joint_laws_on_the_reference_angles_agree_between_engines():
    for c in (JointPD(), JointPID()):
        sc = Scenario(controller=c).replace(duration=0.02, start=(-0.145, 0.0, -0.53))
        a, b = simulate(sc, record_state=True), simulate(sc, record_state=True, engine="reference")
        np.testing.assert_array_equal(a.tau, b.tau)
        np.testing.assert_array_equal(a.state, b.state)
        # the torques are the law's, not eq (18)'s: tau_cmd_i = k_p (q_d,i - q_i) + k_d (q_d,i' - q_i')
        qr = inverse_kinematics(Robot(), a.X_ref[5])
        expect = 800.0 * (qr - a.q[5]) + 6.0 * (jacobian(Robot(), a.X_ref[5]) @ a.V_ref[5] - a.qd[5])
        if isinstance(c, JointPID):
            expect += 8000.0 * a.state[4]
        np.testing.assert_allclose(a.tau_cmd[5], expect, rtol=1e-9, atol=1e-9)
    with pytest.raises(ConfigError, match="writes the motor torques"):
        simulate(Scenario(controller=JointPD()), duration=0.01, distribution="minmax")


@dataclass(frozen=True)
class PIDBefore(PID):
    """PID whose integral is advanced before the command (the law then reads the integral up to t_k inclusive)."""

    name: ClassVar[str] = "pid_before"
    update_order: ClassVar[str] = "before"


def test_an_update_before_the_command_runs_alike_on_every_engine_and_in_lockstep():
    sc = Scenario(controller=PIDBefore()).replace(duration=0.02, start=(-0.145, 0.0, -0.53), record_state=True)
    a, b, after = simulate(sc), simulate(sc, engine="reference"), simulate(sc, controller=PID())
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.X, b.X)
    # the integral after sample k is sum_{j <= k} h e_j either way; before the command, the law at t_k reads it
    # with e_k in (after: without), so the commands differ from the first sample on
    assert a.tau_cmd[0, 0] != after.tau_cmd[0, 0]
    np.testing.assert_allclose(a.state[:, 0], np.cumsum(1e-4 * a.error[:, 0]), rtol=1e-9, atol=1e-15)
    with pytest.raises(ConfigError, match="method = 'DOP853'.*has a state"):
        simulate(Scenario(controller=PID()), duration=0.01, method="DOP853")
    _lockstep_agrees([PIDBefore(), make_controller(PIDBefore, {"ki": 1e6}), PIDBefore(), PIDBefore()])


def test_on_the_mujoco_plant_a_state_sees_delay_and_hold_as_any_law_does():
    pytest.importorskip("mujoco")
    from par4.plants.mujoco import MujocoOptions

    sc = Scenario(controller=PID(), trajectory=POINT, mujoco=MujocoOptions(gravity=9.81, delay=2)).replace(
        duration=0.03, control_dt=3e-4, start=HOLD, plant="mujoco", record_state=True
    )
    r = simulate(sc)
    assert r.success and r.state.shape == (len(r.t), 3)
    held = np.arange(len(r.t)) // 3  # the command of sample k applies from sample k + 2 on, held 3 steps
    first = np.nonzero(held >= 2)[0][0]
    for k in range(first, len(r.t)):
        np.testing.assert_array_equal(r.tau[k], r.tau_cmd[3 * (held[k] - 2)])
    # the integral advances once per control sample (h = 3e-4 s) and holds between samples
    assert np.all(r.state[1::3] == r.state[0::3][: len(r.state[1::3])])
    z = np.cumsum(3e-4 * r.error[0::3], axis=0)  # the controller sees the plate's state (no noise, no encoder)
    np.testing.assert_allclose(r.state[0::3], z, rtol=1e-9, atol=1e-16)
    np.testing.assert_array_equal(r.state, simulate(sc, engine="reference").state)


def test_adrcs_tracking_differentiator_follows_its_discrete_and_continuous_closed_forms():
    """td > 0: v1, v2 (state 9..14) are forward Euler of v1'' = -td^2 (v1 - X_d) - 2 td v1' from the start at
    rest, close to the continuous (1 + td t) e^(-td t) approach; the first command has no kick from the offset."""
    td, h = 80.0, 1e-4
    start = (HOLD[0] - 0.004, HOLD[1] + 0.002, HOLD[2])
    r = _hold(make_controller("adrc", {"td": td}), 0.08, start=start, control_dt=h, record_state=True)
    assert r.success and r.state.shape == (len(r.t), 15)
    assert r.state_labels[9:] == ("v1_x", "v1_y", "v1_z", "v2_x", "v2_y", "v2_z")
    v1, v2 = np.array(start, dtype=float), np.zeros(3)
    expect = []
    for _ in range(len(r.t)):  # the state after each sample's update
        v1, v2 = v1 + h * v2, v2 + h * (-td * td * (v1 - np.array(HOLD)) - 2 * td * v2)
        expect.append(np.r_[v1, v2])
    np.testing.assert_allclose(r.state[:, 9:], np.array(expect), rtol=1e-12, atol=1e-15)
    t = r.t + h
    cont = np.array(HOLD) + np.outer((1 + td * t) * np.exp(-td * t), np.array(start) - np.array(HOLD))
    assert np.abs(r.state[:, 9:12] - cont).max() < 2e-3 * 0.004  # forward Euler at td h = 0.008: O(td h)
    # the first command: no feedback (the error to v1 starts at 0), only the TD's acceleration through the model,
    # F = M (-td^2 (X0 - X_d)), smaller than the plain law's kick kp (X_d - X0) for td^2 < kp
    from par4.model import dynamics

    ms = dynamics.model_state(Robot(), np.array(start), np.zeros(3))
    F = ms.M @ (-td * td * (np.array(start) - np.array(HOLD)))
    np.testing.assert_allclose(ms.J.T @ r.tau_cmd[0], F, rtol=1e-9, atol=1e-9)
    plain = _hold(make_controller("adrc"), 0.001, start=start, control_dt=h)
    assert np.abs(r.tau_cmd[0]).max() < 0.7 * np.abs(plain.tau_cmd[0]).max()
    np.testing.assert_array_equal(r.tau, _hold(make_controller("adrc", {"td": td}), 0.08, start=start,
                                               control_dt=h, engine="reference").tau)
