import json

import pytest

from par4.cli import main
from par4.errors import ConfigError
from par4.simulation import simulate
from par4.simulation.scenario import Scenario
from par4.studies.batch import apply_change, grid, run_batch

BASE = Scenario().replace(duration=0.05)
AXES = {
    "controller": ["apd", "anpd"],
    "simulation.start": [None, (0.0, 0.0, -0.2), (-0.149, 0.0, -0.53)],  # the middle one is unreachable
    "controller.kd": [150.0, 3e4],  # 3e4 at 1 kHz without saturation diverges
}


def _scenarios():
    base = BASE.replace(control_dt=1e-3, saturation="none", max_speed=20.0)
    return grid(base, AXES)


def test_failing_runs_are_rows_with_their_status():
    res = run_batch(_scenarios(), workers=1)
    assert len(res.rows) == 12 and [r["index"] for r in res.rows] == list(range(12))
    by = {(r["controller"], r["simulation.start"], r["controller.kd"]): r for r in res.rows}
    unreachable = [r for r in res.rows if r["simulation.start"] == json.dumps([0.0, 0.0, -0.2])]
    assert len(unreachable) == 4 and all(r["status"] == "refused" for r in unreachable)
    assert all("cannot start there" in r["message"] for r in unreachable)
    assert by[("apd", None, 3e4)]["status"] == "diverged"
    assert "max_speed" in by[("apd", None, 3e4)]["message"]
    assert by[("apd", None, 150.0)]["status"] == "completed"


def test_batch_rows_equal_single_runs():
    items = _scenarios()
    res = run_batch(items, workers=1)
    for (changes, sc), row in list(zip(items, res.rows))[:3]:
        if isinstance(sc, Exception) or row["status"] != "completed":
            continue
        m = simulate(sc).metrics()
        assert row["rmse"] == m.rmse and row["peak_torque"] == m.peak_torque


def test_bit_identical_whatever_the_workers():
    a = run_batch(_scenarios(), workers=1)
    b = run_batch(_scenarios(), workers=2, chunk_size=1)
    c = run_batch(_scenarios(), workers=2)
    assert a.rows == b.rows == c.rows


def test_keep_series_and_save(tmp_path):
    items = grid(BASE, {"controller": ["apd", "ctc"]})
    res = run_batch(items, workers=2, keep_series=True)
    assert all(r is not None and len(r.t) == 501 for r in res.results)
    res.save(tmp_path)
    assert (tmp_path / "batch.csv").read_text().splitlines()[0].startswith("index,controller,status")
    assert (tmp_path / "series" / "run_00001" / "timeseries.npz").exists()
    data = json.loads((tmp_path / "batch.json").read_text())
    assert data["par4_version"] and len(data["rows"]) == 2


def test_bad_grid_keys():
    with pytest.raises(ConfigError, match="apd has no gain 'alpha1'"):
        apply_change(apply_change(Scenario(), "controller", "apd"), "controller.alpha1", 0.5)
    with pytest.raises(ConfigError, match="grid key 'horizon': unknown"):
        apply_change(Scenario(), "horizon", 1.0)
    # a bad value becomes a refused row, not an exception
    res = run_batch(grid(BASE, {"controller.kp": [-1.0]}), workers=1)
    assert res.rows[0]["status"] == "refused" and "expected values > 0" in res.rows[0]["message"]


def test_par4_batch_cli(tmp_path, capsys):
    rc = main(["batch", "--grid", "controller=apd,nanpd", "--grid", "simulation.dt=1e-4,5e-5", "--duration", "0.02",
               "--workers", "2", "--json", "--out", str(tmp_path)])
    assert rc == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert len(rows) == 4 and all(r["status"] == "completed" for r in rows)
    assert (tmp_path / "batch.csv").exists()


# ---- a full disk: no torn row --------------------------------------------------


def test_a_line_cut_short_by_a_full_disk_is_undone_and_names_the_file(tmp_path, monkeypatch):
    import errno
    import os

    from par4 import io

    path = tmp_path / "rows.jsonl"
    io.append_line(path, '{"index": 0}')
    real = os.write

    def short_then_full(fd, data):
        if len(data) > 4:
            return real(fd, bytes(data[:4]))  # a part of the line, as a disk filling up writes it
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", short_then_full)
    with pytest.raises(OSError) as info:
        io.append_line(path, '{"index": 1}')
    monkeypatch.setattr(os, "write", real)
    assert info.value.filename == str(path) and info.value.errno == errno.ENOSPC
    assert path.read_text() == '{"index": 0}\n'  # nothing of the second line


def test_a_resumed_batch_drops_a_torn_last_row_and_runs_it_again(tmp_path):
    from par4.studies.batch import _read_rows

    items = grid(BASE.replace(duration=0.01), {"controller": ["apd", "anpd"], "controller.kp": [1e4, 2e4]})
    whole = run_batch(items, workers=1, out=tmp_path / "whole")
    out = tmp_path / "b"
    run_batch(items, workers=1, out=out)
    rows = out / "rows.jsonl"
    lines = rows.read_text().splitlines(keepends=True)
    rows.write_text("".join(lines[:2]) + lines[2][: len(lines[2]) // 2])  # the third row torn by a full disk
    again = run_batch(items, workers=1, out=out, resume=True)
    assert rows.read_text().endswith("\n") and len(_read_rows(rows)) == 4
    assert all(json.loads(ln) for ln in rows.read_text().splitlines())  # every line a whole row
    assert again.rows == whole.rows
    assert (out / "batch.csv").read_bytes() == (tmp_path / "whole" / "batch.csv").read_bytes()


def test_an_out_that_is_a_link_to_a_directory_is_written_there_and_stays_a_link(tmp_path, capsys):
    target = tmp_path / "real"
    target.mkdir()
    link = tmp_path / "link"
    link.symlink_to(target)
    items = grid(BASE.replace(duration=0.01), {"controller": ["apd", "anpd"]})
    run_batch(items, workers=1, out=link)
    assert link.is_symlink() and (target / "batch.csv").is_file()
    assert main(["simulate", "--controller", "apd", "--duration", "0.002", "--out", str(tmp_path / "run")]) == 0
    (tmp_path / "runlink").symlink_to(tmp_path / "runreal")  # dangling
    assert main(["simulate", "--controller", "apd", "--duration", "0.002", "--out", str(tmp_path / "runlink")]) == 2
    err = capsys.readouterr().err
    assert "a symbolic link to" in err and "which does not exist" in err and ".tmp" not in err
    assert (tmp_path / "runlink").is_symlink() and not (tmp_path / "runreal").exists()


def test_an_out_in_a_directory_without_write_rights_names_the_out_not_a_temporary(tmp_path, capsys, monkeypatch):
    import errno
    import tempfile

    def refused(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / ".run.tmp-abcd"))

    monkeypatch.setattr(tempfile, "mkdtemp", refused)  # what a read-only directory answers (root is exempt)
    assert main(["simulate", "--controller", "apd", "--duration", "0.002", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert f"{str(tmp_path / 'run')!r}: cannot write it" in err and "Permission denied" in err and ".tmp" not in err
