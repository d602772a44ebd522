"""Batch and study rows sized by the robot's motor count: rms_torque_1 ... rms_torque_<n>."""

import csv
import io
import json
import math

import numpy as np
import pytest

from par4.cli import main
from par4.errors import ConfigError
from par4.model.robot import ROBOTS
from par4.simulation import simulate
from par4.simulation.scenario import Scenario
from par4.studies.batch import METRIC_COLUMNS, metric_columns, run_batch
from par4.studies.runner import run_unit
from par4.studies.spec import parse_study

DELTA = Scenario(robot=ROBOTS["delta3"]).replace(duration=0.02)
PAR4 = Scenario().replace(duration=0.02)
PER_AXIS = [f"{n}_{a}" for n in ("rmse", "iae", "ise", "max_abs_error") for a in "xyz"]


def test_metric_columns_follow_the_motor_count():
    assert METRIC_COLUMNS == ("rmse", "rmse_xz", *PER_AXIS, "peak_torque",
                              "rms_torque_1", "rms_torque_2", "rms_torque_3", "rms_torque_4", "saturated_fraction")
    assert metric_columns(3) == ("rmse", "rmse_xz", *PER_AXIS, "peak_torque",
                                 "rms_torque_1", "rms_torque_2", "rms_torque_3", "saturated_fraction")
    assert metric_columns(5)[-3:] == ("rms_torque_4", "rms_torque_5", "saturated_fraction")


def _rms(res):
    return np.sqrt(np.mean(res.tau**2, axis=0))


def test_a_mixed_batch_has_the_union_of_the_motor_columns():
    res = run_batch([DELTA, PAR4], workers=1)
    d3, p4 = res.rows
    assert d3["status"] == p4["status"] == "completed"
    assert [k for k in d3 if k.startswith("rms_torque")] == ["rms_torque_1", "rms_torque_2", "rms_torque_3"]
    assert [k for k in p4 if k.startswith("rms_torque")] == [f"rms_torque_{i}" for i in range(1, 5)]
    # the values are the motors' RMS of the applied torque series
    assert [d3[f"rms_torque_{i + 1}"] for i in range(3)] == pytest.approx(_rms(simulate(DELTA)), rel=1e-9)
    assert res.columns[-2:] == ["rms_torque_3", "rms_torque_4"]
    assert math.isnan(res.column("rms_torque_4")[0]) and res.column("rms_torque_4")[1] > 0
    table = list(csv.DictReader(io.StringIO(res.csv_text())))
    assert table[0]["rms_torque_4 [N m]"] == "" and float(table[1]["rms_torque_4 [N m]"]) > 0


def test_par4_batch_of_a_three_arm_robot(tmp_path, capsys):
    rc = main(["batch", "--robot", "delta3", "--grid", "controller=apd,anpd", "--duration", "0.02",
               "--workers", "1", "--json", "--out", str(tmp_path / "b")])
    assert rc == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert all(r["status"] == "completed" and r["rms_torque_3"] > 0 and "rms_torque_4" not in r for r in rows)
    header = (tmp_path / "b" / "batch.csv").read_text().splitlines()[0]
    assert header.endswith(",rms_torque_2 [N m],rms_torque_3 [N m]") and "rms_torque_4" not in header


def _spec(**study):
    return {"study": {"kind": "ensemble", "samples": 1, "controllers": ["apd"], **study},
            "scenario": {"robot": ROBOTS["delta3"].to_dict(), "simulation": {"duration": 0.02}}}


def test_a_study_row_of_a_three_arm_robot():
    spec = parse_study(_spec(metrics=["rmse", "rms_torque_3"]))
    assert spec.n_motors() == 3
    row = run_unit(spec, ("ensemble", 0, 0, "apd", -1, None))
    assert row["status"] == "completed", row["message"]
    assert [k for k in row if k.startswith("rms_torque")] == ["rms_torque_1", "rms_torque_2", "rms_torque_3"]
    assert [row[f"rms_torque_{i + 1}"] for i in range(3)] == pytest.approx(
        _rms(simulate(spec.base_scenario("apd"))), rel=1e-9)
    refused = run_unit(spec, ("ensemble", 0, 0, "apd", -1, {"controller.kp": -1.0}))
    assert refused["status"] == "refused" and math.isnan(refused["rms_torque_3"]) and "rms_torque_4" not in refused


def test_a_study_names_only_its_robots_motors():
    with pytest.raises(ConfigError, match=r"study.metrics: 'rms_torque_4' is unknown; accepted: .*rms_torque_3, "
                                          r"saturated_fraction$"):
        parse_study(_spec(metrics=["rms_torque_4"]))
    with pytest.raises(ConfigError, match=r"tune.objective: metric 'rms_torque_4' is unknown"):
        parse_study({**_spec(kind="tune"), "tune": {"space": {"controller.kp": {"low": 1e3, "high": 1e4}},
                                                    "objective": {"metric": "rms_torque_4"}}})
    par4 = {"study": {"kind": "ensemble", "samples": 1, "controllers": ["apd"], "metrics": ["rms_torque_4"]}}
    assert parse_study(par4).metrics == ("rms_torque_4",)
