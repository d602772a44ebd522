"""The HTML report, quick plots, to_pandas, and the video (everything short of a browser)."""

import json
import math
import re
from html.parser import HTMLParser
from types import SimpleNamespace

import numpy as np
import pytest

from par4.cli import main
from par4.control import make_controller
from par4.model import kinematics
from par4.model.robot import Robot
from par4.report import build_report, load_source, write_report
from par4.report.animation import mechanism_points
from par4.report.figures import paired_differences
from par4.simulation import simulate
from par4.simulation.results import SimulationResult
from par4.simulation.scenario import Scenario


@pytest.fixture(scope="module")
def runs():
    return {n: simulate(Scenario(controller=make_controller(n)), duration=0.05) for n in ("apd", "anpd")}


class _Refs(HTMLParser):
    """Every src/href/action attribute, every <script src> and <link>."""

    def __init__(self):
        super().__init__()
        self.refs, self.tags = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for k, v in attrs:
            if k in ("src", "href", "action", "data", "poster", "srcset") and v is not None:
                self.refs.append((tag, k, v))


def _external(refs):
    return [r for r in refs if re.match(r"\s*(https?:|ftp:|wss?:|//)", r[2], re.I)]


def _anim(text):
    m = re.search(r'<script type="application/json" id="par4-anim-data">(.*?)</script>', text, re.S)
    return json.loads(m.group(1).replace("<\\/", "</"))


def synthetic_run(n: int, N: int = 60):
    """A run of an n-armed robot, built by hand (the geometry is consistent: q from the IK of each arm)."""
    alpha = 2 * np.pi * np.arange(n) / n
    u = np.stack([np.cos(alpha), np.sin(alpha), np.zeros(n)], axis=1)
    robot = SimpleNamespace(n=n, alpha=alpha, u=u, P_A=0.35 * u, R_b=0.35, R_tp=0.1, l_A=0.35, l_B=0.8)
    t = np.linspace(0, 0.05, N)
    X = np.stack([0.1 * np.sin(40 * t), 0.05 * np.cos(40 * t), -0.53 + 0 * t], axis=1)
    d = X[:, None, :] + (robot.R_tp - robot.R_b) * u[None]
    a, c = np.einsum("kij,ij->ki", d, u), d[..., 2]
    K = (np.sum(d * d, axis=-1) + robot.l_A**2 - robot.l_B**2) / (2 * robot.l_A)
    q = np.arctan2(c, a) + np.arccos(K / np.hypot(a, c))
    z3, zn = np.zeros((N, 3)), np.zeros((N, n))
    tau = 10 * np.sin(t[:, None] * 50 + np.arange(n))
    res = SimulationResult(t=t, X=X, V=z3, A=z3, X_ref=X + 1e-9, V_ref=z3, A_ref=z3, tau_cmd=tau * 1.1, tau=tau,
                           q=q, qd=zn, lyapunov=np.abs(np.sin(40 * t)) + 1e-30, lyapunov_rate=np.cos(40 * t),
                           config={"controller": {"name": f"{n}-arm"}})
    return robot, res


def test_report_is_one_self_contained_file(runs, tmp_path):
    p = write_report(runs, tmp_path / "compare.html")
    text = p.read_text()
    parser = _Refs()
    parser.feed(text)
    assert not _external(parser.refs), f"external references: {_external(parser.refs)[:5]}"
    assert "link" not in parser.tags  # no stylesheet or icon to fetch
    assert not any(t == "script" and k == "src" for t, k, _ in parser.refs)  # every script inlined
    assert "sourceMappingURL" not in text
    assert "Plotly.newPlot" in text and len(text) > 3_000_000  # plotly's bundle is in the page
    for anchor in ("summary", "animation", "path", "errors", "errors-log", "torques", "saturation", "lyapunov",
                   "config"):
        assert f'id="{anchor}"' in text, anchor
    for control in ("par4-anim-play", "par4-anim-slider", "par4-anim-speed", "par4-anim-run"):
        assert f'id="{control}"' in text, control
    assert p.stat().st_size < 12_000_000


