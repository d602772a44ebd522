"""Studies built on single runs: batches, grids, ensembles and tuning on Dask, the paper's reproduction, the
validation against MuJoCo.

``par4.studies.load(DIR)`` reads a study's rows (``par4 study run``) as a pandas DataFrame;
``par4.studies.run_study(SPEC, DIR)`` runs one.
"""

__all__ = ["load", "run_study"]


def load(directory):
    """A study's rows as a pandas DataFrame (see :func:`par4.studies.storage.load`)."""
    from par4.studies.extras import READ_MODULES, require

    require("par4.studies.load", READ_MODULES)
    from par4.studies.storage import load as _load

    return _load(directory)


def run_study(spec, out, **options):
    """Run a study spec and store its rows under ``out`` (see :func:`par4.studies.study.run_study`)."""
    from par4.studies.extras import require

    require("par4.studies.run_study")
    from par4.studies.study import run_study as _run

    return _run(spec, out, **options)
