"""Identification on the MuJoCo plant as the "unknown robot": excite, log, identify, validate, track.

The plant is Table 1's robot with gravity, a payload and motor friction, its
encoders quantised and noisy: values par4's model is not told.  The script

1. designs two excitations (``par4 excite``; seeds 0 and 1), runs each on the
   plant under APD with Table 1's model, and keeps the logs (the encoder
   angles as the plant's encoders report them: quantised, with noise);
2. identifies the parameters from the first log (``par4.identification.identify``)
   and writes the identified robot file;
3. predicts the plate forces and torques of the held-out second log with the
   identified model and with Table 1's;
4. runs APD and CTC on the plant on the paper's sinusoid from an ensemble of
   starts, with Table 1's robot and with the identified one, and reports the
   median RMSE and a bootstrap 95 % interval of the paired ratio.

Each configuration writes ``OUT/<name>/results.json`` and the figures
``docs/img/identification_<name>_*.png`` (with ``--figures``).

Usage: python examples/identification_demo.py [--out id-demo] [--config lumped|full|all] [--starts 8]
       [--duration 10] [--figures]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from par4.control import make_controller
from par4.identification import Log, identify
from par4.identification.excite import excite
from par4.identification.output import write_identification
from par4.model.robot import DEFAULT_ROBOT
from par4.plants.mujoco import MujocoOptions
from par4.simulation import Scenario, simulate
from par4.trajectories import FileTrajectory, Sinusoid

CONFIGS = {
    # forearms lumped as the simplified model assumes: the model's structure is the plant's
    "lumped": dict(gravity=9.81, payload=0.5, viscous=0.03, encoder_counts=2**16, noise_std=1e-5),
    # every option on: forearm rods with their inertia, MuJoCo's Coulomb friction (frictionloss)
    "full": dict(
        gravity=9.81, payload=0.5, viscous=0.03, coulomb=0.2, forearm_inertia=True, encoder_counts=2**16, noise_std=1e-5
    ),
}


def encoder_log(run, opts: MujocoOptions, seed: int, name: str) -> Log:
    """The run's motor angles as its encoders report them: noise, then quantisation; its applied torques."""
    rng = np.random.default_rng(seed)
    q = run.q + rng.normal(scale=opts.noise_std, size=run.q.shape)
    res = 2 * np.pi / opts.encoder_counts
    return Log(np.asarray(run.t), np.round(q / res) * res, np.asarray(run.tau), name)


def truth(opts: MujocoOptions) -> dict:
    r = DEFAULT_ROBOT
    return {"payload": opts.payload, "M_tot": r.M_tot + opts.payload, "viscous": opts.viscous, "coulomb": opts.coulomb}


def bootstrap_ratio(a, b, rng, n=4000):
    """Median of a / b (paired) and its bootstrap 95 % interval."""
    r = np.asarray(a) / np.asarray(b)
    meds = np.median(r[rng.integers(0, r.size, (n, r.size))], axis=1)
    return float(np.median(r)), [float(np.quantile(meds, 0.025)), float(np.quantile(meds, 0.975))]


