import math

import pytest

from par4.errors import ConfigError
from par4.model.robot import Robot


def test_defaults_are_table_1():
    r = Robot()
    assert (r.R_b, r.R_tp, r.l_A, r.l_B) == (0.35, 0.1, 0.35, 0.8)
    assert (r.m_tp, r.I_act, r.I_arm, r.m_f, r.tau_max) == (0.6, 0.003, 0.071, 0.3, 90.0)
    assert r.alpha == pytest.approx((0, math.pi / 2, math.pi, 3 * math.pi / 2))


def test_toml_round_trip(tmp_path):
    r = Robot(l_B=0.9, m_tp=1.1)
    p = tmp_path / "robot.toml"
    r.save(p)
    assert Robot.load(p) == r


def test_frozen_and_replace():
    r = Robot()
    with pytest.raises(AttributeError):
        r.l_A = 1.0
    assert r.replace(l_A=0.4).l_A == 0.4


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"l_A": 0.0}, r"robot.l_A = 0.0: expected a value > 0"),
        ({"m_tp": -1.0}, r"robot.m_tp = -1.0: expected a value > 0"),
        ({"m_f": -0.1}, r"robot.m_f = -0.1: expected a value >= 0"),
        ({"R_b": math.nan}, r"robot.R_b = nan: expected a finite number"),
        ({"tau_max": math.inf}, r"robot.tau_max = inf: expected a finite number"),
        ({"R_tp": 0.4}, r"robot.R_tp = 0.4: expected a value < R_b = 0.35"),
        ({"l_B": 0.05, "l_A": 0.1}, r"robot.l_B = 0.05: the forearm is too short"),
        ({"alpha": (0, 1)}, r"robot.alpha = \(0, 1\): expected 3 or more finite motor-axis angles"),
        ({"l_B": "long"}, r"robot.l_B = 'long': expected a number"),
    ],
)
def test_bad_values_are_refused(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        Robot(**kwargs)


def test_unknown_key_in_file(tmp_path):
    p = tmp_path / "r.toml"
    p.write_text("[robot]\nl_A = 0.35\nlength = 3\n")
    with pytest.raises(ConfigError, match=r"robot.length: unknown key; accepted keys are"):
        Robot.load(p)


def test_bad_value_in_file(tmp_path):
    p = tmp_path / "r.toml"
    p.write_text("[robot]\nl_A = -0.35\n")
    with pytest.raises(ConfigError, match=r"robot.l_A = -0.35"):
        Robot.load(p)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        Robot.load(tmp_path / "nope.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[robot\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        Robot.load(p)
