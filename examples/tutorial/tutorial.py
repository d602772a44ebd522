# %% [markdown]
# # par4 tutorial
#
# From a first simulation to a fair, tuned comparison of two controllers, a report and a
# robustness check on the MuJoCo plant.  This page is `examples/tutorial/tutorial.py`, a
# percent-script: run it whole (`python examples/tutorial/tutorial.py`, about a minute, most of it
# numba compiling kernels the first time), or cell by cell in an editor that knows `# %%` cells
# (VS Code, Spyder, JupyterLab with jupytext).  `docs/tutorial.md` is the same text, written from
# the script by `python tools/tutorial_md.py`; the tests run the script, so every line here works.
#
# The tuning cell needs the `studies` extra (`pip install 'par4[studies]'`).  Everything the
# tutorial writes goes to `tutorial-out/` (or the directory in `PAR4_TUTORIAL_OUT`).

# %%
import os
import shlex
from pathlib import Path

import numpy as np

from par4.cli import main as par4_main
from par4.control import make_controller
from par4.simulation import Scenario, simulate

OUT = Path(os.environ.get("PAR4_TUTORIAL_OUT", "tutorial-out"))
OUT.mkdir(exist_ok=True)


def shell(command: str) -> None:
    """Run a par4 command line, as the shell would (`par4 simulate ...`), and stop on a failure."""
    print(f"$ par4 {command}")
    code = par4_main(shlex.split(command))
    assert code == 0, f"par4 {command}: exit status {code}"


# %% [markdown]
# ## 1. A first simulation
#
# A scenario is a robot (Table 1 of the paper by default), a reference trajectory (a sinusoid in
# x), a controller and the settings of the run.  Here APD starts at rest 5 mm off the reference
# and runs for 0.3 s.  `res.metrics()` are the run's figures, in SI units (`docs/units.md`):
# RMSE in metres, torques in N m.

# %%
start = (-0.145, 0.0, -0.53)
res = simulate(Scenario(controller=make_controller("apd")), duration=0.3, start=start)
m = res.metrics()
print(res.status, res.message)
print(f"RMSE {m.rmse:.3e} m, peak torque {m.peak_torque:.1f} N m, saturated {100 * m.saturated_fraction:.0f} %")

# %% [markdown]
# The same run from the command line; `--out` saves the series (`timeseries.csv`, whose header
# names each column's unit: `X_x [m]`), the metrics and a `scenario.toml` that runs it again.

# %%
shell(f"simulate --controller apd --duration 0.3 --start {','.join(map(str, start))} --out {OUT}/apd --overwrite")

# %% [markdown]
# ## 2. The reference against the actual path
#
# `res.X` is the plate's position (N x 3, metres), `res.X_ref` the reference, `res.error` their
# difference, all on the time grid `res.t`.  The error starts at the 5 mm offset and decays.

# %%
err = np.linalg.norm(res.error, axis=1)
for t in (0.0, 0.05, 0.1, 0.3):
    k = int(np.searchsorted(res.t, t - 1e-12))
    print(f"t = {res.t[k]:.2f} s: X = {np.round(res.X[k], 4)} m, reference {np.round(res.X_ref[k], 4)} m, "
          f"|e| = {1e3 * err[k]:.3f} mm")
fig = res.plot("path")  # matplotlib: the reference dotted
fig.savefig(OUT / "path.png")
shell(f"plot {OUT}/apd")  # every plot of the saved run, in apd/plots/

# %% [markdown]
# ## 3. A controller of your own
#
# A controller is a gains dataclass and a law.  The law writes the plate force `F` from the state
# and the reference; par4 compiles it into its loop (numba), distributes the force over the motors
# (eq 18) and saturates the torques, as for the built-in controllers.  The gains arrive as `g`:
# row j is field j, column i is axis i.  Here: PD plus the model's feedforward (APD's structure)
# with a gain on the velocity error that grows with the position error.

# %%
from dataclasses import dataclass, field  # noqa: E402
from typing import Any, ClassVar  # noqa: E402

from numba import njit  # noqa: E402

from par4.control import Controller, Gains, linear_potential  # noqa: E402


@dataclass(frozen=True)
class BoostGains(Gains):
    """kp [N/m], kd [N s/m], boost [1/m]: the velocity gain is kd (1 + boost |e|)."""

    kp: Any = 2e4
    kd: Any = 150.0
    boost: Any = 50.0


@njit(cache=True)
def boost_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    for i in range(3):
        e = Xr[i] - X[i]
        F[i] = g[0, i] * e + g[1, i] * (1.0 + g[2, i] * abs(e)) * (Vr[i] - V[i])
    for r in range(3):
        for c in range(3):
            F[r] += M[r, c] * Ar[c] + C[r, c] * Vr[c]


@dataclass(frozen=True)
class BoostPD(Controller):
    """PD with feedforward and a boosted velocity gain (the tutorial's own controller)."""

    gains: BoostGains = field(default_factory=BoostGains)
    name: ClassVar[str] = "boost_pd"
    law: ClassVar = boost_law
    potential: ClassVar = linear_potential  # V(t) of eq (39) with the PD part's potential


