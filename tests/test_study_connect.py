"""Starting a study's executor: Ctrl-C while a local cluster starts, addresses that are no Dask scheduler,
a scheduler without workers, and a Ctrl-C before the command's own handler is in place."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

import par4.studies.runner as runner
from par4.errors import ConfigError
from par4.studies import run_study


def _spec():
    return {
        "study": {"kind": "ensemble", "name": "t", "seed": 1, "samples": 2, "controllers": ["apd"]},
        "scenario": {"simulation": {"duration": 0.002, "start": [-0.15, 0.0, -0.53]}},
        "distributions": {"simulation.start[0]": {"dist": "uniform", "low": -1e-9, "high": 1e-9, "mode": "offset"}},
    }


def test_a_ctrl_c_while_the_local_cluster_starts_interrupts_and_stops_it(monkeypatch):
    """Held off while the cluster starts (its workers inherit it held), then raised: never dropped."""
    import dask.distributed

    started = []
    real = dask.distributed.LocalCluster

    def starting(*args, **kwargs):
        cluster = real(*args, **kwargs)
        started.append(cluster)
        os.kill(os.getpid(), signal.SIGINT)  # as a Ctrl-C typed while the workers start
        time.sleep(0.05)
        return cluster

    monkeypatch.setattr(dask.distributed, "LocalCluster", starting)
    with pytest.raises(KeyboardInterrupt):
        runner.make_executor("dask", workers=1)
    assert started and started[0].status.name == "closed"
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, set())  # this thread's mask restored
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def _sigint_blocked() -> bool:
    return signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, set())


def test_spawned_workers_never_see_a_ctrl_c(tmp_path):
    """They start with SIGINT blocked, though multiprocessing's resource tracker unblocks it where it starts."""
    ex = runner.make_executor("dask", workers=2)  # spawned: this test process has other threads
    try:
        assert set(ex.client.run(_sigint_blocked).values()) == {True}
        assert len(ex.client.run(_sigint_blocked)) == 2
    finally:
        ex.close()
    assert not _sigint_blocked()


class _Server:
    """A TCP service on 127.0.0.1 that, for each connection, sends ``greeting`` (or nothing) and keeps it open."""

    def __init__(self, greeting: bytes = b""):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.conns: list = []
        self.greeting = greeting
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(c)
            if self.greeting:
                c.sendall(self.greeting)

    def close(self):
        for c in self.conns:
            c.close()
        self.sock.close()


def test_a_service_that_never_speaks_first_is_refused_in_time_and_leaves_no_study(tmp_path, monkeypatch):
    """A web server (or a dashboard's port) waits for its client; Dask's client would wait on it for ever."""
    monkeypatch.setattr(runner, "GREETING_TIMEOUT", 0.5)
    server = _Server()
    try:
        t0 = time.perf_counter()
        with pytest.raises(ConfigError, match=r"--scheduler 'tcp://127\.0\.0\.1:\d+': not a Dask scheduler"):
            run_study(_spec(), tmp_path / "s", scheduler=server.address)
        assert time.perf_counter() - t0 < 20
    finally:
        server.close()
    assert not (tmp_path / "s").exists()


def test_host_and_port_without_a_scheme_are_probed_too(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "GREETING_TIMEOUT", 0.5)
    server = _Server()
    try:
        with pytest.raises(ConfigError, match="not a Dask scheduler .*tls://HOST:PORT for one that speaks TLS"):
            run_study(_spec(), tmp_path / "s", scheduler=server.address.removeprefix("tcp://"))
    finally:
        server.close()


def test_a_service_that_speaks_another_protocol_is_refused_by_name_not_as_out_of_memory(tmp_path):
    server = _Server(b"SSH-2.0-OpenSSH_9.2\r\n" * 8)
    try:
        with pytest.raises(ConfigError, match="not a Dask scheduler"):
            run_study(_spec(), tmp_path / "s", scheduler=server.address)
    finally:
        server.close()
    assert not (tmp_path / "s").exists()


def test_a_scheduler_no_worker_has_joined_is_refused_after_a_wait(tmp_path, monkeypatch):
    import json

    monkeypatch.setattr(runner, "WORKER_WAIT", 1.0)
    file = tmp_path / "scheduler.json"  # the port it chose (port 0: no race for a free one)
    proc = subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                             "--no-dashboard", "--scheduler-file", str(file)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, cwd=tmp_path)
    try:
        for _ in range(240):  # until it has written its address
            if file.exists() and file.read_text().strip():
                break
            time.sleep(0.25)
        addr = json.loads(file.read_text())["address"]
        with pytest.raises(ConfigError, match=r"no worker has joined it \(waited 1 s\); start one .*dask worker"):
            run_study(_spec(), tmp_path / "s", scheduler=addr)
        with pytest.raises(ConfigError, match="no worker has joined"):  # HOST:PORT, without tcp://, as Dask takes it
            run_study(_spec(), tmp_path / "s", scheduler=addr.removeprefix("tcp://"))
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
    assert not (tmp_path / "s").exists()


def test_a_ctrl_c_before_the_command_handles_it_exits_130_without_a_traceback(monkeypatch, capsys):
    import par4.cli
    import par4.compiling

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(par4.compiling, "fewer_collections", interrupted)
    try:
        with pytest.raises(SystemExit) as exit_:
            par4.cli.run()
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)  # run() ignores a second Ctrl-C
    assert exit_.value.code == 130
    assert capsys.readouterr().err.strip() == "interrupted"


def test_the_command_line_module_imports_without_numpy():
    """So that a Ctrl-C during a command's start lands in the command, which answers it (exit 130)."""
    code = "import sys, par4.cli, par4; assert 'numpy' not in sys.modules, 'numpy'; print(par4.__version__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip()


@pytest.mark.parametrize("argv, message", [
    (["--samples", "0"], "--samples 0: expected an integer >= 1"),
    (["--samples", "-3"], "--samples -3: expected an integer >= 1"),
    (["--workers", "0"], "--workers 0: expected an integer >= 1"),
])
def test_study_run_names_its_options_as_typed(tmp_path, capsys, argv, message):
    from par4.cli import main

    spec = tmp_path / "s.toml"
    spec.write_text('[study]\nkind = "ensemble"\nsamples = 2\ncontrollers = ["apd"]\n'
                    '[distributions."mujoco.seed"]\ndist = "integers"\nlow = 0\nhigh = 9\n'
                    '[scenario.simulation]\nplant = "mujoco"\nduration = 0.002\n')
    assert main(["study", "run", str(spec), "--out", str(tmp_path / "o"), *argv]) == 2
    assert capsys.readouterr().err.strip() == f"par4 study: error: {message}"
    assert not (tmp_path / "o").exists()
