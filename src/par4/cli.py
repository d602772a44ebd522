"""The ``par4`` command line."""

from __future__ import annotations

import argparse
import json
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
    from par4.robot import Robot

    return Robot() if path is None else Robot.load(path)


# ---- inspect ---------------------------------------------------------------


def _inspect(args) -> int:
    from par4 import dynamics, kinematics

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
