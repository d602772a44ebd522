"""A study directory that cannot lie: one writer at a time, every row what ran, chunks checked before
they are trusted, every process gone when the command is."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from par4.io import OutputError
from par4.studies import load, run_study


def _spec(samples=4, controllers=("apd",), chunk=2, **tables):
    spec = {
        "study": {
            "kind": "ensemble",
            "name": "t",
            "seed": 1,
            "samples": samples,
            "controllers": list(controllers),
            "chunk_size": chunk,
        },
        "scenario": {"simulation": {"duration": 0.002, "start": [-0.15, 0.0, -0.53]}},
        "distributions": {"simulation.start[0]": {"dist": "uniform", "low": -1e-9, "high": 1e-9, "mode": "offset"}},
    }
    spec.update(tables)
    return spec


def _hold_lock(path):
    """A second process holding the writer's lock of ``path`` until its stdin closes."""
    code = textwrap.dedent(
        f"""
        import sys
        from par4.io import output_lock
        with output_lock({str(path)!r}):
            print("held", flush=True)
            sys.stdin.read()
        """
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


# ---- one writer --------------------------------------------------------------


@pytest.mark.parametrize("resume", [False, True])
def test_a_second_writer_of_a_study_directory_is_refused_and_writes_nothing(tmp_path, resume):
    out = tmp_path / "s"
    if resume:
        run_study(_spec(samples=2), out, executor="inline")
    before = sorted(p.name for p in (out / "rows").iterdir()) if resume else None
    holder = _hold_lock(out)
    try:
        with pytest.raises(OutputError, match="another par4 process is writing this directory"):
            run_study(_spec(samples=6), out, executor="inline", resume=resume)
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    if resume:
        assert sorted(p.name for p in (out / "rows").iterdir()) == before
        assert len(load(out)) == 2
    else:
        assert not out.exists()
    run_study(_spec(samples=6), out, executor="inline", resume=resume)  # the lock gone: it runs
    assert len(load(out)) == 6


# ---- every row is what ran: one input per value ------------------------------

from par4.errors import ConfigError  # noqa: E402
from par4.studies.spec import parse_study  # noqa: E402

NUDGE = {"dist": "uniform", "low": -1e-6, "high": 1e-6, "mode": "offset"}


def _grid(**tables):
    spec = _spec(samples=2, controllers=("apd", "anpd"), **tables)
    spec["study"]["kind"] = "grid"
    return spec


@pytest.mark.parametrize(
    ("tables", "first", "second"),
    [
        (
            {"distributions": {"simulation.start": NUDGE, "simulation.start[0]": NUDGE}},
            "distributions.simulation.start",
            "distributions.simulation.start[0]",
        ),
        (
            {
                "distributions": {
                    "controller.kp": {"dist": "uniform", "low": 1e4, "high": 2e4},
                    "controllers.apd.kp": {"dist": "uniform", "low": 1e4, "high": 2e4},
                }
            },
            "distributions.controller.kp",
            "distributions.controllers.apd.kp",
        ),
        (
            {"distributions": {"start": NUDGE, "simulation.start[1]": NUDGE}},
            "distributions.start",
            "distributions.simulation.start[1]",
        ),
    ],
)
def test_two_draws_of_one_value_are_refused_naming_both(tables, first, second):
    spec = _spec(controllers=("apd", "anpd"))
    spec.update(tables)
    with pytest.raises(ConfigError) as info:
        parse_study(spec)
    assert first in str(info.value) and second in str(info.value) and "keep one" in str(info.value)


def test_a_grid_axis_and_a_distribution_on_one_key_are_refused_naming_both():
    spec = _grid(
        grid={"controller.kp": [1e4, 2e4]},
        distributions={"controller.kp": {"dist": "uniform", "low": 1e4, "high": 2e4}},
    )
    with pytest.raises(ConfigError, match=r"grid\.controller\.kp and distributions\.controller\.kp: both set"):
        parse_study(spec)
    spec = _grid(
        grid={"simulation.start": [[-0.15, 0.0, -0.53], [-0.14, 0.0, -0.53]]},
        distributions={"simulation.start[2]": NUDGE},
    )
    with pytest.raises(ConfigError, match=r"grid\.simulation\.start and distributions\.simulation\.start\[2\]"):
        parse_study(spec)


def test_different_elements_and_different_controllers_gains_are_accepted():
    parse_study(_spec(distributions={"simulation.start[0]": NUDGE, "simulation.start[1]": NUDGE}))
    gain = {"dist": "uniform", "low": 1e4, "high": 2e4}
    parse_study(
        _spec(controllers=("apd", "anpd"), distributions={"controllers.apd.kp": gain, "controllers.anpd.kp": gain})
    )


def test_a_distribution_over_the_controller_is_refused():
    spec = _spec(controllers=("apd", "anpd"))
    spec["distributions"] = {"controller": {"dist": "choice", "values": ["apd", "anpd"]}}
    with pytest.raises(
        ConfigError,
        match=r"^distributions\.controller: the controller is not drawn or swept; "
        r"list the controllers in study\.controllers",
    ):
        parse_study(spec)


def test_a_base_file_is_checked_as_simulate_config_checks_it(tmp_path):
    (tmp_path / "base.toml").write_text("[simulaton]\nduration = 0.5\n")
    spec = _spec()
    spec["scenario"] = {"file": "base.toml", "simulation": {"duration": 0.002, "start": [-0.15, 0.0, -0.53]}}
    with pytest.raises(ConfigError, match=r"scenario\.file '.*base\.toml': simulaton: unknown key"):
        parse_study(spec, tmp_path)
    (tmp_path / "base.toml").write_text("[simulation]\nduration = 0.5\n")
    assert parse_study(spec, tmp_path).scenario["simulation"]["duration"] == 0.002


@pytest.mark.parametrize("value", [5, 1.5, True, ["base.toml"], ""])
def test_a_base_file_that_is_not_a_path_is_refused_by_name(value):
    spec = _spec()
    spec["scenario"] = {"file": value}
    with pytest.raises(ConfigError, match=r"^scenario\.file = .*: expected the path of a scenario file"):
        parse_study(spec)


# ---- every row is what ran: random specs -------------------------------------

import json  # noqa: E402

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from par4.studies.runner import _simulate  # noqa: E402
from par4.studies.spec import build_scenario, get_value, set_value  # noqa: E402

#: Keys a random spec draws or sweeps, each with a distribution and two grid values.
POOL = {
    "simulation.start": (
        {"dist": "uniform", "low": -1e-4, "high": 1e-4, "mode": "offset"},
        [[-0.15, 0.0, -0.53], [-0.145, 0.0, -0.53]],
    ),
    "simulation.start[0]": ({"dist": "normal", "mean": 0.0, "std": 1e-4, "mode": "offset"}, [-0.15, -0.14]),
    "simulation.start[2]": ({"dist": "uniform", "low": -1e-4, "high": 1e-4, "mode": "offset"}, [-0.53, -0.52]),
    "controller.kp": ({"dist": "uniform", "low": -0.2, "high": 0.2, "mode": "relative"}, [1e4, 3e4]),
    "controllers.apd.kp": ({"dist": "loguniform", "low": 1e4, "high": 4e4}, [1.5e4, 2.5e4]),
    "controllers.anpd.kd": ({"dist": "uniform", "low": 4e3, "high": 6e3}, [4.5e3, 5.5e3]),
    "simulation.duration": ({"dist": "uniform", "low": 0.001, "high": 0.003}, [0.001, 0.002]),
}


def _value_of(key):
    """(label or None for every controller, the value's key, element or None) of a key in POOL: the oracle."""
    base, _, idx = key.partition("[")
    lab = None
    if base.startswith("controllers."):
        _, lab, gain = base.split(".")
        base = f"controller.{gain}"
    return lab, base, int(idx[:-1]) if idx else None


def _clash(a, b):
    (la, ba, ia), (lb, bb, ib) = _value_of(a), _value_of(b)
    return ba == bb and (la is None or lb is None or la == lb) and (ia is None or ib is None or ia == ib)


def _missing(v):
    return v is None or (isinstance(v, float) and np.isnan(v))


def _cell_value(v):
    return tuple(json.loads(v)) if isinstance(v, str) and v.startswith("[") else v


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    drawn=st.lists(st.sampled_from(sorted(POOL)), max_size=3, unique=True),
    swept=st.lists(st.sampled_from(sorted(POOL)), max_size=2, unique=True),
    seed=st.integers(0, 2**31 - 1),
)
def test_every_stored_row_is_the_scenario_that_ran(tmp_path_factory, drawn, swept, seed):
    kind = "grid" if swept else "ensemble"
    spec = {
        "study": {
            "kind": kind,
            "name": "random",
            "seed": seed,
            "samples": 2 if drawn else 1,
            "controllers": ["apd", "anpd"],
        },
        "scenario": {"simulation": {"duration": 0.002, "start": [-0.15, 0.0, -0.53]}},
    }
    if drawn:
        spec["distributions"] = {k: POOL[k][0] for k in drawn}
    if swept:
        spec["grid"] = {k: POOL[k][1] for k in swept}
    setters = [*swept, *drawn] if swept else drawn
    clashes = [(a, b) for i, a in enumerate(setters) for b in setters[i + 1 :] if _clash(a, b)]
    if clashes:
        with pytest.raises(ConfigError) as info:
            parse_study(spec)
        msg = str(info.value)
        assert any(a in msg and b in msg for a, b in clashes), msg
        return
    checked = parse_study(spec)
    rows = load(run_study(spec, tmp_path_factory.mktemp("s") / "s", executor="inline"))
    assert len(rows) == len(checked.grid_cells()) * checked.samples * 2
    for r in rows.to_dict("records"):
        # the row's inputs alone, applied to the base scenario, give the run again: the same metrics
        sc = build_scenario(checked.scenario, r["controller"])
        given_ = [k for k in setters if not _missing(r.get(k))]  # another controller's gain: no input here
        for k in given_:
            sc = set_value(sc, k, _cell_value(r[k]), r["controller"])
        for k in given_:
            assert np.allclose(
                np.asarray(get_value(sc, k, r["controller"]), float),
                np.asarray(_cell_value(r[k]), float),
                rtol=0,
                atol=0,
            )
        again = _simulate(sc)
        assert again["status"] == r["status"]
        for m in ("rmse", "peak_torque", "rmse_x"):
            assert again[m] == r[m] or (np.isnan(again[m]) and np.isnan(r[m])), (k, m)


