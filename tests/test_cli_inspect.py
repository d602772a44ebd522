import json

import numpy as np
import pytest

from par4.cli import main
from par4.model import dynamics, kinematics
from par4.model.robot import Robot

KEYS = {
    "q",
    "jacobian",
    "jacobian_dot",
    "mass_matrix",
    "coriolis_matrix",
    "condition_number",
    "in_nominal_workspace",
}


def test_inspect_json_matches_library(capsys):
    assert main(["inspect", "--pose", "-0.1,0.05,-0.55", "--velocity", "1,0,-0.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == KEYS
    r, X, V = Robot(), np.array([-0.1, 0.05, -0.55]), np.array([1, 0, -0.5])
    np.testing.assert_allclose(out["q"], kinematics.inverse_kinematics(r, X))
    np.testing.assert_allclose(out["jacobian_dot"], kinematics.jacobian_dot(r, X, V))
    np.testing.assert_allclose(out["coriolis_matrix"], dynamics.coriolis_matrix(r, X, V))
    assert np.shape(out["jacobian"]) == (4, 3) and np.shape(out["mass_matrix"]) == (3, 3)
    assert out["in_nominal_workspace"] is True


def test_inspect_table_and_robot_file(tmp_path, capsys):
    p = tmp_path / "r.toml"
    Robot(l_B=0.85).save(p)
    assert main(["inspect", "--pose", "0,0,-0.6", "--robot", str(p)]) == 0
    text = capsys.readouterr().out
    assert "cond(J_m)" in text and "M [kg]" in text


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["--pose", "0,0"], "--pose '0,0': expected 3 comma-separated numbers"),
        (["--pose", "0,x,1"], "expected 3 comma-separated numbers"),
        (["--pose", "0,inf,-0.5"], "expected finite numbers"),
        (["--pose", "0,0,0"], r"unreachable: arm 1"),
        (["--velocity", "1,2"], "--velocity"),
        (["--robot", "/nonexistent.toml"], "no such file"),
    ],
)
def test_inspect_bad_input(argv, pattern, capsys):
    assert main(["inspect", "--json", *argv]) != 0
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1
    import re

    assert re.search(pattern, lines[0])
