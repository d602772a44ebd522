"""A Scenario's parts are of their kind when it is built: a ConfigError in words, not an AttributeError in the run."""

import re
from dataclasses import field
from typing import ClassVar

import pytest

from par4.control import APD, Controller, LinearGains, make_controller
from par4.errors import ConfigError
from par4.model.robot import load_robot
from par4.plants.mujoco import MujocoOptions
from par4.simulation import Scenario, Settings, simulate
from par4.trajectories import make_trajectory


@pytest.mark.parametrize(
    "changes, message",
    [
        (
            {"controller": "apd"},
            r"^Scenario\.controller = 'apd': expected a controller instance, such as "
            r"par4\.control\.make_controller\('apd'\)$",
        ),
        (
            {"controller": None},
            r"^Scenario\.controller = None: expected a controller instance, such as .*make_controller",
        ),
        ({"controller": APD}, r"^Scenario\.controller = <class .*APD'>: expected an instance, not the class: APD\(\)"),
        ({"controller": Controller()}, r"^Scenario\.controller = Controller\(.*\): expected a controller with a law"),
        (
            {"robot": "par4"},
            r"^Scenario\.robot = 'par4': expected a par4\.model\.robot\.Robot, such as .*load_robot\('par4'\)",
        ),
        ({"robot": None}, r"^Scenario\.robot = None: expected a par4\.model\.robot\.Robot"),
        ({"robot": {"m_tp": 0.8}}, r"^Scenario\.robot = \{'m_tp': 0\.8\}: expected .*Robot\.from_dict"),
        (
            {"trajectory": "sinusoid"},
            r"^Scenario\.trajectory = 'sinusoid': expected a trajectory, an object with evaluate\(t\) -> \(X, V, A\), "
            r"such as par4\.trajectories\.make_trajectory\('sinusoid'\)$",
        ),
        ({"trajectory": None}, r"^Scenario\.trajectory = None: expected a trajectory"),
        (
            {"trajectory": type(make_trajectory("sinusoid"))},
            r"^Scenario\.trajectory = <class .*: expected a trajectory",
        ),
        (
            {"settings": {"duration": 0.01}},
            r"^Scenario\.settings = \{'duration': 0\.01\}: expected a par4\.simulation\.Settings",
        ),
        ({"settings": None}, r"^Scenario\.settings = None: expected a par4\.simulation\.Settings"),
        ({"mujoco": {"gravity": 9.8}}, r"^Scenario\.mujoco = \{'gravity': 9\.8\}: expected .*MujocoOptions"),
        ({"mujoco": None}, r"^Scenario\.mujoco = None: expected a par4\.plants\.mujoco\.MujocoOptions"),
    ],
    ids=lambda v: repr(v)[:40] if isinstance(v, dict) else "",
)
def test_a_part_of_the_wrong_type_is_refused_when_the_scenario_is_built(changes, message):
    with pytest.raises(ConfigError, match=message):
        Scenario(**changes)
    with pytest.raises(ConfigError, match=message):  # and when a part is replaced
        Scenario().replace(**changes)


def test_simulate_of_a_controller_name_says_what_to_give():
    with pytest.raises(ConfigError, match=r"make_controller\('apd'\)"):
        simulate(Scenario(controller="apd"), duration=0.001)


def test_a_users_controller_instance_is_a_controller_and_its_class_is_not():
    class MyPD(Controller):
        gains: LinearGains = field(default_factory=LinearGains)
        name: ClassVar[str] = "my_pd_types"
        law: ClassVar = APD.laws()[0]

    class MyAPD(APD):  # a subclass of a built-in, its law inherited
        name: ClassVar[str] = "my_apd_types"

    for cls in (MyPD, MyAPD):
        sc = Scenario(controller=cls())
        assert sc.controller == cls() and sc.to_dict()["controller"]["name"].endswith(cls.__qualname__)
        with pytest.raises(
            ConfigError, match="expected an instance, not the class: " + re.escape(cls.__qualname__ + "()")
        ):
            Scenario(controller=cls)
    # the parts of every kind par4 makes are accepted as they were
    sc = Scenario(
        robot=load_robot("par4"),
        trajectory=make_trajectory("sinusoid"),
        controller=make_controller("nanpd"),
        settings=Settings(duration=0.01),
        mujoco=MujocoOptions(),
    )
    assert sc.settings.duration == 0.01
