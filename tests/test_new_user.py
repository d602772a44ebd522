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
    assert main(["study", "report", "o", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["units"]["rmse"] == "m"
    assert main(["study", "report", "o"]) == 0
    assert "rmse [m] (completed runs)" in capsys.readouterr().out
    # par4 report and par4 plot of a study directory
    assert main(["report", "o", "-o", "o.html"]) == 0
    page = Path("o.html").read_text()
    assert "<title>par4 study: &#x27;study&#x27;, 1 run</title>" in page and 'id="convergence"' in page
    assert main(["plot", "o", "--format", "svg"]) == 0
    assert sorted(p.name for p in Path("o/plots").iterdir()) == ["convergence.svg", "distributions.svg"]
    assert Path("o/plots/convergence.svg").read_text().lstrip().startswith("<?xml")
    capsys.readouterr()
    assert main(["study", "run", str(ROOT / "examples/studies/ensemble.toml"), "--out", "e", "--evaluate", "1"]) == 2
    assert "only a tuning study" in capsys.readouterr().err and not Path("e").exists()


# ---- units: one table, in every file, JSON output and table ----------------------------------


def test_every_series_and_metric_has_a_unit():
    from dataclasses import fields

    from par4.simulation.results import Metrics, SimulationResult
    from par4.studies.batch import METRIC_COLUMNS
    from par4.units import label, strip_unit, unit

    for name in [*SimulationResult.SERIES, "constraint_violation", *(f.name for f in fields(Metrics)), *METRIC_COLUMNS]:
        assert unit(name) is not None, name
    assert unit("X_ref_z") == "m" and unit("tau_cmd_4") == "N m" and unit("rms_torque_3") == "N m"
    assert unit("controller") is None and label("controller") == "controller"
    for name in ("X_x", "tau_12", "iae_y", "saturated_fraction"):
        assert strip_unit(label(name)) == (name, unit(name))


def test_a_saved_run_says_the_unit_of_each_column_and_metric(tmp_path, capsys):
    import numpy as np

    from par4.simulation.results import SimulationResult
    from par4.units import UNITS, strip_unit

    d = tmp_path / "run"
    assert main(["simulate", "--controller", "apd", "--duration", "0.01", "--out", str(d), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    header = (d / "timeseries.csv").read_text().splitlines()[0].split(",")
    names = [strip_unit(h) for h in header]
    assert all(u is not None for _, u in names), header
    assert dict(names)["t"] == "s" and dict(names)["qd_2"] == "rad/s" and dict(names)["lyapunov"] == "J"
    res = SimulationResult.load(d)  # the npz reads back as before
    rows = np.loadtxt(d / "timeseries.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(rows[:, [n for n, _ in names].index("tau_3")], res.tau[:, 2])
    m = json.loads((d / "metrics.json").read_text())
    assert set(m["metrics"]) <= set(m["units"]) and m["units"]["rmse"] == "m" and m["units"]["iae"] == "m s"
    assert m["units"]["final_time"] == "s" and printed["units"] == m["units"]
    assert all(UNITS[k] == v for k, v in m["units"].items())


def test_compare_batch_and_capability_json_carry_units(tmp_path, capsys):
    assert main(["compare", "--controllers", "apd,anpd", "--duration", "0.01", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["apd", "anpd"] and out["anpd"]["units"]["peak_torque"] == "N m"
    assert (
        main(["batch", "--grid", "controller=apd,anpd", "--duration", "0.01", "--json", "--out", str(tmp_path / "b")])
        == 0
    )
    units = json.loads(capsys.readouterr().out)["units"]
    assert units["rmse_x"] == "m" and units["rms_torque_4"] == "N m" and "controller" not in units
    head = (tmp_path / "b/batch.csv").read_text().splitlines()[0].split(",")
    assert "rmse [m]" in head and "controller" in head and "ise_z [m^2 s]" in head
    assert json.loads((tmp_path / "b/batch.json").read_text())["units"] == units
    assert main(["batch", "--grid", "controller=apd,anpd", "--duration", "0.01"]) == 0
    assert "RMSE [m]" in capsys.readouterr().out
    assert main(["capability", "--json"]) == 0
    units = json.loads(capsys.readouterr().out)["units"]
    assert units["isotropic_force"] == "N" and units["tau_max"] == "N m"


def test_docs_units_lists_the_table_of_the_code():
    import re

    from par4.units import UNITS

    text = (ROOT / "docs/units.md").read_text()
    rows = dict(re.findall(r"^\| `([^`]+)` \| ([^|]+?) \|$", text, flags=re.M))
    assert rows == UNITS


# ---- the HTML report's torque panel on a saturated run ---------------------------------------


def test_the_torque_panel_shows_the_applied_torque_of_a_saturated_run():
    import numpy as np

    from par4.control import make_controller
    from par4.report.figures import fig_torques
    from par4.simulation import Scenario, simulate

    r = simulate(Scenario(controller=make_controller("anpd")), duration=0.02, start=(-0.145, 0, -0.53))
    assert np.max(np.abs(r.tau_cmd)) > 10 * 90  # commanded far beyond the 90 N m limit
    fig = fig_torques({"anpd": r})
    lo, hi = fig.layout.yaxis.range
    assert hi == pytest.approx(1.1 * max(90.0, np.max(np.abs(r.tau)))) and lo == -hi
    assert all(fig.layout[f"yaxis{k}"].range[1] == hi for k in ("", "2", "3", "4"))
    assert "clipped" in fig.layout.title.text and f"{np.max(np.abs(r.tau_cmd)):.4g}" in fig.layout.title.text
    calm = simulate(Scenario(controller=make_controller("apd")), duration=0.02)  # on the reference: no saturation
    assert "clipped" not in fig_torques({"apd": calm}).layout.title.text


# ---- reports and figures of comparisons, batches and studies ----------------------------------


def test_a_batch_report_is_titled_a_batch_and_an_interrupted_one_says_so(tmp_path, capsys):
    b = tmp_path / "b"
    assert main(["batch", "--grid", "controller=apd,anpd", "--duration", "0.01", "--out", str(b)]) == 0
    assert main(["report", str(b), "-o", str(tmp_path / "b.html")]) == 0
    page = (tmp_path / "b.html").read_text()
    assert "<title>par4 batch: 2 runs</title>" in page and "INCOMPLETE: this batch" not in page
    assert '<div class="scroll"><table>' in page and "td{white-space:nowrap}" in page  # wide tables scroll
    assert "<th>rmse [m]</th>" in page
    # what an interrupted batch leaves: batch.json with complete = false and the planned number of runs
    data = json.loads((b / "batch.json").read_text())
    data.update(complete=False, runs=6)
    (b / "batch.json").write_text(json.dumps(data))
    assert main(["report", str(b), "-o", str(tmp_path / "i.html")]) == 0
    page = (tmp_path / "i.html").read_text()
    assert "(incomplete)</title>" in page and "INCOMPLETE: this batch was interrupted; 2 of 6 runs" in page
    assert "--resume" in page


def test_plot_overlays_a_comparison_and_draws_a_batch(tmp_path, capsys):
    import matplotlib.image as mpimg

    c = tmp_path / "c"
    assert main(["compare", "--controllers", "apd,anpd", "--duration", "0.02", "--out", str(c)]) == 0
    assert main(["plot", str(c)]) == 0
    names = sorted(p.name for p in (c / "plots").iterdir())
    assert names == sorted(f"comparison_{k}.png" for k in ("path", "errors_log", "torques", "lyapunov"))
    img = mpimg.imread(c / "plots/comparison_path.png")
    assert img.shape[0] > 300 and img[..., :3].std() > 0.05  # a drawn figure, not a blank page
    assert main(["plot", str(c), "--format", "pdf", "--out", str(tmp_path / "pdf")]) == 0
    assert (tmp_path / "pdf/comparison_torques.pdf").read_bytes().startswith(b"%PDF")
    b = tmp_path / "b"
    grid = ["--grid", "controller=apd,anpd", "--grid", "simulation.start=-0.15,0,-0.53;-0.148,0,-0.53"]
    assert main(["batch", *grid, "--duration", "0.02", "--out", str(b)]) == 0
    assert main(["plot", str(b)]) == 0
    assert sorted(p.name for p in (b / "plots").iterdir()) == ["distributions.png", "paired.png"]
    with pytest.raises(SystemExit):  # argparse names the formats it accepts
        main(["plot", str(b), "--format", "eps"])
    assert "invalid choice: 'eps'" in capsys.readouterr().err


def test_the_overlay_draws_every_run_and_the_reference():
    import numpy as np

    from par4.control import make_controller
    from par4.simulation import Scenario, simulate
    from par4.simulation.plots import plot_overlay

    runs = {c: simulate(Scenario(controller=make_controller(c)), duration=0.01) for c in ("apd", "ctc")}
    fig = plot_overlay(runs, "path")
    ax = fig.axes[0]
    labels = [ln.get_label() for ln in ax.lines]
    assert labels == ["apd", "ctc", "reference"]
    np.testing.assert_array_equal(ax.lines[1].get_ydata(), runs["ctc"].X[:, 0])
    np.testing.assert_array_equal(ax.lines[2].get_ydata(), runs["apd"].X_ref[:, 0])
    with pytest.raises(ValueError, match="expected one of path"):
        plot_overlay(runs, "pie")


# ---- the smaller inconsistencies -----------------------------------------------------------


def test_direction_takes_a_negative_vector_as_start_does(capsys):
    assert main(["capability", "--direction", "-1,0,0", "--json"]) == 0
    a = json.loads(capsys.readouterr().out)
    assert main(["capability", "--direction=-1,0,0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["max_force"] == a["max_force"]


@pytest.mark.parametrize("dist", ["minmax", "saturation_aware", "preload"])
def test_a_distribution_on_a_three_arm_robot_is_refused(dist, capsys):
    assert main(["simulate", "--robot", "delta3", "--distribution", dist, "--duration", "0.01"]) == 2
    err = capsys.readouterr().err
    assert f"--distribution {dist!r}: has no effect on a 3-motor robot" in err
    assert main(["simulate", "--robot", "delta3", "--distribution", "pinv", "--duration", "0.01"]) == 0


@pytest.mark.parametrize(
    "argv",
    [["simulate", "--out", ""], ["compare", "--out", " "], ["workspace", "--out", ""], ["plot", ".", "--out", ""]],
)
def test_an_empty_out_is_refused(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and "argument --out" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("cmd, subs", [("config", "show"), ("study", "run | report | reproduce")])
def test_a_command_without_its_sub_command_names_them(cmd, subs, capsys):
    assert main([cmd]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"par4 {cmd}: error: choose a command: {subs} (par4 {cmd} COMMAND --help says more)"


def test_every_option_has_help_text():
    import argparse

    from par4.cli import build_parser

    def walk(p, words=()):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    yield from walk(sub, (*words, name))
            elif a.option_strings and a.dest != "help":
                yield " ".join(words), a

    missing = [f"par4 {w} {a.option_strings[0]}" for w, a in walk(build_parser()) if not a.help]
    assert missing == []


def test_the_cli_reference_keeps_the_batch_epilog_as_written():
    text = (ROOT / "docs/cli.md").read_text()
    assert "\n  --grid controller=apd,anpd                 scalars: comma-separated\n" in text
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    p = subprocess.run(
        [sys.executable, str(ROOT / "tools/cli_reference.py"), "--check"], env=env, capture_output=True, text=True
    )
    assert p.returncode == 0, p.stderr


def test_compare_names_a_users_controller_as_json_does_and_says_what_it_saved(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)  # examples.custom_controller imports from the repository root
    monkeypatch.syspath_prepend(str(ROOT))
    ctrl = "examples.custom_controller:SlidingPD"
    out = tmp_path / "c"
    assert main(["compare", "--controllers", f"apd,{ctrl}", "--duration", "0.01", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2].split()[0] == ctrl
    assert lines[-1] == f"saved to {out}/: one run directory per controller (apd/, sliding_pd/); par4 report {out}"
    assert sorted(p.name for p in out.iterdir()) == ["apd", "sliding_pd"]


def test_run_metrics_reads_the_motor_count_from_the_run():
    import numpy as np

    from par4.simulation import Scenario
    from par4.simulation.engine import RunOutput, run_metrics
    from par4.simulation.ensemble import run_ensemble
    from par4.simulation.loop import N_METRICS

    runs = run_ensemble([Scenario().replace(start=(-0.15 + 1e-9 * i, 0, -0.53)) for i in range(2)])
    assert run_metrics(runs[0]) == run_metrics(runs[0], 4)
    for n in (3, 4, 6):  # a run of fewer than two samples: the empty metrics have one entry per motor
        r = RunOutput(None, 1, "diverged", "", np.zeros(N_METRICS + 2 * n), {})
        assert len(run_metrics(r).peak_torque_motor) == n


def test_the_readme_library_snippet_runs_twice(tmp_path, monkeypatch, capsys):
    import re

    import matplotlib

    matplotlib.use("Agg")
    (block,) = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    monkeypatch.chdir(tmp_path)
    for _ in range(2):
        exec(compile(block, "README.md", "exec"), {})  # noqa: S102 - the README's own example
    assert (tmp_path / "run" / "scenario.toml").exists()


def test_the_readme_lists_every_doc():
    text = (ROOT / "README.md").read_text()
    for doc in sorted((ROOT / "docs").glob("*.md")):
        assert f"`docs/{doc.name}`" in text, doc.name
    assert "par4 study reproduce" in text and "pip install '.[studies]'" in text and "Python 3.11" in text


# ---- the tutorial runs as written ------------------------------------------------------------


@pytest.mark.slow
def test_the_tutorial_runs_and_its_page_is_the_script(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(SRC), "PAR4_TUTORIAL_OUT": str(tmp_path / "out"), "MPLBACKEND": "Agg"}
    p = subprocess.run(
        [sys.executable, str(ROOT / "tools/tutorial_md.py"), "--check"], env=env, capture_output=True, text=True
    )
    assert p.returncode == 0, p.stderr  # docs/tutorial.md is the script's text
    p = subprocess.run(
        [sys.executable, str(ROOT / "examples/tutorial/tutorial.py")],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    out = tmp_path / "out"
    for f in (
        "apd/timeseries.csv",
        "path.png",
        "tune/best/apd.toml",
        "comparison.html",
        "study.html",
        "tune/plots/convergence.svg",
    ):
        assert (out / f).is_file(), f
    assert "tuned APD, RMSE on the model" in p.stdout and "(completed)" in p.stdout
