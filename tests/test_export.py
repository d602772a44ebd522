"""The exported C library against the simulation: replay, in the loop, other targets, faults, bad input."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from par4.control import make_controller
from par4.errors import ConfigError
from par4.export import (
    BuildError,
    Library,
    export_controller,
    qemu_aarch64,
    reference_step,
    relative_error,
    replay,
    replay_native,
    replay_rows,
    run_in_loop,
)
from par4.export.kernel import FAULTS
from par4.plants.mujoco import MujocoOptions
from par4.simulation import Scenario, simulate

pytestmark = pytest.mark.slow  # each export compiles its law (8-10 s)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CI = bool(os.environ.get("CI"))
LAWS = ("apd", "anpd", "nanpd", "napd", "ctc", "custom_controller:SlidingPD")
#: Replay agreement, max |tau_lib - tau_sim| / max |tau_sim| per motor.  The library's forward kinematics
#: (normal equations by cofactors: it may call only libm) and the simulation's (NumPy's lstsq) stop at the same
#: least-squares pose to about an ulp, and the velocity estimate divides that by the control period: measured
#: up to 1.3e-12 (docs/deploy.md); many rows, and every row of ANPD and NANPD here, agree bit for bit.
TOL = 2e-12


def _scenario(name: str) -> Scenario:
    sc = Scenario(controller=make_controller(name), mujoco=MujocoOptions(encoder_counts=2**16))
    return sc.replace(plant="mujoco", duration=0.02, control_dt=1e-3)


def _need(tool: str) -> None:
    if shutil.which(tool) is None:
        if CI:
            pytest.fail(f"{tool} is not installed (.ci/run installs it); CI needs it")
        pytest.skip(f"{tool} is not installed (Debian's cross toolchains and qemu-user)")


@pytest.fixture(scope="module", autouse=True)
def _user_module():
    paths = [str(EXAMPLES), str(Path(__file__).parent)]
    sys.path[:0] = paths
    yield
    for p in paths:
        sys.path.remove(p)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Per law: (scenario, recorded run, host export directory)."""
    out = {}
    root = tmp_path_factory.mktemp("export")
    for i, name in enumerate(LAWS):
        sc = _scenario(name)
        run = simulate(sc)
        assert run.success, run.message
        d = root / f"lib{i}"
        export_controller(sc, d)
        out[name] = (sc, run, d)
    return out


@pytest.mark.parametrize("name", LAWS)
def test_replay_gives_the_recorded_torques(built, name):
    sc, run, d = built[name]
    t, q, tau = replay_rows(run)
    lt, codes = replay(Library(d), t, q)
    assert not codes.any()
    assert relative_error(lt, tau) <= TOL
    assert np.any(np.all(lt == tau, axis=1))  # and rows bit for bit
    # the replay tool (C, the static library) gives the very numbers of the shared one through ctypes
    nt, nc, _ = replay_native(d, t, q)
    np.testing.assert_array_equal(nt, lt)


@pytest.mark.parametrize("name", ["apd", "custom_controller:SlidingPD"])
def test_in_the_loop_rmse_equals_the_in_process_controllers(built, name):
    sc, run, d = built[name]
    e = run_in_loop(d, sc)
    assert e.status == "completed", e.message
    assert math.isclose(e.metrics().rmse, run.metrics().rmse, rel_tol=1e-9)
    np.testing.assert_allclose(e.X, run.X, rtol=0, atol=1e-12)


def test_cli_simulate_exported(built, tmp_path):
    from par4.cli import main

    sc, run, d = built["apd"]
    args = ["--plant", "mujoco", "--mujoco", "encoder_counts=65536", "--duration", "0.02", "--control-dt", "1e-3"]
    assert main(["simulate", "--controller", f"exported:{d}", *args, "--out", str(tmp_path / "r")]) == 0
    from par4.simulation import SimulationResult

    back = SimulationResult.load(tmp_path / "r")
    assert math.isclose(back.metrics().rmse, run.metrics().rmse, rel_tol=1e-9)


def test_aarch64_under_qemu_replays_to_the_same_torques(built, tmp_path):
    _need("aarch64-linux-gnu-gcc")
    _need("qemu-aarch64")
    sc, run, d = built["anpd"]
    a = tmp_path / "aarch64"
    m = export_controller(sc, a, "aarch64-linux-gnu")
    assert int.from_bytes((a / "par4_replay").read_bytes()[18:20], "little") == 183  # ELF e_machine: EM_AARCH64
    t, q, tau = replay_rows(run)
    at, codes, _ = replay_native(a, t, q, emulator=qemu_aarch64())
    host, _ = replay(Library(d), t, q)
    assert not codes.any()
    np.testing.assert_array_equal(at, host)  # same IR, same libm results here: the same torques
    assert relative_error(at, tau) <= TOL
    assert set(m["needs"]) <= {"pow", "sincos", "sin", "cos", "sqrt"}


def test_cortex_m_object_links_against_newlib_libm(built, tmp_path):
    _need("arm-none-eabi-gcc")
    sc, _, _ = built["nanpd"]
    c = tmp_path / "m7"
    m = export_controller(sc, c, "thumbv7em-none-eabihf")
    assert (c / "par4_controller.o").is_file() and (c / "par4_image.elf").is_file()
    out = subprocess.run(["arm-none-eabi-readelf", "-A", str(c / "par4_controller.o")], capture_output=True, text=True)
    assert "Tag_ABI_VFP_args: VFP registers" in out.stdout  # the hard-float ABI
    assert 0 < m["sizes"]["text"] < 64 * 1024
    print(f"Cortex-M7 object: {m['sizes']}")


