"""Ctrl-C, for real: SIGINT to the process group of a running ``par4 batch``, once and twice.

The command must end within a couple of seconds with one line, exit status
130, no traceback and no worker left; the rows that finished are in the
directory, and ``--resume`` ends with the table of an uninterrupted batch,
bit for bit.
"""

import os
import signal
import subprocess
import sys
import time

import pytest

# 30 runs on the NumPy engine: about 50 ms each, long enough to interrupt in the middle
BATCH = ["batch", "--engine", "reference", "--duration", "0.02", "--workers", "2",
         "--grid", "controller=apd,anpd,ctc", "--grid", "controller.kp=1e4,2e4,3e4,4e4,5e4,6e4,7e4,8e4,9e4,1e5"]
N_RUNS = 30


def _par4(*args):
    return [sys.executable, "-c", "import sys; from par4.cli import main; sys.exit(main())", *args]


def _group_gone(pgid, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def _interrupt(out, *, twice: bool, after_rows: int):
    proc = subprocess.Popen(_par4(*BATCH, "--out", str(out)), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    rows = out / "rows.jsonl"
    end = time.monotonic() + 60
    while time.monotonic() < end and proc.poll() is None:
        if rows.exists() and rows.read_text().count("\n") >= after_rows:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the batch ended before it could be interrupted"
    t0 = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    if twice:
        time.sleep(0.05)
        try:
            os.killpg(proc.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
    stdout, stderr = proc.communicate(timeout=10)
    elapsed = time.monotonic() - t0
    return proc, stdout, stderr, elapsed


@pytest.fixture(scope="module")
def reference_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "b"
    r = subprocess.run(_par4(*BATCH, "--out", str(out)), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return (out / "batch.csv").read_bytes(), (out / "batch.json").read_bytes()


@pytest.mark.parametrize("twice,after", [(False, 1), (True, 4), (True, 12)])
def test_ctrl_c_keeps_finished_rows_and_resume_completes_them(tmp_path, reference_table, twice, after):
    out = tmp_path / "b"
    proc, stdout, stderr, elapsed = _interrupt(out, twice=twice, after_rows=after)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "Traceback" not in stdout
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("interrupted: "), stderr
    assert f"of {N_RUNS} runs saved to {out}" in lines[0]
    assert elapsed < 5.0
    assert _group_gone(proc.pid), "a worker outlived the interrupted batch"
    # every line is a complete row
    saved = (out / "rows.jsonl").read_text()
    assert saved.endswith("\n") or saved == ""
    done = int(lines[0].split()[1])
    assert done == saved.count("\n") and after <= done < N_RUNS
    # without --resume a non-empty directory is refused
    r = subprocess.run(_par4(*BATCH, "--out", str(out)), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not empty" in r.stderr
    r = subprocess.run(_par4(*BATCH, "--out", str(out), "--resume"), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    csv_ref, json_ref = reference_table
    assert (out / "batch.csv").read_bytes() == csv_ref
    assert (out / "batch.json").read_bytes() == json_ref


def test_resume_refuses_another_batch(tmp_path):
    out = tmp_path / "b"
    proc, _, stderr, _ = _interrupt(out, twice=False, after_rows=1)
    assert proc.returncode == 130, stderr
    other = [a if a != "0.02" else "0.03" for a in BATCH]
    r = subprocess.run(_par4(*other, "--out", str(out), "--resume"), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "another base scenario or grid" in r.stderr and "Traceback" not in r.stderr


def test_ctrl_c_of_a_single_run_leaves_no_directory(tmp_path):
    out = tmp_path / "run"
    # the NumPy engine: a long Python loop that Ctrl-C reaches at once (3 s of it: about 10 s of loop, so the
    # Ctrl-C at 2 s lands in it and not in the saving or the exit of a run that already finished)
    proc = subprocess.Popen(_par4("simulate", "--controller", "apd", "--engine", "reference", "--duration", "3.0",
                                  "--out", str(out)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    time.sleep(2.0)
    assert proc.poll() is None
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=10)
    assert proc.returncode == 130 and stderr.strip() == "interrupted" and "Traceback" not in stderr
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == []  # no temporary sibling, no lock left


def _live_in_group(pgid):
    """Processes of the group that still run (a zombie, dead and not yet reaped, does not count)."""
    import psutil

    out = []
    for p in psutil.process_iter(["status"]):
        try:
            if os.getpgid(p.pid) == pgid and p.info["status"] != psutil.STATUS_ZOMBIE:
                out.append(p.pid)
        except (ProcessLookupError, psutil.Error, OSError):
            pass
    return out


def _group_ends(pgid, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not _live_in_group(pgid):
            return True
        time.sleep(0.05)
    return False


def _start_batch(out, after_rows):
    proc = subprocess.Popen(_par4(*BATCH, "--out", str(out)), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    rows = out / "rows.jsonl"
    end = time.monotonic() + 60
    while time.monotonic() < end and proc.poll() is None:
        if rows.exists() and rows.read_text().count("\n") >= after_rows:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the batch ended before it could be stopped"
    return proc


def test_sigterm_is_handled_as_ctrl_c_exit_143(tmp_path, reference_table):
    # `kill PID` (a scheduler's time limit): to the command alone, not its group
    out = tmp_path / "b"
    proc = _start_batch(out, after_rows=2)
    os.kill(proc.pid, signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=15)
    assert proc.returncode == 143, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("interrupted: ") and "Traceback" not in stderr + stdout, stderr
    assert _group_ends(proc.pid, 5.0), "a worker outlived the terminated batch"
    r = subprocess.run(_par4(*BATCH, "--out", str(out), "--resume"), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (out / "batch.csv").read_bytes() == reference_table[0]


def test_a_killed_batch_takes_its_workers_with_it_and_resumes(tmp_path, reference_table):
    out = tmp_path / "b"
    proc = _start_batch(out, after_rows=2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=15)
    assert _group_ends(proc.pid, 5.0), "a worker outlived the killed batch (and would hold its lock)"
    r = subprocess.run(_par4(*BATCH, "--out", str(out), "--resume"), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr  # the lock went with the workers
    assert (out / "batch.csv").read_bytes() == reference_table[0]


STUDY = """
[study]
kind = "ensemble"
name = "stopped"
seed = 1
samples = 60
controllers = ["apd"]
chunk_size = 2
[scenario.simulation]
duration = 0.02
start = [-0.15, 0.0, -0.53]
engine = "reference"
[distributions."simulation.start[0]"]
dist = "uniform"
low = -1e-6
high = 1e-6
mode = "offset"
"""


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL, signal.SIGINT, "twice"])
def test_a_stopped_study_leaves_no_process_and_resumes(tmp_path, sig):
    """Stopped by SIGTERM, SIGKILL, Ctrl-C or Ctrl-C twice (the second while it stops: no effect, the same
    one line with the count and --resume)."""
    import psutil

    spec = tmp_path / "spec.toml"
    spec.write_text(STUDY)
    out = tmp_path / "s"
    cmd = [sys.executable, "-m", "par4.cli", "study", "run", str(spec), "--out", str(out), "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    end = time.monotonic() + 120
    while time.monotonic() < end and proc.poll() is None:
        if (out / "rows").is_dir() and len(list((out / "rows").glob("*.parquet"))) >= 1:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the study ended before it could be stopped"
    kids = psutil.Process(proc.pid).children(recursive=True)
    if sig == "twice":
        os.kill(proc.pid, signal.SIGINT)
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGINT)
        sig = signal.SIGINT
    else:
        os.kill(proc.pid, sig)
    _, stderr = proc.communicate(timeout=60)
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
    else:
        assert proc.returncode == 128 + sig, stderr
        lines = [ln for ln in stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "--resume" in lines[0] and "Traceback" not in stderr, stderr
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        alive = [k for k in kids if k.is_running() and k.status() != psutil.STATUS_ZOMBIE]
        if not alive:
            break
        time.sleep(0.05)
    assert not alive, f"{len(alive)} of the study's processes outlived it"
    r = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    from par4.studies import load

    assert len(load(out)) == 60 and (load(out).status == "completed").all()
