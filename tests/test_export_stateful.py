"""Laws with a state exported: replay against the simulation, the state in the caller's buffer, its fault."""

from __future__ import annotations

import math
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from par4.control import make_controller
from par4.export import Library, export_controller, reference_step, relative_error, replay_native, replay_rows
from par4.export.kernel import FAULTS, STATE_HEADER
from par4.model.robot import Robot
from par4.plants.mujoco import MujocoOptions
from par4.simulation import Scenario, simulate

pytestmark = pytest.mark.slow  # each export compiles its law (8-10 s)

CI = bool(os.environ.get("CI"))
#: The replay's agreement of tests/test_export.py (the forward kinematics' last ulp, over the control period).
TOL = 2e-12
#: A robot with gravity and friction (the joint laws feed them forward: the consts carry the loads).
LOADED = Robot(gravity=9.81, viscous=0.05, coulomb=0.02)
CASES = {
    "pid": {},
    "joint_pid": {"robot": LOADED, "gravity": 9.81},
    "carried_law:Carried": {},
}


def _scenario(name: str, robot=None, gravity: float = 0.0) -> Scenario:
    sc = Scenario(controller=make_controller(name), mujoco=MujocoOptions(encoder_counts=2**16, gravity=gravity))
    if robot is not None:
        sc = sc.replace(robot=robot)
    return sc.replace(plant="mujoco", duration=0.02, control_dt=1e-3, record_state=True)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Per law: (scenario, recorded run, host export directory, manifest)."""
    sys.path.insert(0, str(Path(__file__).parent))
    try:
        out = {}
        root = tmp_path_factory.mktemp("export_stateful")
        for i, (name, kw) in enumerate(CASES.items()):
            sc = _scenario(name, **kw)
            run = simulate(sc)
            assert run.success, run.message
            d = root / f"lib{i}"
            m = export_controller(sc, d)
            out[name] = (sc, run, d, m)
        yield out
    finally:
        sys.path.remove(str(Path(__file__).parent))


@pytest.mark.parametrize("name", list(CASES))
def test_replay_gives_the_simulations_torques_and_state(built, name):
    sc, run, d, _ = built[name]
    t, q, tau = replay_rows(run)
    lib = Library(d)
    state = lib.new_state()
    assert lib.init(state, q[0]) == 0
    size = sc.controller.state_size(sc.robot)
    hold = sc.settings.hold_steps
    lt = np.zeros_like(tau)
    scale = np.max(np.abs(run.state), axis=0)  # an entry near 0 (the y integral) differs by the FK's last ulp
    for k in range(len(t)):
        assert lib.step(state, t[k], q[k], lt[k]) == 0
        # the law's state after sample k's update is the simulation's recorded one (--record-state)
        got = state[STATE_HEADER : STATE_HEADER + size]
        np.testing.assert_allclose(got, run.state[k * hold], rtol=0, atol=1e-11 * scale.max())
    assert relative_error(lt, tau) <= TOL
    assert np.any(np.all(lt == tau, axis=1))  # and rows bit for bit
    nt, nc, _ = replay_native(d, t, q)  # the C replay tool (static library): the very numbers of ctypes
    assert not nc.any()
    np.testing.assert_array_equal(nt, lt)


def test_the_loads_reach_the_exported_joint_law(built):
    # independent of the export: the simulation's torques on the loaded robot carry the gravity feed-forward,
    # so an export without the load constants could not replay them
    sc, run, _, _ = built["joint_pid"]
    bare = simulate(sc.replace(robot=Robot()))
    _, _, tau = replay_rows(run)
    _, _, tau0 = replay_rows(bare)
    assert np.max(np.abs(tau - tau0)) > 1e3 * TOL * np.max(np.abs(tau))


@pytest.mark.parametrize("name", list(CASES))
def test_manifest_and_header_record_the_state(built, name):
    sc, run, d, m = built[name]
    n, size = sc.robot.n, sc.controller.state_size(sc.robot)
    ls = m["law_state"]
    assert ls["stateful"] and ls["doubles"] == size and ls["offset"] == STATE_HEADER
    assert ls["labels"] == list(sc.controller.state_labels(sc.robot))
    assert ls["carry"] == {"F": 3, "tau_cmd": n, "tau": n} and ls["carry_offset"] == STATE_HEADER + size
    assert m["state_doubles"] == STATE_HEADER + size + 3 + 2 * n
    h = (d / "par4_controller.h").read_text()
    assert f"#define PAR4_STATE_LAW_DOUBLES {size} " in h and f"#define PAR4_STATE_DOUBLES {m['state_doubles']}\n" in h
    lib = Library(d)
    assert lib.lib.par4_controller_size() == 8 * m["state_doubles"]
    state = lib.new_state()
    _, q, _ = replay_rows(run)
    assert lib.init(state, q[0]) == 0
    X0 = run.X[0]
    V0 = run.V[0]
    np.testing.assert_array_equal(
        state[STATE_HEADER : STATE_HEADER + size], sc.controller.initial_state(sc.robot, X0, V0)
    )
    assert state[STATE_HEADER - 1] == size  # law_len
    assert not state[STATE_HEADER + size :].any()  # the carry: zeros before the first step


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # the interpreted reference computes with the inf
def test_a_non_finite_law_state_faults_with_zero_torque(built):
    sc, run, d, _ = built["pid"]
    t, q, _ = replay_rows(run)
    lib, ref = Library(d), reference_step(sc)
    sl, sr = lib.new_state(), ref.new_state()
    assert lib.init(sl, q[0]) == ref.init(sr, q[0]) == 0
    tl, tr = np.zeros(4), np.zeros(4)
    for k in range(3):
        assert lib.step(sl, t[k], q[k], tl) == ref.step(sr, t[k], q[k], tr) == 0
    np.testing.assert_allclose(tl, tr, rtol=1e-12, atol=1e-12)
    sl[STATE_HEADER + 1] = sr[STATE_HEADER + 1] = math.inf  # the integral of the y error overflowed
    before = sl.copy()
    tl[:], tr[:] = 5.0, 5.0
    assert lib.step(sl, t[3], q[3], tl) == ref.step(sr, t[3], q[3], tr) == 12
    assert not tl.any() and not tr.any()  # the safe command: zero torque
    changed = np.flatnonzero(sl != before)
    assert list(changed) == [3]  # only the latched fault: the state is the one before the step
    np.testing.assert_array_equal(sl, sr)
    assert lib.step(sl, t[4], q[4], tl) == 12  # latched
    assert FAULTS[12][0] == "PAR4_FAULT_NONFINITE_LAW_STATE" and "state" in lib.fault(12)


def test_aarch64_under_qemu_replays_a_stateful_law_to_the_same_torques(built, tmp_path):
    from par4.export import qemu_aarch64

    for tool in ("aarch64-linux-gnu-gcc", "qemu-aarch64"):
        if shutil.which(tool) is None:
            if CI:
                pytest.fail(f"{tool} is not installed (.ci/run installs it); CI needs it")
            pytest.skip(f"{tool} is not installed (Debian's cross toolchains and qemu-user)")
    sc, run, d, _ = built["pid"]
    a = tmp_path / "aarch64"
    export_controller(sc, a, "aarch64-linux-gnu")
    t, q, tau = replay_rows(run)
    at, codes, _ = replay_native(a, t, q, emulator=qemu_aarch64())
    host, _, _ = replay_native(d, t, q)
    assert not codes.any()
    np.testing.assert_array_equal(at, host)
    assert relative_error(at, tau) <= TOL


def test_stateless_layout_is_unchanged(built):
    from par4.export import kernel as K

    # a law without a state: the header alone, the work buffer of before (9 reference columns)
    assert K.state_length(0, 4, False) == STATE_HEADER == 11
    assert K.work_length(4) == 2 * 4 + 4 + 4 + 12 + 12 + 9 + 9 + 9 + 3 + 3 + 4 + 2 + 4 + 9 + 3 + 3 + 12
