"""The analysis subcommands of ``par4``: ``workspace``, ``capability``, ``cycle``, ``redundancy``.

:func:`add_commands` adds them to the main parser's subparsers
(``par4.cli.build_parser`` calls it); each handler prints a table or, with
``--json``, one JSON object, and returns the exit status.
"""

from __future__ import annotations

import math

import numpy as np

from par4.errors import ConfigError
from par4.io import atomic_directory, check_output_dir, dumps, out_dir, write_atomic
from par4.units import label, units_of

__all__ = ["add_commands"]

_ROBOT_HELP = (
    "robot TOML file, or a preset: par4 (default), par4-minus-one (= par4-minus-4), par4-minus-1 ... par4-minus-4, "
    "delta3"
)


def _vector(text: str, name: str) -> np.ndarray:
    try:
        v = np.array([float(p) for p in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"{name} {text!r}: expected 3 comma-separated finite numbers")
    return v


def _workspace(args) -> int:
    from par4.analysis.arms import resolve_robot
    from par4.analysis.capability import save_workspace, workspace_map

    arms = resolve_robot(args.robot)
    check_output_dir(args.out, overwrite=args.overwrite)  # before the maps are computed
    maps = workspace_map(arms, z=args.z, extent=args.extent, n=args.grid, directions=args.directions)
    with atomic_directory(args.out, overwrite=args.overwrite) as tmp:  # complete or absent
        title = f"{arms.name} ({arms.n_motors} motors, tau_max {arms.tau_max:g} N m)"
        record = {
            "robot": arms.name,
            "n_motors": arms.n_motors,
            "tau_max": arms.tau_max,
            "z": args.z,
            "extent": args.extent,
            "grid": args.grid,
            "directions": args.directions,
        }
        summ = save_workspace(maps, tmp, title=title, record=record)
    summ.update(robot=arms.name, n_motors=arms.n_motors, out=str(args.out))
    if args.json:
        print(dumps({**summ, "units": units_of(summ)}))
        return 0
    print(f"{arms.name}: {arms.n_motors} motors, plane z = {args.z:g} m, statistics within r <= 0.3 m")
    print(f"{'quantity':<28} {'min':>10} {'mean':>10} {'max':>10}")
    for k in (
        "isotropic_force",
        "isotropic_force_pinv",
        "gain",
        "condition_number",
        "reach_margin",
        "direction_gain_mean",
        "direction_gain_max",
    ):
        s = summ.get(k)
        if s:
            print(f"{label(k):<28} {s['min']:>10.4g} {s['mean']:>10.4g} {s['max']:>10.4g}")
    print(f"wrote {args.out}/workspace.png, workspace.npz, workspace.json")
    return 0


def _capability(args) -> int:
    from par4.analysis.arms import resolve_robot
    from par4.analysis.capability import capability, direction_gain

    arms = resolve_robot(args.robot)
    X = _vector(args.pose, "--pose")
    d = _vector(args.direction, "--direction") if args.direction else None
    out = capability(arms, X, d)
    out["direction_gain"] = direction_gain(arms.motor_jacobian(X), arms.tau_max, args.directions)
    out["robot"] = arms.name
    if args.json:
        print(dumps({**out, "units": units_of(out)}))
        return 0
    print(f"{arms.name} at X = {X.tolist()} m ({out['n_motors']} motors, tau_max {out['tau_max']:g} N m)")
    print(f"isotropic force          {out['isotropic_force']:10.4g} N  (pinv only {out['isotropic_force_pinv']:.4g} N)")
    if d is not None:
        print(f"largest force along d    {out['max_force']:10.4g} N  (pinv only {out['max_force_pinv']:.4g} N)")
    g = out["direction_gain"]
    print(f"null-space gain over {g['n']} random directions: mean {100 * g['mean']:.1f} %, max {100 * g['max']:.1f} %")
    print(f"cond(J_m) {out['condition_number']:.4g}, reach margin {out['reach_margin']:.4g}")
    return 0


def _cycle(args) -> int:
    from par4.analysis.arms import resolve_robot
    from par4.analysis.cycle import cycle_loads, shortest_period
    from par4.control.distribution import DISTRIBUTIONS, check_distribution
    from par4.trajectories import make_trajectory

    if args.setting and args.distribution not in ("preload", "all"):
        raise ConfigError(
            f"--setting {args.setting:g}: only --distribution preload (or all) takes a setting, its preload [N m]"
        )
    if args.write_scenario:
        from pathlib import Path

        parent = Path(args.write_scenario).resolve().parent
        if not parent.is_dir():
            raise ConfigError(f"--write-scenario {args.write_scenario!r}: no directory {str(parent)!r} to write it in")
        if Path(args.write_scenario).is_dir():
            raise ConfigError(
                f"--write-scenario {args.write_scenario!r}: is a directory; expected a file name (scenario.toml)"
            )
    arms = resolve_robot(args.robot, payload=args.payload)
    traj = make_trajectory(args.trajectory)
    names = list(DISTRIBUTIONS) if args.distribution == "all" else [args.distribution]
    for nm in names:
        check_distribution(nm, arms.n_motors, args.setting if nm == "preload" else 0.0, "--distribution")
    if args.distribution == "all" and arms.n_motors == 3 and args.setting:
        names.remove("preload")
    loads = cycle_loads(arms, traj, args.gravity, args.samples)
    res = {
        nm: shortest_period(
            arms, traj, nm, gravity=args.gravity, setting=args.setting if nm == "preload" else 0.0, loads=loads
        )
        for nm in names
    }
    for r in res.values():
        r["trajectory"] = traj.name
    if args.write_scenario:
        import tomli_w

        from par4.analysis.cycle import scenario_at_period

        sc = scenario_at_period(arms, traj, res[names[0]])
        write_atomic(args.write_scenario, tomli_w.dumps(sc))
    if args.json:
        one = res[names[0]] if len(names) == 1 else {"results": res}
        print(dumps({**one, "units": units_of(k for r in res.values() for k in r)}))
        return 0
    print(
        f"{arms.name} ({arms.n_motors} motors), {traj.name}, payload {args.payload:g} kg, "
        f"gravity {args.gravity:g} m/s^2, tau_max {arms.tau_max:g} N m"
    )
    print(f"{'distribution':<17} {'period [s]':>11} {'cycles/min':>11} {'peak acc [g]':>13} {'motor':>6}")
    for nm, r in res.items():
        if not r["feasible"]:
            print(f"{nm:<17} infeasible: {r['reason']}")
            continue
        print(
            f"{nm:<17} {r['period']:>11.4f} {r['cycles_per_minute']:>11.1f} "
            f"{r['peak_acceleration_g']:>13.2f} {r['limiting_motor']:>6}"
        )
    return 0


def _redundancy(args) -> int:
    from par4.analysis.study import run_study

    with atomic_directory(args.out, overwrite=args.overwrite) as tmp:  # complete or absent
        run_study(tmp, n_dirs=args.directions, n_samples=args.samples, verbose=not args.quiet)
    print(f"wrote {args.out}/study.md and {args.out}/study.json")
    return 0


def _finite(text):
    """An option's finite number (argparse names the option in its error: "argument --z: expected ...")."""
    import argparse

    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def _positive(text):
    """A finite number > 0."""
    import argparse

    v = _finite(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def _count(lo: int, hi: int):
    """An argparse type: an integer in [lo, hi] (hi keeps the arrays a run allocates within memory)."""
    import argparse

    def count(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer from {lo} to {hi}, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected an integer from {lo} to {hi}, got {text!r}")
        return v

    return count


def add_commands(sub) -> None:
    """Add ``workspace``, ``capability`` and ``cycle`` to an argparse subparsers object."""
    sp = sub.add_parser("workspace", help="maps of force capability, cond(J_m) and reach over a plane")
    sp.add_argument("--z", type=_finite, default=-0.58, help="plane height [m] (-0.58)")
    sp.add_argument("--extent", type=_positive, default=0.35, help="half-width of the square grid [m] (0.35)")
    sp.add_argument("--grid", type=_count(3, 1001), default=41, help="points per side, 3-1001 (41)")
    sp.add_argument(
        "--directions",
        type=_count(0, 10_000),
        default=0,
        help="also the null-space gain along N random directions at each point (0: off)",
    )
    sp.add_argument("--robot", default=None, help=_ROBOT_HELP)
    sp.add_argument("--out", type=out_dir, default="workspace", help="output directory (workspace/)")
    sp.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(func=_workspace)

    sp = sub.add_parser("capability", help="force capability at one pose, with and without the null space")
    sp.add_argument("--pose", default="0,0,-0.58", help="plate position X,Y,Z [m]")
    sp.add_argument(
        "--direction", default=None, help="also the largest force along DX,DY,DZ (write --direction=-1,0,0)"
    )
    sp.add_argument(
        "--directions", type=_count(1, 1_000_000), default=500, help="random directions for the gain statistics"
    )
    sp.add_argument("--robot", default=None, help=_ROBOT_HELP)
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(func=_capability)

    sp = sub.add_parser("cycle", help="shortest period of a time-scaled trajectory within tau_max")
    sp.add_argument(
        "--trajectory", default="pick_and_place", help="pick_and_place (25/305/25 mm) | sinusoid | circle | p2p"
    )
    sp.add_argument("--distribution", default="pinv", help="pinv | minmax | preload | saturation_aware | all")
    sp.add_argument("--setting", type=_finite, default=0.0, help="preload [N m] for --distribution preload")
    sp.add_argument("--payload", type=_finite, default=0.0, help="mass added to the plate [kg]")
    sp.add_argument("--gravity", type=_finite, default=0.0, help="g along -z [m/s^2] (0: the paper's model)")
    sp.add_argument("--robot", default=None, help=_ROBOT_HELP)
    sp.add_argument("--samples", type=_count(10, 1_000_000), default=2000, help="samples of the cycle (2000)")
    sp.add_argument(
        "--write-scenario",
        dest="write_scenario",
        default=None,
        metavar="FILE",
        help="write a scenario TOML running the trajectory at the (first) distribution's period "
        "for par4 compare --config FILE",
    )
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(func=_cycle)

    sp = sub.add_parser("redundancy", help="the design study of docs/redundancy.md (30 s to a minute)")
    sp.add_argument("--out", type=out_dir, default="redundancy", help="output directory (redundancy/)")
    sp.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    sp.add_argument("--directions", type=_count(1, 100_000), default=200, help="random directions per pose (200)")
    sp.add_argument("--samples", type=_count(10, 1_000_000), default=2000, help="samples per cycle (2000)")
    sp.add_argument("--quiet", action="store_true", help="no progress output")
    sp.set_defaults(func=_redundancy)
