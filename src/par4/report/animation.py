"""The report's 3D animation: the mechanism drawn from a run's own q and X.

The points come from the run's joint angles and plate positions (eq 1), for
any number of arms n:

* shoulders (motors) P_Ai = R_b u_i (``robot.P_A``), fixed;
* elbows P_Bi = P_Ai + l_A (cos q_i u_i + sin q_i e_z);
* plate attachments P_Ci = X + R_tp u_i.

The page draws them with plotly's WebGL ``scatter3d`` (the library the
report's plots already carry, so the 3D view adds no second bundle) and a
small script of its own plays them: play/pause, a time slider and a speed
control, in simulated time.
"""

from __future__ import annotations

import json

import numpy as np

from par4.errors import ConfigError

__all__ = ["mechanism_points", "animation_data", "ANIMATION_JS"]

#: Frames per run at most; a 1 s run at 1e-4 s is shown at 2.5 ms a frame.
MAX_FRAMES = 400


def mechanism_points(robot, q, X) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shoulders, elbows and plate attachments of a robot along a run.

    Parameters
    ----------
    robot : Robot
        Any number of arms n: ``robot.u`` (n, 3), ``robot.P_A`` (n, 3),
        ``robot.l_A`` and ``robot.R_tp`` are used.
    q : array_like, shape (N, n)
        Joint angles [rad].
    X : array_like, shape (N, 3)
        Plate positions [m].

    Returns
    -------
    P_A : (n, 3), P_B : (N, n, 3), P_C : (N, n, 3)  [m]
    """
    u = np.asarray(robot.u, dtype=float)
    P_A = np.asarray(robot.P_A, dtype=float)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    X = np.atleast_2d(np.asarray(X, dtype=float))
    n = len(u)
    if q.shape[1:] != (n,):
        raise ConfigError(f"q has shape {q.shape}: expected (N, {n}) for a robot with {n} arms")
    if X.shape != (len(q), 3):
        raise ConfigError(f"X has shape {X.shape}: expected ({len(q)}, 3), one plate position per sample of q")
    ez = np.array([0.0, 0.0, 1.0])
    P_B = P_A[None] + robot.l_A * (np.cos(q)[..., None] * u[None] + np.sin(q)[..., None] * ez)
    P_C = X[:, None, :] + robot.R_tp * u[None]
    return P_A, P_B, P_C


def _frames(t: np.ndarray, max_frames: int) -> np.ndarray:
    """Indices of at most max_frames samples, evenly spaced, first and last included."""
    if len(t) <= max_frames:
        return np.arange(len(t))
    return np.unique(np.linspace(0, len(t) - 1, max_frames).round().astype(int))


def _r(a, digits: int = 5) -> list:
    """Rounded nested lists, with None (JSON null: a gap in the drawing) for a non-finite value."""
    a = np.round(np.asarray(a, dtype=float), digits)
    obj = a.astype(object)
    obj[~np.isfinite(a)] = None
    return obj.tolist()


def animation_data(runs: dict, robot, max_frames: int = MAX_FRAMES) -> dict:
    """JSON-ready data the page's animation script plays.

    Parameters
    ----------
    runs : dict of name -> SimulationResult
    robot : Robot
        The geometry shared by the runs (taken from the first run's config).
    """
    P_A = np.asarray(robot.P_A, dtype=float)
    out = {
        "n": int(len(P_A)),
        "P_A": _r(P_A),
        "base_radius": float(robot.R_b * 1.15),
        "plate_radius": float(robot.R_tp),
        "runs": [],
    }
    lo = np.vstack([P_A, [[0, 0, 0.03]]]).min(axis=0)
    hi = np.vstack([P_A, [[0, 0, 0.03]]]).max(axis=0)
    for name, res in runs.items():
        if len(res.t) == 0:
            continue
        idx = _frames(res.t, max_frames)
        _, P_B, P_C = mechanism_points(robot, res.q[idx], res.X[idx])
        ref_idx = _frames(res.t, 4 * max_frames)
        pts = np.concatenate([P_B.reshape(-1, 3), P_C.reshape(-1, 3), res.X_ref[ref_idx]])
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts):
            lo, hi = np.minimum(lo, pts.min(axis=0)), np.maximum(hi, pts.max(axis=0))
        out["runs"].append(  # type: ignore[attr-defined]
            {
                "name": str(name),
                "t": _r(res.t[idx], 7),
                "P_B": _r(P_B.reshape(len(idx), -1)),
                "P_C": _r(P_C.reshape(len(idx), -1)),
                "X": _r(res.X[idx], 7),
                "t_ref": _r(res.t[ref_idx], 7),
                "X_ref": _r(res.X_ref[ref_idx], 7),
                "status": res.status,
            }
        )
    pad = 0.05 * float(np.max(hi - lo)) + 0.02
    out["range"] = [[float(a - pad), float(b + pad)] for a, b in zip(lo, hi)]
    return out


def data_script(data: dict) -> str:
    """The data as a ``<script type="application/json">`` element."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    return f'<script type="application/json" id="par4-anim-data">{text}</script>'


#: The player: builds the 3D figure and drives it with Plotly.restyle.
ANIMATION_JS = r"""
(function () {
  "use strict";
  var D = JSON.parse(document.getElementById("par4-anim-data").textContent);
  var div = document.getElementById("par4-anim");
  var n = D.n, run = 0, k = 0, playing = false, tSim = 0, last = null;
  var sel = document.getElementById("par4-anim-run");
  var slider = document.getElementById("par4-anim-slider");
  var speed = document.getElementById("par4-anim-speed");
  var button = document.getElementById("par4-anim-play");
  var label = document.getElementById("par4-anim-time");

  function circle(r, z, m) {
    var x = [], y = [], zz = [];
    for (var i = 0; i <= m; i++) { var a = 2 * Math.PI * i / m; x.push(r * Math.cos(a)); y.push(r * Math.sin(a)); zz.push(z); }
    return [x, y, zz];
  }
  function col(a, j) { return a.map(function (p) { return p[j]; }); }
  // arms, forearms, plate of frame k of run r (null separates segments)
  function geometry(R, k) {
    var B = R.P_B[k], C = R.P_C[k], arm = [[], [], []], fore = [[], [], []], plate = [[], [], []];
    for (var i = 0; i < n; i++) {
      for (var j = 0; j < 3; j++) {
        arm[j].push(D.P_A[i][j], B[3 * i + j], null);
        fore[j].push(B[3 * i + j], C[3 * i + j], null);
        plate[j].push(C[3 * i + j]);
      }
    }
    for (var j2 = 0; j2 < 3; j2++) plate[j2].push(C[j2]);
    var tr = [[], [], []];
    for (var m = 0; m <= k; m++) for (var j3 = 0; j3 < 3; j3++) tr[j3].push(R.X[m][j3]);
    var x = R.X[k];
    return [arm, fore, plate, tr, [[x[0]], [x[1]], [x[2]]]];
  }
  var base = circle(D.base_radius, 0.02, 64);
  function traces() {
    var R = D.runs[run], g = geometry(R, 0);
    function line(p, name, color, width, extra) {
      var t = {type: "scatter3d", mode: "lines", name: name, x: p[0], y: p[1], z: p[2],
               line: {color: color, width: width}, connectgaps: false, hoverinfo: "name"};
      for (var key in extra) t[key] = extra[key];
      return t;
    }
    return [
      line(base, "base", "#777777", 6, {surfaceaxis: 2, surfacecolor: "rgba(150,150,150,0.35)"}),
      {type: "scatter3d", mode: "markers", name: "motors", x: col(D.P_A, 0), y: col(D.P_A, 1), z: col(D.P_A, 2),
       marker: {size: 7, color: "#222222", symbol: "square"}},
      line([col(R.X_ref, 0), col(R.X_ref, 1), col(R.X_ref, 2)], "reference path", "#444444", 5, {}),
      line(g[0], "arms", "#1f5fbf", 10, {}),
      line(g[1], "forearms", "#d9822b", 5, {}),
      line(g[2], "plate", "#2e8b3a", 8, {surfaceaxis: 2, surfacecolor: "rgba(46,139,58,0.45)"}),
      line(g[3], "actual trace", "#e0301e", 7, {}),
      {type: "scatter3d", mode: "markers", name: "plate centre X", x: g[4][0], y: g[4][1], z: g[4][2],
       marker: {size: 4, color: "#c0392b"}}
    ];
  }
  var layout = {
    margin: {l: 0, r: 0, t: 0, b: 0}, showlegend: true, legend: {x: 0, y: 1},
    paper_bgcolor: "#ffffff", uirevision: "keep",
    scene: {aspectmode: "data", camera: {eye: {x: 1.3, y: -1.3, z: 0.55}},
            xaxis: {title: {text: "x [m]"}, range: D.range[0], autorange: false},
            yaxis: {title: {text: "y [m]"}, range: D.range[1], autorange: false},
            zaxis: {title: {text: "z [m]"}, range: D.range[2], autorange: false}}
  };
  function show(frame) {
    var R = D.runs[run];
    k = Math.max(0, Math.min(R.t.length - 1, frame));
    var g = geometry(R, k);
    Plotly.restyle(div, {x: [g[0][0], g[1][0], g[2][0], g[3][0], g[4][0]],
                         y: [g[0][1], g[1][1], g[2][1], g[3][1], g[4][1]],
                         z: [g[0][2], g[1][2], g[2][2], g[3][2], g[4][2]]}, [3, 4, 5, 6, 7]);
    slider.value = k;
    label.textContent = "t = " + R.t[k].toFixed(4) + " s";
  }
  function frameAt(t) {  // last frame with time <= t
    var T = D.runs[run].t, lo = 0, hi = T.length - 1;
    if (t >= T[hi]) return hi;
    while (hi - lo > 1) { var mid = (lo + hi) >> 1; if (T[mid] <= t) lo = mid; else hi = mid; }
    return lo;
  }
  function tick(now) {
    if (!playing) return;
    var T = D.runs[run].t;
    if (last !== null) tSim += (now - last) / 1000 * parseFloat(speed.value);
    last = now;
    if (tSim > T[T.length - 1]) tSim = T[0];
    show(frameAt(tSim));
    requestAnimationFrame(tick);
  }
  function setPlaying(p) {
    playing = p; last = null;
    button.textContent = p ? "Pause" : "Play";
    if (p) { tSim = D.runs[run].t[k]; requestAnimationFrame(tick); }
  }
  function selectRun(r) {
    run = r; k = 0;
    slider.max = D.runs[run].t.length - 1;
    Plotly.react(div, traces(), layout, {displaylogo: false, responsive: true});
    show(0);
  }
  button.addEventListener("click", function () { setPlaying(!playing); });
  slider.addEventListener("input", function () { setPlaying(false); show(parseInt(slider.value, 10)); });
  if (sel) sel.addEventListener("change", function () { setPlaying(false); selectRun(parseInt(sel.value, 10)); });
  selectRun(0);
  window.par4Animation = {
    seek: function (t) { setPlaying(false); show(frameAt(t)); return D.runs[run].t[k]; },
    play: function () { setPlaying(true); },
    pause: function () { setPlaying(false); },
    frame: function () { return k; },
    frames: function () { return D.runs[run].t.length; }
  };
})();
"""
