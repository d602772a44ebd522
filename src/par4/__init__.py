"""par4: simulation and control of Delta/Par4-like parallel robots.

The public API is this namespace: ``par4.simulate(scenario)`` runs one closed
loop and returns a :class:`SimulationResult`; a :class:`Scenario` holds a
:class:`Robot`, a trajectory (:data:`TRAJECTORIES`), a controller
(:func:`make_controller`, :func:`register` for your own, :data:`CONTROLLERS`)
and its :class:`Settings`; :func:`run_ensemble` runs many in lockstep;
:func:`run_study` and :func:`load_study_rows` run and read studies (the
``studies`` extra); par4's errors are subclasses of ``ValueError`` and
``RuntimeError`` (:mod:`par4.errors`).  Everything else is reachable from its
module (``par4.model.kinematics``, ``par4.model.dynamics``, ``par4.plants``,
``par4.analysis``, ``par4.report``...); the paper's own reproduction and
validation are in :mod:`par4.paper`.
"""

from typing import TYPE_CHECKING

from par4.errors import (
    ConfigError,
    ForwardKinematicsError,
    SimulationError,
    SingularityWarning,
    SingularPoseError,
    UnreachablePoseError,
)

#: The public API: name -> the module that defines it, imported on first use (PEP 562), so that
#: ``import par4`` costs neither NumPy nor numba.
_PUBLIC = {
    "Robot": "par4.model.robot",
    "DEFAULT_ROBOT": "par4.model.robot",
    "load_robot": "par4.model.robot",
    "simulate": "par4.simulation",
    "Scenario": "par4.simulation",
    "Settings": "par4.simulation",
    "SimulationResult": "par4.simulation",
    "Metrics": "par4.simulation",
    "make_controller": "par4.control",
    "register": "par4.control",
    "CONTROLLERS": "par4.control",
    "TRAJECTORIES": "par4.trajectories",
    "run_ensemble": "par4.simulation.ensemble",
    "run_study": "par4.studies",
    "load_study_rows": "par4.studies",
}
_RENAMED = {"load_study_rows": "load"}

if TYPE_CHECKING:  # what __getattr__ gives, typed for mypy and editors
    from par4.control import CONTROLLERS, make_controller, register
    from par4.model.robot import DEFAULT_ROBOT, Robot, load_robot
    from par4.simulation import Metrics, Scenario, Settings, SimulationResult, simulate
    from par4.simulation.ensemble import run_ensemble
    from par4.studies import load as load_study_rows
    from par4.studies import run_study
    from par4.trajectories import TRAJECTORIES

    __version__: str


def __getattr__(name: str):
    """The public names (:data:`_PUBLIC`) and ``par4.__version__``, made on first use (PEP 562).

    ``import par4`` then costs neither NumPy nor importlib.metadata: the ``par4`` command imports what a
    command needs inside it, where a Ctrl-C is answered as an interruption
    (exit status 130), not with a traceback from an import.
    """
    if name in _PUBLIC:
        import importlib

        value = getattr(importlib.import_module(_PUBLIC[name]), _RENAMED.get(name, name))
        globals()[name] = value
        return value
    if name == "__version__":  # importlib.metadata: 0.05-0.09 s to import
        from importlib.metadata import PackageNotFoundError, version

        try:
            v = version("par4")
        except PackageNotFoundError:  # running from a source tree
            v = "0.1.0"
        globals()["__version__"] = v
        return v
    raise AttributeError(f"module 'par4' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC) | {"__version__"})


__all__ = [  # the names of _PUBLIC, written out for linters and editors
    "__version__",
    "Robot",
    "DEFAULT_ROBOT",
    "load_robot",
    "simulate",
    "Scenario",
    "Settings",
    "SimulationResult",
    "Metrics",
    "make_controller",
    "register",
    "CONTROLLERS",
    "TRAJECTORIES",
    "run_ensemble",
    "run_study",
    "load_study_rows",
    "ConfigError",
    "ForwardKinematicsError",
    "SimulationError",
    "SingularityWarning",
    "SingularPoseError",
    "UnreachablePoseError",
]
