"""`par4 study reproduce` takes its options as `par4 study run` does: checked before anything runs or is
written, one error line naming the option, nothing left on disk by a refused command, silent with --quiet,
and an --out that is new, empty or its own (written by `par4 study reproduce`: rerun, it grows)."""

import re

import pytest

import par4.paper.reproduce as rp
import par4.studies.runner as runner
from par4.cli import main
from par4.studies.storage import load

REAL_EXECUTOR = runner.make_executor


@pytest.fixture
def tiny(monkeypatch):
    """Two variants of 2-ms runs, on this process (no cluster): the command's wiring, in about a second."""
    specs = rp.ensemble_specs
    monkeypatch.setattr(rp, "ensemble_specs", lambda samples, **kw: specs(samples, duration=0.002, **kw)[:2])
    monkeypatch.setattr(runner, "make_executor", lambda kind="dask", **kw: REAL_EXECUTOR("inline"))
    return [rp._slug(label) for label in rp.ASSUMPTIONS[:2]]


def _reproduce(out, *argv):
    return main(["study", "reproduce", "--out", str(out), *argv])


def _tree(path):
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


def _one_error(capsys, pattern):
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and re.fullmatch("par4 study: error: " + pattern, err[0]), cap.err
    assert cap.out == ""


def test_quiet_prints_nothing(tmp_path, capsys, tiny):
    out = tmp_path / "r"
    assert _reproduce(out, "--samples", "1", "--quiet") == 0
    cap = capsys.readouterr()
    assert (cap.out, cap.err) == ("", "")
    assert (out / "ensembles.md").exists()
    # without --quiet: the tables on stdout, and where they went on stderr
    assert _reproduce(out, "--samples", "1") == 0
    cap = capsys.readouterr()
    assert "ANPD < APD" in cap.out and cap.err.strip().splitlines()[-1] == f"wrote {out}/ensembles.md"


@pytest.mark.parametrize(
    ("argv", "pattern"),
    [
        (["--samples", "0"], r"--samples 0: expected an integer >= 1"),
        (["--samples", "-3"], r"--samples -3: expected an integer >= 1"),
        (["--samples", "1", "--workers", "0"], r"--workers 0: expected an integer >= 1"),
        (["--samples", "1", "--workers", "-1"], r"--workers -1: expected an integer >= 1"),
        (["--samples", "1", "--workers", "1", "--scheduler", "foo://x"], r"--workers and --scheduler: choose one .*"),
        (["--samples", "1", "--scheduler", "foo://x"], r"--scheduler 'foo://x': not a scheduler address .*"),
    ],
)
def test_a_refused_option_prints_one_error_and_leaves_nothing(tmp_path, capsys, argv, pattern):
    # the real executor: what refuses a bad address is the one that would run the study
    assert _reproduce(tmp_path / "a" / "b", *argv) == 2
    _one_error(capsys, pattern)
    assert not (tmp_path / "a").exists()


def test_a_refused_scheduler_prints_no_progress_and_changes_an_existing_study_not(tmp_path, capsys, monkeypatch, tiny):
    out = tmp_path / "r"
    assert _reproduce(out, "--samples", "1", "--quiet") == 0
    before = _tree(out)
    capsys.readouterr()
    monkeypatch.setattr(runner, "make_executor", REAL_EXECUTOR)
    # grown to 2 samples, the variants have runs left: the scheduler is refused before any of them
    assert _reproduce(out, "--samples", "2", "--scheduler", "foo://x") == 2
    _one_error(capsys, r"--scheduler 'foo://x': not a scheduler address .*")
    assert _tree(out) == before
    # every variant stored: no executor needed, none started (not even the bad address's)
    assert _reproduce(out, "--samples", "1", "--scheduler", "foo://x", "--quiet") == 0


def test_out_new_empty_or_its_own_else_refused(tmp_path, capsys, tiny):
    # empty: accepted
    out = tmp_path / "r"
    out.mkdir()
    assert _reproduce(out, "--samples", "1", "--quiet") == 0
    assert all(len(load(out / s)) == 1 * 5 for s in tiny)
    # its own, rerun with more samples: the variants' studies grow
    assert _reproduce(out, "--samples", "2", "--quiet") == 0
    assert all(len(load(out / s)) == 2 * 5 for s in tiny)
    capsys.readouterr()
    # ... but do not shrink: refused in this command's words (it has no --resume), before any executor starts
    before = _tree(out)
    assert _reproduce(out, "--samples", "1", "--scheduler", "foo://x") == 2
    _one_error(capsys, rf"--samples 1: '{re.escape(str(out))}' holds the variants' ensembles of 2 samples; "
               r"they grow but do not shrink: give --samples 2 or more, or another --out")
    assert _tree(out) == before

    # a folder of other files
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine\n")
    assert _reproduce(other, "--samples", "1") == 2
    _one_error(capsys, rf"--out '{re.escape(str(other))}': the directory is not empty and holds none of the "
               r"reproduction's ensembles .*choose a new or empty directory, or one that par4 study reproduce wrote")
    assert _tree(other) == ["notes.txt"]
    # one study of par4 study run
    one = out / tiny[0]
    before = _tree(one)
    assert _reproduce(one, "--samples", "1") == 2
    _one_error(capsys, rf"--out '{re.escape(str(one))}': the directory holds one study .*")
    assert _tree(one) == before
    # par4 reproduce --study's directory, whose ensembles/ is one: named
    parent = tmp_path / "reproduction"
    parent.mkdir()
    (parent / "report.md").write_text("# report\n")
    out.rename(parent / "ensembles")
    assert _reproduce(parent, "--samples", "1") == 2
    _one_error(capsys, r"--out .*holds none of the reproduction's ensembles .*"
               rf"\(its ensembles/ is one: --out '{re.escape(str(parent / 'ensembles'))}'\)")
    # a file
    f = tmp_path / "file"
    f.write_text("")
    assert _reproduce(f, "--samples", "1") == 2
    _one_error(capsys, rf"--out '{re.escape(str(f))}': exists and is not a directory; choose a directory")
