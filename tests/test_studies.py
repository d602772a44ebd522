"""Studies: specs, distributions, statistics, storage with resume, Dask (local and a real scheduler), tuning."""

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from io import StringIO
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from par4.errors import ConfigError
from par4.studies import load, run_study
from par4.studies.distributions import sample_rng
from par4.studies.progress import Progress
from par4.studies.runner import StudyInterrupted, plan_chunks
from par4.studies.spec import load_study, parse_study
from par4.studies.stats import bootstrap_ci, paired_comparison, summarize, wilson_interval

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "studies"


def small_ensemble(samples=4, duration=0.1, **study):
    """The shipped ensemble, shorter (the first 0.1 s already has the saturated transient)."""
    return {
        "study": {"kind": "ensemble", "name": "small", "seed": 3, "samples": samples,
                  "controllers": ["apd", "anpd", "nanpd"], "chunk_size": 1, "bootstrap": 200, **study},
        "scenario": {"simulation": {"duration": duration, "start": [-0.145, 0.0, -0.53]}},
        "distributions": {
            "simulation.start[0]": {"dist": "uniform", "low": -1e-9, "high": 1e-9, "mode": "offset"},
            "simulation.start[1]": {"dist": "normal", "mean": 0.0, "std": 1e-9, "mode": "offset"},
            "controller.kp": {"dist": "uniform", "low": -0.01, "high": 0.01, "mode": "relative"},
        },
    }


def frames_equal(a, b):
    pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True), check_exact=True)


# ---- statistics -------------------------------------------------------------


def test_bootstrap_interval_covers_the_mean_of_a_known_sample():
    rng = np.random.default_rng(0)
    hits = 0
    for i in range(200):
        x = rng.normal(2.0, 1.0, size=40)
        lo, hi = bootstrap_ci(x, n_boot=400, seed=i)
        hits += lo <= 2.0 <= hi
    assert 0.88 <= hits / 200 <= 0.99  # nominal 95 % (percentile bootstrap is a little narrow at n = 40)
    x = rng.normal(0.0, 1.0, size=400)
    lo, hi = bootstrap_ci(x, n_boot=2000, seed=1)
    half = 1.96 * x.std(ddof=1) / math.sqrt(len(x))  # the normal-theory interval
    assert lo < x.mean() < hi
    assert abs((hi - lo) / 2 - half) < 0.1 * half


def test_median_interval_is_the_limit_of_resampling():
    rng = np.random.default_rng(4)
    for n in (7, 40, 201):
        x = rng.lognormal(size=n)
        v = np.median(x[rng.integers(0, n, size=(20000, n))], axis=1)
        lo, hi = np.quantile(v, [0.025, 0.975])
        assert bootstrap_ci(x, "median") == pytest.approx((lo, hi), rel=0.02)


