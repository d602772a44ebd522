"""What a study prints and reports: the status counts (at the end, while it runs, resumed), the terminal bar,
and the report's figures that one value cannot give (std and intervals of n < 2, a percent of B = 0)."""

import json
import math
import re
import time
import tomllib
from collections import Counter
from dataclasses import replace
from io import StringIO
from pathlib import Path

import numpy as np
import pytest

from par4.io import dumps
from par4.studies import load, run_study
from par4.studies.progress import Progress
from par4.studies.runner import StudyInterrupted
from par4.studies.spec import load_study
from par4.studies.stats import bootstrap_ci, format_statistics, paired_comparison, summarize
from par4.studies.study import stored_statuses

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "studies"

START = [-0.145, 0.0, -0.53]


def tiny_ensemble(samples=1, controllers=("apd", "anpd", "nanpd"), start=START, duration=0.002):
    return {
        "study": {"kind": "ensemble", "name": "tiny", "seed": 3, "samples": samples,
                  "controllers": list(controllers), "chunk_size": 1, "bootstrap": 200},
        "scenario": {"simulation": {"duration": duration, "start": list(start)}},
        "distributions": {
            "simulation.start[0]": {"dist": "uniform", "low": -1e-9, "high": 1e-9, "mode": "offset"},
        },
    }


def tiny_tune(duration=0.002):
    """The shipped tuning study, two controllers, 3 trials of 2 samples (batch 2: two rounds), 2 evaluated."""
    spec = load_study(EXAMPLES / "tune.toml")
    return replace(spec, controllers=("apd", "nanpd"),
                   scenario={**spec.scenario, "simulation": {**spec.scenario["simulation"], "duration": duration}},
                   tune={**spec.tune, "trials": 3, "ensemble": 2, "evaluate": 2, "batch": 2, "sampler": "tpe",
                         "space": {k: spec.tune["space"][k] for k in ("apd", "nanpd")}})


TUNE_TOTAL = 2 * 3 * 2 + 2 * 2  # controllers x trials x ensemble + controllers x evaluate


def counts_of(line: str) -> Counter:
    """The status counts at the end of a plain progress line ("...; completed 12, diverged 4")."""
    _, _, tail = line.partition("; ")
    return Counter({m[1]: int(m[2]) for m in re.finditer(r"(\w+) (\d+)", tail)})


class Terminal(StringIO):
    def isatty(self):
        return True


# ---- 1. the final status counts of a tuning study ----------------------------------


def test_a_tuning_studys_stored_statuses_count_its_trials_and_its_evaluation(tmp_path):
    out = run_study(tiny_tune(), tmp_path / "t", executor="inline")
    counts = stored_statuses(out)
    assert counts is not None and sum(counts.values()) == TUNE_TOTAL
    assert counts == Counter(load(out)["status"])  # the tune and the evaluate phases' runs


def test_par4_study_run_prints_a_tuning_studys_status_counts_at_the_end(tmp_path, monkeypatch, capsys):
    import tomli_w

    import par4.studies.study as study
    from par4.cli import main

    data = tomllib.loads((EXAMPLES / "tune.toml").read_text())
    data["study"]["controllers"] = ["apd"]
    data["scenario"]["simulation"]["duration"] = 0.002
    data["tune"] |= {"trials": 2, "ensemble": 1, "evaluate": 2, "batch": 2, "sampler": "tpe",
                     "space": {"apd": data["tune"]["space"]["apd"]}}
    path = tmp_path / "tune.toml"
    path.write_text(tomli_w.dumps(data))
    real = study.run_study
    monkeypatch.setattr(study, "run_study", lambda *a, **kw: real(*a, **{**kw, "executor": "inline"}))  # no cluster
    main(["study", "run", str(path), "--out", str(tmp_path / "t")])
    err = capsys.readouterr().err.splitlines()
    runs = [ln for ln in err if ln.startswith("runs: ")]
    assert runs, err
    df = load(tmp_path / "t")
    said = Counter({st: int(n) for n, st in (part.split() for part in runs[-1][len("runs: "):].split(", "))})
    assert said == Counter(df["status"]) and len(df) == 4  # "runs: 4 completed"


