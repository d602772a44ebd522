"""The optional dependencies of ``par4 study`` (the ``studies`` extra), checked before any work starts.

``pip install par4`` installs what ``simulate``, ``compare``, ``batch``, ``report``, ``plot`` and the
analyses need; the studies run on Dask and store Parquet, which the ``studies`` extra adds
(``pip install 'par4[studies]'``).  A command that needs it calls :func:`require` first, so a missing
module is one line naming the extra, not a traceback after minutes of work.
"""

from __future__ import annotations

import importlib

from par4.errors import MissingDependencyError

__all__ = ["STUDY_MODULES", "READ_MODULES", "require"]

#: What running a study needs: the Dask cluster, the Parquet rows, the tuners, the progress bar.
STUDY_MODULES = ("dask", "distributed", "pandas", "pyarrow", "optuna", "cmaes", "tqdm")
#: What reading a stored study needs (``par4 study report``, ``par4 report|plot STUDY_DIR``).
READ_MODULES = ("pandas", "pyarrow")

INSTALL = "pip install 'par4[studies]' (from a clone of par4: pip install '.[studies]')"


def missing(modules=STUDY_MODULES) -> list[str]:
    """The names in ``modules`` that cannot be imported here."""
    gone = []
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            gone.append(name)
    return gone


def require(what: str, modules=STUDY_MODULES) -> None:
    """Raise :class:`~par4.errors.MissingDependencyError` naming the extra when a module is missing.

    ``what`` names the command or function in the message (``par4 study run``).
    """
    gone = missing(modules)
    if gone:
        raise MissingDependencyError(
            f"{what} needs the optional 'studies' dependencies ({', '.join(gone)} not installed): {INSTALL}"
        )
