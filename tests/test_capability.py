"""Force capability: exact geometry against linprog, n = 3, workspace maps and the CLI."""

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conftest import poses
from par4.analysis.arms import ArmSet, arm_set, resolve_robot
from par4.analysis.capability import (
    capability,
    direction_gain,
    force_polytope,
    isotropic_force,
    max_force,
    max_force_lp,
    pinv_matrix,
    workspace_map,
)
from par4.cli import main
from par4.errors import ConfigError
from par4.model import kinematics

TAU = 90.0
directions = st.tuples(*[st.floats(-1, 1)] * 3).map(np.array).filter(lambda d: np.linalg.norm(d) > 1e-2)


@given(poses(), directions)
def test_max_force_matches_linprog(robot, X, d):
    J = kinematics.jacobian(robot, X)
    for ns in (True, False):
        assert max_force(J, d, TAU, ns) == pytest.approx(max_force_lp(J, d, TAU, ns), rel=1e-8)
    assert max_force(J, d, TAU, True) >= max_force(J, d, TAU, False) * (1 - 1e-12)


@given(poses(), directions)
def test_isotropic_force_is_the_inscribed_radius(robot, X, d):
    J = kinematics.jacobian(robot, X)
    for ns in (True, False):
        assert isotropic_force(J, TAU, ns) <= max_force(J, d, TAU, ns) * (1 + 1e-12)
    P = force_polytope(J, TAU)
    k = int(np.argmin(P.offsets))  # attained along the nearest facet's normal
    assert max_force(J, P.normals[k], TAU) == pytest.approx(P.offsets[k], rel=1e-10)
    H = pinv_matrix(J)
    i = int(np.argmax(np.linalg.norm(H, axis=1)))
    assert max_force(J, H[i], TAU, False) == pytest.approx(isotropic_force(J, TAU, False), rel=1e-10)


def test_polytope_vertices_and_facets_agree(robot):
    J = kinematics.jacobian(robot, np.array([0.1, -0.2, -0.6]))
    P = force_polytope(J, TAU)
    assert P.vertices.shape[1] == 3 and len(P.vertices) == 14  # zonotope of 4 generic vectors
    slack = P.normals @ P.vertices.T - P.offsets[:, None]
    assert np.all(slack <= 1e-9 * TAU)
    assert np.allclose(slack.max(axis=1), 0.0, atol=1e-9 * TAU)


@given(poses(), directions)
def test_three_motors_capability_is_the_unique_distributions(robot, X, d):
    for J in (kinematics.jacobian(robot, X)[:3], arm_set("delta3").motor_jacobian(X)):
        unique = TAU / np.max(np.abs(np.linalg.solve(J.T, d / np.linalg.norm(d))))
        assert max_force(J, d, TAU, True) == pytest.approx(unique, rel=1e-10)
        assert max_force(J, d, TAU, False) == pytest.approx(unique, rel=1e-10)
        assert max_force_lp(J, d, TAU, True) == pytest.approx(unique, rel=1e-8)
        assert isotropic_force(J, TAU, True) == pytest.approx(isotropic_force(J, TAU, False), rel=1e-10)


def test_arm_set_reproduces_the_robot(robot):
    X = np.array([0.05, -0.1, -0.57])
    a = arm_set("par4")
    np.testing.assert_allclose(a.jacobian(X), kinematics.jacobian(robot, X), rtol=1e-14)
    assert a.M_tot == robot.M_tot and a.I_tot == robot.I_tot
    assert arm_set("par4-minus-one").motor_jacobian(X).shape == (3, 3)
    assert arm_set("delta3").M_tot == pytest.approx(robot.m_tp + 1.5 * robot.m_f)
    with pytest.raises(ConfigError, match="preset"):
        resolve_robot("nonesuch")
    with pytest.raises(ConfigError, match="at least 3 motors"):
        ArmSet(passive=(0, 1))


def test_gain_and_one_motor_removed_at_the_centre():
    X = np.array([0.0, 0.0, -0.58])
    four = capability(arm_set("par4"), X)
    minus = capability(arm_set("par4-minus-one"), X)
    assert four["isotropic_gain"] > 0.1
    assert minus["isotropic_force"] == pytest.approx(0.5 * four["isotropic_force"], rel=1e-9)
    g = direction_gain(arm_set().motor_jacobian(X), TAU, 100)
    assert 0 <= g["min"] <= g["mean"] <= g["max"]


def test_workspace_map_and_cli(tmp_path, capsys):
    m = workspace_map(arm_set(), z=-0.58, extent=0.3, n=5)
    assert m["isotropic_force"].shape == (5, 5)
    assert np.all(m["gain"][np.isfinite(m["gain"])] > 0)
    assert main(["workspace", "--grid", "7", "--out", str(tmp_path), "--json", "--robot", "delta3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_motors"] == 3 and abs(out["gain"]["max"]) < 1e-9
    assert (tmp_path / "workspace.png").exists() and (tmp_path / "workspace.npz").exists()
    assert main(["capability", "--pose", "0.1,0,-0.6", "--direction=-1,0,0", "--json", "--directions", "20"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["max_force"] >= out["max_force_pinv"]


@pytest.mark.parametrize("modname", ["par4.control.distribution", "par4.analysis.arms", "par4.analysis.capability",
                                     "par4.analysis.cycle", "par4.analysis.study", "par4.analysis.cli"])
def test_public_names_have_docstrings(modname):
    import importlib
    import inspect

    mod = importlib.import_module(modname)
    assert mod.__doc__
    for name in mod.__all__:
        obj = getattr(mod, name)
        if inspect.isfunction(obj) or inspect.isclass(obj) or hasattr(obj, "py_func"):
            assert (getattr(obj, "__doc__", None) or "").strip(), f"{modname}.{name}"
