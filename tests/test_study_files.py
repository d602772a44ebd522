"""A study's files when the disk says no: one line naming --out and the cause, nothing half made, what is stored
kept; a study.json that is not a study's named as such."""

import errno
import json

import pytest

from par4.cli import main
from par4.errors import ConfigError
from par4.studies import load, run_study
from par4.studies.storage import StudyStore


def _spec(samples=4):
    return {
        "study": {"kind": "ensemble", "name": "t", "seed": 1, "samples": samples, "controllers": ["apd"],
                  "chunk_size": 2},
        "scenario": {"simulation": {"duration": 0.002, "start": [-0.15, 0.0, -0.53]}},
        "distributions": {"simulation.start[0]": {"dist": "uniform", "low": -1e-9, "high": 1e-9, "mode": "offset"}},
    }


def _read_only(*args, **kwargs):
    raise OSError(errno.EROFS, "Read-only file system")


def test_an_out_that_cannot_be_written_is_named_and_left_as_it_was(tmp_path, monkeypatch):
    monkeypatch.setattr(StudyStore, "_write_spec", _read_only)
    with pytest.raises(ConfigError, match=r"^--out '.*/s': cannot write there \(Read-only file system\)$"):
        run_study(_spec(), tmp_path / "s", executor="inline")
    assert not (tmp_path / "s").exists()
    (tmp_path / "empty").mkdir()  # a directory the user made stays, empty
    with pytest.raises(ConfigError, match="cannot write there"):
        run_study(_spec(), tmp_path / "empty", executor="inline")
    assert (tmp_path / "empty").is_dir() and not any((tmp_path / "empty").iterdir())


def test_rows_that_cannot_be_stored_stop_the_study_keeping_what_is_stored(tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    out = tmp_path / "s"
    run_study(_spec(samples=2), out, executor="inline")  # one chunk stored
    real, calls = pq.write_table, []

    def full_disk(table, where, *a, **k):
        calls.append(where)
        if len(calls) > 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(table, where, *a, **k)

    monkeypatch.setattr(pq, "write_table", full_disk)
    with pytest.raises(ConfigError, match=r"cannot store the rows of chunk ensemble-\S+ .*No space left on device.*"
                                          r"chunks stored before it are kept.*--resume"):
        run_study(_spec(samples=6), out, executor="inline", resume=True)
    assert len(load(out)) == 4  # the first study's chunk and the resumed study's first
    assert not [p for p in (out / "rows").iterdir() if p.name.startswith(".")]  # no temporary file left
    monkeypatch.setattr(pq, "write_table", real)
    run_study(_spec(samples=6), out, executor="inline", resume=True)
    assert load(out).equals(load(run_study(_spec(samples=6), tmp_path / "whole", executor="inline")))


@pytest.mark.parametrize(
    "text, why",
    [("{bad", "Expecting property name"), ("{}", "no spec with its"), ("[1, 2]", "no spec with its"),
     (json.dumps({"spec": {"study": {"kind": "ensemble"}}}), "no spec with its")],
)
def test_a_study_json_that_is_not_a_studys_is_named(tmp_path, capsys, text, why):
    d = tmp_path / "d"
    d.mkdir()
    (d / "study.json").write_text(text)
    for argv in (["study", "report", str(d)], ["study", "run", "x.toml", "--out", str(d), "--resume"]):
        if argv[2] == "x.toml":
            (tmp_path / "x.toml").write_text("[study]\nsamples = 1\n")
            argv[2] = str(tmp_path / "x.toml")
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"par4 study: error: {d / 'study.json'}: not a study's study.json") and why in err, err
        assert "Traceback" not in err and len(err.splitlines()) == 1