def test_median_interval_is_the_binomial_order_statistic_interval():
    # the exact interval from scipy.stats' binomial tail, computed here independently: the same ends
    from scipy.stats import binom

    rng = np.random.default_rng(11)
    for n in (1, 2, 3, 10, 99, 100, 101, 1000, 2001):
        xs = np.sort(rng.lognormal(size=n))
        ends = []
        for r in sorted({(n - 1) // 2, n // 2}):
            cdf = binom.sf(r, n, np.arange(1, n + 1) / n)
            j = [min(int(np.searchsorted(cdf, q)), n - 1) for q in (0.025, 0.975)]
            ends.append((xs[j[0]], xs[j[1]]))
        want = (float(np.mean([e[0] for e in ends])), float(np.mean([e[1] for e in ends])))
        assert bootstrap_ci(xs, "median") == want


def test_summary_of_a_known_sample():
    s = summarize([1.0, 2.0, 3.0, 4.0, np.nan], n_boot=200)
    assert s["n"] == 4 and s["mean"] == 2.5 and s["median"] == 2.5
    assert s["std"] == pytest.approx(np.std([1, 2, 3, 4], ddof=1))
    assert 1.0 <= s["mean_ci"][0] <= 2.5 <= s["mean_ci"][1] <= 4.0
    assert all(math.isnan(v) for v in summarize([5.0])["mean_ci"])  # one value: no interval


def test_wilson_interval_closed_form():
    z = 1.959963984540054
    assert wilson_interval(0, 10)[1] == pytest.approx(z * z / (10 + z * z))  # k = 0: upper = z^2 / (n + z^2)
    lo, hi = wilson_interval(50, 100)
    assert lo + hi == pytest.approx(1.0) and lo == pytest.approx(0.4038, abs=1e-4)


def test_paired_comparison_of_identical_inputs_is_not_distinguishable():
    a = np.random.default_rng(1).lognormal(size=50)
    r = paired_comparison(a, a.copy(), n_boot=300)
    assert r["win_rate"] == 0.5 and r["win_rate_ci"][0] < 0.5 < r["win_rate_ci"][1]
    assert r["median_improvement"] == 0 and r["median_improvement_ci"] == [0.0, 0.0]
    assert r["verdict"] == "not distinguishable"


def test_paired_comparison_decides_a_clear_difference_and_counts_failures():
    a = np.random.default_rng(2).lognormal(size=60)
    r = paired_comparison(a, a + 1.0, n_boot=300)
    assert r["win_rate"] == 1.0 and r["verdict"] == "A better"
    assert r["median_improvement"] == pytest.approx(1.0) and r["median_improvement_ci"] == pytest.approx([1, 1])
    assert paired_comparison(a + 1.0, a, n_boot=300)["verdict"] == "B better"
    # B stops early on every sample: A wins all, no pair completed on both sides, completing decides
    r = paired_comparison(a, a, np.ones(60, bool), np.zeros(60, bool), n_boot=300)
    assert r["win_rate"] == 1.0 and r["n_both_completed"] == 0 and r["verdict"] == "A better"
    assert math.isnan(r["median_improvement"])
    r = paired_comparison(a[:4], a[:4], np.zeros(4, bool), np.zeros(4, bool), n_boot=300)
    assert r["win_rate"] == 0.5 and r["verdict"] == "not distinguishable"


# ---- specs ------------------------------------------------------------------


def test_spec_errors_name_the_key_the_value_and_what_is_accepted():
    base = small_ensemble()
    cases = [
        ({**base, "bogus": {}}, "bogus: unknown table"),
        ({**base, "study": {**base["study"], "kind": "sweep"}}, "study.kind = 'sweep': choose one of grid"),
        ({**base, "distributions": {"simulation.start[0]": {"dist": "gauss"}}}, "distributions.simulation.start[0].dist"),
        ({**base, "distributions": {"simulation.start[0]": {"dist": "uniform", "low": 1, "high": 0}}}, "high = 0"),
        ({**base, "distributions": {"robot.nope": {"dist": "normal", "mean": 0, "std": 1}}}, "robot.nope"),
        ({**base, "study": {**base["study"], "metrics": ["rsme"]}}, "'rsme' is unknown; accepted: rmse"),
        ({**base, "scenario": {"simulation": {"durration": 1}}}, "scenario.simulation.durration: unknown key"),
    ]
    for data, words in cases:
        with pytest.raises(ConfigError, match=None) as info:
            parse_study(data)
        assert words in str(info.value), (words, str(info.value))


def test_samples_are_paired_and_independent_of_the_chunking(tmp_path):
    a = sample_rng(5, 17).uniform(size=3)
    assert np.array_equal(a, sample_rng(5, 17).uniform(size=3))
    assert not np.array_equal(a, sample_rng(5, 18).uniform(size=3))
    assert not np.array_equal(a, sample_rng(5, 17, "tune").uniform(size=3))
    one = run_study(small_ensemble(samples=3, duration=0.02), tmp_path / "a", executor="inline")
    spec = small_ensemble(samples=3, duration=0.02, chunk_size=2)
    two = run_study(spec, tmp_path / "b", executor="inline")
    assert len(plan_chunks(parse_study(spec))) == 2
    df = load(one)
    frames_equal(df, load(two))
    # every controller of a sample saw the same draws (paired); the relative kp nudge is per controller
    for _, g in df.groupby("sample_id"):
        assert g["simulation.start[0]"].nunique() == 1 and g["simulation.start[1]"].nunique() == 1
    assert df["simulation.start[0]"].nunique() == 3
    assert set(df.columns) >= {"phase", "sample_id", "controller", "status", "message", "rmse", "peak_torque"}


def test_grid_with_samples_per_cell(tmp_path):
    spec = {"study": {"kind": "grid", "samples": 2, "controllers": ["apd"], "seed": 1},
            "scenario": {"simulation": {"duration": 0.02}},
            "grid": {"controller.kp": [1e4, 2e4], "simulation.start": [[-0.145, 0.0, -0.53], [-0.15, 0.0, -0.53]]},
            "distributions": {"robot.m_tp": {"dist": "uniform", "low": -0.1, "high": 0.1, "mode": "relative"}}}
    df = load(run_study(spec, tmp_path / "g", executor="inline"))
    assert len(df) == 8 and (df.phase == "grid").all() and sorted(df.cell.unique()) == [0, 1, 2, 3]
    assert (df.groupby("sample_id")["robot.m_tp"].nunique() == 1).all()  # the same draws in every cell
    assert df["controller.kp"].tolist()[:4] == [1e4, 1e4, 1e4, 1e4]


# ---- storage, interrupts and resume -------------------------------------------


def test_resume_after_an_interrupt_equals_an_uninterrupted_study(tmp_path):
    spec = small_ensemble(samples=4, duration=0.05)
    full = load(run_study(spec, tmp_path / "full", executor="inline"))

    def stop_after_two(phase, key, rows, seen=[]):
        seen.append(key)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(StudyInterrupted) as info:
        run_study(spec, tmp_path / "cut", executor="inline", on_chunk=stop_after_two)
    assert info.value.done == 6 and info.value.total == 12
    assert len(load(tmp_path / "cut")) == 6  # the finished chunks are kept
    with pytest.raises(ConfigError, match="already holds a study"):
        run_study(spec, tmp_path / "cut", executor="inline")
    with pytest.raises(ConfigError, match="holds another study"):
        run_study({**spec, "study": {**spec["study"], "seed": 4}}, tmp_path / "cut", executor="inline", resume=True)
    with pytest.raises(ConfigError, match="grows but does not shrink"):
        run_study(spec, tmp_path / "cut", executor="inline", resume=True, samples=3)  # shrinking is not resuming
    done = []
    run_study(spec, tmp_path / "cut", executor="inline", resume=True, on_chunk=lambda p, k, r: done.append(k))
    assert len(done) == 2  # only the two chunks that were missing
    frames_equal(load(tmp_path / "cut"), full)


def test_a_refused_study_leaves_nothing_and_a_folder_of_other_files_is_refused(tmp_path):
    spec = small_ensemble(samples=2, duration=0.02)
    # refused before any run: no study is left to block the corrected command
    with pytest.raises(ConfigError, match="workers = 0"):
        run_study(spec, tmp_path / "w0", workers=0, executor="processes")
    assert not (tmp_path / "w0").exists()
    (tmp_path / "kept").mkdir()
    with pytest.raises(ConfigError, match="workers = 0"):
        run_study(spec, tmp_path / "kept", workers=0, executor="processes")
    assert (tmp_path / "kept").is_dir() and not any((tmp_path / "kept").iterdir())  # the user's folder stays
    run_study(spec, tmp_path / "w0", executor="inline")  # the retry is a new study
    assert len(load(tmp_path / "w0")) == 6  # 2 samples x 3 controllers
    # a folder that holds something else, or a file: refused, nothing written into it
    other = tmp_path / "run"
    other.mkdir()
    (other / "metrics.json").write_text("{}")
    with pytest.raises(ConfigError, match="not empty and holds no study"):
        run_study(spec, other, executor="inline")
    assert sorted(p.name for p in other.iterdir()) == ["metrics.json"]
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match="exists and is not a directory"):
        run_study(spec, tmp_path / "afile", executor="inline")


def test_an_ensemble_grows_with_resume_and_more_samples(tmp_path):
    spec = small_ensemble(samples=2, duration=0.02, chunk_size=3)
    run_study(spec, tmp_path / "grown", executor="inline")
    ran = []
    run_study(spec, tmp_path / "grown", executor="inline", resume=True, samples=5,
              on_chunk=lambda p, k, rows: ran.extend(r["sample_id"] for r in rows))
    assert sorted(set(ran)) == [2, 3, 4]  # only the new samples ran
    full = run_study({**spec, "study": {**spec["study"], "samples": 5}}, tmp_path / "five", executor="inline")
    frames_equal(load(tmp_path / "grown"), load(full))


def test_ctrl_c_on_the_command_line_keeps_finished_runs_and_resume_completes(tmp_path):
    # enough work after the first stored chunk (40 chunks, about 3 s of runs, where the first write may wait
    # 0.3 s for pyarrow's import) that the Ctrl-C lands mid-study
    spec = tmp_path / "spec.toml"
    import tomli_w

    samples, duration = 400, 1.0
    total = 3 * samples
    spec.write_text(tomli_w.dumps(small_ensemble(samples=samples, duration=duration, chunk_size=10)))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "par4.cli", "study", "run", str(spec), "--out", str(out), "--workers", "1"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not list((out / "rows").glob("*.parquet")) and time.monotonic() - t0 < 60:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "--resume" in err
    kept = len(load(out))
    assert 0 < kept < total
    r = subprocess.run(cmd + ["--resume", "--quiet"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "" and r.stderr == ""
    df = load(out)
    assert len(df) == total and df[["sample_id", "controller"]].drop_duplicates().shape[0] == total
    ref = small_ensemble(samples=samples, duration=duration, chunk_size=10)
    ref = load(run_study(ref, tmp_path / "ref", executor="inline"))
    frames_equal(df, ref)


def test_a_study_started_with_ctrl_c_ignored_runs_through_it(tmp_path):
    # `par4 study run ... &` in a script: the shell starts it with SIGINT ignored, and it stays ignored
    import tomli_w

    samples = 400
    spec = tmp_path / "spec.toml"
    spec.write_text(tomli_w.dumps(small_ensemble(samples=samples, duration=1.0, chunk_size=10)))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "par4.cli", "study", "run", str(spec), "--out", str(out), "--workers", "1", "--quiet"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    t0 = time.monotonic()
    while not list((out / "rows").glob("*.parquet")) and time.monotonic() - t0 < 60:
        time.sleep(0.05)
    sent_at = len(list((out / "rows").glob("*.parquet")))
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert sent_at < 40 and len(load(out)) == 3 * samples


def test_a_ctrl_c_that_python_swallows_still_stops_the_study(tmp_path, capsys):
    """A KeyboardInterrupt raised where Python ignores exceptions (a GC callback) is not lost."""
    import gc

    spec = parse_study(small_ensemble(samples=6, duration=0.01))

    class Swallowing:
        """An executor whose first chunk is followed by a Ctrl-C that lands in a garbage-collector callback."""

        def map_unordered(self, fn, args_list):
            def callback(phase, info):
                os.kill(os.getpid(), signal.SIGINT)  # raised here, in the callback: Python prints and ignores it

            for i, a in enumerate(args_list):
                yield i, fn(*a)
                if i == 0:
                    gc.callbacks.append(callback)
                    try:
                        gc.collect()
                    finally:
                        gc.callbacks.remove(callback)

        def close(self):
            pass

    from par4.studies.runner import run_chunks
    from par4.studies.storage import StudyStore

    store = StudyStore(tmp_path / "s")
    store.open(spec, resume=False)
    chunks = [(k, u[:2]) for k, u in plan_chunks(spec)][:3]
    assert len(chunks) == 3
    with pytest.raises(KeyboardInterrupt):
        run_chunks(Swallowing(), store, spec, "ensemble", chunks)
    # the Ctrl-C was swallowed while the second chunk ran: that chunk is kept, and the study stops before the third
    assert len(store.done("ensemble")) == 2
    assert "Exception ignored" not in capsys.readouterr().err  # no traceback of the swallowed Ctrl-C either


# ---- Dask -------------------------------------------------------------------------


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def dask_cluster(tmp_path):
    """A real ``dask scheduler`` and ``dask worker`` on 127.0.0.1, as subprocesses."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ)
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=env, cwd=tmp_path)]
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", addr, "--nworkers", "2", "--nthreads",
                                       "1", "--no-dashboard"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, env=env, cwd=tmp_path))
        from dask.distributed import Client

        with Client(addr, timeout=60) as c:
            c.wait_for_workers(2, timeout=60)
        yield addr
    finally:
        for p in reversed(procs):  # the worker first, while its scheduler still answers
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_results_identical_on_a_local_cluster_a_real_scheduler_and_inline(tmp_path, dask_cluster):
    spec = small_ensemble(samples=4, duration=0.1)
    local = load(run_study(spec, tmp_path / "local", workers=2))
    remote = load(run_study(spec, tmp_path / "remote", scheduler=dask_cluster))
    inline = load(run_study(spec, tmp_path / "inline", executor="inline"))
    frames_equal(local, remote)
    frames_equal(local, inline)
    assert (local.status == "completed").all() and local.rmse.gt(0).all()


# ---- the shipped examples, the CLI, progress ------------------------------------------


def test_shipped_ensemble_runs_and_reports(tmp_path):
    from par4.cli import main

    out = tmp_path / "ens"
    assert main(["study", "run", str(EXAMPLES / "ensemble.toml"), "--out", str(out), "--samples", "3",
                 "--workers", "2", "--quiet"]) == 0
    df = load(out)
    assert len(df) == 9 and set(df.controller) == {"apd", "anpd", "nanpd"}
    from par4.studies.report import report

    data, text = report(out)
    assert data["complete"] and "paired comparisons" in text
    pairs = {(p["a"], p["b"]): p for p in data["groups"][0]["pairs"]}
    assert set(pairs) == {("apd", "anpd"), ("apd", "nanpd"), ("anpd", "nanpd")}
    assert pairs[("anpd", "nanpd")]["metrics"]["rmse"]["verdict"] in ("A better", "B better", "not distinguishable")
    assert main(["study", "run", str(EXAMPLES / "ensemble.toml"), "--out", str(out), "--quiet"]) == 2


def test_report_json(tmp_path, capsys):
    from par4.cli import main

    out = run_study(small_ensemble(samples=3, duration=0.02), tmp_path / "s", executor="inline")
    assert main(["study", "report", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["runs"] == 9 and data["groups"][0]["controllers"]["apd"]["metrics"]["rmse"]["n"] == 3


def test_shipped_tune_gives_each_controller_the_same_budget_and_writes_runnable_best_gains(tmp_path):
    spec = load_study(EXAMPLES / "tune.toml")
    assert spec.tune["sampler"] in ("cmaes", "tpe") and set(spec.controllers) == {"apd", "anpd", "nanpd", "ctc"}
    small = replace(spec, scenario={**spec.scenario, "simulation": {**spec.scenario["simulation"], "duration": 0.1}},
                    tune={**spec.tune, "ensemble": 2, "evaluate": 3, "batch": 2})
    out = run_study(small, tmp_path / "t", samples=3, workers=2)
    df = load(out)
    tune = df[df.phase == "tune"]
    assert tune.groupby("controller").trial.nunique().to_dict() == {"apd": 3, "anpd": 3, "nanpd": 3, "ctc": 3}
    assert (tune.groupby(["controller", "trial"]).size() == 2).all()
    assert len(df[df.phase == "evaluate"]) == 12
    from par4.cli import main
    from par4.simulation.scenario import load_scenario_file

    best = json.loads((out / "best" / "best.json").read_text())
    for label in ("apd", "anpd", "nanpd", "ctc"):
        cfg = load_scenario_file(out / "best" / f"{label}.toml")
        assert cfg["gains"][label]["kp"][0] == pytest.approx(best[label]["params"]["kp"])
    assert main(["simulate", "--config", str(out / "best" / "ctc.toml"), "--controller", "ctc",
                 "--duration", "0.01"]) == 0


def test_shipped_mujoco_tune_is_the_realism_studys_every_option_with_a_noise_seed_per_start(tmp_path):
    from par4.studies.runner import unit_scenario
    from par4.paper.validation import REALISM_VARIANTS

    spec = load_study(EXAMPLES / "tune_mujoco.toml")
    plain = load_study(EXAMPLES / "tune.toml")
    assert spec.tune == plain.tune | {"evaluate": spec.tune["evaluate"]}  # the same budget, search and objective
    base = spec.base_scenario("anpd")
    assert base.settings.plant == "mujoco"
    everything = dict(REALISM_VARIANTS)["all together"]
    assert {k: getattr(base.mujoco, k) for k in everything if k != "seed"} == {
        k: v for k, v in everything.items() if k != "seed"}
    scs = [unit_scenario(spec, ("tune", 0, i, "apd", 0, None))[1] for i in (0, 1)]
    assert scs[0].mujoco.seed != scs[1].mujoco.seed and scs[0].settings.start != scs[1].settings.start
    small = replace(spec, controllers=("apd", "ctc"),
                    scenario={**spec.scenario, "simulation": {**spec.scenario["simulation"], "duration": 0.003}},
                    tune={**spec.tune, "ensemble": 1, "evaluate": 1, "batch": 2,
                          "space": {k: spec.tune["space"][k] for k in ("apd", "ctc")}})
    out = run_study(small, tmp_path / "t", samples=2, executor="inline")
    df = load(out)
    assert set(df.status) == {"completed"} and len(df) == 6
    assert set(json.loads((out / "best" / "best.json").read_text())) == {"apd", "ctc"}
    fal = load_study(EXAMPLES / "tune_mujoco_fal.toml")  # the same study, fal's widths searched too
    widths = {"delta1": {"low": 1e-5, "high": 1e-2, "log": True}, "delta2": {"low": 1e-3, "high": 1.0, "log": True}}
    assert fal.tune["space"] == {k: v | widths if k in ("anpd", "nanpd") else v for k, v in spec.tune["space"].items()}
    assert (fal.scenario, fal.distributions, fal.seed, fal.controllers) == (
        spec.scenario, spec.distributions, spec.seed, spec.controllers)



def test_shipped_stateful_tune_is_the_mujoco_tune_with_the_laws_with_memory_beside():
    spec = load_study(EXAMPLES / "tune_stateful.toml")
    mj = load_study(EXAMPLES / "tune_mujoco.toml")
    assert spec.controllers == ("apd", "anpd", "ctc", "pid", "adrc", "joint_pid")
    assert (spec.scenario, spec.distributions, spec.seed, spec.metrics) == (
        mj.scenario, mj.distributions, mj.seed, mj.metrics)
    drop = lambda t: {k: v for k, v in t.items() if k != "space"}  # noqa: E731
    assert drop(spec.tune) == drop(mj.tune)  # the same budget, sampler, objective and constraints
    assert set(spec.tune["space"]) == set(spec.controllers)
    for law in ("apd", "anpd", "ctc"):  # the laws of both studies search the same box
        assert spec.tune["space"][law] == mj.tune["space"][law]

def test_tune_resume_after_an_interrupt_equals_an_uninterrupted_campaign(tmp_path):
    spec = load_study(EXAMPLES / "tune.toml")
    spec = replace(spec, controllers=("apd", "nanpd"),
                   scenario={**spec.scenario, "simulation": {**spec.scenario["simulation"], "duration": 0.03}},
                   tune={**spec.tune, "trials": 5, "ensemble": 2, "evaluate": 2, "batch": 2, "sampler": "tpe",
                         "space": {k: spec.tune["space"][k] for k in ("apd", "nanpd")}})
    full = load(run_study(spec, tmp_path / "full", executor="inline"))

    def stop(phase, key, rows, seen=[]):
        seen.append(key)
        if len(seen) in (3, 8):
            raise KeyboardInterrupt

    with pytest.raises(StudyInterrupted):
        run_study(spec, tmp_path / "cut", executor="inline", on_chunk=stop)
    with pytest.raises(StudyInterrupted):
        run_study(spec, tmp_path / "cut", executor="inline", on_chunk=stop, resume=True)
    run_study(spec, tmp_path / "cut", executor="inline", resume=True)
    frames_equal(load(tmp_path / "cut"), full)
    assert (json.loads((tmp_path / "cut" / "best" / "best.json").read_text())
            == json.loads((tmp_path / "full" / "best" / "best.json").read_text()))


def test_tune_evaluate_resumed_under_another_chunk_size_neither_redoes_nor_skips_a_sample(tmp_path, monkeypatch):
    """A study interrupted in its evaluate phase and resumed by a par4 whose default chunk size differs."""
    import par4.studies.runner as runner

    spec = load_study(EXAMPLES / "tune.toml")
    spec = replace(spec, controllers=("apd",),
                   scenario={**spec.scenario, "simulation": {**spec.scenario["simulation"], "duration": 0.02}},
                   tune={**spec.tune, "trials": 2, "ensemble": 1, "evaluate": 7, "batch": 2, "sampler": "tpe",
                         "space": {"apd": spec.tune["space"]["apd"]}})
    full = load(run_study(spec, tmp_path / "full", executor="inline"))
    monkeypatch.setattr(runner, "MIN_CHUNK", 2)
    monkeypatch.setattr(runner, "MAX_CHUNK", 2)

    def stop(phase, key, rows):
        if phase == "evaluate":
            raise KeyboardInterrupt  # after the first evaluate chunk (samples 0-1) is stored

    with pytest.raises(StudyInterrupted):
        run_study(spec, tmp_path / "cut", executor="inline", on_chunk=stop)
    monkeypatch.setattr(runner, "MIN_CHUNK", 3)
    monkeypatch.setattr(runner, "MAX_CHUNK", 3)
    ran = []
    run_study(spec, tmp_path / "cut", executor="inline", resume=True,
              on_chunk=lambda p, k, rows: ran.extend(r["sample_id"] for r in rows if p == "evaluate"))
    assert sorted(ran) == [2, 3, 4, 5, 6]  # the stored samples 0-1 are not run again
    cut = load(tmp_path / "cut")
    assert sorted(cut[cut.phase == "evaluate"].sample_id) == list(range(7))  # none twice, none missing
    frames_equal(cut, full)


def test_default_chunks_hold_a_lockstep_chunk_and_give_every_worker_tasks():
    from par4.studies.runner import TASKS_PER_WORKER, default_chunk

    spec = replace(parse_study(small_ensemble(samples=3, duration=0.02)), chunk_size=None)
    assert default_chunk(spec, 1000) == 64 and default_chunk(spec, 10_000) == 157 and default_chunk(spec, 10**6) == 256
    assert default_chunk(spec, 1000, workers=2) == 64  # 16 tasks: 8 a worker
    assert default_chunk(spec, 100, workers=2) == 13  # 8 tasks of 13, not 2 of 64
    assert default_chunk(spec, 1000, workers=32) == 8  # 125 tasks: about 4 a worker
    assert default_chunk(spec, 10, workers=32) == 4  # never below the lockstep kernel's smallest group
    for n, w in ((100, 2), (1000, 32), (5000, 8), (777, 5)):
        assert -(-n // default_chunk(spec, n, workers=w)) >= (TASKS_PER_WORKER - 1) * w
    assert default_chunk(replace(spec, chunk_size=7), 1000, workers=32) == 7  # the spec's own size wins


def test_progress_plain_lines_and_quiet():
    s = StringIO()
    p = Progress(10, label="x", stream=s, interval=0.0)
    p.update(["completed"] * 4)
    p.update(["completed", "diverged"] * 3)
    p.close()
    lines = s.getvalue().splitlines()
    assert lines[0].startswith("x: 0/10 runs") and lines[-1].startswith("x: 10/10 runs (100 %)")
    assert "completed 7, diverged 3" in lines[-1] and "ETA" in lines[-1]
    q = StringIO()
    p = Progress(10, quiet=True, stream=q)
    p.update(["completed"] * 10)
    p.close()
    assert q.getvalue() == ""


@pytest.mark.parametrize("modname", ["par4.studies", "par4.studies.spec", "par4.studies.distributions",
                                     "par4.studies.runner", "par4.studies.storage", "par4.studies.stats",
                                     "par4.studies.progress", "par4.studies.tune", "par4.studies.report",
                                     "par4.studies.cli"])
def test_study_modules_document_their_public_names(modname):
    import importlib
    import inspect

    mod = importlib.import_module(modname)
    assert mod.__doc__, modname
    for name in mod.__all__:
        obj = getattr(mod, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            assert obj.__doc__ and obj.__doc__.strip(), f"{modname}.{name} has no docstring"


def test_the_realism_example_draws_a_noise_seed_per_sample():
    from par4.studies.runner import run_unit

    spec = load_study(EXAMPLES / "realism.toml")
    assert spec.base_scenario("apd").settings.plant == "mujoco"
    short = replace(spec, scenario={**spec.scenario, "simulation": {"duration": 0.002, "plant": "mujoco"}})
    rows = [run_unit(short, ("ensemble", 0, i, "apd", -1, None)) for i in (0, 1)]
    assert rows[0]["mujoco.seed"] != rows[1]["mujoco.seed"] and rows[0]["status"] == "completed"


def test_the_delay_example_nudges_each_start_and_delays_the_torque():
    from par4.studies.runner import run_unit, unit_scenario

    spec = load_study(EXAMPLES / "delay.toml")
    base = spec.base_scenario("anpd")
    assert base.settings.plant == "mujoco" and base.mujoco.delay == 2
    scs = [unit_scenario(spec, ("ensemble", 0, i, "anpd", -1, None))[1] for i in (0, 1)]
    d = [abs(sc.settings.start[k] - base.settings.start[k]) for sc in scs for k in (0, 1)]
    assert 0 < max(d) <= 1e-9 and scs[0].settings.start != scs[1].settings.start
    short = replace(spec, scenario={**spec.scenario, "simulation": {**spec.scenario["simulation"], "duration": 0.002}})
    assert run_unit(short, ("ensemble", 0, 0, "apd", -1, None))["status"] == "completed"


def test_progress_bar_on_a_terminal():
    class Terminal(StringIO):
        def isatty(self):
            return True

    s = Terminal()
    p = Progress(10, label="x", stream=s)
    p.update(["completed"] * 3 + ["diverged"])
    p.close()
    assert "4/10" in s.getvalue() and "completed 3, diverged 1" in s.getvalue()


def test_a_refused_runs_metrics_are_nulls_in_the_parquet_files(tmp_path):
    # a Parquet reader other than par4's (pyarrow, duckdb, polars) skips them in its aggregates
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    spec = {"study": {"kind": "grid", "name": "g", "seed": 1, "samples": 1, "controllers": ["apd"]},
            "scenario": {"simulation": {"duration": 0.01}},
            "grid": {"simulation.start": [[-0.15, 0.0, -0.53], [0.0, 0.0, -0.2]]}}
    d = run_study(spec, tmp_path / "g", executor="inline")
    t = pq.read_table(sorted((d / "rows").glob("*.parquet")))
    status = t.column("status").to_pylist()
    assert sorted(status) == ["completed", "refused"]
    assert t.column("rmse").null_count == 1 and t.column("message").null_count == 0
    assert pc.mean(t.column("rmse")).as_py() == load(d).rmse.mean()
    # a chunk of refused runs only: its metric columns stay double, readable with the others in any order
    one = run_study({**spec, "study": {**spec["study"], "chunk_size": 1}}, tmp_path / "one", executor="inline")
    files = sorted((one / "rows").glob("*.parquet"))
    assert len(files) == 2
    for order in (files, files[::-1]):
        t = pq.read_table(order)
        assert str(t.schema.field("rmse").type) == "double" and t.column("rmse").null_count == 1
    assert str(load(one).rmse.dtype) == "float64"


def test_resume_refuses_a_users_controller_whose_module_changed(tmp_path, monkeypatch):
    from par4.studies.storage import StudyStore

    src = (Path(__file__).resolve().parents[1] / "examples" / "custom_controller.py").read_text()
    src = src.replace('name: ClassVar[str] = "sliding_pd"', 'name: ClassVar[str] = "sliding_pd_resume_test"')
    src = src.replace("@register\n", "")
    mod = tmp_path / "mylaw_resume.py"
    mod.write_text(src)
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = parse_study(small_ensemble(samples=2, controllers=["apd", "mylaw_resume:SlidingPD"]))
    StudyStore(tmp_path / "s").open(spec, resume=False)
    assert json.loads((tmp_path / "s" / "study.json").read_text())["user_code"]["mylaw_resume:SlidingPD"]
    StudyStore(tmp_path / "s").open(spec.with_samples(4), resume=True)  # unchanged: it grows
    mod.write_text(src.replace("kp: Any = 2e4", "kp: Any = 3e4"))
    with pytest.raises(ConfigError, match="module of controller 'mylaw_resume:SlidingPD' changed"):
        StudyStore(tmp_path / "s").open(spec.with_samples(4), resume=True)


def test_samples_with_nothing_to_sample_are_refused():
    # the runs are deterministic: several samples without distributions would be copies counted as draws
    spec = {"study": {"kind": "ensemble", "samples": 3, "controllers": ["apd"]},
            "scenario": {"simulation": {"duration": 0.01}}}
    with pytest.raises(ConfigError, match=r"study.samples = 3: with no \[distributions\] every sample is the same run"):
        parse_study(spec)
    one = parse_study({**spec, "study": {**spec["study"], "samples": 1}})
    with pytest.raises(ConfigError, match="--samples = 5: with no"):
        one.with_samples(5)
    grid = {"study": {"kind": "grid", "controllers": ["apd"]}, "scenario": {"simulation": {"duration": 0.01}},
            "grid": {"simulation.distribution": ["pinv", "magic"]}}
    with pytest.raises(ConfigError, match="grid.simulation.distribution = 'magic': no cell it is in builds"):
        parse_study(grid)  # a value that fails in every cell is refused up front, not stored as refused rows
    # a value valid only with another key's is not: the failing combinations are refused rows of their own
    combos = {**grid, "grid": {"simulation.distribution": ["pinv", "preload"], "simulation.preload": [0.0, 5.0]}}
    assert len(parse_study(combos).grid_cells()) == 4


def test_a_study_resumed_with_fewer_samples_says_it_cannot_shrink(tmp_path):
    from par4.studies.storage import StudyStore

    spec = parse_study(small_ensemble(samples=4))
    StudyStore(tmp_path / "s").open(spec, resume=False)
    with pytest.raises(ConfigError, match="the study has 4 samples and --samples asks for 2; a study grows but does not"):
        StudyStore(tmp_path / "s").open(spec.with_samples(2), resume=True)


def test_the_report_table_fits_a_long_controller_label():
    from par4.studies.stats import format_statistics

    one = {"n": 2, "mean": 1.0, "median": 1.0, "std": 0.0, "mean_ci": [1.0, 1.0], "median_ci": [1.0, 1.0]}
    ctrls = {c: {"status": {"completed": 2}, "metrics": {"rmse": one}} for c in ("apd", "examples.custom:SlidingPD")}
    stats = {"name": "s", "kind": "ensemble", "phase": "ensemble", "runs": 4, "metrics": ["rmse"],
             "groups": [{"inputs": {}, "cell": 0, "controllers": ctrls, "pairs": []}]}
    rows = [ln for ln in format_statistics(stats).splitlines() if ln.startswith("  ")]
    cols = {ln.index(" n") if "controller" in ln else ln.index(" 2 ") for ln in rows}  # the n column, every row
    assert len(cols) == 1, rows


def test_a_study_runs_with_fewer_collections_and_restores_the_collector(tmp_path):
    """The study's own process collects garbage every COMPILE_GC_THRESHOLD allocations while it runs, as before after."""
    import gc

    from par4.compiling import COMPILE_GC_THRESHOLD

    before = gc.get_threshold()
    seen = []
    try:
        gc.set_threshold(800, *before[1:])
        run_study(small_ensemble(samples=2, duration=0.01), tmp_path / "s", executor="inline",
                  on_chunk=lambda phase, key, rows: seen.append(gc.get_threshold()[0]))
        assert seen and set(seen) == {COMPILE_GC_THRESHOLD}, seen
        assert gc.get_threshold()[0] == 800
    finally:
        gc.set_threshold(*before)