def run_config(name: str, out: Path, starts: int, duration: float, figures: bool) -> dict:
    t0 = time.time()
    opts = MujocoOptions(**CONFIGS[name])
    d = out / name
    d.mkdir(parents=True, exist_ok=True)
    logs = []
    for seed in (0, 1):
        cached = d / f"log{seed}.npz"
        if cached.exists():  # the plant's logs are the slow part: kept, so the fit can be rerun on them
            z = np.load(cached)
            logs.append(Log(z["t"], z["q"], z["tau"], f"{name}-log{seed}"))
            continue
        e = excite(DEFAULT_ROBOT, duration=duration, seed=seed, evaluations=800)
        path = d / f"excite{seed}.csv"
        e.save(path)
        sc = Scenario(
            robot=DEFAULT_ROBOT,
            trajectory=FileTrajectory(path=str(path)),
            controller=make_controller("apd"),
            mujoco=opts,
        ).replace(duration=duration, plant="mujoco")
        run = simulate(sc)
        assert run.status == "completed", run.message
        lg = encoder_log(run, opts, seed + 10, f"{name}-log{seed}")
        np.savez(cached, t=lg.t, q=lg.q, tau=lg.tau)
        logs.append(lg)
        print(f"[{name}] log {seed}: {time.time() - t0:.0f} s, excitation cond {e.condition_number:.3g}", flush=True)
    tic = time.perf_counter()
    ident = identify(logs[0], DEFAULT_ROBOT, gravity=opts.gravity, validate=logs[1])
    t_identify = time.perf_counter() - tic
    write_identification(ident, d / "ID", overwrite=True)
    p = ident.parameters()
    tr = truth(opts)
    val = ident.validation["logs"][0]
    res = {
        "config": CONFIGS[name],
        "identify_seconds": t_identify,
        "condition_number": ident.condition_number,
        "parameters": {k: {"value": v["value"], "std": v["std"]} for k, v in p.items()},
        "truth": tr,
        "payload_error_pct": 100 * (p["payload"]["value"] - tr["payload"]) / tr["payload"],
        "viscous_error_pct": [
            100 * (p[f"viscous_{i + 1}"]["value"] - tr["viscous"]) / tr["viscous"] for i in range(DEFAULT_ROBOT.n)
        ],
        "heldout": {
            "identified": val["identified"],
            "nominal": val["nominal"],
            "torque_ratio": val["torque_ratio"],
        },
    }
    print(f"[{name}] identified in {t_identify:.2f} s: payload {p['payload']['value']:.4f} (truth {tr['payload']})")
    # tracking: Table 1's robot against the identified one, on the same plant (mujoco.robot = par4)
    rng = np.random.default_rng(2024)
    offsets = rng.uniform(-0.01, 0.01, (starts, 3))
    base = np.array(Sinusoid().evaluate(0.0)[0])
    plant = MujocoOptions(**{**CONFIGS[name], "robot": "par4"})
    track = {}
    for ctrl in ("apd", "ctc"):
        rm = {"table1": [], "identified": []}
        for label, robot in (("table1", DEFAULT_ROBOT), ("identified", ident.robot)):
            for k in range(starts):
                sc = Scenario(robot=robot, controller=make_controller(ctrl), mujoco=plant).replace(
                    duration=1.0, plant="mujoco", start=tuple(base + offsets[k]), record_every=10
                )
                r = simulate(sc)
                rm[label].append(r.metrics().rmse if r.status == "completed" else float("nan"))
        med, ci = bootstrap_ratio(rm["table1"], rm["identified"], rng)
        track[ctrl] = {
            "rmse_table1": rm["table1"],
            "rmse_identified": rm["identified"],
            "median_table1": float(np.median(rm["table1"])),
            "median_identified": float(np.median(rm["identified"])),
            "ratio_median": med,
            "ratio_ci95": ci,
        }
        print(f"[{name}] {ctrl}: RMSE ratio {med:.3g} {ci} ({time.time() - t0:.0f} s)", flush=True)
    res["tracking"] = track
    (d / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    if figures:
        plot(name, ident, track)
    return res


def plot(name: str, ident, track) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = Path(__file__).resolve().parents[1] / "docs" / "img"
    val = ident.validation["logs"][0]["_data"]
    from par4.identification import predict

    fig, ax = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for r, a in enumerate("xyz"):
        ax[r].plot(val.t, val.y[:, r], "k", lw=1, label="measured $J_m^T\\tau$")
        ax[r].plot(val.t, predict(ident.value, val)[:, r], "C0--", lw=1, label="identified")
        ax[r].plot(val.t, predict(ident.nominal, val)[:, r], "C3:", lw=1, label="Table 1")
        ax[r].set_ylabel(f"$F_{a}$ [N]")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[2].set_xlabel("t [s]")
    fig.suptitle(f"held-out log, {name} plant")
    fig.tight_layout()
    fig.savefig(img / f"identification_{name}_heldout.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(1, 2, figsize=(8, 3.2))
    for k, ctrl in enumerate(("apd", "ctc")):
        t = track[ctrl]
        ax[k].boxplot([np.array(t["rmse_table1"]) * 1e3, np.array(t["rmse_identified"]) * 1e3])
        ax[k].set_xticks([1, 2], ["Table 1", "identified"])
        ax[k].set_title(f"{ctrl.upper()}: ratio {t['ratio_median']:.2f}")
        ax[k].set_ylabel("RMSE [mm]")
    fig.tight_layout()
    fig.savefig(img / f"identification_{name}_tracking.png", dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="id-demo")
    ap.add_argument("--config", default="all", choices=[*CONFIGS, "all"])
    ap.add_argument("--starts", type=int, default=8)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--figures", action="store_true")
    a = ap.parse_args()
    names = list(CONFIGS) if a.config == "all" else [a.config]
    for n in names:
        run_config(n, Path(a.out), a.starts, a.duration, a.figures)


if __name__ == "__main__":
    main()
