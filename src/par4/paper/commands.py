"""The ``par4`` command's handlers for the paper's application."""

from __future__ import annotations

import sys

__all__ = ["study_reproduce"]


def study_reproduce(args) -> int:
    """``par4 study reproduce``: the assumption study's variants as ensembles of nudged starts.

    Its options are checked before anything runs or is written, as ``par4 study run``'s: a refused
    command prints one error line and leaves no directory behind."""
    from par4.errors import ConfigError
    from par4.studies.extras import require

    require("par4 study reproduce")
    from par4.paper.reproduce import ensemble_study
    from par4.studies.cli import entry_process

    if args.samples < 1:
        raise ConfigError(f"--samples {args.samples}: expected an integer >= 1")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers {args.workers}: expected an integer >= 1")
    if args.workers is not None and args.scheduler:
        raise ConfigError("--workers and --scheduler: choose one (the scheduler's cluster has its own workers)")
    md = ensemble_study(
        args.out,
        samples=args.samples,
        workers=args.workers,
        scheduler=args.scheduler,
        quiet=args.quiet,
        fork_workers=entry_process(),
    )
    if not args.quiet:
        print(md)
        print(f"wrote {args.out}/ensembles.md", file=sys.stderr)
    return 0