mine = simulate(Scenario(controller=BoostPD()), duration=0.3, start=start)
print(f"boost_pd: RMSE {mine.metrics().rmse:.3e} m (APD: {m.rmse:.3e} m)")

# %% [markdown]
# A controller in an importable module runs from the command line too:
# `par4 simulate --controller mypkg.laws:BoostPD` (`examples/custom_controller.py` is one).

# %% [markdown]
# ## 4. A fair, tuned comparison on a small ensemble
#
# One run says little: a controller can win on one start and lose on the next.  A tuning study
# gives each controller the same budget (`trials`) on the same random starts (`ensemble`, drawn
# from the distributions), then compares the tuned controllers on fresh starts (`evaluate`),
# paired.  The sizes here are tiny so that the tutorial runs in a minute; `examples/studies/`
# holds realistic specs and `docs/studies.md` says what each key does.

# %%
spec = {
    "study": {"kind": "tune", "name": "tutorial", "seed": 3, "controllers": ["apd", "ctc"]},
    "scenario": {"simulation": {"duration": 0.1, "start": [-0.15, 0.0, -0.53]}},
    "distributions": {
        "simulation.start[0]": {"dist": "uniform", "low": -0.004, "high": 0.004, "mode": "offset"},
        "simulation.start[2]": {"dist": "uniform", "low": -0.002, "high": 0.002, "mode": "offset"},
    },
    "tune": {
        "sampler": "random",
        "trials": 6,
        "batch": 3,
        "ensemble": 3,
        "evaluate": 8,
        "objective": {"metric": "rmse", "aggregate": "mean"},
        "constraints": {"status": "completed"},
        "space": {
            "apd": {"kp": {"low": 1e4, "high": 1e6, "log": True}, "kd": {"low": 50.0, "high": 5e3, "log": True}},
            "ctc": {"kp": {"low": 1e2, "high": 1e5, "log": True}, "kd": {"low": 5.0, "high": 500.0, "log": True}},
        },
    },
}
from par4.studies import run_study  # noqa: E402
from par4.studies.report import report  # noqa: E402

study_dir = OUT / "tune"
if study_dir.exists():
    import shutil

    shutil.rmtree(study_dir)
run_study(spec, study_dir, executor="inline")  # "inline": this process; the default is Dask
stats, text = report(study_dir)
print(text)

# %% [markdown]
# The report gives each controller's mean and median with bootstrap intervals and, for each pair,
# how often one beat the other on the same start.  Each tuned controller's gains are in
# `tune/best/NAME.toml`, a scenario file that runs it: `par4 simulate --config tune/best/apd.toml`.

# %%
shell(f"simulate --config {study_dir}/best/apd.toml --duration 0.3 --start {','.join(map(str, start))}")

# %% [markdown]
# ## 5. A report
#
# `par4 report` writes one self-contained HTML page (interactive plots, a 3D animation; it works
# offline) of a run, a comparison, a batch or a study; `par4 plot` writes the figures for a paper
# (PNG, SVG or PDF).  From Python, `write_report` takes runs by name.

# %%
from par4.report import write_report  # noqa: E402

print(write_report({"apd": res, "boost_pd": mine}, OUT / "comparison.html"))
shell(f"report {study_dir} -o {OUT}/study.html")
shell(f"plot {study_dir} --format svg")

# %% [markdown]
# ## 6. A robustness check on the MuJoCo plant
#
# The controllers were designed, and tuned, on the simplified model of the paper (eqs 13-15).
# The MuJoCo plant is an independent multibody model of the same robot, with what the model leaves
# out as options: gravity, the forearms' inertia, a payload, friction, encoder quantisation, noise.
# The tuned APD runs on both; the gap is how much the comparison above owes to the model.

# %%
from par4.plants.mujoco import MujocoOptions  # noqa: E402
from par4.simulation.scenario import load_scenario_file  # noqa: E402

tuned = load_scenario_file(study_dir / "best" / "apd.toml")
ctrl = make_controller("apd", tuned["gains"]["apd"])
base = Scenario(controller=ctrl).replace(duration=0.1, start=start)
model = simulate(base)
real = MujocoOptions(gravity=9.81, payload=0.2, viscous=0.02, forearm_inertia=True, encoder_counts=65536)
plant = simulate(base.replace(plant="mujoco", mujoco=real))
print(f"tuned APD, RMSE on the model {model.metrics().rmse:.3e} m, on MuJoCo with gravity, a payload, friction, "
      f"forearm inertia and encoders {plant.metrics().rmse:.3e} m ({plant.status})")

# %% [markdown]
# ## Where next
#
# * `docs/cli.md`: every command and option.
# * `docs/studies.md`: grids, ensembles and tuning on a Dask cluster; `par4 study report`.
# * `docs/architecture.md`: how a run goes through the loop; adding a plant or a trajectory.
# * `docs/reproduction.md`, `docs/validation.md`: the paper's numbers and how far the model holds.