# ---- a study directory is checked before it is trusted ----------------------

import shutil  # noqa: E402

from par4.cli import main  # noqa: E402
from par4.studies.storage import StudyStore  # noqa: E402


def _chunks(out):
    return sorted((out / "rows").glob("*.parquet"))


def _copy_over(out, tmp_path):
    a, b, _ = _chunks(out)
    shutil.copyfile(a, b)  # b now holds a's rows: 2 samples twice, 2 missing
    return b


def _foreign(out, tmp_path):
    other = _spec(samples=6)
    other["study"]["seed"] = 99
    o = run_study(other, tmp_path / "other", executor="inline")
    victim = _chunks(out)[1]
    shutil.copyfile(_chunks(o)[1], victim)
    return victim


def _truncated(out, tmp_path):
    victim = _chunks(out)[2]
    victim.write_bytes(victim.read_bytes()[:-40])
    return victim


def _bit_flipped(out, tmp_path):
    import pyarrow.parquet as pq

    victim = _chunks(out)[0]
    meta = pq.ParquetFile(victim).metadata
    col = next(
        meta.row_group(0).column(i)
        for i in range(meta.num_columns)
        if meta.row_group(0).column(i).path_in_schema == "rmse"
    )
    data = bytearray(victim.read_bytes())
    data[col.data_page_offset + col.total_compressed_size - 2] ^= 0x10  # in the rmse page's values
    victim.write_bytes(bytes(data))
    return victim