def test_the_animation_plays_the_runs_own_q_and_x(runs, tmp_path):
    text = build_report(runs)
    data = _anim(text)
    robot = Robot()
    assert data["n"] == robot.n and np.allclose(data["P_A"], robot.P_A)
    run = data["runs"][0]
    res = runs[run["name"]]
    t = np.array(run["t"])
    idx = np.searchsorted(res.t, t - 1e-12)
    np.testing.assert_allclose(res.t[idx], t, atol=1e-7)
    np.testing.assert_allclose(np.array(run["X"]), res.X[idx], atol=1e-7)
    # the elbows match the model's own kinematics (eq 1), arm by arm
    P_B = np.array(run["P_B"]).reshape(len(t), robot.n, 3)
    for k in (0, len(t) // 2, len(t) - 1):
        np.testing.assert_allclose(P_B[k], kinematics.elbow_points(robot, res.q[idx[k]]), atol=1e-5)
    # the forearms close the loop: |P_B - P_C| = l_B
    P_C = np.array(run["P_C"]).reshape(len(t), robot.n, 3)
    np.testing.assert_allclose(np.linalg.norm(P_B - P_C, axis=-1), robot.l_B, atol=1e-4)
    assert run["t"][0] == 0.0 and run["t"][-1] == pytest.approx(res.t[-1])


@pytest.mark.parametrize("n", [3, 6])
def test_any_number_of_arms(n, tmp_path):
    robot, res = synthetic_run(n)
    P_A, P_B, P_C = mechanism_points(robot, res.q, res.X)
    assert P_A.shape == (n, 3) and P_B.shape == P_C.shape == (len(res.t), n, 3)
    np.testing.assert_allclose(np.linalg.norm(P_B - P_A, axis=-1), robot.l_A)
    np.testing.assert_allclose(np.linalg.norm(P_C - res.X[:, None], axis=-1), robot.R_tp)
    np.testing.assert_allclose(np.linalg.norm(P_B - P_C, axis=-1), robot.l_B, atol=1e-12)
    text = build_report(res, robot=robot)
    assert _anim(text)["n"] == n
    assert f"tau_{n} [N m]" in text and f"tau_{n + 1} [N m]" not in text
    df = res.to_pandas()
    assert [f"tau_{m}" for m in range(1, n + 1)] == [c for c in df.columns if re.fullmatch(r"tau_\d+", c)]


def test_mechanism_points_name_bad_shapes():
    robot = Robot()
    with pytest.raises(ValueError, match=r"q has shape \(2, 3\): expected \(N, 4\)"):
        mechanism_points(robot, np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="X has shape"):
        mechanism_points(robot, np.zeros((2, 4)), np.zeros((3, 3)))


def test_saved_runs_comparisons_and_batches_are_read_back(runs, tmp_path):
    for name, r in runs.items():
        r.save(tmp_path / "cmp" / name)
    kind, got = load_source(tmp_path / "cmp" / "apd")
    assert kind == "runs" and list(got) == ["apd"]
    np.testing.assert_array_equal(got["apd"].q, runs["apd"].q)
    kind, got = load_source(tmp_path / "cmp")
    assert kind == "runs" and sorted(got) == ["anpd", "apd"]
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_source(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty.*expected a run directory"):
        load_source(tmp_path / "empty")
    with pytest.raises(ValueError, match=r"report file .*x\.txt.*\.html"):
        write_report(runs, tmp_path / "x.txt")
    with pytest.raises(TypeError, match="SimulationResult"):
        build_report({"a": 1})


def test_paired_differences_pair_on_the_grid_axes():
    rows = []
    for i, (c, s, rmse) in enumerate([("apd", "a", 1.0), ("apd", "b", 2.0), ("anpd", "a", 0.5), ("anpd", "b", 1.0),
                                      ("anpd", "c", 9.0)]):
        rows.append({"index": i, "controller": c, "start": s, "status": "completed", "rmse": rmse})
    (p,) = paired_differences(rows, "rmse")
    assert p["a"] == "apd" and p["b"] == "anpd" and p["pairs"] == 2  # "c" has no partner
    assert p["mean"] == pytest.approx(-0.75) and p["lo"] <= p["mean"] <= p["hi"]


def test_cli_simulate_report_plot_and_batch(tmp_path, capsys):
    d, f = tmp_path / "run", tmp_path / "run.html"
    assert main(["simulate", "--controller", "apd", "--duration", "0.02", "--out", str(d), "--report", str(f)]) == 0
    assert f.stat().st_size > 1_000_000
    assert main(["report", str(d)]) == 0 and (d / "report.html").exists()
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "report source" in capsys.readouterr().err
    assert main(["render", "--out", str(tmp_path / "r"), "--video", "x.avi"]) == 2
    assert "--video 'x.avi'" in capsys.readouterr().err and not (tmp_path / "r").exists()  # refused up front
    # the video's options are checked before the still is written: a refusal leaves no output
    for bad, words in ((["--video", "v.gif", "--size", "10"], "--size '10'"),
                       (["--video", "v.gif", "--run", str(tmp_path / "nodir")], "not a saved run"),
                       (["--size", "64,48"], "it sets the video"),
                       (["--video", "v.gif", "--fps", "0"], "--fps 0"),
                       (["--video", "v.gif", "--speed", "-1"], "--speed -1")):
        assert main(["render", "--out", str(tmp_path / "r"), *bad]) == 2
        assert words in capsys.readouterr().err and not (tmp_path / "r").exists()
    # options with no effect are refused, not ignored
    for bad, words in ((["--fps", "10"], "--fps 10: it sets the video"),
                       (["--speed", "1"], "--speed 1.0: it sets the video"),
                       (["--controller", "ctc"], "it sets the run of --frames or --video"),
                       (["--video", "v.gif", "--run", str(d), "--duration", "1"], "the saved run of --run has its own"),
                       (["--video", "v.gif", "--size", "100000,100000"], "from 16 to 8192 pixels")):
        assert main(["render", "--out", str(tmp_path / "r"), *bad]) == 2, bad
        assert words in capsys.readouterr().err and not (tmp_path / "r").exists()
    assert main(["plot", str(d), "--out", str(tmp_path / "png")]) == 0
    import matplotlib.image as mpimg

    for kind in ("overview", "path", "errors", "errors_log", "torques", "lyapunov"):
        img = mpimg.imread(tmp_path / "png" / f"{kind}.png")
        assert img[..., :3].std() > 0.05, kind
    b = tmp_path / "batch.html"
    assert main(["batch", "--grid", "controller=apd,anpd", "--grid", "simulation.start=-0.15,0,-0.53;-0.148,0,-0.53",
                 "--duration", "0.02", "--workers", "1", "--report", str(b)]) == 0
    text = b.read_text()
    assert 'id="distributions"' in text and 'id="paired"' in text


def test_to_pandas_matches_the_csv(runs, tmp_path):
    pd = pytest.importorskip("pandas")
    from par4.units import strip_unit

    r = runs["anpd"]
    r.save(tmp_path)
    df = r.to_pandas()
    csv = pd.read_csv(tmp_path / "timeseries.csv", index_col="t [s]")
    csv.columns = [strip_unit(c)[0] for c in csv.columns]  # "X_x [m]": the names of to_pandas, with their units
    assert list(csv.columns) == [c for c in df.columns if not c.startswith("error_")]
    np.testing.assert_array_equal(df[csv.columns].to_numpy(), csv.to_numpy())
    np.testing.assert_array_equal(df.index.to_numpy(), r.t)
    np.testing.assert_array_equal(df[["error_x", "error_y", "error_z"]].to_numpy(), r.error)
    assert df.attrs["status"] == "completed" and df.attrs["config"] == r.config


def test_plot_returns_a_figure(runs):
    import matplotlib.pyplot as plt

    fig = runs["apd"].plot()
    assert len(fig.axes) == 4
    assert fig.axes[1].get_yscale() == "log"  # errors on a log-magnitude axis
    plt.close(fig)
    fig, ax = plt.subplots()
    assert runs["apd"].plot("torques", ax=ax) is fig
    assert len(ax.lines) == 4 + 2  # four motors and the two limits
    assert len({str(line.get_linestyle()) for line in ax.lines[:4]}) == 4  # told apart by dash style
    plt.close(fig)
    with pytest.raises(ValueError, match="kind = 'pie'"):
        runs["apd"].plot("pie")


def test_video_mp4_and_gif(runs, tmp_path):
    from PIL import Image

    from par4.viz.video import write_video

    r = runs["apd"]
    gif = write_video(r, tmp_path / "v.gif", fps=10, speed=0.1, width=160, height=120)
    with Image.open(gif) as im:
        assert im.n_frames == math.ceil(r.t[-1] / 0.1 * 10) + 1
        im.seek(0)
        a = np.asarray(im.convert("RGB"), dtype=float)
        im.seek(im.n_frames - 1)
        b = np.asarray(im.convert("RGB"), dtype=float)
    assert a.shape == (120, 160, 3) and np.abs(a - b).mean() > 0.1  # the robot moved
    import imageio_ffmpeg

    mp4 = write_video(r, tmp_path / "v.mp4", fps=10, speed=0.1, width=161, height=120)
    gen = imageio_ffmpeg.read_frames(str(mp4))
    meta = next(gen)
    assert meta["size"] == (162, 120) and meta["codec"] == "h264"
    assert sum(1 for _ in gen) == 6
    with pytest.raises(ValueError, match="expected a name ending in .mp4 or .gif"):
        write_video(r, tmp_path / "v.avi")


def test_still_has_a_light_background_and_a_floor(tmp_path):
    import matplotlib.image as mpimg

    from par4.viz.render import render_still

    img = mpimg.imread(render_still(tmp_path / "still.png", width=320, height=240))[..., :3]
    assert img[:20].mean() > 0.8  # light sky, not black
    assert img[-60:-30].std() > 0.03  # a textured floor in front


@pytest.mark.parametrize("modname", ["par4.report", "par4.report.html", "par4.report.figures",
                                     "par4.report.animation", "par4.simulation.plots", "par4.report.quick", "par4.viz.render",
                                     "par4.viz.video"])
def test_public_names_have_docstrings(modname):
    import importlib
    import inspect

    mod = importlib.import_module(modname)
    assert mod.__doc__, modname
    for name in mod.__all__:
        obj = getattr(mod, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            assert obj.__doc__ and obj.__doc__.strip(), f"{modname}.{name} has no docstring"


def test_a_run_that_stopped_early_still_reports(tmp_path):
    res = simulate(Scenario(controller=make_controller("anpd")).replace(start=(0.0, 0.0, -0.53)), duration=0.2)
    assert res.status == "left_workspace"
    res.X[-1, 0] = np.nan  # a non-finite sample is drawn as a gap, never written as NaN into the page's JSON
    text = build_report(res)
    data = _anim(text)  # strict JSON: json.loads would accept NaN, so check for it
    assert "NaN" not in json.dumps(data) and data["runs"][0]["X"][-1][0] is None
    assert "left_workspace" in text and "status-bad" in text


def test_reproduce_report_wiring(tmp_path, monkeypatch, capsys):
    import par4.paper.reproduce as rep

    short = lambda sc: simulate(sc, duration=0.02)  # noqa: E731 - the wiring, not the paper's 1 s runs
    monkeypatch.setattr(rep, "simulate", short)
    monkeypatch.setattr(rep, "_runs", lambda engine: {n: short(Scenario(controller=make_controller(n)))
                                                      for n in ("apd", "anpd", "nanpd")})
    for fig in ("_fig_fal", "_fig_reference", "_fig_series", "_fig_lyapunov"):  # PNGs: test_cli_runs has them
        monkeypatch.setattr(rep, fig, lambda *a, **k: None)
    f = tmp_path / "repro.html"
    assert main(["reproduce", "--out", str(tmp_path / "r"), "--quiet", "--report", str(f)]) == 0
    text = f.read_text()
    names = [r["name"] for r in _anim(text)["runs"]]
    assert names == ["apd", "anpd", "nanpd", "apd (5 mm off)", "anpd (5 mm off)", "nanpd (5 mm off)"]
    assert "Table 3" in text  # report.md is in the page
    # a report inside --out (the docs' example): written into the directory built whole, not lost when it is
    # renamed into place
    inside = tmp_path / "r2" / "report.html"
    assert main(["reproduce", "--out", str(tmp_path / "r2"), "--quiet", "--report", str(inside)]) == 0
    assert "Table 3" in inside.read_text() and (tmp_path / "r2" / "report.md").exists()
