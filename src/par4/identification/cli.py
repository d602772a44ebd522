"""The identification subcommands of ``par4``: ``excite`` and ``identify``.

:func:`add_commands` adds them to the main parser's subparsers
(``par4.cli.build_parser`` calls it); each handler prints a summary or, with
``--json``, one JSON object, and returns the exit status.
"""

from __future__ import annotations

import sys

from par4.errors import ConfigError
from par4.io import check_output_dir, dumps

__all__ = ["add_commands"]


def _excite(args) -> int:
    from pathlib import Path

    from par4.identification.excite import excite

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise ConfigError(f"--out {str(out)!r}: exists; pass --overwrite to replace it")
    if out.suffix.lower() not in (".csv", ".parquet", ".pq"):
        raise ConfigError(f"--out {str(out)!r}: expected a .csv or .parquet file")
    centre = tuple(float(v) for v in args.centre.split(","))
    if len(centre) != 3:
        raise ConfigError(f"--centre {args.centre!r}: expected X,Y,Z [m]")
    e = excite(
        args.robot,
        duration=args.duration,
        harmonics=args.harmonics,
        centre=centre,
        margin=args.margin,
        max_speed=args.max_speed,
        evaluations=args.evaluations,
        seed=args.seed,
    )
    e.save(out)
    info = {
        "out": str(out),
        "condition_number": e.condition_number,
        "peak_torque": e.peak_torque,
        "peak_speed": e.peak_speed,
        "min_jq": e.min_jq,
        "period": e.period,
        "duration": e.duration,
        "evaluations": e.evaluations,
    }
    if args.json:
        print(dumps(info))
    else:
        print(
            f"wrote {out}: {e.duration:g} s, period {e.period:g} s, condition number {e.condition_number:.4g}, "
            f"peak torque {e.peak_torque:.3g} N m, peak speed {e.peak_speed:.3g} m/s\n"
            f"run it: par4 simulate --trajectory file:{out} ... --out LOG"
        )
    return 0


def _identify(args) -> int:
    from par4.identification.core import identify
    from par4.identification.output import json_summary, write_identification

    check_output_dir(args.out, overwrite=args.overwrite)
    fix = [f for part in (args.fix or []) for f in part.split(",") if f]
    ident = identify(
        args.logs,
        args.robot,
        cutoff=args.cutoff,
        decimate=args.decimate,
        fix=fix,
        gravity=args.gravity,
        validate=args.validate or None,
    )
    write_identification(ident, args.out, overwrite=args.overwrite)
    if args.json:
        print(dumps(json_summary(ident)))
        return 0
    w = sys.stdout.write
    w(f"{'parameter':16s} {'value':>12s} {'std':>10s} {'relative':>9s} {'nominal':>10s}\n")
    for name, p in ident.parameters().items():
        rel = f"{100 * p['relative']:.3g} %" if p["relative"] != float("inf") else "n/a"
        w(f"{name:16s} {p['value']:12.6g} {p['std']:10.3g} {rel:>9s} {p['nominal']:10.6g} {p['unit']}\n")
    w(
        f"condition number {ident.condition_number:.4g}; residual RMS "
        + ", ".join(f"{a} {v:.3g} N" for a, v in zip("xyz", ident.residual_rms))
        + "\n"
    )
    if ident.validation:
        for row in ident.validation["logs"]:
            w(
                f"validation {row['log']}: torque RMS {row['identified']['torque_rms']:.4g} N m identified, "
                f"{row['nominal']['torque_rms']:.4g} N m nominal (ratio {row['torque_ratio']:.3g})\n"
            )
    w(f"wrote {args.out}/robot.toml, identification.json, identification.html\n")
    return 0


def add_commands(sub) -> None:
    """Add ``excite`` and ``identify`` to an argparse subparsers object."""
    from par4.identification.core import DEFAULT_CUTOFF

    sp = sub.add_parser("excite", help="an excitation trajectory for identification (a t,x,y,z file)")
    sp.add_argument("--robot", default=None, help="robot TOML file or name (par4)")
    sp.add_argument("--duration", type=float, default=10.0, help="length of the motion [s] (10)")
    sp.add_argument("--harmonics", type=int, default=5, help="Fourier harmonics per axis (5)")
    sp.add_argument("--centre", default="0,0,-0.58", help="centre of the motion X,Y,Z [m] (0,0,-0.58)")
    sp.add_argument("--margin", type=float, default=0.2, help="fraction of tau_max kept free (0.2)")
    sp.add_argument("--max-speed", type=float, default=1.5, help="largest plate speed [m/s] (1.5)")
    sp.add_argument("--evaluations", type=int, default=1500, help="optimiser's budget of evaluations (1500)")
    sp.add_argument("--seed", type=int, default=0, help="optimiser's seed (0)")
    sp.add_argument("--out", default="excite.csv", help="trajectory file, .csv or .parquet (excite.csv)")
    sp.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(func=_excite)

    sp = sub.add_parser("identify", help="identify masses, inertia, gravity and friction from logs")
    sp.add_argument("logs", nargs="+", metavar="LOG", help="par4 simulate --out directory, or a CSV/Parquet/NPZ log")
    sp.add_argument("--robot", default=None, help="the nominal robot: TOML file or name (par4)")
    sp.add_argument("--out", required=True, help="output directory: robot.toml, identification.json, .html")
    sp.add_argument("--cutoff", type=float, default=DEFAULT_CUTOFF, help=f"low-pass cut-off [Hz] ({DEFAULT_CUTOFF:g})")
    sp.add_argument("--decimate", type=int, default=None, help="keep every k-th sample (default: to 10 cutoff Hz)")
    sp.add_argument("--fix", action="append", metavar="NAME", help="hold a parameter at the nominal value")
    sp.add_argument("--gravity", type=float, default=None, help="g of the robot file if the nominal has none")
    sp.add_argument("--validate", action="append", metavar="LOG", help="a held-out log to check predictions on")
    sp.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    sp.add_argument("--json", action="store_true", help="print identification.json")
    sp.set_defaults(func=_identify)
