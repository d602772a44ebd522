"""``par4 study``: run a study spec on Dask, and report its statistics.

::

    par4 study run SPEC.toml --out DIR [--samples N] [--workers N | --scheduler ADDRESS] [--resume] [--quiet]
    par4 study report DIR [--json]
    par4 study reproduce [--out DIR] [--samples N] [--workers N | --scheduler ADDRESS] [--quiet]

Registered by :func:`add_commands` on the ``par4`` parser.
"""

from __future__ import annotations

import sys

from par4.errors import ConfigError
from par4.io import dumps, needs_command, out_dir

__all__ = ["add_commands", "study_run", "study_report"]


def study_run(args) -> int:
    """``par4 study run``: 0 when every run completed, 1 when some stopped (diverged, singular, left the
    workspace), 2 when some were refused (as ``par4 batch``; a tuning study: 0), 130 when interrupted
    (143 by SIGTERM; every finished chunk kept)."""
    from par4.studies.extras import require

    require("par4 study run")  # before the imports below, which need it
    from par4.studies.runner import StudyInterrupted
    from par4.studies.storage import StudyStore
    from par4.studies.study import run_study, stored_statuses

    if args.samples is not None and args.samples < 1:
        raise ConfigError(f"--samples {args.samples}: expected an integer >= 1")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers {args.workers}: expected an integer >= 1")
    if args.workers is not None and args.scheduler:
        raise ConfigError("--workers and --scheduler: choose one (the scheduler's cluster has its own workers)")
    spec = args.spec
    if getattr(args, "evaluate", None) is not None:
        spec = _with_evaluate(args.spec, args.samples, args.evaluate)
    try:
        out = run_study(
            spec,
            args.out,
            samples=args.samples,
            workers=args.workers,
            scheduler=args.scheduler,
            resume=args.resume,
            quiet=args.quiet,
            fork_workers=entry_process(),
        )
    except StudyInterrupted as exc:
        from par4.io import interrupt_status

        print(f"par4 study run: {exc}", file=sys.stderr)
        return interrupt_status()
    counts = stored_statuses(out)
    if not args.quiet:
        if counts:
            print("runs: " + ", ".join(f"{n} {st}" for st, n in counts.most_common()), file=sys.stderr)
        print(f"wrote {out}/ (study.json, rows/*.parquet); par4 study report {out}", file=sys.stderr)
    tune = bool(counts) and StudyStore(out).read_spec()["spec"]["study"]["kind"] == "tune"
    if tune:
        _print_best(out, quiet=args.quiet)
    if not counts or tune:
        return 0  # a tuning study's stopped or refused trials are scored, not failures of the study
    if counts.get("refused") or counts.get("error"):
        return 2
    return 0 if set(counts) <= {"completed"} else 1


def _with_evaluate(path, samples, evaluate):
    """The spec of ``path`` with ``tune.evaluate = evaluate`` (``--evaluate``); refused for a study not tuning."""
    from dataclasses import replace

    from par4.errors import ConfigError
    from par4.studies.spec import load_study

    spec = load_study(path, samples=samples)
    if spec.kind != "tune":
        raise ConfigError(f'--evaluate {evaluate}: only a tuning study (kind = "tune") has an evaluation phase')
    if isinstance(evaluate, bool) or evaluate < 0:
        raise ConfigError(f"--evaluate {evaluate}: expected an integer >= 0 (0: no final comparison)")
    return replace(spec, tune={**spec.tune, "evaluate": int(evaluate)})


def _print_best(out, quiet: bool = False) -> None:
    """Each tuned controller's best trial; a best trial that met no constraint is a warning, even with --quiet."""
    import json
    from pathlib import Path

    path = Path(out) / "best" / "best.json"
    if not path.is_file():
        return
    for label, b in json.loads(path.read_text()).items():
        line = f"best {label}: trial {b['trial']}, objective {b['objective']:.6g} -> {out}/best/{label}.toml"
        if not b["feasible"]:
            print(
                f"par4 study run: warning: {label}: no trial met the constraints ([tune.constraints]); "
                f"best/{label}.toml holds the lowest objective's gains, which break them ({line})",
                file=sys.stderr,
            )
        elif not quiet:
            print(line, file=sys.stderr)


def entry_process() -> bool:
    """Whether this process is the ``par4`` command itself (not a caller of :func:`par4.cli.main`)."""
    import os

    a0 = sys.argv[0] if sys.argv else ""
    return os.path.basename(a0) == "par4" or a0.replace("\\", "/").endswith("par4/cli.py")


def study_report(args) -> int:
    """``par4 study report``: the statistics of a study's rows, as text or JSON."""
    from par4.studies.extras import READ_MODULES, require

    require("par4 study report", READ_MODULES)
    from par4.studies.report import report

    data, text = report(args.dir)
    print(dumps(data) if args.json else text)  # strict JSON: a missing figure is null
    return 0


def add_commands(subparsers, reproduce=None) -> None:
    """Add ``study run``, ``study report`` and, with its handler ``reproduce``, ``study reproduce``.

    ``study reproduce`` belongs to the paper's application (:mod:`par4.paper`), which the library does not
    import: the ``par4`` command passes its handler in."""
    sp = subparsers.add_parser("study", help="grids, ensembles and tuning campaigns on Dask, with statistics")
    sub = sp.add_subparsers(dest="study_command", metavar="COMMAND")
    sp.set_defaults(func=needs_command(sp, ("run", "report", "reproduce")))
    r = sub.add_parser("run", help="run a study spec (TOML); rows stream to DIR/rows/*.parquet")
    r.add_argument("spec", help="study spec TOML file (see par4.studies.spec)")
    r.add_argument("--out", type=out_dir, required=True, help="output directory")
    r.add_argument("--samples", type=int, default=None, help="ensemble size (tune: trials per controller)")
    r.add_argument(
        "--evaluate",
        type=int,
        default=None,
        help="tune: samples of the final comparison of the tuned controllers (tune.evaluate; 0: none)",
    )
    r.add_argument("--workers", type=int, default=None, help="processes of the local Dask cluster (all cores)")
    r.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler, tcp://HOST:PORT")
    r.add_argument("--resume", action="store_true", help="continue the study in --out, keeping finished runs")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.set_defaults(func=study_run)
    p = sub.add_parser("report", help="statistics of a study: intervals, paired win rates, verdicts")
    p.add_argument("dir", help="a study's output directory")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=study_report)
    if reproduce is None:
        return
    e = sub.add_parser("reproduce", help="the reproduction's assumption study as ensembles of nudged starts")
    e.add_argument(
        "--out", type=out_dir, default="reproduction/ensembles", help="output directory (reproduction/ensembles/)"
    )
    e.add_argument("--samples", type=int, default=100, help="nudged starts per variant (100)")
    e.add_argument("--workers", type=int, default=None, help="processes of the local Dask cluster (all cores)")
    e.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler")
    e.add_argument("--quiet", action="store_true", help="no progress output")
    e.set_defaults(func=reproduce)
