"""The redundancy design study of ``docs/redundancy.md``: ``par4 redundancy``.

Runs, from the simplified model only:

1. the null space's force gain over the paper's nominal workspace (the
   cylinder of :class:`par4.model.kinematics.NominalWorkspace`);
2. three arms against four: the paper's robot, the same robot with one motor
   removed (``par4-minus-one``: arm 4, across the pick-and-place axis;
   ``par4-minus-1``: arm 1, along it) and a 120-degree three-arm Delta
   (``delta3``), force capability and cycle time;
3. the shortest 25/305/25 mm pick-and-place period against payload for each
   distribution, without and with gravity;
4. the cost of each compiled strategy per call inside a numba loop.

Writes ``study.json``, ``study.md`` (the tables) and ``cycle_payload.png`` to the output directory.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from numba import njit

from par4.analysis.arms import arm_set
from par4.analysis.capability import direction_gain, isotropic_force, max_force
from par4.analysis.cycle import cycle_loads, shortest_period
from par4.control.distribution import DISTRIBUTION_CODES, distribute_code
from par4.io import dumps
from par4.model.kinematics import NominalWorkspace, condition_number
from par4.trajectories import PickAndPlace

__all__ = ["run_study", "strategy_cost"]

ROBOTS = ("par4", "par4-minus-one", "par4-minus-1", "delta3")
PAYLOADS = (0.0, 0.5, 1.0, 2.0, 5.0)


def _stats(v) -> dict:
    v = np.asarray(v, dtype=float)
    return {"min": float(v.min()), "mean": float(v.mean()), "max": float(v.max())}


def _capability_over(arms, points, n_dirs: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    D = rng.normal(size=(n_dirs, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    iso, iso0, gmean, gmax, cond, dirf = [], [], [], [], [], []
    for X in points:
        J = arms.motor_jacobian(X)
        a, b = isotropic_force(J, arms.tau_max, True), isotropic_force(J, arms.tau_max, False)
        iso.append(a)
        iso0.append(b)
        g = direction_gain(J, arms.tau_max, n_dirs, seed)
        gmean.append(g["mean"])
        gmax.append(g["max"])
        cond.append(condition_number(J))
        dirf.append([max_force(J, d, arms.tau_max, True) for d in D])
    return {
        "isotropic_force": _stats(iso),
        "isotropic_force_pinv": _stats(iso0),
        "isotropic_gain": _stats(np.array(iso) / np.array(iso0) - 1),
        "direction_gain_mean": _stats(gmean),
        "direction_gain_max": _stats(gmax),
        "condition_number": _stats(cond),
        "_directional": np.array(dirf),
    }


@njit(cache=True)
def _loop(code, Js, Fs, tau_max, setting, reps):
    m = Js.shape[1]
    tau = np.empty(m)
    acc = 0.0
    for _ in range(reps):
        for k in range(Js.shape[0]):
            acc += distribute_code(code, Js[k], Fs[k], tau_max, setting, tau)
            acc += tau[0]
    return acc


def strategy_cost(n_poses: int = 200, reps: int = 500, seed: int = 0) -> dict:
    """Nanoseconds per call of each strategy inside a compiled loop (n = 4, random poses and forces)."""
    arms = arm_set()
    pts = NominalWorkspace().samples()
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(pts), n_poses)
    Js = np.array([arms.motor_jacobian(pts[i]) for i in idx])
    Fs = rng.normal(scale=400.0, size=(n_poses, 3))
    out = {}
    for name, code in DISTRIBUTION_CODES.items():
        _loop(code, Js, Fs, 90.0, 10.0, 1)  # compile / warm
        best = np.inf
        for _ in range(7):
            t0 = time.perf_counter()
            _loop(code, Js, Fs, 90.0, 10.0, reps)
            best = min(best, time.perf_counter() - t0)
        out[name] = 1e9 * best / (reps * n_poses)
    return out


def run_study(out="redundancy", n_dirs: int = 200, n_samples: int = 2000, verbose: bool = False) -> dict:
    """Run the study and write ``study.json`` and ``study.md``; returns the results."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"n_directions": n_dirs, "n_samples": n_samples}
    ws = NominalWorkspace()
    pts = ws.samples(n_r=5, n_theta=16, n_z=3)
    res["workspace_points"] = len(pts)

    # 1-2. capability over the nominal workspace, each robot
    cap, dirs = {}, {}
    for name in ROBOTS:
        c = _capability_over(arm_set(name), pts, n_dirs)
        dirs[name] = c.pop("_directional")
        cap[name] = c
        if verbose:
            print(f"capability {name}: isotropic mean {c['isotropic_force']['mean']:.1f} N")
    for name in ROBOTS[1:]:
        ratio = dirs[name] / dirs["par4"]
        cap[name]["directional_force_vs_par4"] = _stats(ratio)
        cap[name]["isotropic_force_vs_par4_mean"] = (
            cap[name]["isotropic_force"]["mean"] / cap["par4"]["isotropic_force"]["mean"]
        )
    centre = np.array([0.0, 0.0, -0.58])
    res["centre"] = {
        name: {
            "isotropic_force": isotropic_force(arm_set(name).motor_jacobian(centre), 90.0, True),
            "isotropic_force_pinv": isotropic_force(arm_set(name).motor_jacobian(centre), 90.0, False),
        }
        for name in ROBOTS
    }
    res["capability"] = cap

    # 3. cycle time against payload
    traj = PickAndPlace()
    cyc = []
    for name in ROBOTS:
        for g in (0.0, 9.81):
            for m in PAYLOADS:
                arms = arm_set(name, payload=m)
                L = cycle_loads(arms, traj, g, n_samples)
                dists = [("pinv", 0.0), ("minmax", 0.0), ("saturation_aware", 0.0)]
                if arms.n_motors == 4:
                    dists.append(("preload", 10.0))
                for d, s in dists:
                    r = shortest_period(arms, traj, d, gravity=g, setting=s, loads=L)
                    cyc.append(
                        {
                            k: r[k]
                            for k in (
                                "robot",
                                "distribution",
                                "setting",
                                "payload",
                                "gravity",
                                "period",
                                "cycles_per_minute",
                                "peak_acceleration_g",
                                "feasible",
                            )
                        }
                    )
            if verbose:
                print(f"cycle {name} g={g}: done")
    res["cycle"] = cyc

    # 4. cost per call
    res["cost_ns"] = strategy_cost()

    _plot_cycle(res, out / "cycle_payload.png")
    (out / "study.json").write_text(dumps(res, indent=2))
    (out / "study.md").write_text(_markdown(res))
    return res


