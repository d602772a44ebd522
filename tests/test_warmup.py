"""par4 warmup: each kernel asked for is compiled (or loaded) once, with its progress; bad names refused."""

import pytest

from par4.cli import main
from par4.errors import ConfigError
from par4.simulation.warmup import KERNELS, warmup_steps


def test_warmup_prepares_each_kernel_with_a_progress_line(capsys):
    assert main(["warmup", "--controllers", "napd", "--kernels", "single,lockstep"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("[1/2] napd (single)") and out[1].startswith("[2/2] napd (lockstep)")
    assert out[-1].startswith("2 kernels ready in")


def test_warmup_quiet_prints_nothing(capsys):
    assert main(["warmup", "--controllers", "napd", "--kernels", "single", "--quiet"]) == 0
    assert capsys.readouterr().out == ""


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--controllers", "nope"], "controller 'nope': choose from apd"),
        (["--kernels", "gpu"], "kernel 'gpu': choose from single, lockstep, mujoco"),
    ],
)
def test_warmup_refuses_unknown_names(argv, message, capsys):
    assert main(["warmup", *argv]) == 2
    assert message in capsys.readouterr().err


def test_the_default_steps_cover_every_controller_and_kernel():
    from par4.control import CONTROLLERS

    steps = warmup_steps()
    assert {(s.controller, s.kernel) for s in steps} == {(c, k) for c in CONTROLLERS for k in KERNELS}
    with pytest.raises(ConfigError):
        warmup_steps(["apd"], ["single", "bogus"])