def _repeated(out, tmp_path):
    # a second writer with another chunk size (another --workers): the same runs under another key
    store = StudyStore(out)
    rows = load(out)
    part = rows[rows.sample_id.isin([1, 2])].to_dict("records")
    return store.write_chunk("ensemble", "00000-000000001", part)


@pytest.mark.parametrize(
    ("corrupt", "words"),
    [
        (_copy_over, "holds the rows of chunk ensemble-00000-000000000 (a copy)"),
        (_foreign, "belongs to another study"),
        (_truncated, "cannot be read"),
        (_bit_flipped, "cannot be read"),
        (_repeated, "repeats 1 run that ensemble-00000-000000000.parquet holds"),
    ],
)
def test_a_corrupted_study_is_refused_by_name_and_resume_repairs_it(tmp_path, capsys, corrupt, words):
    spec = _spec(samples=6)
    clean = load(run_study(spec, tmp_path / "clean", executor="inline"))
    out = run_study(spec, tmp_path / "s", executor="inline")
    victim = corrupt(out, tmp_path)
    with pytest.raises(ConfigError) as info:
        load(out)
    msg = str(info.value)
    assert victim.name in msg and words in msg and "--resume" in msg, msg
    assert main(["study", "report", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and victim.name in err and "--resume" in err, err
    with pytest.warns(UserWarning, match=r"set aside in .*rejected.*their samples run again"):
        run_study(spec, out, executor="inline", resume=True)
    assert load(out).equals(clean)  # bit for bit the uninterrupted study
    assert main(["study", "report", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["complete"] is True
    assert (out / "rejected").is_dir() and any((out / "rejected").iterdir())


def test_a_missing_chunk_is_reported_incomplete_and_resume_runs_exactly_it(tmp_path, capsys):
    spec = _spec(samples=6)
    clean = load(run_study(spec, tmp_path / "clean", executor="inline"))
    out = run_study(spec, tmp_path / "s", executor="inline")
    _chunks(out)[1].unlink()
    assert main(["study", "report", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["complete"] is False and data["stored_runs"] == 4
    ran = []
    run_study(spec, out, executor="inline", resume=True, on_chunk=lambda p, k, rows: ran.append(k))
    assert ran == ["00000-000000002"] and load(out).equals(clean)


def test_each_chunk_records_its_study_and_runs(tmp_path):
    import pyarrow.parquet as pq

    from par4.studies.storage import CHUNK_META

    out = run_study(_spec(samples=4), tmp_path / "s", executor="inline")
    stored = json.loads((out / "study.json").read_text())
    for f in _chunks(out):
        meta = json.loads(pq.read_schema(f).metadata[CHUNK_META])
        assert meta["study"] == stored["growth_digest"] and meta["phase"] == "ensemble"
        assert f.name == f"ensemble-{meta['key']}.parquet" and meta["runs"] == 2


# ---- a worker killed by its runs ---------------------------------------------

from par4.studies.runner import WorkerDied, make_executor  # noqa: E402


class _DiesOnSecondTask:
    """An executor whose worker dies on the second task, as one killed by a user's law would."""

    name, workers = "test", 1

    def map_unordered(self, fn, args_list):
        for i, args in enumerate(args_list):
            yield i, WorkerDied("KilledWorker: the law killed it") if i == 1 else fn(*args)

    def cancel(self):
        pass

    def close(self):
        pass


def test_runs_whose_worker_died_are_error_rows_with_their_inputs(tmp_path):
    spec = _spec(samples=6)
    clean = load(run_study(spec, tmp_path / "clean", executor="inline"))
    rows = load(run_study(spec, tmp_path / "s", executor=_DiesOnSecondTask()))
    died = rows[rows.status == "error"]
    assert list(died.sample_id) == [2, 3]  # the second chunk's runs, every one kept as a row
    assert died.message.str.contains("the worker process running it died .KilledWorker: the law killed it").all()
    assert (died["simulation.start[0]"].to_numpy() == clean.loc[died.index, "simulation.start[0]"].to_numpy()).all()
    ok = rows.status == "completed"
    assert rows[ok].equals(clean[ok])


def test_a_dask_task_that_kills_its_worker_is_reported_not_raised():
    import os

    import dask
    import distributed  # noqa: F401 - its defaults loaded first: config.set's exit restores them, not a dict without them

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        ex = make_executor("dask", workers=1)
        try:
            out = dict(ex.map_unordered(os._exit, [(9,)]))
        finally:
            ex.close()
    assert isinstance(out[0], WorkerDied) and "KilledWorker" in out[0]


def test_a_cluster_that_loses_every_worker_is_said_within_a_bounded_time(monkeypatch):
    """No worker left for WORKER_WAIT s: ClusterLost (par4's own error, exit 2), not a wait for ever."""
    import time

    from par4.studies import runner

    monkeypatch.setattr(runner, "WORKER_WAIT", 1.0)
    monkeypatch.setattr(runner, "WORKER_POLL", 0.2)
    ex = make_executor("dask", workers=1)
    try:
        tasks = ex.map_unordered(time.sleep, [(0.05,)] + [(30.0,)] * 3)
        first = next(tasks)  # the cluster works: the short task finishes
        assert first[0] == 0
        for w in list(ex.cluster.workers.values()):  # every worker gone, its nanny too: none restarts it
            ex.cluster.sync(w.close)
        t0 = time.monotonic()
        with pytest.raises(runner.ClusterLost, match="no worker for 1 s"):
            next(tasks)
        assert time.monotonic() - t0 < 15
    finally:
        ex.close()


# ---- sizes checked before planning -------------------------------------------


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda s: s["study"].update(samples=10**12), r"study\.samples = 1000000000000: 1e\+12 runs .* would take"),
        (lambda s: s["study"].update(bootstrap=10**13), r"study\.bootstrap = 10000000000000: the report's resamples"),
        (lambda s: s["scenario"]["simulation"].update(memory_budget=1e30), r"more than this machine's memory"),
    ],
)
def test_a_study_too_large_for_memory_is_refused_before_anything_is_planned(tmp_path, change, words):
    import time

    spec = _spec()
    change(spec)
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=words):
        run_study(spec, tmp_path / "s", executor="inline")
    assert time.monotonic() - t0 < 2.0 and not (tmp_path / "s").exists()


def test_tuning_sizes_are_bounded_too(tmp_path):
    spec = _spec(controllers=("apd",))
    spec["study"]["kind"] = "tune"
    spec["tune"] = {"trials": 10**6, "ensemble": 10**6, "space": {"apd": {"kp": {"low": 1e4, "high": 3e4}}}}
    with pytest.raises(ConfigError, match=r"tune\.trials = 1000000, tune\.ensemble = 1000000.*would take"):
        run_study(spec, tmp_path / "s", executor="inline")


def test_the_report_refuses_a_bootstrap_beyond_memory(tmp_path, capsys):
    out = run_study(_spec(samples=2), tmp_path / "s", executor="inline")
    stored = json.loads((out / "study.json").read_text())
    stored["spec"]["study"]["bootstrap"] = 10**13
    (out / "study.json").write_text(json.dumps(stored))
    assert main(["study", "report", str(out)]) == 2
    assert "study.bootstrap = 10000000000000: the report's resamples would take" in capsys.readouterr().err


def test_an_explicit_memory_budget_beyond_the_machine_is_refused(capsys):
    assert main(["simulate", "--controller", "apd", "--duration", "0.01", "--memory-budget", "1e30"]) == 2
    assert "more than this machine's memory" in capsys.readouterr().err


def test_an_integer_bound_beyond_int64_is_refused_by_name():
    spec = _spec()
    spec["distributions"] = {"simulation.record_every": {"dist": "integers", "low": 1, "high": 1e30}}
    with pytest.raises(ConfigError, match=r"distributions\.simulation\.record_every\.high = .*below 2\*\*63"):
        parse_study(spec)
