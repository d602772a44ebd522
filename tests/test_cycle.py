"""Cycle time: the time-scaling law, bisection against the exact solve, n = 3, the CLI."""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from par4.analysis.arms import arm_set
from par4.analysis.cycle import TimeScaled, cycle_loads, peak_torque, shortest_period
from par4.cli import main
from par4.errors import ConfigError
from par4.model.robot import ROBOTS
from par4.trajectories import PickAndPlace

N = 400


@pytest.fixture(scope="module")
def loads():
    return cycle_loads(arm_set(), PickAndPlace(), 0.0, N)


@settings(max_examples=10, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.floats(0.3, 5.0))
def test_torque_scales_as_one_over_T_squared(loads, k):
    base = loads
    slow = cycle_loads(arm_set(), TimeScaled(PickAndPlace(), k), 0.0, N)
    np.testing.assert_allclose(slow.F_dyn, base.F_dyn / k**2, rtol=1e-9, atol=1e-9 * np.abs(base.F_dyn).max())
    for name in ("pinv", "minmax"):
        assert peak_torque(slow, name)[0] == pytest.approx(peak_torque(base, name)[0] / k**2, rel=1e-9)


def test_period_is_invariant_under_the_base_timing(loads):
    a = arm_set()
    slow = PickAndPlace(vertical_time=0.25, horizontal_time=0.75)  # every segment 2.5x longer
    for name in ("pinv", "minmax", "saturation_aware"):
        r1 = shortest_period(a, distribution=name, loads=loads)
        r2 = shortest_period(a, slow, name, n_samples=N)
        assert r1["method"] == "exact"
        assert r2["period"] == pytest.approx(r1["period"], rel=1e-9)
        assert r1["peak_torque"] == pytest.approx(a.tau_max, rel=1e-12)
        assert r1["cycles_per_minute"] == pytest.approx(60 / r1["period"])
        # T = T0 sqrt(P0 / tau_max)
        P0 = peak_torque(loads, "minmax" if name == "saturation_aware" else name)[0]
        assert r1["period"] == pytest.approx(loads.T0 * np.sqrt(P0 / a.tau_max), rel=1e-12)


def test_bisection_agrees_with_the_exact_solve(loads):
    a = arm_set()
    exact = shortest_period(a, distribution="minmax", loads=loads)
    tiny = shortest_period(a, distribution="minmax", gravity=1e-9, n_samples=N)
    assert tiny["method"] == "bisection"
    assert tiny["period"] == pytest.approx(exact["period"], rel=1e-8)


def test_distributions_payload_and_gravity(loads):
    a = arm_set()
    p = {n: shortest_period(a, distribution=n, loads=loads)["period"] for n in ("pinv", "minmax", "saturation_aware")}
    assert p["minmax"] <= p["pinv"] and p["saturation_aware"] == p["minmax"]
    pre = shortest_period(a, distribution="preload", setting=20.0, loads=loads)
    assert pre["method"] == "bisection" and pre["period"] > p["pinv"]
    periods = [shortest_period(a.with_payload(m), distribution="pinv", n_samples=N)["period"] for m in (0, 1, 2)]
    assert periods[0] < periods[1] < periods[2]
    g = shortest_period(a, distribution="pinv", gravity=9.81, n_samples=N)
    assert g["feasible"] and g["peak_torque"] <= a.tau_max * (1 + 1e-9)
    heavy = shortest_period(a.with_payload(20.0), distribution="pinv", gravity=100.0, n_samples=N)
    assert not heavy["feasible"] and heavy["period"] == np.inf


def test_three_motors_every_distribution_gives_the_same_period():
    for name in ("par4-minus-one", "delta3"):
        a = arm_set(name)
        L = cycle_loads(a, PickAndPlace(), 0.0, N)
        ps = [shortest_period(a, distribution=d, loads=L)["period"] for d in ("pinv", "minmax", "saturation_aware")]
        assert ps[1] == pytest.approx(ps[0], rel=1e-9) and ps[2] == pytest.approx(ps[0], rel=1e-9)
    four = shortest_period(arm_set(), distribution="minmax", n_samples=N)["period"]
    assert four < ps[0]


def test_cli_cycle(capsys):
    assert main(["cycle", "--distribution", "minmax", "--payload", "0.5", "--samples", "400", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"period", "cycles_per_minute", "peak_acceleration_g"} <= set(out)
    assert out["cycles_per_minute"] == pytest.approx(60 / out["period"])
    assert main(["cycle", "--distribution", "all", "--robot", "delta3", "--samples", "400", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["results"]) == {"pinv", "minmax", "preload", "saturation_aware"}
    assert main(["cycle", "--distribution", "nope"]) == 2
    assert "pinv, minmax" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="gravity"):
        cycle_loads(arm_set(), PickAndPlace(), float("nan"))


def test_rescaled_equals_time_scaled_and_writes_a_loadable_scenario(tmp_path, capsys):
    from par4.analysis.cycle import rescaled
    from par4.simulation.scenario import load_scenario_file
    from par4.trajectories import make_trajectory

    t = np.linspace(0, 3, 301)
    for name in ("pick_and_place", "sinusoid", "circle", "p2p"):
        base = make_trajectory(name)
        for a, b in zip(rescaled(base, 0.7).evaluate(t), TimeScaled(base, 0.7).evaluate(t)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    path = tmp_path / "sc.toml"
    assert main(["cycle", "--distribution", "minmax", "--payload", "0.5", "--samples", "400",
                 "--write-scenario", str(path), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    sc = load_scenario_file(path)
    assert sc["trajectory"].period == pytest.approx(r["period"], rel=1e-12)
    assert sc["robot"].m_tp == pytest.approx(0.6 + 0.5)
    # any robot whose arms all have motors: the scenario has its arms (delta3: three)
    assert main(["cycle", "--robot", "delta3", "--samples", "400", "--write-scenario", str(path), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    sc = load_scenario_file(path)
    assert sc["robot"].n == 3 and sc["robot"].alpha == ROBOTS["delta3"].alpha
    assert sc["trajectory"].period == pytest.approx(r["period"], rel=1e-12)
    # a removed motor: no robot the closed loop can drive
    assert main(["cycle", "--robot", "par4-minus-one", "--write-scenario", str(path)]) == 2
    assert "motor of arm 4 is removed" in capsys.readouterr().err
