"""Every public name is documented, and documented parameters exist."""

import importlib
import inspect

import pytest

MODULES = ["par4.model.robot", "par4.model.kinematics", "par4.model.dynamics", "par4.control", "par4.trajectories", "par4.simulation.scenario",
           "par4.simulation.loop", "par4.simulation.kernels", "par4.simulation.results", "par4.simulation.engine", "par4.studies.batch", "par4.plants.mujoco", "par4.plants.base", "par4.plants.model", "par4.model.terms", "par4.control.laws", "par4.control.saturation", "par4.control.controllers", "par4.studies.validation",
           "par4.viz.render", "par4.studies.reproduce", "par4.errors"]


@pytest.mark.parametrize("modname", MODULES)
def test_public_names_have_docstrings(modname):
    mod = importlib.import_module(modname)
    assert mod.__doc__, modname
    for name in getattr(mod, "__all__", []):
        obj = getattr(mod, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            assert obj.__doc__ and obj.__doc__.strip(), f"{modname}.{name} has no docstring"


@pytest.mark.parametrize("cls", ["par4.model.robot.Robot", "par4.simulation.scenario.Settings", "par4.plants.mujoco.MujocoOptions",
                                 "par4.control.LinearGains", "par4.control.NonlinearGains"])
def test_every_field_is_documented(cls):
    from dataclasses import fields

    mod, _, name = cls.rpartition(".")
    c = getattr(importlib.import_module(mod), name)
    for f in fields(c):
        assert f.name in c.__doc__, f"{cls}.{f.name} is not in the docstring"
