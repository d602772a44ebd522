"""What a user new to par4 trips on: missing extras, files that say what they hold, units, figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from par4.cli import main

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"


def _run_hidden(hidden, argv, cwd):
    """``par4 ARGV`` in a subprocess where the modules ``hidden`` cannot be imported."""
    code = (
        "import sys\n"
        f"for m in {list(hidden)!r}: sys.modules[m] = None\n"
        "from par4.cli import main\n"
        f"sys.exit(main({list(argv)!r}))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, env=env, timeout=120)


@pytest.mark.parametrize(
    "hidden, argv",
    [
        (["dask"], ["study", "run", str(ROOT / "examples/studies/ensemble.toml"), "--out", "e"]),
        (["optuna"], ["study", "run", str(ROOT / "examples/studies/tune.toml"), "--out", "e"]),
        (["pandas"], ["study", "report", "e"]),
        (["dask"], ["study", "reproduce", "--out", "e", "--samples", "2"]),
        (["dask", "distributed"], ["reproduce", "--study", "--samples", "5", "--out", "e"]),
    ],
)
def test_a_missing_extra_is_one_line_naming_it_before_any_work(tmp_path, hidden, argv):
    p = _run_hidden(hidden, argv, tmp_path)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr  # no traceback
    assert "pip install 'par4[studies]'" in lines[0] and hidden[0] in lines[0]
    assert not (tmp_path / "e").exists()  # nothing started, nothing written


def test_the_library_names_the_extra_too(tmp_path):
    code = (
        "import sys\nsys.modules['pyarrow'] = None\nimport par4.studies\n"
        "try:\n    par4.studies.load('x')\nexcept RuntimeError as e:\n    print(e)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert "pip install 'par4[studies]'" in p.stdout and "pyarrow" in p.stdout


# ---- --gains PRESET: compare and batch apply it to the controllers asked for -------------------


def test_compare_applies_a_preset_to_the_controllers_named(tmp_path, capsys):
    from dataclasses import asdict

    from par4.control.controllers import NonlinearGains

    assert (
        main(
            [
                "compare",
                "--gains",
                "paper-literal",
                "--controllers",
                "anpd",
                "--duration",
                "0.02",
                "--out",
                str(tmp_path / "c"),
            ]
        )
        == 0
    )
    ctrl = json.loads((tmp_path / "c/anpd/config.json").read_text())["controller"]
    lit = asdict(NonlinearGains.paper_literal())
    assert ctrl["delta1"] == list(lit["delta1"]) and ctrl["delta2"] == list(lit["delta2"])
    capsys.readouterr()
    assert main(["compare", "--gains", "paper-literal", "--controllers", "anpd,apd", "--duration", "0.02"]) == 2
    err = capsys.readouterr().err
    assert "--gains 'paper-literal'" in err and "apd" in err


def test_batch_applies_a_preset_to_its_controller_axis(capsys):
    assert (
        main(["batch", "--gains", "paper-literal", "--grid", "controller=apd,anpd", "--duration", "0.02", "--json"])
        == 2
    )
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["status"] for r in rows] == ["refused", "completed"]
    assert "preset" in rows[0]["message"]


# ---- a tuning study's files say what they hold -----------------------------------------------

TINY_TUNE = """
[study]
kind = "tune"
seed = 1
controllers = ["apd"]

[scenario.simulation]
duration = 0.01
start = [-0.15, 0.0, -0.53]

[distributions."simulation.start[0]"]
dist = "uniform"
low = -0.001
high = 0.001
mode = "offset"

[tune]
sampler = "random"
trials = 2
batch = 2
ensemble = 1
evaluate = 50

[tune.constraints]
max_peak_torque = 1.0

[tune.space.apd]
kp = { low = 1e5, high = 1e6, log = true }
"""


@pytest.mark.slow
def test_a_tuned_gains_file_runs_its_controller_and_says_it_is_infeasible(tmp_path, capsys, monkeypatch):
    import par4.studies

    monkeypatch.chdir(tmp_path)
    Path("tiny.toml").write_text(TINY_TUNE)
    assert main(["study", "run", "tiny.toml", "--out", "o", "--evaluate", "1", "--workers", "1", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning: apd: no trial met the constraints" in err  # said even with --quiet
    best = Path("o/best/apd.toml").read_text()
    assert "INFEASIBLE" in best
    kp = json.loads(Path("o/best/best.json").read_text())["apd"]["params"]["kp"]
    # the file alone runs the tuned controller (it used to run ANPD with its default gains)
    assert main(["simulate", "--config", "o/best/apd.toml", "--json"]) == 0
    cfg = json.loads(capsys.readouterr().out)["config"]["controller"]
    assert cfg["name"] == "apd" and cfg["kp"] == [kp] * 3
    rows = par4.studies.load("o")
    assert (rows["phase"] == "evaluate").sum() == 1  # --evaluate 1 replaced the spec's 50 samples
    assert main(["study", "run", str(ROOT / "examples/studies/ensemble.toml"), "--out", "e", "--evaluate", "1"]) == 2
    assert "only a tuning study" in capsys.readouterr().err and not Path("e").exists()
