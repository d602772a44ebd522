"""Nothing lost, nothing silent: atomic outputs, the memory budget, options with no effect, batch honesty,
one computation of the metrics, configurations that re-run, and the examples."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from par4.cli import main
from par4.errors import ConfigError
from par4.io import OutputError, atomic_directory, dumps, output_lock
from par4.plants.mujoco import MujocoOptions
from par4.simulation import simulate
from par4.simulation.budget import check_budget, estimate_bytes
from par4.simulation.results import Metrics, SimulationResult, compute_metrics
from par4.simulation.scenario import Scenario, Settings, load_scenario_file
from par4.studies.batch import grid, run_batch

ROOT = Path(__file__).resolve().parents[1]


def _par4(*args):
    return [sys.executable, "-c", "import sys; from par4.cli import main; sys.exit(main())", *args]


def _strict(text):
    def bad(c):
        raise AssertionError(f"not strict JSON: {c}")

    return json.loads(text, parse_constant=bad)


# ---- atomic outputs ---------------------------------------------------------


def test_concurrent_writers_one_wins_and_nothing_is_mixed(tmp_path):
    out = tmp_path / "same"
    procs = [subprocess.Popen(_par4("simulate", "--controller", c, "--duration", "0.3", "--out", str(out)),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for c in ("apd", "anpd", "nanpd", "ctc")]
    results = [(p.wait(timeout=120), p.stderr.read()) for p in procs]
    ok = [i for i, (rc, _) in enumerate(results) if rc == 0]
    assert len(ok) == 1, results
    for rc, err in results:
        if rc != 0:
            assert rc == 2 and ("another par4 process" in err or "not empty" in err) and "Traceback" not in err
    name = ("apd", "anpd", "nanpd", "ctc")[ok[0]]
    metrics = _strict((out / "metrics.json").read_text())
    config = _strict((out / "config.json").read_text())
    res = SimulationResult.load(out)
    assert metrics["controller"] == config["controller"]["name"] == res.config["controller"]["name"] == name
    assert len((out / "timeseries.csv").read_text().splitlines()) == 3002  # header + every sample: not truncated
    assert sorted(p.name for p in tmp_path.iterdir()) == ["same"]  # no temporary sibling or lock left


def test_a_held_lock_refuses_a_second_writer(tmp_path):
    out = tmp_path / "run"
    with output_lock(out):
        r = subprocess.run(_par4("simulate", "--controller", "apd", "--duration", "0.01", "--out", str(out),
                                 "--overwrite"), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "another par4 process is writing" in r.stderr
    assert not out.exists()


def test_failed_write_leaves_nothing_and_overwrite_replaces(tmp_path):
    out = tmp_path / "d"
    with pytest.raises(RuntimeError):
        with atomic_directory(out) as tmp:
            (tmp / "half.csv").write_text("1,2")
            raise RuntimeError("disk full")
    assert list(tmp_path.iterdir()) == []
    res = simulate(duration=0.01)
    res.save(out)
    with pytest.raises(OutputError, match="not empty.*--overwrite"):
        res.save(out)
    (out / "stale.txt").write_text("old")
    res.save(out, overwrite=True)
    assert not (out / "stale.txt").exists() and (out / "scenario.toml").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not a directory"):
        res.save(tmp_path / "file", overwrite=True)


def test_strict_json_everywhere(capsys):
    assert dumps({"a": [math.nan, math.inf, -math.inf, np.float64(1.5)]}) == '{"a": [null, null, null, 1.5]}'
    assert main(["inspect", "--pose", "0,0,-0.9", "--json"]) in (0, 2)
    out = capsys.readouterr().out
    if out:
        _strict(out)


def test_fewer_than_two_samples_give_null_metrics(tmp_path):
    z3, z4 = np.zeros((1, 3)), np.zeros((1, 4))
    one = SimulationResult(t=np.zeros(1), X=z3, V=z3, A=z3, X_ref=z3 + 1, V_ref=z3, A_ref=z3, tau_cmd=z4,
                           tau=z4, q=z4, qd=z4, lyapunov=np.zeros(1), lyapunov_rate=np.zeros(1), status="diverged")
    m = compute_metrics(one, 90.0)
    assert m == Metrics.empty(4) and m.rmse is None and m.iae == (None, None, None)
    one.save(tmp_path / "one")
    assert _strict((tmp_path / "one" / "metrics.json").read_text())["metrics"]["rmse"] is None


# ---- memory budget ------------------------------------------------------------


def test_runs_that_cannot_fit_are_refused_before_they_start():
    with pytest.raises(ConfigError, match=r"would allocate about .*shorten the duration, lengthen dt"):
        Scenario().replace(duration=1e5)  # 1e9 steps
    with pytest.raises(ConfigError, match="simulation.memory_budget = 1000000.0"):
        Scenario().replace(duration=10.0, memory_budget=1e6)
    with pytest.raises(ConfigError, match="expected fewer than 1e15"):
        Settings(duration=1e300, dt=1e-300)
    s = Settings(duration=1.0, plant="mujoco", memory_budget=1e12)
    assert estimate_bytes(s, MujocoOptions(delay=10**9))["delay"] > 1e11
    with pytest.raises(ConfigError, match="reduce mujoco.delay"):
        check_budget(Settings(duration=1.0, plant="mujoco", memory_budget=1e9), MujocoOptions(delay=10**8))
    r = subprocess.run(_par4("simulate", "--controller", "apd", "--duration", "1e5"), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "would allocate" in r.stderr and "Traceback" not in r.stderr


def test_record_every_keeps_the_metrics_of_every_step(tmp_path):
    full = simulate(duration=0.05)
    thin = simulate(duration=0.05, record_every=7)
    none = simulate(duration=0.05, record_every=0)
    assert len(full.t) == 501 and len(thin.t) == 73 and thin.t[-1] == full.t[-1] and len(none.t) == 0
    assert thin.metrics() == full.metrics() == none.metrics()
    assert thin.summary() == full.summary() == none.summary()
    thin.save(tmp_path / "thin")
    back = SimulationResult.load(tmp_path / "thin")
    assert len(back.t) == 73 and back.metrics() == full.metrics()


# ---- options with no effect ----------------------------------------------------


@pytest.mark.parametrize("argv,pattern", [
    (["--mujoco", "gravity=9.81"], "has no effect without --plant mujoco"),
    (["--method", "DOP853", "--control-dt", "1e-3"], "has no effect with --method DOP853"),
    (["--method", "Radau", "--engine", "compiled"], "has no effect with --method Radau"),
    (["--control-dt", "2", "--duration", "1"], "longer than the run"),
    (["--plant", "mujoco", "--mujoco", "delay=100", "--control-dt", "1e-3", "--duration", "0.05"],
     "not shorter than the run"),
])
def test_options_with_no_effect_are_refused(capsys, argv, pattern):
    assert main(["simulate", "--controller", "apd", *argv]) == 2
    assert pattern in capsys.readouterr().err


@pytest.mark.parametrize("plants, refused", [(["model"], True), (["model", "mujoco"], False)])
def test_mujoco_options_in_a_batch_matter_only_where_a_grid_axis_runs_mujoco(tmp_path, capsys, plants, refused):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[simulation]\nduration = 0.002\n[mujoco]\ndelay = 2\n[grid]\n\"simulation.plant\" = {plants!r}\n"
                   .replace("'", '"'))
    argv = ["batch", "--config", str(cfg), "--out", str(tmp_path / "b")]
    if refused:
        assert main(argv) == 2
        assert '[mujoco] options in the scenario file have no effect without plant = "mujoco"' in capsys.readouterr().err
        assert not (tmp_path / "b").exists()
    else:  # refused or not, never for the MuJoCo options
        main(argv)
        assert "no effect" not in capsys.readouterr().err
    plant_axis = "--grid=simulation.plant=" + ",".join(plants)
    assert (main(["batch", "--controller", "apd", "--duration", "0.002", "--mujoco", "delay=2", plant_axis]) == 2) \
        == refused


def test_scenario_file_errors_name_the_key_as_the_file_writes_it():
    from par4.simulation.scenario import parse_scenario

    with pytest.raises(ConfigError, match=r"controller.name = 5: expected a controller's name, a string"):
        parse_scenario({"controller": {"name": 5}})
    path = "examples.custom_controller:SlidingPD"
    with pytest.raises(ConfigError, match=r'controllers."examples.custom_controller:SlidingPD".ks = -1'):
        parse_scenario({"controllers": {path: {"ks": -1}}})


def test_compare_runs_the_controllers_named_once_each(tmp_path, capsys):
    # an empty list is not "all of them", and a controller named twice is not silently run once
    for argv, words in ((["--controllers", ""], "--controllers '': expected controller names"),
                        (["--controllers", "apd,APD"], "named more than once")):
        assert main(["compare", "--duration", "0.001", *argv]) == 2
        assert words in capsys.readouterr().err
    cfg = tmp_path / "c.toml"
    cfg.write_text("[compare]\ncontrollers = []\n")
    assert main(["compare", "--duration", "0.001", "--config", str(cfg)]) == 2
    assert "expected a non-empty list" in capsys.readouterr().err


def test_paths_that_cannot_be_used_are_named(tmp_path, capsys):
    # the operating system's error, in the words of the option that gave the path (no bare "[Errno 17]")
    (tmp_path / "afile").write_text("x")
    cases = [
        (["simulate", "--duration", "0.001", "--out", str(tmp_path / "afile" / "sub")],
         f"--out '{tmp_path / 'afile' / 'sub'}': cannot write there: File exists"),
        (["simulate", "--config", str(tmp_path)], "is a directory; expected a TOML file"),
    ]
    for argv, words in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert words in err and "Errno" not in err and "Traceback" not in err, err
    with pytest.raises(SystemExit) as exit_:  # argparse's refusal, with the option's own words
        main(["workspace", "--z", "abc"])
    assert exit_.value.code == 2
    assert "argument --z: expected a finite number, got 'abc'" in capsys.readouterr().err
    for argv in (["simulate"], ["config", "show"], ["study", "run", "s.toml", "--out", "d"]):
        with pytest.raises(SystemExit):  # an unknown option: the (sub)command's usage, not the top level's
            main([*argv, "--bogus"])
        err = capsys.readouterr().err
        cmd = " ".join(a for a in argv if a not in ("s.toml", "--out", "d"))
        assert f"usage: par4 {cmd}" in err and f"par4 {cmd}: error: unrecognized arguments: --bogus" in err, err


def test_mujoco_table_without_the_mujoco_plant_is_refused(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text("[mujoco]\ngravity = 9.81\n")
    assert main(["simulate", "--config", str(p), "--duration", "0.01"]) == 2
    assert "no effect without plant" in capsys.readouterr().err


def test_a_saved_adaptive_configuration_records_what_was_in_effect():
    cfg = simulate(duration=0.002, method="DOP853", dt=1e-3).config["simulation"]
    assert cfg["control_dt"] == 0.0 and cfg["engine"] == "reference"


# ---- batch honesty -------------------------------------------------------------


def test_batch_exit_status_and_summary(capsys, tmp_path):
    base = ["batch", "--duration", "0.01", "--workers", "1"]
    assert main([*base, "--grid", "controller=apd,anpd"]) == 0
    assert "runs: 2 completed" in capsys.readouterr().out
    assert main([*base, "--grid", "robot.nonsense=1,2"]) == 2
    out = capsys.readouterr().out
    assert "runs: 2 refused" in out
    assert out.count("refused (row 1, 2): ") == 1 and "nonsense" in out.split("refused (row 1, 2): ")[1]  # why, once
    assert main([*base, "--grid", "controller.kp=1e4,-1"]) == 2
    out = capsys.readouterr().out
    assert "1 completed" in out and "1 refused" in out and "refused (row 2): " in out
    cfg = tmp_path / "s.toml"
    cfg.write_text("[simulation]\nmax_speed = 20.0\ncontrol_dt = 1e-3\nsaturation = 'none'\n")
    assert main(["batch", "--config", str(cfg), "--duration", "0.05", "--workers", "1", "--grid",
                 "controller=apd", "--grid", "controller.kd=150,3e4"]) == 1  # one run diverges
    out = capsys.readouterr().out
    assert "1 completed" in out and "1 diverged" in out
    with pytest.raises(SystemExit):
        main(["batch", "--help"])
    h = capsys.readouterr().out
    assert "x,y,z;x,y,z" in h and "exit status" in h and "--resume" in h


def test_one_scenario_one_number_through_every_path(capsys, tmp_path):
    opts = ["--duration", "0.05", "--control-dt", "1e-3", "--saturation", "none"]
    assert main(["simulate", "--controller", "anpd", *opts, "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)["metrics"]
    assert main(["compare", "--controllers", "anpd", *opts, "--json"]) == 0
    cmp_ = json.loads(capsys.readouterr().out)["anpd"]["metrics"]
    rows = []
    for extra in ([], ["--series", "--out", str(tmp_path / "b")]):
        assert main(["batch", *opts, "--grid", "controller=anpd", "--workers", "1", "--json", *extra]) == 0
        rows.append(json.loads(capsys.readouterr().out)["rows"][0])
    api = simulate(Scenario().replace(duration=0.05, control_dt=1e-3, saturation="none")).metrics().to_dict()
    assert sim == cmp_ == api
    for row in rows:
        assert row["rmse"] == sim["rmse"] and row["iae_x"] == sim["iae"][0]
        assert row["rms_torque_3"] == sim["rms_torque_motor"][2] and row["peak_torque"] == sim["peak_torque"]
    keep = run_batch(grid(Scenario().replace(duration=0.05, control_dt=1e-3, saturation="none"),
                          {"controller": ["anpd"]}), workers=1, keep_series=True)
    assert keep.rows[0]["rmse"] == sim["rmse"]


# ---- configurations that re-run ----------------------------------------------------


CASES = [
    ["--controller", "apd"],
    ["--controller", "anpd", "--gains", "paper-literal", "--saturation", "scale"],
    ["--controller", "nanpd", "--trajectory", "circle", "--control-dt", "0"],
    ["--controller", "napd", "--trajectory", "p2p", "--engine", "reference"],
    ["--controller", "ctc", "--trajectory", "pick_and_place", "--start", "-0.15,0,-0.58", "--record-every", "3"],
    ["--controller", "anpd", "--method", "DOP853", "--dt", "1e-3"],
    ["--controller", "apd", "--plant", "mujoco", "--control-dt", "2e-4", "--mujoco", "gravity=9.81",
     "--mujoco", "payload=0.2", "--mujoco", "viscous=0.05", "--mujoco", "coulomb=0.1",
     "--mujoco", "encoder_counts=65536", "--mujoco", "noise_std=1e-6", "--mujoco", "seed=3",
     "--mujoco", "delay=1", "--mujoco", "forearm_inertia=true"],
]


@pytest.mark.parametrize("argv", CASES, ids=lambda a: "-".join(x.strip("-") for x in a[1:4]))
def test_saved_scenario_reproduces_the_run_bit_for_bit(tmp_path, capsys, argv):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["simulate", *argv, "--duration", "0.01", "--out", str(a)]) in (0, 1)
    assert main(["simulate", "--config", str(a / "scenario.toml"), "--out", str(b)]) in (0, 1)
    capsys.readouterr()
    ra, rb = SimulationResult.load(a), SimulationResult.load(b)
    assert ra.config == rb.config
    for k, v in ra.arrays().items():
        np.testing.assert_array_equal(v, rb.arrays()[k], err_msg=k)
    assert (a / "metrics.json").read_bytes() == (b / "metrics.json").read_bytes()
    assert (a / "timeseries.csv").read_bytes() == (b / "timeseries.csv").read_bytes()


def test_config_show_prints_every_default(capsys):
    assert main(["config", "show"]) == 0
    text = capsys.readouterr().out
    import tomllib

    d = tomllib.loads(text)
    assert {"robot", "trajectory", "simulation", "controller", "controllers"} <= set(d)
    assert set(Settings().to_dict()) - {"start", "memory_budget"} <= set(d["simulation"])
    assert d["robot"]["tau_max"] == 90.0 and d["controller"]["name"] == "anpd"


def test_examples_load_and_run(capsys, tmp_path):
    scenario, robot = ROOT / "examples" / "scenario.toml", ROOT / "examples" / "robot.toml"
    cfg = load_scenario_file(scenario)
    assert cfg["controller"] == "anpd" and cfg["grid"] and cfg["controllers"]
    assert main(["simulate", "--config", str(scenario), "--robot", str(robot), "--duration", "0.02"]) == 0
    assert main(["batch", "--config", str(scenario), "--duration", "0.02", "--workers", "1",
                 "--out", str(tmp_path / "g")]) == 0
    assert "runs: 8 completed" in capsys.readouterr().out
    assert main(["config", "show", "--config", str(scenario), "--robot", str(robot)]) == 0
    assert "l_B = 0.85" in capsys.readouterr().out


def test_readme_and_docs_need_nothing_outside_the_repository():
    for p in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]:
        assert "../shared" not in p.read_text(), p


def test_compare_out_is_one_atomic_directory(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", "--controllers", "apd,anpd", "--duration", "0.01", "--out", str(out)]
    assert main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["anpd", "apd"]
    assert (out / "apd" / "scenario.toml").exists() and (out / "anpd" / "metrics.json").exists()
    assert main(argv) == 2 and "not empty" in capsys.readouterr().err
    assert main([*argv, "--overwrite"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmp"]


def test_outputs_that_cannot_be_written_are_refused_before_the_run(tmp_path, capsys, monkeypatch):
    import par4.simulation

    def no_run(*a, **k):
        raise AssertionError("the run started before its outputs were checked")

    monkeypatch.setattr(par4.simulation, "simulate", no_run)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("kept")
    cases = [
        (["simulate", "--out", str(tmp_path / "full")], "not empty; give --overwrite"),
        (["simulate", "--report", str(tmp_path)], "expected a name ending in .html"),
        (["simulate", "--report", str(tmp_path / "r.txt")], "expected a name ending in .html"),
        (["compare", "--report", str(tmp_path / "r.txt")], "expected a name ending in .html"),
        (["batch", "--grid", "controller=apd", "--report", str(tmp_path / "r.txt")], "expected a name ending in .html"),
    ]
    (tmp_path / "d.html").mkdir()
    cases.append((["simulate", "--report", str(tmp_path / "d.html")], "is a directory"))
    for argv, words in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err, err
    assert (tmp_path / "full" / "x").read_text() == "kept"


def test_outputs_get_the_permissions_of_the_umask(tmp_path, capsys):
    # tempfile makes 0600 files and 0700 directories; an output renamed into place must not keep them
    import os
    import stat

    old = os.umask(0o022)
    os.umask(old)
    out, page = tmp_path / "run", tmp_path / "r.html"
    assert main(["simulate", "--controller", "apd", "--duration", "0.01", "--out", str(out),
                 "--report", str(page)]) == 0
    expect_dir, expect_file = 0o777 & ~old, 0o666 & ~old
    assert stat.S_IMODE(out.stat().st_mode) == expect_dir
    assert stat.S_IMODE(page.stat().st_mode) == expect_file
    for f in out.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == expect_file, f
    from par4.io import write_atomic

    os.chmod(page, 0o600)  # a file replaced keeps the mode its owner gave it
    write_atomic(page, "<html></html>")
    assert stat.S_IMODE(page.stat().st_mode) == 0o600


def test_every_json_output_is_strict(tmp_path, capsys):
    # an infeasible cycle has no period: null, not Infinity (json.loads would accept Infinity: parse strictly)
    def strict(text):
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))

    assert main(["cycle", "--payload", "200", "--gravity", "9.81", "--samples", "200", "--json"]) == 0
    r = strict(capsys.readouterr().out)
    assert r["feasible"] is False and r["period"] is None
    assert main(["workspace", "--grid", "5", "--out", str(tmp_path / "w"), "--json"]) == 0
    strict(capsys.readouterr().out)
    saved = strict((tmp_path / "w" / "workspace.json").read_text())
    assert saved["units"] and set(saved["units"]) <= set(saved)  # the file says its units, as --json does


def test_workspace_out_is_complete_or_refused(tmp_path, capsys):
    out = tmp_path / "w"
    assert main(["workspace", "--grid", "5", "--out", str(out)]) == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert main(["workspace", "--grid", "5", "--out", str(out)]) == 2
    assert "not empty; give --overwrite" in capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    assert main(["workspace", "--grid", "5", "--out", str(out), "--overwrite"]) == 0
    assert sorted(before) == sorted(p.name for p in out.iterdir())


def test_record_every_past_what_numpy_indexes_is_refused():
    # found by the fuzz test: 1e19 passed the integer check, then failed as a NumPy index after the run
    with pytest.raises(ConfigError, match=r"record_every = 1e\+19: expected an integer from 0 to 2\^53"):
        Settings(record_every=1e19)
    assert Settings(record_every=2**53).record_every == 2**53


def test_a_damaged_run_file_and_a_file_as_plot_out_are_named(tmp_path, capsys):
    run = tmp_path / "run"
    simulate(duration=0.01).save(run)
    assert main(["plot", str(run), "--out", str(run / "timeseries.csv")]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    np.savez(run / "timeseries.npz", t=np.array([object()], dtype=object))  # pickled data: NumPy would advise loading it
    for argv in (["plot", str(run)], ["report", str(run)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "not a par4 run's series file" in err and "allow_pickle" not in err, err
    data = (run / "timeseries.npz").read_bytes()
    (run / "timeseries.npz").write_bytes(data[: len(data) // 2])  # truncated: zipfile's BadZipFile
    assert main(["plot", str(run)]) == 2
    assert "not a par4 run's series file (BadZipFile)" in capsys.readouterr().err


def test_the_starts_conditioning_check_is_silent_where_the_run_refuses_the_start():
    """Starts the model cannot take (overflowing, at an arm's centre) raise the run's own error, no NumPy warning.

    The check of cond(J_m) at the start runs the model's terms as Python, where
    NumPy scalars warn on overflow and division by 0; under warnings-as-errors
    the user still gets the run's words, not a RuntimeWarning.
    """
    import warnings

    from par4.errors import UnreachablePoseError

    r = Scenario().robot
    for start in ((1e200, 0.0, 0.0), (r.R_b - r.R_tp, 0.0, 0.0)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with pytest.raises(UnreachablePoseError, match="simulation.start"):
                simulate(Scenario(), duration=0.001, start=start)


def test_nearly_parallel_motor_axes_run_with_a_warning_in_words(tmp_path, capsys):
    # one degree apart passes the reference check (rank 3) but leaves cond(J_m) at 3e4: said, not silent
    robot = tmp_path / "near.toml"
    robot.write_text("alpha = [0.0, 0.0175, 0.035]\n")
    assert main(["simulate", "--robot", str(robot), "--duration", "0.005"]) in (0, 1)
    err = capsys.readouterr().err
    assert "par4 simulate: warning: robot.alpha = [0.0, 0.0175, 0.035]: cond(J_m) = 3.34e+04 > 100" in err, err
    assert "Warning:" not in err  # the command's words, not Python's file:line format
