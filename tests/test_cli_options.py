"""Command-line options and scenario files: what the file says applies unless an option replaces it, and options
that cannot work are refused before anything runs."""

import json

import pytest

from par4.cli import main


def _metrics(capsys, argv):
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_a_files_gains_apply_to_the_default_controller(tmp_path, capsys):
    """[controllers.anpd] with no [controller] table: ANPD runs (the default) with the file's gains."""
    sim = "[simulation]\nduration = 0.02\nstart = [-0.145, 0.0, -0.53]\n"
    (tmp_path / "g.toml").write_text("[controllers.anpd]\nkp = 2e5\n" + sim)
    (tmp_path / "n.toml").write_text('[controller]\nname = "anpd"\n[controllers.anpd]\nkp = 2e5\n' + sim)
    (tmp_path / "d.toml").write_text(sim)
    with_gains = _metrics(capsys, ["simulate", "--config", str(tmp_path / "g.toml")])
    named = _metrics(capsys, ["simulate", "--config", str(tmp_path / "n.toml")])
    default = _metrics(capsys, ["simulate", "--config", str(tmp_path / "d.toml")])
    assert with_gains == named != default


def test_a_batch_over_controllers_builds_each_with_the_files_gains(tmp_path):
    import pandas as pd

    sim = "[simulation]\nduration = 0.02\nstart = [-0.145, 0.0, -0.53]\n"
    (tmp_path / "g.toml").write_text('[controller]\nname = "anpd"\n[controllers.anpd]\nkp = 2e5\n' + sim)
    (tmp_path / "d.toml").write_text(sim)
    main(["batch", "--config", str(tmp_path / "g.toml"), "--grid", "controller=anpd,apd", "--out", str(tmp_path / "g")])
    main(["batch", "--config", str(tmp_path / "d.toml"), "--grid", "controller=anpd,apd", "--out", str(tmp_path / "d")])
    main(["simulate", "--config", str(tmp_path / "g.toml"), "--out", str(tmp_path / "one")])
    g, d = (pd.read_csv(tmp_path / n / "batch.csv").set_index("controller") for n in ("g", "d"))
    g, d = (t.rename(columns={"rmse [m]": "rmse"}) for t in (g, d))  # the header carries the unit
    one = json.loads((tmp_path / "one" / "metrics.json").read_text())["metrics"]
    assert g.loc["anpd", "rmse"] == pytest.approx(one["rmse"], rel=1e-12) and g.loc["anpd", "rmse"] != d.loc["anpd", "rmse"]
    assert g.loc["apd", "rmse"] == d.loc["apd", "rmse"]  # no [controllers.apd]: APD's own gains


def test_a_mujoco_option_given_replaces_the_files_even_with_its_default_value(tmp_path, capsys):
    (tmp_path / "m.toml").write_text('[simulation]\nduration = 0.01\nplant = "mujoco"\n[mujoco]\ngravity = 9.81\n')
    (tmp_path / "z.toml").write_text('[simulation]\nduration = 0.01\nplant = "mujoco"\n')
    argv = ["simulate", "--controller", "apd", "--config"]
    off = _metrics(capsys, [*argv, str(tmp_path / "m.toml"), "--mujoco", "gravity=0"])
    none = _metrics(capsys, [*argv, str(tmp_path / "z.toml")])
    on = _metrics(capsys, [*argv, str(tmp_path / "m.toml")])
    assert off == none != on


@pytest.mark.parametrize("argv, message", [
    (["validate", "--states", "0"], "--states 0: expected an integer >= 1"),
    (["validate", "--states", "-3"], "--states -3: expected an integer >= 1"),
    (["simulate", "--duration", "0.01", "--report", "/nonexistent-dir/r.html"],
     "--report '/nonexistent-dir/r.html': its directory '/nonexistent-dir' does not exist"),
])
def test_options_that_cannot_work_are_refused_before_anything_runs(tmp_path, capsys, argv, message):
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_write_scenario_at_a_directory_is_refused(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    assert main(["cycle", "--write-scenario", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert f"--write-scenario {str(tmp_path / 'd')!r}: is a directory" in err and "Traceback" not in err


def test_a_second_run_into_the_same_out_is_refused_at_once_and_the_first_keeps_its_result(tmp_path, capsys):
    import subprocess
    import sys
    import time

    out = tmp_path / "cc"
    first = subprocess.Popen([sys.executable, "-m", "par4.cli", "simulate", "--engine", "reference", "--duration",
                              "1.0", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lock = tmp_path / ".cc.lock"
        for _ in range(400):  # until the first run has claimed its --out
            if lock.exists() or first.poll() is not None:
                break
            time.sleep(0.05)
        assert first.poll() is None, "the first run ended before the second started: lengthen it"
        t0 = time.perf_counter()
        assert main(["simulate", "--duration", "0.01", "--out", str(out), "--overwrite"]) == 2
        assert time.perf_counter() - t0 < 30
        assert "another par4 process is writing this directory" in capsys.readouterr().err
    finally:
        _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    assert (out / "metrics.json").exists() and (out / "scenario.toml").exists()


def test_plot_of_a_run_that_kept_no_samples_is_refused(tmp_path, capsys):
    assert main(["simulate", "--duration", "0.01", "--record-every", "0", "--out", str(tmp_path / "r")]) == 0
    capsys.readouterr()
    assert main(["plot", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "the run kept no samples" in err and "nothing to plot" in err
    assert not (tmp_path / "r" / "plots").exists()


def test_resume_and_overwrite_on_another_batch_say_choose_one(tmp_path, capsys):
    out = str(tmp_path / "b")
    assert main(["batch", "--duration", "0.005", "--grid", "controller=apd", "--out", out]) == 0
    capsys.readouterr()
    argv = ["batch", "--duration", "0.005", "--grid", "controller=anpd", "--out", out, "--resume"]
    assert main(argv) == 2
    assert "or use --overwrite to start again" in capsys.readouterr().err
    assert main([*argv, "--overwrite"]) == 2
    assert "--resume and --overwrite: choose one" in capsys.readouterr().err