def _plot_cycle(res, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, g in zip(axes, (0.0, 9.81)):
        for rb, d, style in [
            ("par4", "pinv", "C0-o"),
            ("par4", "minmax", "C1-s"),
            ("par4", "preload", "C2:^"),
            ("par4-minus-one", "pinv", "C3--x"),
            ("par4-minus-1", "pinv", "C5--v"),
            ("delta3", "pinv", "C4--d"),
        ]:
            rows = [
                r
                for r in res["cycle"]
                if r["robot"] == rb and r["distribution"] == d and r["gravity"] == g and r["feasible"]
            ]
            label = f"{rb} {d}" if rb == "par4" else f"{rb} (unique)"
            label += " 10 N m" if d == "preload" else ""
            ax.plot([r["payload"] for r in rows], [r["cycles_per_minute"] for r in rows], style, label=label)
        ax.set_title(f"25/305/25 mm pick and place, g = {g:g} m/s^2", fontsize=9)
        ax.set_xlabel("payload [kg]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("cycles per minute (torque-limited, simplified model)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _markdown(res) -> str:
    L = ["# Redundancy study (generated by `par4 redundancy`)", ""]
    L += [
        (
            f"Nominal workspace: {res['workspace_points']} poses; {res['n_directions']} random directions; "
            f"tau_max 90 N m; {res['n_samples']} samples per cycle."
        ),
        "",
    ]
    L += [
        "## Force capability over the nominal workspace",
        "",
        (
            "| robot | isotropic force [N] min / mean / max | pinv only [N] mean | isotropic gain mean "
            "| directional gain mean (max) | cond(J_m) max |"
        ),
        "|---|---|---|---|---|---|",
    ]
    for name, c in res["capability"].items():
        f = c["isotropic_force"]
        L.append(
            f"| {name} | {f['min']:.0f} / {f['mean']:.0f} / {f['max']:.0f} | "
            f"{c['isotropic_force_pinv']['mean']:.0f} | {100 * c['isotropic_gain']['mean']:.1f} % | "
            f"{100 * c['direction_gain_mean']['mean']:.1f} % ({100 * c['direction_gain_max']['max']:.1f} %) | "
            f"{c['condition_number']['max']:.2f} |"
        )
    L += [
        "",
        (
            "| robot | largest force along a direction, relative to par4: min / mean / max "
            "| isotropic force relative to par4 (means) |"
        ),
        "|---|---|---|",
    ]
    for name, c in res["capability"].items():
        if "directional_force_vs_par4" in c:
            r = c["directional_force_vs_par4"]
            L.append(
                f"| {name} | {r['min']:.3f} / {r['mean']:.3f} / {r['max']:.3f} | "
                f"{c['isotropic_force_vs_par4_mean']:.3f} |"
            )
    cols = [
        ("par4", "pinv"),
        ("par4", "minmax"),
        ("par4", "saturation_aware"),
        ("par4", "preload"),
        ("par4-minus-one", "pinv"),
        ("par4-minus-1", "pinv"),
        ("delta3", "pinv"),
    ]
    heads = [
        "par4 pinv",
        "par4 minmax",
        "par4 saturation_aware",
        "par4 preload 10 N m",
        "par4-minus-one (any)",
        "par4-minus-1 (any)",
        "delta3 (any)",
    ]
    cell = {(r["robot"], r["distribution"], r["gravity"], r["payload"]): r for r in res["cycle"]}
    L += [
        "",
        "## Pick-and-place 25/305/25 mm: shortest period [s] (cycles/min, peak acceleration [g])",
        "",
        "| g [m/s^2] | payload [kg] | " + " | ".join(heads) + " |",
        "|---" * (2 + len(heads)) + "|",
    ]
    for g in sorted({r["gravity"] for r in res["cycle"]}):
        for m in sorted({r["payload"] for r in res["cycle"]}):
            row = []
            for rb, d in cols:
                r = cell.get((rb, d, g, m))
                if r is None or not r["feasible"]:
                    row.append("infeasible" if r is not None else "")
                else:
                    row.append(f"{r['period']:.4f} ({r['cycles_per_minute']:.0f}, {r['peak_acceleration_g']:.1f})")
            L.append(f"| {g:g} | {m:g} | " + " | ".join(row) + " |")
    L += ["", "## Cost per call (compiled loop, n = 4)", "", "| strategy | ns per call |", "|---|---|"]
    for k, v in res["cost_ns"].items():
        L.append(f"| {k} | {v:.0f} |")
    return "\n".join(L) + "\n"