# ---- 2. a resumed tuning study's running counts ------------------------------------


def test_a_resumed_tuning_studys_progress_counts_the_runs_stored_before(tmp_path):
    spec = tiny_tune()
    s = StringIO()
    run_study(spec, tmp_path / "full", executor="inline", quiet=False, progress_stream=s)
    full = s.getvalue().splitlines()[-1]
    assert full.startswith(f"{spec.name}: {TUNE_TOTAL}/{TUNE_TOTAL} runs")

    seen = []

    def stop(phase, key, rows):
        seen.append(key)
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(StudyInterrupted) as info:
        run_study(spec, tmp_path / "cut", executor="inline", on_chunk=stop)
    before = info.value.done
    assert 0 < before < TUNE_TOTAL
    s = StringIO()
    run_study(spec, tmp_path / "cut", executor="inline", resume=True, quiet=False, progress_stream=s)
    lines = s.getvalue().splitlines()
    assert lines[0].startswith(f"{spec.name}: {before}/{TUNE_TOTAL} runs")
    assert sum(counts_of(lines[0]).values()) == before  # the stored runs, counted from the first line
    assert lines[-1].startswith(f"{spec.name}: {TUNE_TOTAL}/{TUNE_TOTAL} runs")
    assert counts_of(lines[-1]) == counts_of(full) == Counter(load(tmp_path / "cut")["status"])


# ---- 3. the terminal bar shows the counts of the runs it counts ---------------------


def last_draw(stream) -> str:
    return stream.getvalue().split("\r")[-1]


def test_the_terminal_bar_shows_the_counts_of_the_runs_it_counts():
    s = Terminal()
    p = Progress(10, label="x", stream=s)
    try:
        time.sleep(0.15)  # past tqdm's mininterval: update() redraws the bar
        p.update(["completed"] * 3 + ["diverged"])
        draw = last_draw(s)
        assert "4/10" in draw and "completed 3, diverged 1" in draw, draw
        time.sleep(0.15)
        p.update(["completed"] * 6)
        draw = last_draw(s)
        assert "10/10" in draw and "completed 9, diverged 1" in draw, draw
    finally:
        p.close()


def test_a_resumed_studys_bar_shows_the_stored_counts_from_its_first_draw():
    s = Terminal()
    p = Progress(30, done=6, label="x", stream=s, counts={"completed": 5, "diverged": 1})
    try:
        draw = last_draw(s)
        assert "6/30" in draw and "completed 5, diverged 1" in draw, draw
    finally:
        p.close()


# ---- 4. no interval of one value; n/a, not nan -------------------------------------


def test_one_value_has_no_std_and_no_interval():
    s = summarize([5.0])
    assert s["n"] == 1 and s["mean"] == 5.0 and s["median"] == 5.0
    assert math.isnan(s["std"]) and all(math.isnan(v) for v in s["mean_ci"] + s["median_ci"])
    x = np.array([1.0, 2.0, 4.0, 8.0])  # two values and more: the same figures as before
    s = summarize(x, n_boot=300, seed=5)
    assert s["std"] == float(np.std(x, ddof=1))
    assert s["mean_ci"] == list(bootstrap_ci(x, "mean", n_boot=300, seed=5))
    assert s["median_ci"] == list(bootstrap_ci(x, "median", n_boot=300, seed=6))


def test_one_pair_has_no_interval_of_the_improvement_and_is_not_distinguishable():
    r = paired_comparison([1.0], [3.0], n_boot=200)
    assert r["n_both_completed"] == 1 and r["median_improvement"] == 2.0 and r["median_improvement_pct"] > 0
    assert all(math.isnan(v) for v in r["median_improvement_ci"] + r["median_improvement_pct_ci"])
    assert r["verdict"] == "not distinguishable"
    # one sample where both completed among many where only A did: the win rate decides, as with none
    a, b = np.linspace(1.0, 2.0, 12), np.linspace(1.0, 2.0, 12) - 0.5
    ok_b = np.zeros(12, bool)
    ok_b[0] = True  # B lower on its one completed sample
    r = paired_comparison(a, b, np.ones(12, bool), ok_b, n_boot=200)
    assert r["n_both_completed"] == 1 and all(math.isnan(v) for v in r["median_improvement_ci"])
    assert r["win_rate_ci"][0] > 0.5 and r["verdict"] == "A better"
    assert paired_comparison(a, b, np.ones(12, bool), np.zeros(12, bool))["verdict"] == "A better"  # unchanged


