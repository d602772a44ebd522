"""The ``par4`` command line."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
import math
import sys
import warnings
from collections.abc import Sequence

import numpy as np

__all__ = ["main"]


class CLIError(Exception):
    """A bad command-line input; printed as one line on stderr."""


def parse_vector(text: str, name: str, n: int = 3) -> np.ndarray:
    """Parse "a,b,c" into n finite floats, naming the option on failure."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != n:
        raise CLIError(f"{name} {text!r}: expected {n} comma-separated numbers, got {len(parts)}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise CLIError(f"{name} {text!r}: expected {n} comma-separated numbers") from None
    if not all(math.isfinite(v) for v in vals):
        raise CLIError(f"{name} {text!r}: expected finite numbers")
    return np.array(vals)


def _load_robot(path):
    from par4.model.robot import Robot

    return Robot() if path is None else Robot.load(path)


# ---- inspect ---------------------------------------------------------------


def _inspect(args) -> int:
    from par4.model import dynamics, kinematics

    X = parse_vector(args.pose, "--pose")
    Xd = parse_vector(args.velocity, "--velocity") if args.velocity else np.zeros(3)
    robot = _load_robot(args.robot)
    q = kinematics.inverse_kinematics(robot, X)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cond = kinematics.check_singularity(robot, X, q)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    J = kinematics.jacobian(robot, X, q)
    out = {
        "q": q.tolist(),
        "jacobian": J.tolist(),
        "jacobian_dot": kinematics.jacobian_dot(robot, X, Xd, q).tolist(),
        "mass_matrix": dynamics.mass_matrix(robot, X, q).tolist(),
        "coriolis_matrix": dynamics.coriolis_matrix(robot, X, Xd, q).tolist(),
        "condition_number": cond,
        "in_nominal_workspace": bool(kinematics.NominalWorkspace().contains(X)),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    np.set_printoptions(precision=6, suppress=False, linewidth=100)
    print(f"pose X = {X.tolist()} m, velocity X' = {Xd.tolist()} m/s")
    print(f"q [rad]            {np.array(out['q'])}")
    for key, label in [
        ("jacobian", "J_m [rad/m]"),
        ("jacobian_dot", "J_m' [rad/(m s)]"),
        ("mass_matrix", "M [kg]"),
        ("coriolis_matrix", "C [kg/s]"),
    ]:
        print(label)
        print(np.array(out[key]))
    print(f"cond(J_m)          {cond:.6g}")
    print(f"nominal workspace  {'inside' if out['in_nominal_workspace'] else 'outside'}")
    return 0


# ---- simulate / compare ----------------------------------------------------


def _scenario(args, controller_name=None):
    """The scenario a command describes: config file first, then the options."""
    from par4.control import make_controller
    from par4.simulation.scenario import Scenario, Settings, load_scenario_file
    from par4.trajectories import make_trajectory

    cfg = load_scenario_file(args.config) if args.config else None
    robot = _load_robot(args.robot) if args.robot or not cfg else cfg["robot"]
    traj = cfg["trajectory"] if cfg else make_trajectory("sinusoid")
    if args.trajectory:
        traj = make_trajectory(args.trajectory)
    sim = dict(cfg["settings"]) if cfg else {}
    for key in ("duration", "dt", "control_dt", "saturation", "engine", "plant", "method"):
        if getattr(args, key, None) is not None:
            sim[key] = getattr(args, key)
    if args.start:
        sim["start"] = tuple(parse_vector(args.start, "--start"))
    settings = Settings(**sim)
    gains = (cfg["gains"] if cfg else {}).get(controller_name, {}) if controller_name else {}
    if getattr(args, "gains", None):
        gains = {**gains, "preset": args.gains}
    ctrl = make_controller(controller_name or "anpd", gains)
    from par4.plants.mujoco import MujocoOptions, options_from_pairs

    mj = cfg["mujoco"] if cfg else MujocoOptions()
    if getattr(args, "mujoco", None):
        # options given on the command line override those of the file
        given, default = options_from_pairs(args.mujoco).to_dict(), MujocoOptions().to_dict()
        mj = replace(mj, **{k: v for k, v in given.items() if v != default[k]})
    return Scenario(robot=robot, trajectory=traj, controller=ctrl, settings=settings, mujoco=mj), cfg


def _summary_line(name, summ):
    m = summ["metrics"]
    return (f"{name:<7} {summ['status']:<15} {m['rmse']:>11.4e} {m['rmse_xz']:>11.4e} "
            f"{m['max_abs_error'][0]:>10.3e} {m['max_abs_error'][2]:>10.3e} "
            f"{m['peak_torque']:>9.2f} {100 * m['saturated_fraction']:>7.1f}")


_HEADER = (f"{'ctrl':<7} {'status':<15} {'RMSE [m]':>11} {'RMSE_xz':>11} {'max|e_x|':>10} "
           f"{'max|e_z|':>10} {'peak tau':>9} {'sat %':>7}")


def _simulate(args) -> int:
    from par4.simulation.loop import simulate

    sc, _ = _scenario(args, args.controller.lower())
    res = simulate(sc)
    summ = res.summary()
    if args.out:
        res.save(args.out)
        summ["out"] = str(args.out)
    if args.json:
        summ["config"] = res.config
        print(json.dumps(summ))
    else:
        print(_HEADER)
        print(_summary_line(sc.controller.name, summ))
        if res.status != "completed":
            print(f"stopped: {res.message}")
        if args.out:
            print(f"saved to {args.out}/ (timeseries.csv, timeseries.npz, metrics.json, config.json)")
    return 0 if res.status == "completed" else 1


def _compare(args) -> int:
    from par4.control import CONTROLLERS
    from par4.simulation.loop import simulate

    _, cfg = _scenario(args, "apd")
    if args.controllers:
        names = [n.strip().lower() for n in args.controllers.split(",") if n.strip()]
    elif cfg and cfg["controllers"]:
        names = cfg["controllers"]
    else:
        names = list(CONTROLLERS)
    out = {}
    for name in names:
        sc, _ = _scenario(args, name)
        res = simulate(sc)
        out[name] = res.summary()
        if args.out:
            res.save(f"{args.out}/{name}")
    if args.json:
        print(json.dumps(out))
    else:
        print(_HEADER)
        for name, summ in out.items():
            print(_summary_line(name, summ))
    return 0 if all(s["status"] == "completed" for s in out.values()) else 1


def _parse_grid_value(text: str):
    def one(v):
        v = v.strip()
        try:
            return float(v)
        except ValueError:
            return v

    if ";" in text:  # vectors: a,b,c;d,e,f
        return [tuple(float(x) for x in part.split(",")) for part in text.split(";")]
    return [one(v) for v in text.split(",")]


def _batch(args) -> int:
    from par4.studies.batch import grid, run_batch

    base, cfg = _scenario(args, None)
    axes = dict(cfg["grid"]) if cfg else {}
    for g in args.grid or []:
        key, sep, vals = g.partition("=")
        if not sep or not vals:
            raise CLIError(f"--grid {g!r}: expected KEY=V1,V2,... (vectors: KEY=x,y,z;x,y,z)")
        axes[key.strip()] = _parse_grid_value(vals)
    if not axes:
        raise CLIError("par4 batch needs at least one --grid KEY=V1,V2,... (or a [grid] table in --config)")
    if "controller" not in axes and args.controller_name:
        base = base.replace(controller=_scenario(args, args.controller_name)[0].controller)
    items = grid(base, axes)
    res = run_batch(items, workers=args.workers, keep_series=args.series, base=base)
    if args.out:
        res.save(args.out)
    if args.json:
        print(json.dumps({"rows": res.rows}))
    else:
        keys = list(axes)
        print(" ".join(f"{k:>16}" for k in keys) + f" {'status':>15} {'RMSE [m]':>11} {'peak tau':>9}")
        for r in res.rows:
            cells = " ".join(f"{str(r.get(k))[:16]:>16}" for k in keys)
            print(f"{cells} {r['status']:>15} {r.get('rmse', float('nan')):>11.4e} {r.get('peak_torque', float('nan')):>9.2f}")
        if args.out:
            print(f"saved to {args.out}/batch.csv")
    return 0


def _validate(args) -> int:
    from par4.studies.validation import validate

    validate(args.out, n_states=args.states, realism=args.realism, verbose=True)
    print(f"wrote {args.out}/validation.json and {args.out}/agreement.png"
          + (f" and {args.out}/realism.md" if args.realism else ""))
    return 0


def _render(args) -> int:
    from par4.viz.render import render_frames, render_still

    robot = _load_robot(args.robot)
    X = parse_vector(args.pose, "--pose")
    p = render_still(f"{args.out}/still.png", robot, X)
    print(f"wrote {p}")
    if args.frames:
        from par4.control import make_controller
        from par4.simulation.scenario import Scenario
        from par4.simulation.loop import simulate

        res = simulate(Scenario(robot=robot, controller=make_controller(args.controller)), duration=args.duration)
        frames = render_frames(res, f"{args.out}/frames", n_frames=args.frames)
        print(f"wrote {len(frames)} frames to {args.out}/frames/ (ffmpeg -framerate 25 -i frame_%04d.png motion.mp4)")
    return 0


def _reproduce(args) -> int:
    from par4.studies.reproduce import reproduce

    out = reproduce(args.out, engine=args.engine, study=args.study, verbose=not args.quiet)
    print(f"wrote {out}/report.md")
    return 0


def _add_run_options(sp, *, many=False):
    if many is None:  # batch: the base controller
        sp.add_argument("--controller", dest="controller_name", default=None, help="base controller (anpd)")
    elif many:
        sp.add_argument("--controllers", default=None, help="comma-separated names (default: all)")
    else:
        sp.add_argument("--controller", required=True, help="apd | anpd | nanpd | napd | ctc")
    sp.add_argument("--config", default=None, help="scenario TOML file")
    sp.add_argument("--robot", default=None, help="robot TOML file")
    sp.add_argument("--trajectory", default=None, help="sinusoid | circle | p2p | pick_and_place")
    sp.add_argument("--duration", type=float, default=None, help="horizon [s] (1)")
    sp.add_argument("--dt", type=float, default=None, help="RK4 step [s] (1e-4)")
    sp.add_argument("--control-dt", dest="control_dt", type=float, default=None,
                    help="controller period [s] (dt); 0 = continuous")
    sp.add_argument("--start", default=None, help="start at rest at X,Y,Z [m] (default: on the reference)")
    sp.add_argument("--saturation", default=None, help="clip | scale | none (clip)")
    sp.add_argument("--gains", default=None, help="gain preset: paper-literal (Table 2 with delta_y = 0)")
    sp.add_argument("--engine", default=None, help="compiled | reference (compiled)")
    sp.add_argument("--plant", default=None, help="model | mujoco (model)")
    sp.add_argument("--method", default=None, help="rk4 | DOP853 | Radau (rk4)")
    sp.add_argument("--mujoco", action="append", metavar="KEY=VALUE",
                    help="MuJoCo plant option, e.g. gravity=9.81, payload=0.5, viscous=0.05, coulomb=0.5, "
                         "encoder_counts=65536, noise_std=1e-5, seed=1, delay=2, forearm_inertia=true")
    sp.add_argument("--out", default=None, help="directory to save the time series, metrics and config")
    sp.add_argument("--json", action="store_true", help="print one JSON object")


# ---- parser ----------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from par4 import __version__

    p = argparse.ArgumentParser(prog="par4", description="Delta/Par4-like robot toolkit")
    p.add_argument("--version", action="version", version=f"par4 {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    sp = sub.add_parser("inspect", help="kinematics and dynamics at one plate state")
    sp.add_argument("--pose", default="-0.15,0,-0.53", help="plate position X,Y,Z [m]")
    sp.add_argument("--velocity", default=None, help="plate velocity VX,VY,VZ [m/s]")
    sp.add_argument("--robot", default=None, help="robot TOML file (default: Table 1)")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(func=_inspect)

    sp = sub.add_parser("simulate", help="run one controller on a scenario")
    _add_run_options(sp)
    sp.set_defaults(func=_simulate)

    sp = sub.add_parser("compare", help="run several controllers on the same scenario")
    _add_run_options(sp, many=True)
    sp.set_defaults(func=_compare)

    sp = sub.add_parser("batch", help="run a grid of scenario variants on all cores")
    _add_run_options(sp, many=None)
    sp.add_argument("--grid", action="append", metavar="KEY=V1,V2",
                    help="an axis of the grid: controller, controller.<gain>, robot.<field>, "
                         "trajectory.<field>, simulation.<setting> (repeatable)")
    sp.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    sp.add_argument("--series", action="store_true", help="also save every run's time series")
    sp.set_defaults(func=_batch)

    sp = sub.add_parser("validate", help="check the simplified model against the MuJoCo plant")
    sp.add_argument("--out", default="validation", help="output directory (validation/)")
    sp.add_argument("--states", type=int, default=200, help="random states for the acceleration check")
    sp.add_argument("--realism", action="store_true", help="also run the realism study (about a minute)")
    sp.set_defaults(func=_validate)

    sp = sub.add_parser("render", help="offscreen pictures of the robot (MuJoCo)")
    sp.add_argument("--out", default="render", help="output directory")
    sp.add_argument("--pose", default="-0.15,0,-0.53", help="plate position of the still X,Y,Z [m]")
    sp.add_argument("--robot", default=None, help="robot TOML file")
    sp.add_argument("--frames", type=int, default=0, help="also write N frames of a run")
    sp.add_argument("--controller", default="apd", help="controller of the run the frames show")
    sp.add_argument("--duration", type=float, default=0.34, help="duration of that run [s]")
    sp.set_defaults(func=_render)

    sp = sub.add_parser("reproduce", help="reproduce the paper's tables and figures")
    sp.add_argument("--out", default="reproduction", help="output directory (reproduction/)")
    sp.add_argument("--engine", default="compiled", help="compiled | reference")
    sp.add_argument("--study", action="store_true",
                    help="also run the assumption study of docs/reproduction.md (about a minute)")
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(func=_reproduce)

    from par4.studies.cli import add_commands as _add_study_commands

    _add_study_commands(sub)  # par4 study run | report
    return p


_VECTOR_OPTIONS = ("--pose", "--velocity", "--start")


def _join_negative_values(argv: list[str]) -> list[str]:
    """Let ``--pose -0.15,0,-0.53`` through: argparse would read the value as an option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in _VECTOR_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    try:
        return int(args.func(args) or 0)
    except (CLIError, ValueError, RuntimeError, OSError) as exc:
        msg = " ".join(str(exc).split())
        print(f"par4 {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
