"""par4 simulate / compare / reproduce end to end, scenario files, saved results."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from par4.cli import main
from par4.errors import ConfigError, SimulationError, UnreachablePoseError
from par4.io import OutputError
from par4.simulation.results import SimulationResult
from par4.simulation.scenario import load_scenario_file

FIXED = {"rmse", "rmse_xz", "iae", "ise", "max_abs_error", "peak_torque", "saturated_fraction"}


def run_json(capsys, argv):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, json.loads(cap.out), cap.err


def test_simulate_json_schema(capsys):
    rc, out, _ = run_json(capsys, ["simulate", "--controller", "apd", "--duration", "0.05", "--json"])
    assert rc == 0
    assert {"controller", "status", "message", "metrics"} <= set(out)
    assert out["controller"] == "apd" and out["status"] == "completed"
    assert FIXED <= set(out["metrics"])
    assert len(out["metrics"]["max_abs_error"]) == 3
    assert out["config"]["simulation"]["duration"] == 0.05


def test_simulate_out_saves_everything(tmp_path, capsys):
    d = tmp_path / "run"
    rc = main(["simulate", "--controller", "nanpd", "--duration", "0.02", "--start", "-0.149,0,-0.53",
               "--saturation", "scale", "--out", str(d)])
    assert rc == 0
    for f in ("timeseries.csv", "timeseries.npz", "metrics.json", "config.json"):
        assert (d / f).stat().st_size > 0
    res = SimulationResult.load(d)
    assert res.config["simulation"]["saturation"] == "scale"
    assert res.config["simulation"]["start"] == [-0.149, 0.0, -0.53]
    assert res.config["par4_version"]
    header = (d / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["t [s]", "X_x [m]", "X_y [m]", "X_z [m]"] and "tau_4 [N m]" in header
    rows = np.loadtxt(d / "timeseries.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(rows[:, 1:4], res.X)
    m = json.loads((d / "metrics.json").read_text())
    assert m["metrics"]["rmse"] == pytest.approx(res.metrics().rmse, rel=1e-15)


def test_a_failed_run_is_saved_with_its_status(tmp_path, capsys):
    d = tmp_path / "bad"
    rc = main(["simulate", "--controller", "anpd", "--start", "0,0,-0.53", "--duration", "0.2", "--out", str(d), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 1 and out["status"] == "left_workspace"
    res = SimulationResult.load(d)
    assert res.status == "left_workspace" and "t = 0.12" in res.message
    assert len(res.t) == out["samples"]


def test_compare_json_keyed_by_controller(capsys):
    rc, out, _ = run_json(capsys, ["compare", "--controllers", "apd,anpd,ctc", "--duration", "0.03", "--json"])
    assert rc == 0 and list(out) == ["apd", "anpd", "ctc"]
    assert all(v["status"] == "completed" for v in out.values())


def test_compare_table(capsys):
    assert main(["compare", "--duration", "0.02"]) == 0
    text = capsys.readouterr().out
    for name in ("apd", "anpd", "nanpd", "napd", "ctc"):
        assert re.search(rf"^{name}\s+completed", text, re.M)


def test_scenario_file(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(
        """
