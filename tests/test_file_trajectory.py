"""Trajectories from files: the spline against the analytic path, and the refusals."""

from __future__ import annotations

import numpy as np
import pytest

from par4.errors import ConfigError, UnreachablePoseError
from par4.simulation import Scenario, simulate
from par4.trajectories import FileTrajectory, make_trajectory


def _path(t):
    w = 2 * np.pi
    X = np.c_[0.1 * np.sin(w * t), 0.05 * np.cos(w * t), -0.55 + 0.02 * np.sin(2 * w * t)]
    V = np.c_[0.1 * w * np.cos(w * t), -0.05 * w * np.sin(w * t), 0.04 * w * np.cos(2 * w * t)]
    A = np.c_[-0.1 * w**2 * np.sin(w * t), -0.05 * w**2 * np.cos(w * t), -0.08 * w**2 * np.sin(2 * w * t)]
    return X, V, A


def _write(path, t, X, header="t,x,y,z"):
    np.savetxt(path, np.c_[t, X], delimiter=",", header=header, comments="")
    return path


@pytest.mark.parametrize("header", ["t,x,y,z", "t [s],X_x [m],X_y [m],X_z [m]"])
def test_spline_matches_the_sampled_path(tmp_path, header):
    t = np.arange(0.0, 1.0 + 1e-9, 0.005)
    tr = make_trajectory(f"file:{_write(tmp_path / 'p.csv', t, _path(t)[0], header)}")
    tt = np.random.default_rng().uniform(0.05, 0.95, 50)
    for got, want, tol in zip(tr.evaluate(tt), _path(tt), (1e-9, 1e-6, 1e-3)):
        np.testing.assert_allclose(got, want, atol=tol * np.abs(want).max())
    X, V, A = tr.evaluate(np.array([-1.0, 2.0]))  # holds the ends, at rest
    np.testing.assert_allclose(X, _path(np.array([0.0, 1.0]))[0], atol=1e-12)
    assert np.all(V == 0) and np.all(A == 0)


def test_parquet_and_scenario_file(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    t = np.arange(0.0, 0.3, 0.01)
    X = _path(t)[0]
    pq.write_table(pa.table({"t": t, "x": X[:, 0], "y": X[:, 1], "z": X[:, 2]}), tmp_path / "p.parquet")
    tr = FileTrajectory(path=str(tmp_path / "p.parquet"))
    np.testing.assert_allclose(tr.evaluate(t)[0], X, atol=1e-12)
    from par4.simulation.scenario import load_scenario_file

    (tmp_path / "s.toml").write_text(f'[trajectory]\nname = "file"\npath = "{tmp_path / "p.parquet"}"\n')
    sc = load_scenario_file(tmp_path / "s.toml")
    assert sc["trajectory"] == tr


@pytest.mark.parametrize(
    "t, X, words",
    [
        (np.array([0, 0.01, 0.01, 0.02, 0.03]), None, "does not increase"),
        (np.array([0, 0.01, 0.5, 0.51, 0.52]), None, "coarser than max_step"),
        (np.array([0, 0.01, 0.02]), None, "expected at least 4"),
        (np.arange(5) * 0.01, np.full((5, 3), np.nan), "row 1 is not finite"),
    ],
)
def test_bad_files_are_refused(tmp_path, t, X, words):
    X = np.tile([0.0, 0.0, -0.55], (t.size, 1)) if X is None else X
    with pytest.raises(ConfigError, match=words):
        make_trajectory(f"file:{_write(tmp_path / 'p.csv', t, X)}")


def test_missing_columns_and_workspace(tmp_path):
    t = np.arange(0.0, 0.2, 0.01)
    with pytest.raises(ConfigError, match="expected t, x, y, z"):
        make_trajectory(f"file:{_write(tmp_path / 'a.csv', t, np.zeros((t.size, 3)), 't,a,b,c')}")
    far = np.tile([0.0, 0.0, -0.55], (t.size, 1))
    far[10:, 0] = 2.0  # out of reach from t = 0.1 s
    tr = make_trajectory(f"file:{_write(tmp_path / 'b.csv', t, far)}", {"max_step": 0.1})
    with pytest.raises(UnreachablePoseError, match="unreachable"):
        simulate(Scenario(trajectory=tr), duration=0.2)


def test_the_command_line_runs_a_file_path_and_saves_a_state_that_reads_back(tmp_path):
    """par4 simulate --trajectory file:PATH --controller pid --record-state --out D: the run is the library's,
    its scenario.toml re-runs it, and the state's columns read back (timeseries.npz and .csv)."""
    import csv

    from par4.cli import main
    from par4.control import make_controller
    from par4.simulation.results import SimulationResult

    t = np.arange(0.0, 1.0 + 1e-9, 0.005)
    path = _write(tmp_path / "p.csv", t, _path(t)[0])
    out = tmp_path / "run"
    args = ["--controller", "pid", "--duration", "0.01", "--record-state"]
    assert main(["simulate", "--trajectory", f"file:{path}", *args, "--out", str(out)]) == 0
    lib = simulate(
        Scenario(trajectory=FileTrajectory(path=str(path)), controller=make_controller("pid")),
        duration=0.01,
        record_state=True,
    )
    saved = SimulationResult.load(out)
    np.testing.assert_array_equal(saved.tau, lib.tau)
    np.testing.assert_array_equal(saved.state, lib.state)
    assert saved.state_labels == tuple(lib.state_labels) and saved.state.shape == (len(lib.t), 3)
    with open(out / "timeseries.csv") as fh:
        header = next(csv.reader(fh))
    assert [h.split(" [")[0] for h in header if h.startswith("state_")] == [f"state_{x}" for x in lib.state_labels]
    assert main(["simulate", "--config", str(out / "scenario.toml"), "--out", str(tmp_path / "again")]) == 0
    np.testing.assert_array_equal(SimulationResult.load(tmp_path / "again").tau, lib.tau)
