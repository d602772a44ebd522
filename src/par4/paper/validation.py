"""The simplified model against the MuJoCo plant, and the realism study.

``par4 validate`` runs :func:`validate` (acceleration agreement at random
states, open-loop agreement under one torque profile, closed-loop RMSE of each
controller on both plants) and, with ``--realism``, :func:`realism_study`.
``docs/validation.md`` reports what they print.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from par4.control import DEFAULT_CONTROLLERS, make_controller
from par4.io import dumps
from par4.model import dynamics, kinematics
from par4.model.robot import Robot
from par4.plants.mujoco import MujocoOptions, MujocoPlant
from par4.simulation import simulate
from par4.simulation.scenario import Scenario

__all__ = [
    "random_states",
    "acceleration_agreement",
    "open_loop_agreement",
    "closed_loop_agreement",
    "validate",
    "REALISM_VARIANTS",
    "realism_study",
]


def random_states(n: int, seed: int = 0, robot: Robot | None = None):
    """n random (X, X', tau) in the nominal workspace: |X'| ~ 2 m/s, tau ~ 30 N m (one per motor of ``robot``)."""
    robot = robot or Robot()
    ws = kinematics.NominalWorkspace()
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        r = ws.radius * np.sqrt(rng.uniform())
        th = rng.uniform(0, 2 * np.pi)
        X = np.array([r * np.cos(th), r * np.sin(th), rng.uniform(ws.z_top - ws.height, ws.z_top)])
        out.append((X, rng.normal(scale=2.0, size=3), rng.normal(scale=30.0, size=robot.n)))  # one torque a motor
    return out


def acceleration_agreement(n: int = 200, seed: int = 0, robot: Robot | None = None) -> np.ndarray:
    """|X''_mujoco - X''_model| / |X''_model| at n random states and torques."""
    robot = robot or Robot()
    plant = MujocoPlant(robot)
    rel = []
    for X, V, tau in random_states(n, seed, robot):
        plant.reset(X, V)
        a_mj = plant.acceleration(tau)
        a_md = dynamics.forward_dynamics(robot, X, V, tau)
        rel.append(np.linalg.norm(a_mj - a_md) / np.linalg.norm(a_md))
    return np.array(rel)


def _rk4_step(deriv, t, X, V, dt):
    """One classical RK4 step of X' = V, V' = deriv(t, X, V)[1] (a plain ODE stepper, independent of the loop)."""
    k1x, k1v = deriv(t, X, V)
    k2x, k2v = deriv(t + dt / 2, X + dt / 2 * k1x, V + dt / 2 * k1v)
    k3x, k3v = deriv(t + dt / 2, X + dt / 2 * k2x, V + dt / 2 * k2v)
    k4x, k4v = deriv(t + dt, X + dt * k3x, V + dt * k3v)
    return (X + dt / 6 * (k1x + 2 * k2x + 2 * k3x + k4x), V + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v))


def open_loop_agreement(duration: float = 0.2, dt: float = 1e-4, robot: Robot | None = None) -> dict:
    """Both plants driven open loop by one torque profile (APD's on the paper's scenario).

    Returns times, both position histories and the largest difference [m].
    """
    robot = robot or Robot()
    ref = simulate(Scenario(robot=robot, controller=make_controller("apd")), duration=duration, dt=dt)
    taus = ref.tau
    X, V = ref.X[0].copy(), ref.V[0].copy()
    Xs_model = [X.copy()]
    for tau in taus[:-1]:
        # RK4 of the simplified model with the torque held over the step
        X, V = _rk4_step(lambda t, x, v, tau=tau: (v, dynamics.forward_dynamics(robot, x, v, tau)), 0.0, X, V, dt)
        Xs_model.append(X.copy())
    plant = MujocoPlant(robot, dt=dt)
    plant.reset(ref.X[0], ref.V[0])
    Xs_mj = [plant.state()[0]]
    viol = [plant.violation()]
    for tau in taus[:-1]:
        plant.step(tau)
        Xs_mj.append(plant.state()[0])
        viol.append(plant.violation())
    Xm, Xj = np.array(Xs_model), np.array(Xs_mj)
    return {
        "t": ref.t,
        "X_model": Xm,
        "X_mujoco": Xj,
        "max_diff": float(np.max(np.abs(Xm - Xj))),
        "travel": float(np.ptp(Xm[:, 0])),
        "max_violation": float(np.max(viol)),
    }


def closed_loop_agreement(controllers=DEFAULT_CONTROLLERS, duration: float = 1.0) -> dict:
    """RMSE of each controller on the paper's scenario on both plants."""
    out = {}
    for name in controllers:
        sc = Scenario(controller=make_controller(name)).replace(duration=duration)
        a = simulate(sc)
        b = simulate(sc, plant="mujoco")
        ma, mb = a.metrics(), b.metrics()
        out[name] = {
            "model": ma.rmse,
            "mujoco": mb.rmse,
            "rel_diff": abs(mb.rmse - ma.rmse) / ma.rmse,
            "abs_diff": abs(mb.rmse - ma.rmse),
            "max_violation": float(np.max(b.constraint_violation)),
            "status": b.status,
        }
    return out


def _figure(acc, ol, cl, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(14, 4))
    axs[0].hist(np.log10(acc), bins=30)
    axs[0].set(
        xlabel="log10 relative difference of X''", ylabel="states", title=f"accelerations, {len(acc)} random states"
    )
    axs[1].semilogy(ol["t"], np.maximum(np.linalg.norm(ol["X_model"] - ol["X_mujoco"], axis=1), 1e-16))
    axs[1].set(xlabel="t [s]", ylabel="|X_mujoco - X_model| [m]", title="open loop, same torque profile")
    names = list(cl)
    xx = np.arange(len(names))
    axs[2].bar(xx - 0.2, [cl[n]["model"] for n in names], 0.4, label="simplified model")
    axs[2].bar(xx + 0.2, [cl[n]["mujoco"] for n in names], 0.4, label="MuJoCo")
    axs[2].set_yscale("log")
    axs[2].set_xticks(xx, [n.upper() for n in names])
    axs[2].set(ylabel="RMSE [m]", title="closed loop, paper's scenario")
    axs[2].legend()
    for a in axs:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def validate(
    out: str | Path = "validation", *, n_states: int = 200, realism: bool = False, verbose: bool = True
) -> dict:
    """Run the three agreement checks, write ``validation.json`` and ``agreement.png``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    acc = acceleration_agreement(n_states)
    ol = open_loop_agreement()
    cl = closed_loop_agreement()
    from par4 import __version__

    summary = {
        "par4_version": __version__,
        "acceleration_rel_diff": {"median": float(np.median(acc)), "max": float(np.max(acc)), "n": len(acc)},
        "open_loop": {k: ol[k] for k in ("max_diff", "travel", "max_violation")},
        "closed_loop": cl,
    }
    _figure(acc, ol, cl, out / "agreement.png")
    if realism:
        summary["realism"] = realism_study()
        (out / "realism.md").write_text(realism_markdown(summary["realism"]))
    (out / "validation.json").write_text(dumps(summary, indent=2))
    if verbose:
        print(f"accelerations: median {np.median(acc):.2e}, max {np.max(acc):.2e} relative ({len(acc)} states)")
        print(
            f"open loop: max |dX| {ol['max_diff']:.3e} m over {ol['travel']:.3f} m of travel, "
            f"loop violation <= {ol['max_violation']:.2e} m"
        )
        for k, v in cl.items():
            print(
                f"closed loop {k:<6} model {v['model']:.6e}  mujoco {v['mujoco']:.6e}  "
                f"rel {v['rel_diff']:.2e}  abs {v['abs_diff']:.2e} m  violation {v['max_violation']:.2e} m"
            )
    return summary


# ---- realism --------------------------------------------------------------

#: (label, MujocoOptions changes) of the realism study.
REALISM_VARIANTS = [
    ("paper's assumptions", {}),
    ("gravity 9.81 m/s^2", {"gravity": 9.81}),
    ("forearm rods (distributed mass, inertia)", {"forearm_inertia": True}),
    ("payload 0.5 kg", {"payload": 0.5}),
    ("viscous friction 0.1 N m s/rad", {"viscous": 0.1}),
    ("Coulomb friction 0.5 N m", {"coulomb": 0.5}),
    ("encoder 2^20 counts/rev + 2 urad noise", {"encoder_counts": 2**20, "noise_std": 2e-6, "seed": 1}),
    ("control delay 2 samples (0.2 ms)", {"delay": 2}),
]
REALISM_VARIANTS.append(("all together", {k: v for _, ch in REALISM_VARIANTS for k, v in ch.items()}))


def realism_study(
    controllers=("apd", "anpd", "nanpd", "napd", "ctc"), duration: float = 1.0, verbose: bool = False
) -> list[dict]:
    """RMSE and peak torque of each controller as each realism option is switched on."""
    rows = []
    for label, changes in REALISM_VARIANTS:
        row = {"variant": label, "options": changes}
        for name in controllers:
            sc = replace(
                Scenario(controller=make_controller(name)).replace(duration=duration, plant="mujoco"),
                mujoco=MujocoOptions(**changes),
            )
            res = simulate(sc)
            m = res.metrics()
            row[name] = {
                "rmse": m.rmse,
                "rmse_xz": m.rmse_xz,
                "peak_torque": m.peak_torque,
                "status": res.status,
                "t_end": float(res.t[-1]),
            }
        rows.append(row)
        if verbose:
            print("  " + label + ": " + ", ".join(f"{n} {row[n]['rmse']:.2e}" for n in controllers))
    return rows


def realism_markdown(rows: list[dict]) -> str:
    names = [k for k in rows[0] if k not in ("variant", "options")]
    lines = [
        "| variant | " + " | ".join(f"{n.upper()} RMSE [m] / peak [N m]" for n in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for r in rows:
        cells = []
        for n in names:
            c = r[n]
            flag = "" if c["status"] == "completed" else f" ({c['status']} at {c['t_end']:.3g} s)"
            cells.append(f"{c['rmse']:.3e} / {c['peak_torque']:.1f}{flag}")
        lines.append(f"| {r['variant']} | " + " | ".join(cells) + " |")
    claims = ["", "| variant | ANPD < APD | ANPD < NANPD (x, z) |", "|---|---|---|"]
    for r in rows:
        a, b = r["apd"]["rmse"], r["anpd"]["rmse"]
        c, d = r["nanpd"]["rmse_xz"], r["anpd"]["rmse_xz"]
        claims.append(
            f"| {r['variant']} | {'yes' if b < a else 'no'} ({100 * (a - b) / a:.1f} %) | "
            f"{'yes' if d < c else 'no'} ({100 * (c - d) / c:.1f} %) |"
        )
    return "\n".join(lines + claims) + "\n"