[robot]
m_tp = 0.8
[trajectory]
name = "circle"
radius = 0.08
[simulation]
duration = 0.03
control_dt = 2e-4
[controllers.anpd]
preset = "paper-literal"
kp = 5e4
[compare]
controllers = ["apd", "anpd"]
"""
    )
    rc, out, _ = run_json(capsys, ["simulate", "--controller", "anpd", "--config", str(p), "--json"])
    assert rc == 0
    cfg = out["config"]
    assert cfg["robot"]["m_tp"] == 0.8 and cfg["trajectory"]["radius"] == 0.08
    assert cfg["controller"]["kp"] == [5e4] * 3 and cfg["controller"]["delta1"][1] == 0.0
    assert cfg["simulation"]["control_dt"] == 2e-4
    rc, out, _ = run_json(capsys, ["compare", "--config", str(p), "--json"])
    assert list(out) == ["apd", "anpd"]


@pytest.mark.parametrize(
    "text, pattern",
    [
        ("[simulation]\nhorizon = 1\n", r"simulation.horizon: unknown key"),
        ("[simulation]\ndt = -1\n", r"simulation.dt = -1: expected a value > 0"),
        ("[robot]\nl_A = 0\n", r"robot.l_A = 0: expected a value > 0"),
        ("[trajectory]\nname = \"spiral\"\n", r"trajectory 'spiral': unknown; choose one of"),
        ("[trajectory]\nname = \"circle\"\nradius = -1\n", r"trajectory.radius = -1: expected a value > 0"),
        ("[trajectory]\nspeed = 3\n", r"trajectory.speed: unknown key for sinusoid"),
        ("[controllers.anpd]\nalpha1 = 3\n", r"controllers.anpd.alpha1 = 3: expected values <= 2"),
        ("[controllers.lqr]\nk = 1\n", r"controllers.lqr: unknown controller"),
        ("[plots]\nx = 1\n", r"plots: unknown key in the scenario file"),
        ("[compare]\ncontrollers = [\"apd\", \"mpc\"]\n", r"compare.controllers: 'mpc' is unknown"),
    ],
)
def test_bad_scenario_files(tmp_path, text, pattern):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=pattern):
        load_scenario_file(p)


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["--controller", "pidd"], r"controller 'pidd': unknown"),
        (["--controller", "apd", "--start", "0,0"], r"--start '0,0': expected 3"),
        (["--controller", "apd", "--saturation", "soft"], r"simulation.saturation = 'soft'"),
        (["--controller", "apd", "--control-dt", "1.5e-4"], r"whole multiple of dt"),
        (["--controller", "apd", "--trajectory", "spiral"], r"trajectory 'spiral'"),
        (["--controller", "apd", "--start", "0,0,-0.2"], r"cannot start there"),
    ],
)
def test_simulate_bad_input(argv, pattern, capsys):
    assert main(["simulate", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(pattern, err[0])


@pytest.mark.slow
def test_reproduce_end_to_end(tmp_path, capsys):
    out = tmp_path / "repro"
    assert main(["reproduce", "--out", str(out), "--quiet"]) == 0
    names = ["table3.md", "table4.md", "results.json", "report.md", "fig04_fal.png", "fig08_reference.png",
             "fig09_errors_apd_anpd.png", "fig10_torques_apd_anpd.png", "fig11_errors_nanpd_anpd.png",
             "fig12_torques_nanpd_anpd.png", "lyapunov.png"]
    for n in names:
        assert (out / n).stat().st_size > 0, n
    for png in [n for n in names if n.endswith(".png")]:
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    capsys.readouterr()
    # the numbers in the report are those of `par4 simulate --json` on the same scenario
    for name in ("apd", "anpd", "nanpd"):
        rc, js, _ = run_json(capsys, ["simulate", "--controller", name, "--json"])
        row = re.search(rf"^\| {name.upper()} \| completed \| (\S+) \| (\S+) \|", report, re.M)
        assert row, name
        assert float(row.group(1)) == pytest.approx(js["metrics"]["rmse"], rel=1e-9)
        assert float(row.group(2)) == pytest.approx(js["metrics"]["rmse_xz"], rel=1e-9)
    t3 = (out / "table3.md").read_text()
    assert "0.0068" in t3 and "0.0013" in t3


def test_reproduce_study_runs_the_variants_as_ensembles(tmp_path, monkeypatch, capsys):
    """`par4 reproduce --study` runs the one-realisation study, then every variant as an ensemble of nudged starts."""
    import par4.paper.reproduce as rp

    calls = []
    monkeypatch.setattr(rp, "assumption_study", lambda **kw: "# assumptions\n")
    monkeypatch.setattr(rp, "ensemble_study", lambda out, **kw: calls.append((Path(out).name, kw)) or "")
    assert main(["reproduce", "--out", str(tmp_path / "r"), "--quiet", "--study", "--samples", "7"]) == 0
    assert calls == [("ensembles", {"samples": 7, "quiet": True, "fork_workers": False})]
    assert main(["reproduce", "--out", str(tmp_path / "r0"), "--quiet", "--study", "--samples", "0"]) == 0
    assert len(calls) == 1
    assert main(["reproduce", "--out", str(tmp_path / "r1"), "--study", "--samples", "-1"]) == 2
    assert "--samples = -1: expected an integer >= 0" in capsys.readouterr().err


def test_ensemble_study_gives_intervals_and_verdicts(tmp_path):
    from par4.paper.reproduce import ASSUMPTIONS, ensemble_study

    md = ensemble_study(tmp_path / "ens", samples=4, workers=1, variants=[ASSUMPTIONS[0], ASSUMPTIONS[2]])
    assert (tmp_path / "ens" / "ensembles.md").read_text() == md
    assert ASSUMPTIONS[0] in md and ASSUMPTIONS[2] in md and ASSUMPTIONS[1] not in md
    assert "95 %" in md or "[" in md


def test_the_ensemble_study_runs_every_variant_on_one_cluster(tmp_path, monkeypatch):
    # one executor for all the variants, passed to each run_study, which leaves it running; closed at the end
    import par4.studies.runner as rn
    from par4.paper.reproduce import ASSUMPTIONS, ensemble_study
    from par4.studies.storage import load

    made = []
    original = rn.make_executor

    def make(kind="dask", **kw):
        ex = original("inline")
        ex.closed = 0
        ex.close = lambda: setattr(ex, "closed", ex.closed + 1)
        made.append((kind, kw, ex))
        return ex

    monkeypatch.setattr(rn, "make_executor", make)
    variants = [ASSUMPTIONS[0], ASSUMPTIONS[2]]
    md = ensemble_study(tmp_path / "one", samples=4, workers=1, variants=variants)
    assert len(made) == 1 and made[0][0] == "dask" and made[0][1]["workers"] == 1
    assert made[0][2].closed == 1
    monkeypatch.undo()
    # the same rows as each variant run on an executor of its own (the study as it ran before)
    from par4.studies.storage import StudyStore
    from par4.studies.study import run_study

    dirs = sorted(p for p in (tmp_path / "one").iterdir() if p.is_dir())
    assert len(dirs) == 2
    for d in dirs:
        own = run_study(StudyStore(d).read_spec()["spec"], tmp_path / "own" / d.name, executor="inline")
        assert load(own).equals(load(d))
    assert ASSUMPTIONS[2] in md
    # every variant stored: the tables again, and no cluster started (not even the unreachable scheduler's)
    again = ensemble_study(tmp_path / "one", samples=4, scheduler="tcp://127.0.0.1:1", variants=variants)
    assert again == md


def test_a_failed_study_leaves_no_task_on_a_callers_executor(tmp_path):
    import pyarrow.parquet  # noqa: F401 - imported now, so the first chunk's write does not wait for it

    from par4.studies.runner import make_executor
    from par4.studies.study import run_study

    # 200 chunks of one 1-s run each (about 1.5 s of work on one worker); the callback fails at the first
    spec = {
        "study": {"kind": "ensemble", "name": "s", "seed": 3, "samples": 200, "controllers": ["apd"], "chunk_size": 1},
        "scenario": {"simulation": {"duration": 1.0, "start": [-0.15, 0.0, -0.53]}},
        "distributions": {"simulation.start[0]": {"dist": "uniform", "low": -1e-4, "high": 1e-4, "mode": "offset"}},
    }

    def boom(phase, key, rows):
        raise RuntimeError("the caller's callback failed")

    ex = make_executor("processes", workers=1)
    try:
        with pytest.raises(RuntimeError, match="callback failed"):
            run_study(spec, tmp_path / "a", executor=ex, on_chunk=boom)
        assert sum(f.cancelled() for f in ex.futures) >= 100  # the queued chunks were dropped
        assert list(ex.map_unordered(len, [("ab",)])) == [(0, 2)]  # and the pool goes on
    finally:
        ex.close()


def test_a_study_on_a_callers_executor_leaves_it_running(tmp_path):
    from par4.studies.runner import make_executor
    from par4.studies.storage import load
    from par4.studies.study import run_study

    spec = {
        "study": {"kind": "ensemble", "name": "s", "seed": 3, "samples": 6, "controllers": ["apd", "anpd"]},
        "scenario": {"simulation": {"duration": 0.01, "start": [-0.15, 0.0, -0.53]}},
        "distributions": {"simulation.start[0]": {"dist": "uniform", "low": -1e-4, "high": 1e-4, "mode": "offset"}},
    }
    ex = make_executor("processes", workers=1)
    try:
        a = load(run_study(spec, tmp_path / "a", executor=ex))
        b = load(run_study(spec, tmp_path / "b", executor=ex))  # the pool still runs
        assert list(ex.map_unordered(len, [("abc",)])) == [(0, 3)]
    finally:
        ex.close()
    c = load(run_study(spec, tmp_path / "c", executor="inline"))
    assert a.equals(b) and a.equals(c) and len(a) == 12


# ---- the par4 command's exit -------------------------------------------------


def _par4(args, tmp_path, env=None, code=None):
    import os
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "par4.cli", *args] if code is None else [sys.executable, "-c", code, *args]
    e = {**os.environ, **(env or {})}
    return subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, env=e, timeout=300)


def test_the_command_exits_with_everything_written(tmp_path):
    # run() ends with the interpreter's ordinary exit: what the command printed and saved is all there
    d = tmp_path / "run"
    p = _par4(["simulate", "--controller", "apd", "--duration", "0.002", "--out", str(d), "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)  # the whole of stdout, flushed
    assert out["status"] == "completed"
    assert json.loads((d / "metrics.json").read_text())["metrics"]["rmse"] == out["metrics"]["rmse"]
    assert np.load(d / "timeseries.npz")["t"].size == 21
    bad = _par4(["simulate", "--dt", "-1"], tmp_path)
    assert bad.returncode == 2 and "dt" in bad.stderr and "Traceback" not in bad.stderr


def test_the_command_leaves_through_the_interpreters_exit():
    # no os._exit, no private atexit call: the exit handlers and the teardown are Python's own
    import inspect

    from par4 import cli

    src = inspect.getsource(cli)
    assert "os._exit" not in src and "_run_exitfuncs" not in src


def _boom(args):
    return {}["a defect"]  # a KeyError: an exception par4 does not raise on purpose


def test_a_defect_is_one_line_exit_3_and_its_traceback_in_a_file(monkeypatch, capsys, tmp_path):
    import tempfile

    from par4 import cli

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(cli, "_config_show", _boom)
    assert cli.main(["config", "show"]) == cli.EXIT_DEFECT == 3
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith(
        "par4 config show: internal error (a defect in par4): KeyError: 'a defect'; traceback written to "
    )
    path = Path(err.strip().rsplit("traceback written to ", 1)[1])
    assert path.parent == tmp_path
    text = path.read_text()
    assert "Traceback (most recent call last)" in text and "_boom" in text and "KeyError: 'a defect'" in text


@pytest.mark.parametrize(
    "exc",
    [ValueError("numpy said so"), RuntimeError("a library's failure"), ArithmeticError("x"), TypeError("y")],
)
def test_a_builtin_exception_is_a_defect_not_bad_input(monkeypatch, capsys, tmp_path, exc):
    import tempfile

    from par4 import cli

    def raises(args):
        raise exc

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(cli, "_config_show", raises)
    assert cli.main(["config", "show"]) == 3
    assert "internal error (a defect in par4)" in capsys.readouterr().err


@pytest.mark.parametrize(
    "exc",
    [
        ConfigError("simulation.dt = -1.0: expected a value > 0"),
        SimulationError("the run could not start"),
        UnreachablePoseError("pose out of reach"),
        OutputError("--out 'x': another par4 process is writing"),
    ],
)
def test_par4s_own_exceptions_are_one_line_exit_2(monkeypatch, capsys, exc):
    from par4 import cli

    def raises(args):
        raise exc

    monkeypatch.setattr(cli, "_config_show", raises)
    assert cli.main(["config", "show"]) == cli.EXIT_BAD_INPUT == 2
    err = capsys.readouterr().err
    assert err == f"par4 config show: error: {exc}\n"


def test_an_os_error_on_a_path_names_the_path_exit_2(monkeypatch, capsys, tmp_path):
    import errno
    import os

    from par4 import cli

    where = tmp_path / "rows.jsonl"

    def raises(args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(where))

    monkeypatch.setattr(cli, "_config_show", raises)
    assert cli.main(["config", "show"]) == 2
    assert capsys.readouterr().err == f"par4 config show: error: {str(where)!r}: No space left on device\n"


def test_the_exit_statuses_are_distinct_and_documented():
    from par4 import cli

    codes = [cli.EXIT_OK, cli.EXIT_STOPPED, cli.EXIT_BAD_INPUT, cli.EXIT_DEFECT, cli.EXIT_SIGINT, cli.EXIT_SIGTERM]
    assert codes == [0, 1, 2, 3, 130, 143]
    for doc in (Path(__file__).parents[1] / "README.md", Path(__file__).parents[1] / "docs" / "cli.md"):
        text = doc.read_text()
        for code in codes:
            assert re.search(rf"\|\s*`?{code}`?\s*\|", text), (doc.name, code)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_the_command_fails_when_its_output_cannot_be_written(tmp_path):
    # a full disk at the last flush: exit status 120 and a message, as Python's own exit gives, not 0
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    with open("/dev/full", "w") as full:
        p = subprocess.run([sys.executable, "-m", "par4.cli", "config", "show"], stdout=full,
                           stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env, timeout=300)
    assert p.returncode == 120 and "could not write the output" in p.stderr
    assert "Exception ignored" not in p.stderr and "Traceback" not in p.stderr


def test_a_reader_that_goes_away_ends_nothing(tmp_path):
    # par4 ... | head: the reader closes the pipe; the command still saves what it was asked to, its exit
    # status is its own, and nothing is printed about the pipe
    import os
    import subprocess
    import sys

    d = tmp_path / "run"
    r, w = os.pipe()
    os.close(r)  # the reader has gone before the first line
    try:
        p = subprocess.run([sys.executable, "-m", "par4.cli", "simulate", "--controller", "apd", "--duration",
                            "0.002", "--out", str(d), "--json"], stdout=w, stderr=subprocess.PIPE, text=True,
                           cwd=tmp_path, timeout=300)
    finally:
        os.close(w)
    assert p.returncode == 0, p.stderr
    assert "Broken pipe" not in p.stderr and "Traceback" not in p.stderr
    assert np.load(d / "timeseries.npz")["t"].size == 21


def test_the_command_waits_for_a_thread_that_is_still_working(tmp_path):
    # a live non-daemon thread (a user's plugin, say) may still be writing: run() then exits the usual way
    code = (
        "import sys, threading, time, pathlib\n"
        "def late():\n"
        "    time.sleep(0.5)\n"
        "    pathlib.Path('late.txt').write_text('done')\n"
        "threading.Thread(target=late).start()\n"
        "sys.argv = ['par4', 'config', 'show']\n"
        "from par4.cli import run\n"
        "run()\n"
    )
    p = _par4([], tmp_path, code=code)
    assert p.returncode == 0, p.stderr
    assert "[simulation]" in p.stdout
    assert (tmp_path / "late.txt").read_text() == "done"


def test_a_profiled_command_exits_the_usual_way(tmp_path):
    # cProfile writes its file after the command returns: the fast exit must not skip it
    import subprocess
    import sys

    prof = tmp_path / "p.prof"
    p = subprocess.run([sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "par4.cli", "config", "show"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "[simulation]" in p.stdout and prof.stat().st_size > 0


def test_the_par4_command_runs_with_fewer_collections(monkeypatch):
    """cli.run (the console entry) runs the command inside compiling.fewer_collections, and returns its status."""
    import gc

    from par4 import cli
    from par4.compiling import COMPILE_GC_THRESHOLD

    seen = []
    monkeypatch.setattr(cli, "main", lambda exiting=False: seen.append((gc.get_threshold()[0], exiting)) or 3)
    before = gc.get_threshold()
    with pytest.raises(SystemExit) as info:
        cli.run()
    assert info.value.code == 3 and seen == [(max(before[0], COMPILE_GC_THRESHOLD), True)]  # exiting: run() ends next
    assert gc.get_threshold() == before
