"""Every public name is documented, and documented parameters exist."""

import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import pytest

MODULES = ["par4.model.robot", "par4.model.kinematics", "par4.model.dynamics", "par4.control", "par4.trajectories", "par4.simulation.scenario",
           "par4.simulation.loop", "par4.simulation.kernels", "par4.simulation.results", "par4.simulation.engine", "par4.studies.batch", "par4.plants.mujoco", "par4.plants.base", "par4.plants.model", "par4.model.terms", "par4.control.laws", "par4.control.saturation", "par4.control.controllers", "par4.paper.validation",
           "par4.viz.render", "par4.paper.reproduce", "par4.errors"]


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


def test_the_readme_library_example_runs_as_written(tmp_path, monkeypatch, capsys):
    import re

    import matplotlib

    matplotlib.use("Agg")
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    (block,) = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    monkeypatch.chdir(tmp_path)  # it saves run/
    exec(compile(block, "README.md", "exec"), {})  # noqa: S102 - the README's own example
    out = capsys.readouterr().out.split("\n")
    assert out[0].startswith("completed ") and out[1].startswith("completed ")
    assert 0 < float(out[1].split()[1]) < 1e-3  # an RMSE in metres, not a raw accumulator
    assert (tmp_path / "run" / "scenario.toml").exists()


@pytest.mark.skipif(sys.version_info[:2] != (3, 11), reason="argparse's layout differs between Python versions")
def test_the_command_reference_is_what_the_parser_prints():
    # docs/cli.md is generated from the parser: every option of every command is in it
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, str(root / "tools" / "cli_reference.py"), "--check"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
