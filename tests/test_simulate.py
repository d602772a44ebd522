"""The closed loop against independent truths: convergence orders, Lyapunov, closed forms, the adaptive solver."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from par4.control import ANPD, APD, NANPD, make_controller
from par4.errors import ConfigError, UnreachablePoseError
from par4.model import dynamics
from par4.simulation import simulate
from par4.simulation.scenario import Scenario, Settings
from par4.trajectories import PointToPoint, Sinusoid


def hold(P):
    """A fixed setpoint."""
    return PointToPoint(start=P, end=P)


def _max_err(res):
    return float(np.max(np.abs(res.error)))


def test_apd_error_falls_at_fourth_order_with_continuous_control():
    errs = [_max_err(simulate(Scenario(controller=APD()), duration=0.2, dt=dt, control_dt=0.0)) for dt in (8e-4, 4e-4, 2e-4)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.6) and np.all(orders < 4.6), (errs, orders)


def test_apd_error_falls_at_first_order_under_zero_order_hold():
    errs = [_max_err(simulate(Scenario(controller=APD()), duration=0.2, dt=dt)) for dt in (4e-4, 2e-4, 1e-4)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(orders - 1.0) < 0.15), (errs, orders)


def test_lyapunov_never_increases_for_anpd_tracking_from_an_offset():
    sc = Scenario(controller=ANPD()).replace(
        start=(-0.1495, 0.0003, -0.5302), saturation="none", control_dt=0.0, dt=2e-5, duration=0.03
    )
    res = simulate(sc)
    assert res.status == "completed"
    V = res.lyapunov
    assert V[0] > 1.0 and V[-1] < 1e-3 * V[0]  # it does converge
    assert np.max(np.diff(V)) <= 1e-6 * V[0]
    # and V' from the recorded accelerations is <= 0 to the same precision
    assert np.max(res.lyapunov_rate) <= 1e-4 * np.max(np.abs(res.lyapunov_rate))


def test_lyapunov_never_increases_for_nanpd_to_a_setpoint():
    P = (0.05, -0.03, -0.56)
    sc = Scenario(controller=NANPD(), trajectory=hold(P)).replace(
        start=(0.0505, -0.0302, -0.5597), saturation="none", control_dt=0.0, dt=2e-5, duration=0.03
    )
    res = simulate(sc)
    V = res.lyapunov
    assert V[-1] < 1e-3 * V[0]
    assert np.max(np.diff(V)) <= 1e-6 * V[0]
    # on a setpoint NANPD and ANPD are the same law
    res2 = simulate(sc.replace(controller=ANPD()))
    np.testing.assert_allclose(res2.X, res.X, rtol=0, atol=1e-15)


def test_linear_pd_on_a_setpoint_matches_the_linearised_response(robot):
    P = np.array([0.08, 0.04, -0.57])
    e0 = np.array([2e-6, -1e-6, 1.5e-6])
    kp, kd = 2e4, 150.0
    sc = Scenario(controller=make_controller("napd"), trajectory=hold(tuple(P))).replace(
        start=tuple(P - e0), control_dt=0.0, dt=1e-4, duration=0.1, saturation="none"
    )
    res = simulate(sc)
    M = dynamics.mass_matrix(robot, P)
    Mi = np.linalg.inv(M)
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-Mi * kp, -Mi * kd]])
    pred = np.array([(expm(A * t) @ np.concatenate([e0, np.zeros(3)]))[:3] for t in res.t[::50]])
    err = res.error[::50]
    # nonlinear terms are O(|e|^2 / |e|) ~ 1e-6 relative; RK4 error is far smaller
    assert np.max(np.abs(err - pred)) < 1e-5 * np.max(np.abs(e0))


@pytest.mark.parametrize("ctrl, tol", [("apd", 1e-9), ("nanpd", 1e-8), ("ctc", 1e-9)])
def test_fixed_step_agrees_with_adaptive(ctrl, tol):
    sc = Scenario(controller=make_controller(ctrl)).replace(duration=0.15, engine="reference")
    ada = simulate(sc.replace(method="DOP853", rtol=1e-11, atol=1e-13))
    assert ada.status == "completed"
    rk_cont = simulate(sc.replace(control_dt=0.0, engine="compiled"))
    rk_zoh = simulate(sc.replace(engine="compiled"))
    # same continuous law: RK4 at 1e-4 s within tol of the adaptive solution (NANPD's
    # linear region is ~4000 rad/s stiff, so its RK4 error is larger)
    assert float(np.max(np.abs(rk_cont.X - ada.X))) < tol
    # the zero-order hold costs at most 2e-5 m on this scenario (the stated tolerance)
    assert np.max(np.abs(rk_zoh.X - ada.X)) < 2e-5


def test_radau_runs_too():
    res = simulate(Scenario(controller=APD()), duration=0.02, method="Radau", engine="reference", rtol=1e-8, atol=1e-10)
    assert res.status == "completed" and len(res.t) == 201


def test_saturation_records_commanded_and_applied():
    sc = Scenario(controller=ANPD()).replace(start=(-0.145, 0.0, -0.53), duration=0.05)
    clip = simulate(sc)
    assert np.max(np.abs(clip.tau)) <= 90.0 + 1e-12
    assert np.max(np.abs(clip.tau_cmd)) > 90.0
    assert clip.metrics().saturated_fraction > 0
    scale = simulate(sc.replace(saturation="scale"))
    k = np.argmax(np.max(np.abs(scale.tau_cmd), axis=1))
    np.testing.assert_allclose(
        scale.tau[k] / np.linalg.norm(scale.tau[k]), scale.tau_cmd[k] / np.linalg.norm(scale.tau_cmd[k])
    )
    free = simulate(sc.replace(saturation="none"))
    np.testing.assert_array_equal(free.tau, free.tau_cmd)


def test_zero_order_hold_holds():
    res = simulate(Scenario(controller=APD()), duration=0.01, control_dt=5e-4)
    # torque changes only every 5 steps
    changes = np.flatnonzero(np.any(np.diff(res.tau, axis=0) != 0, axis=1)) + 1
    assert np.all(changes % 5 == 0)


def test_deterministic():
    sc = Scenario().replace(duration=0.05, start=(-0.149, 0.0, -0.53))
    a, b = simulate(sc), simulate(sc)
    np.testing.assert_array_equal(a.X, b.X)
    assert a.config == b.config and a.config["par4_version"]


# ---- bad input and abnormal ends -------------------------------------------


def test_unreachable_reference_names_first_time_and_pose():
    traj = Sinusoid(amplitude=0.9)
    with pytest.raises(UnreachablePoseError, match=r"reference at t = 0 s: pose \(-0.9, 0, -0.53\) m is unreachable by arm 2"):
        simulate(Scenario(trajectory=traj))
    traj = Sinusoid(amplitude=0.85, phase=0.0)  # starts at x = 0, first out of reach at t = 0.0594 s
    with pytest.raises(UnreachablePoseError, match=r"reference at t = 0.0594 s: pose \(0.764961, 0, -0.53\) m is unreachable by arm 2"):
        simulate(Scenario(trajectory=traj))


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"dt": 0.0}, r"simulation.dt = 0.0: expected a value > 0"),
        ({"dt": 2.0}, r"simulation.dt = 2.0: expected a step no longer than duration"),
        ({"duration": float("nan")}, r"simulation.duration = nan: expected a finite number"),
        ({"control_dt": 1.5e-4}, r"simulation.control_dt = 0.00015: expected 0 \(continuous\) or a whole multiple"),
        ({"control_dt": -1.0}, r"simulation.control_dt = -1.0: expected a value >= 0"),
        ({"saturation": "soft"}, r"simulation.saturation = 'soft': choose one of clip, scale, none"),
        ({"start": (0, 0)}, r"simulation.start = \(0, 0\): expected 3 finite numbers"),
        ({"method": "euler"}, r"simulation.method = 'euler': choose one of rk4, DOP853, Radau"),
        ({"engine": "jax"}, r"simulation.engine = 'jax': choose one of compiled, reference"),
        ({"plant": "gazebo"}, r"simulation.plant = 'gazebo': choose one of model, mujoco"),
    ],
)
def test_bad_settings(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        Settings(**kwargs)


def test_unreachable_start():
    with pytest.raises(UnreachablePoseError, match=r"simulation.start = \[0.0, 0.0, -0.2\]"):
        simulate(Scenario(), start=(0.0, 0.0, -0.2))


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_leaving_the_workspace_stops_and_keeps_the_data(engine):
    # saturated ANPD from the centre: the clipped torques lose the plate (a real finding, docs/reproduction.md)
    res = simulate(Scenario(controller=ANPD()), start=(0.0, 0.0, -0.53), duration=0.2, engine=engine)
    assert res.status == "left_workspace" and not res.success
    assert "left the reachable workspace at t = 0.12" in res.message
    assert 1000 < len(res.t) < 2000
    assert all(len(getattr(res, k)) == len(res.t) for k in res.SERIES)
    assert np.all(np.isfinite(res.X))


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_divergence_stops_with_status(engine):
    ctrl = make_controller("apd", {"kd": 2e4})  # kd dt / M >> 2: the sampled loop is unstable
    res = simulate(Scenario(controller=ctrl), control_dt=1e-3, duration=0.2, max_speed=20.0, engine=engine,
                   saturation="none")
    assert res.status == "diverged"
    assert "exceeded max_speed = 20 m/s" in res.message
    assert np.linalg.norm(res.V[-1]) <= 20.0


def test_engines_stop_at_the_same_place():
    kw = dict(start=(0.0, 0.0, -0.53), duration=0.2)
    a = simulate(Scenario(controller=ANPD()), engine="reference", **kw)
    b = simulate(Scenario(controller=ANPD()), engine="compiled", **kw)
    assert a.status == b.status and len(a.t) == len(b.t)
    # the same words up to the pose (whose y differs by rounding between the engines)
    assert a.message.split("pose")[0] == b.message.split("pose")[0]


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_a_non_finite_state_stops_as_diverged(engine):
    # a reference whose acceleration turns to NaN at t = 0.005 s poisons the feedforward
    from par4.trajectories import Custom

    base = Sinusoid()

    def acc(t):
        a = base.evaluate(t)[2]
        return np.where(np.asarray(t)[..., None] >= 0.005, np.nan, a)

    traj = Custom(lambda t: base.evaluate(t)[0], lambda t: base.evaluate(t)[1], acc)
    res = simulate(Scenario(controller=APD(), trajectory=traj), duration=0.02, engine=engine)
    assert res.status == "diverged"
    assert res.message.startswith("the state became non-finite at t = 0.00")
    assert np.all(np.isfinite(res.X)) and 45 <= len(res.t) <= 52


def test_any_object_with_evaluate_is_a_trajectory_and_its_record_names_it(tmp_path):
    class Still:
        def evaluate(self, t):
            t = np.asarray(t, dtype=float)
            X = np.stack([-0.15 + 0 * t, 0 * t, -0.53 + 0 * t], -1)
            return X, np.zeros_like(X), np.zeros_like(X)

    res = simulate(Scenario(trajectory=Still()), duration=0.01)
    assert res.status == "completed"
    assert res.config["trajectory"]["name"].endswith(":test_any_object_with_evaluate_is_a_trajectory_and_its_record_names_it.<locals>.Still")
    assert "repr" not in res.config["trajectory"]  # object's default repr holds an address: the record would vary
    res.save(tmp_path / "run")
    assert (tmp_path / "run" / "config.json").exists()  # the record; no scenario.toml: it could not be loaded back


def test_a_trajectory_whose_evaluate_gives_the_wrong_shapes_is_refused_in_words():
    class TwoColumns:
        def evaluate(self, t):
            t = np.asarray(t, dtype=float)
            X = np.stack([-0.15 + 0 * t, -0.53 + 0 * t], -1)
            return X, 0 * X, 0 * X

    class OneArray:
        def evaluate(self, t):
            return np.zeros((len(t), 3))

    with pytest.raises(ConfigError, match=r"TwoColumns: evaluate\(t\) for \d+ times returned X of shape \(\d+, 2\)"):
        simulate(Scenario(trajectory=TwoColumns()), duration=0.01)
    with pytest.raises(ConfigError, match=r"OneArray: .* must return three arrays"):
        simulate(Scenario(trajectory=OneArray()), duration=0.01)



@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.one_of(st.floats(), st.sampled_from([0.0, -0.0, 5e-324, 1e16, 1e-5, 0.0001, 2.0**53])),
        min_size=6,
        max_size=60,
    ),
    st.integers(1, 6),
    st.booleans(),
)
def test_series_csv_rows_are_the_text_csv_writer_writes(values, width, integers):
    """timeseries.csv's rows, joined per block, are byte for byte csv.writer's rows of repr(float)."""
    import csv
    import io

    from par4.simulation import results

    n = len(values) // width
    table = np.array(values[: n * width], dtype=float).reshape(n, width)
    if integers:  # an integer table is written as its floats
        table = np.nan_to_num(table, nan=0.0, posinf=1e15, neginf=-1e15).clip(-1e15, 1e15).astype(np.int64)
    expect = io.StringIO(newline="")
    w = csv.writer(expect)
    for row in table:
        w.writerow([repr(float(v)) for v in row])
    for block in (4, results.CSV_BLOCK_ROWS):  # several blocks and a short last one, or one
        got = io.StringIO(newline="")
        old, results.CSV_BLOCK_ROWS = results.CSV_BLOCK_ROWS, block
        try:
            results.write_csv_rows(got, table)
        finally:
            results.CSV_BLOCK_ROWS = old
        assert got.getvalue() == expect.getvalue()


def test_the_reference_table_is_each_trajectorys_evaluate_bit_for_bit(tmp_path):
    """The kernel's table (written by evaluate_into) holds what evaluate returns at its times, for every trajectory."""
    from par4.simulation.engine import reference_table
    from par4.trajectories import TRAJECTORIES, FileTrajectory

    dt, n = 1e-3, 700
    t = np.empty(2 * n + 3)
    t[0::2] = np.arange(n + 2) * dt
    t[1::2] = np.arange(n + 1) * dt + dt / 2
    ts = np.linspace(0.0, 0.5, 51)  # a file that ends before the table does: the hold after its last point too
    rows = np.c_[ts, 0.05 * np.cos(4 * ts), 0.05 * np.sin(4 * ts), -0.58 + 0.01 * ts]
    np.savetxt(tmp_path / "p.csv", rows, delimiter=",", header="t,x,y,z", comments="")
    for cls in TRAJECTORIES.values():
        tr = FileTrajectory(path=str(tmp_path / "p.csv")) if cls is FileTrajectory else cls()
        table = reference_table(tr, dt, n)
        assert table.flags.c_contiguous and table.shape == (2 * n + 3, 9)
        X, V, A = tr.evaluate(t)
        np.testing.assert_array_equal(table, np.hstack([X, V, A]), err_msg=cls.name)

        class Wrapped:  # a user's object with evaluate only: the checked, copied path
            def evaluate(self, t, tr=tr):
                return tr.evaluate(t)

        np.testing.assert_array_equal(reference_table(Wrapped(), dt, n), table, err_msg=cls.name)


def test_a_results_reference_series_are_read_only_views_of_the_shared_table():
    res = simulate(Scenario(controller=APD()), duration=0.01)
    for name in ("X_ref", "V_ref", "A_ref"):
        a = getattr(res, name)
        assert not a.flags.writeable
        with pytest.raises(ValueError):
            a[0, 0] = 1.0
    again = simulate(Scenario(controller=APD()), duration=0.01)
    np.testing.assert_array_equal(again.X_ref, res.X_ref)