def test_example_loop_runs_on_a_fixed_rate_without_faults(built):
    _, _, d = built["apd"]
    p = subprocess.run([str(d / "example_loop"), "20"], capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("cycles 20 overruns ")


def test_two_states_in_one_process_are_independent(built):
    sc, run, d = built["ctc"]
    lib = Library(d)
    t, q, _ = replay_rows(run)
    a, b = lib.new_state(), lib.new_state()
    assert lib.init(a, q[0]) == 0 and lib.init(b, q[0]) == 0
    ta, tb = np.zeros(q.shape[1]), np.zeros(q.shape[1])
    for k in range(len(t)):  # interleaved: b one sample behind a
        assert lib.step(a, t[k], q[k], ta) == 0
        if k:
            assert lib.step(b, t[k - 1], q[k - 1], tb) == 0
    one, _ = replay(lib, t, q)
    np.testing.assert_array_equal(ta, one[-1])
    np.testing.assert_array_equal(tb, one[-2])


FINITE = st.floats(-4.0, 4.0, allow_nan=False)
ODD = st.sampled_from([math.nan, math.inf, -math.inf, 1e300])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    data=st.lists(
        st.tuples(
            st.one_of(st.floats(-1e-3, 1e-3), ODD, st.just(0.0)),  # time jitter (0: on the period)
            st.lists(st.one_of(st.floats(-0.05, 0.05), ODD, FINITE), min_size=4, max_size=4),  # angle offsets
        ),
        min_size=1,
        max_size=6,
    )
)
def test_faults_and_torques_match_the_python_reference(built, data):
    sc, run, d = built["anpd"]
    lib, ref = Library(d), _reference(sc)
    t, q, _ = replay_rows(run)
    sl, sr = lib.new_state(), ref.new_state()
    assert lib.init(sl, q[0]) == ref.init(sr, q[0]) == 0
    for k, (jitter, dq) in enumerate(data):
        tk = (t[k] + jitter) if math.isfinite(jitter) and jitter != 1e300 else jitter
        qk = q[k] + np.array(dq)
        tl, tr = np.full(4, 7.0), np.full(4, 7.0)
        cl, cr = lib.step(sl, tk, qk, tl), ref.step(sr, tk, qk, tr)
        assert cl == cr, (k, tk, qk)
        assert cl in FAULTS
        if cl:
            assert not tl.any()
        np.testing.assert_allclose(tl, tr, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(sl, sr)


_refs: dict = {}


def _reference(sc):
    key = id(sc)
    if key not in _refs:
        _refs[key] = reference_step(sc)
    return _refs[key]


def test_uninitialised_state_faults_with_zero_torque(built):
    _, _, d = built["apd"]
    lib = Library(d)
    tau = np.full(4, 3.0)
    assert lib.step(lib.new_state(), 0.0, np.zeros(4), tau) == 1
    assert not tau.any()
    assert "init" in lib.fault(1) and lib.fault(99) == "unknown fault code"


def test_refusals_leave_nothing(built, tmp_path, monkeypatch):
    sc, _, d = built["apd"]
    with pytest.raises(ConfigError, match="exists"):
        export_controller(sc, d)
    with pytest.raises(ConfigError, match="--target"):
        export_controller(sc, tmp_path / "x", "riscv")
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(BuildError, match="not installed"):
        export_controller(sc, tmp_path / "y", "aarch64-linux-gnu")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_a_law_that_allocates_is_refused(tmp_path):
    sc = _scenario("allocating_law:Allocating")
    with pytest.raises(BuildError, match="cannot be compiled without allocation"):
        export_controller(sc, tmp_path / "z")
    assert not (tmp_path / "z").exists()


def test_in_the_loop_refuses_another_scenario(built):
    sc, _, d = built["apd"]
    with pytest.raises(ConfigError, match="controller.kp"):
        run_in_loop(d, sc.replace(controller=make_controller("apd", {"kp": 1.0})))
    with pytest.raises(ConfigError, match="simulation.control_dt"):
        run_in_loop(d, sc.replace(control_dt=5e-4))
    with pytest.raises(ConfigError, match="encoder_counts"):
        run_in_loop(d, sc.replace(mujoco=MujocoOptions()))


def test_cli_export_benchmark_and_refusal(built, tmp_path, capsys):
    import json

    from par4.cli import main

    args = ["--plant", "mujoco", "--mujoco", "encoder_counts=65536", "--duration", "0.02", "--control-dt", "1e-3"]
    out = tmp_path / "cli"
    assert main(["export", "--controller", "napd", *args, "--benchmark", "--json", "--out", str(out)]) == 0
    rep = json.loads(capsys.readouterr().out)
    (b,) = rep["benchmark"]
    assert b["steps"] == 21 and b["faults"] == 0 and 0 < b["median_us"] <= b["worst_us"]
    assert rep["manifest"]["controller"] == "napd" and (out / "libpar4_controller.so").is_file()
    before = sorted(p.name for p in out.iterdir())
    assert main(["export", "--controller", "napd", *args, "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == before
