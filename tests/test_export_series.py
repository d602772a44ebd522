"""The measured angles a run's controller saw (``q_meas``), recorded beside the torques it commanded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from par4.control import make_controller
from par4.plants.mujoco import MujocoOptions
from par4.simulation import Scenario, SimulationResult, simulate

COUNTS = 4096


@pytest.fixture(scope="module")
def encoder_run():
    sc = Scenario(controller=make_controller("apd"), mujoco=MujocoOptions(encoder_counts=COUNTS))
    return simulate(sc, plant="mujoco", duration=0.004, dt=1e-4, control_dt=5e-4)


def test_q_meas_are_the_quantised_joint_angles_held_between_samples(encoder_run):
    r = encoder_run
    assert r.success, r.message
    assert r.q_meas is not None and r.q_meas.shape == r.q.shape
    res = 2 * math.pi / COUNTS
    hold = 5
    for k in range(len(r.t)):
        at = k - k % hold  # the controller sample whose angles row k holds
        # independent truth: MuJoCo's own hinge angles of that sample, quantised by the encoder
        np.testing.assert_array_equal(r.q_meas[k], np.round(r.q[at] / res) * res)
    # quantised: a whole number of counts
    np.testing.assert_allclose(r.q_meas / res, np.round(r.q_meas / res), atol=1e-9)


def test_q_meas_survives_save_and_load_and_names_its_csv_columns(encoder_run, tmp_path):
    d = encoder_run.save(tmp_path / "run")
    back = SimulationResult.load(d)
    np.testing.assert_array_equal(back.q_meas, encoder_run.q_meas)
    header = (d / "timeseries.csv").read_text().splitlines()[0].split(",")
    cols = [c.split(" [")[0] for c in header]  # robust to units in the header
    n = encoder_run.q.shape[1]
    assert [c for c in cols if c.startswith("q_meas")] == [f"q_meas_{i + 1}" for i in range(n)]


def test_q_meas_is_thinned_with_the_series():
    sc = Scenario(controller=make_controller("apd"), mujoco=MujocoOptions(encoder_counts=COUNTS))
    full = simulate(sc, plant="mujoco", duration=0.004, dt=1e-4, control_dt=5e-4)
    thin = simulate(sc, plant="mujoco", duration=0.004, dt=1e-4, control_dt=5e-4, record_every=4)
    assert thin.q_meas.shape[0] == thin.t.shape[0]
    idx = [int(round(t / 1e-4)) for t in thin.t]
    np.testing.assert_array_equal(thin.q_meas, full.q_meas[idx])


def test_exact_measurement_records_no_q_meas():
    r = simulate(Scenario(controller=make_controller("apd")), plant="mujoco", duration=0.002, control_dt=5e-4)
    assert r.q_meas is None
    assert "q_meas" not in r.arrays()
