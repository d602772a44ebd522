"""The compiled engine against the NumPy reference, series by series."""

import numpy as np
import pytest

from par4.control import CONTROLLERS, make_controller
from par4.simulation.engine import kernel_metrics, run_arrays
from par4.simulation.results import compute_metrics
from par4.simulation.scenario import Scenario
from par4.simulation.loop import simulate
from par4.trajectories import TRAJECTORIES, Custom, make_trajectory

SERIES = ("X", "V", "A", "X_ref", "V_ref", "A_ref", "tau_cmd", "tau", "q", "qd", "lyapunov", "lyapunov_rate")


def assert_same_run(a, b, rtol=1e-10):
    """Agreement to rtol relative to each series' own scale over the whole run.

    For V(t) and V'(t) the scale also includes the run's kinetic-energy scale:
    when tracking is exact to rounding, V itself is rounding noise.
    """
    assert a.status == b.status and len(a.t) == len(b.t)
    np.testing.assert_array_equal(a.t, b.t)
    ke = 0.5 * 5.0 * float(np.max(np.sum(a.V_ref**2, axis=1)))
    for k in SERIES:
        x, y = getattr(a, k), getattr(b, k)
        scale = float(np.max(np.abs(x)))
        if k.startswith("lyapunov"):
            scale = max(scale, ke * (1.0 if k == "lyapunov" else 1e3))
        err = float(np.max(np.abs(x - y))) if x.size else 0.0
        assert err <= rtol * max(scale, 1e-300), f"{k}: {err:.3e} vs scale {scale:.3e}"


CASES = [
    (ctrl, sat, traj)
    for ctrl in CONTROLLERS
    for sat in ("clip", "scale", "none")
    for traj in TRAJECTORIES
]


@pytest.mark.parametrize("ctrl, sat, traj", CASES)
def test_compiled_matches_reference(ctrl, sat, traj):
    tr = make_trajectory(traj)
    X0 = np.asarray(tr.evaluate(0.0)[0])
    # an offset start makes every controller saturate under clip/scale; without
    # saturation start on the reference (the stiff nonlinear laws amplify rounding
    # from an offset at 18 kN)
    start = tuple(X0 + np.array([0.003, -0.002, 0.002])) if sat != "none" else None
    sc = Scenario(controller=make_controller(ctrl), trajectory=tr).replace(duration=0.03, saturation=sat, start=start)
    a = simulate(sc, engine="reference")
    b = simulate(sc, engine="compiled")
    assert a.status == "completed"
    assert_same_run(a, b)


@pytest.mark.parametrize("ctrl", list(CONTROLLERS))
@pytest.mark.parametrize("control_dt", [0.0, 2e-4])
def test_compiled_matches_reference_control_rates(ctrl, control_dt):
    # Slower than about 5 kHz the sampled ANPD/NANPD loops are unstable in their
    # 4000 rad/s linear region and settle into a saturated limit cycle that
    # amplifies rounding: the engines then agree in statistics, not sample by
    # sample (docs/performance.md).
    sc = Scenario(controller=make_controller(ctrl)).replace(duration=0.03, control_dt=control_dt)
    assert_same_run(simulate(sc, engine="reference"), simulate(sc, engine="compiled"))


def test_custom_trajectory_runs_compiled():
    def pos(t):
        t = np.asarray(t)
        return np.stack([0.05 * np.sin(4 * t), 0.03 * np.cos(3 * t) - 0.03, -0.55 + 0 * t], axis=-1)

    def vel(t):
        t = np.asarray(t)
        return np.stack([0.2 * np.cos(4 * t), -0.09 * np.sin(3 * t), 0 * t], axis=-1)

    def acc(t):
        t = np.asarray(t)
        return np.stack([-0.8 * np.sin(4 * t), -0.27 * np.cos(3 * t), 0 * t], axis=-1)

    sc = Scenario(controller=make_controller("apd"), trajectory=Custom(pos, vel, acc)).replace(duration=0.03)
    assert_same_run(simulate(sc, engine="reference"), simulate(sc, engine="compiled"))


@pytest.mark.parametrize("ctrl", ["apd", "anpd"])
def test_kernel_metrics_equal_metrics_of_the_series(ctrl):
    sc = Scenario(controller=make_controller(ctrl)).replace(duration=0.05, start=(-0.147, 0.001, -0.531))
    arrays, samples, code, info, mvec = run_arrays(sc)
    res = simulate(sc)
    a = kernel_metrics(mvec, samples).to_dict()
    b = compute_metrics(res, 90.0).to_dict()
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-300, err_msg=k)