def test_the_report_of_one_sample_says_n_a_and_its_json_null(tmp_path):
    from par4.studies.report import report

    out = run_study(tiny_ensemble(samples=1), tmp_path / "e", executor="inline")
    data, text = report(out)
    js = json.loads(dumps(data))
    for c in ("apd", "anpd", "nanpd"):
        m = js["groups"][0]["controllers"][c]["metrics"]["rmse"]
        assert m["n"] == 1 and m["mean"] is not None
        assert m["std"] is None and m["mean_ci"] == [None, None] and m["median_ci"] == [None, None]
        assert set(m) == {"n", "mean", "median", "std", "mean_ci", "median_ci"}  # the schema as before
    for p in js["groups"][0]["pairs"]:
        r = p["metrics"]["rmse"]
        assert r["n_both_completed"] == 1 and r["median_improvement_ci"] == [None, None]
        assert r["median_improvement_pct_ci"] == [None, None] and r["verdict"] == "not distinguishable"
    assert not re.search(r"\bnan\b", text), text  # (nanpd is a controller)
    rows = [ln.split() for ln in text.splitlines() if ln.startswith("  apd ") and " vs " not in ln]
    assert rows and all(r[1] == "1" and r[4:] == ["n/a", "n/a", "n/a"] for r in rows), rows
    pair = next(ln for ln in text.splitlines() if ln.startswith("  apd vs anpd, rmse:"))
    assert re.search(r"median improvement \S+ \[n/a\], \S+ % \[n/a\] -> not distinguishable$", pair), pair
    assert not re.search(r"\[([^,\]]+), \1\]", pair), pair  # no zero-width interval [x, x]


def test_an_improvement_in_percent_of_a_zero_b_is_n_a():
    a, b = np.linspace(0.1, 0.6, 6), np.zeros(6)  # B (apd, say: a saturated fraction) 0 on every sample
    r = paired_comparison(a, b, n_boot=200)
    assert math.isnan(r["median_improvement_pct"]) and all(math.isnan(v) for v in r["median_improvement_pct_ci"])
    one = summarize(a, n_boot=200)
    ctrls = {c: {"status": {"completed": 6}, "metrics": {"saturated_fraction": one}} for c in ("anpd", "apd")}
    stats = {"name": "s", "kind": "ensemble", "phase": "ensemble", "runs": 12, "metrics": ["saturated_fraction"],
             "groups": [{"inputs": {}, "cell": 0, "controllers": ctrls,
                         "pairs": [{"a": "anpd", "b": "apd", "metrics": {"saturated_fraction": r}}]}]}
    text = format_statistics(stats)
    assert not re.search(r"\bnan\b", text), text  # (nanpd is a controller)
    pair = next(ln for ln in text.splitlines() if "anpd vs apd" in ln)
    assert re.search(r"median improvement -0\.35 \[\S+, \S+\], n/a -> apd better$", pair), pair
    assert json.loads(dumps(r))["median_improvement_pct"] is None  # JSON: null, as before


def test_the_ensembles_summary_of_a_controller_with_no_completed_run_says_n_a(tmp_path):
    from par4.paper.reproduce import _variant_rows

    d = run_study(tiny_ensemble(samples=2, start=[0.0, 0.0, -0.2]), tmp_path / "e", executor="inline")
    assert set(load(d)["status"]) != {"completed"}
    _, cells, claims = _variant_rows("stopped", d)
    assert not any(re.search(r"\bnan\b", c) for c in cells + claims), cells + claims
    d = run_study(tiny_ensemble(samples=1), tmp_path / "one", executor="inline")  # one start: no interval
    _, cells, claims = _variant_rows("one", d)
    assert not any(re.search(r"\bnan\b|\[([^,\]]+), \1\]", c) for c in cells + claims), cells + claims
