"""A study directory that cannot lie: one writer at a time, every row what ran, chunks checked before
they are trusted, every process gone when the command is."""

import subprocess
import sys
import textwrap

import pytest

from par4.io import OutputError
from par4.studies import load, run_study


def _spec(samples=4, controllers=("apd",), chunk=2, **tables):
    spec = {
        "study": {"kind": "ensemble", "name": "t", "seed": 1, "samples": samples, "controllers": list(controllers),
                  "chunk_size": chunk},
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
