"""par4: simulation and control of Delta/Par4-like parallel robots.

The pieces, each in its own module:

* :mod:`par4.model.robot` -- the robot description (Table 1).
* :mod:`par4.model.kinematics` -- inverse/forward kinematics and Jacobians (eqs 1-6).
* :mod:`par4.model.dynamics` -- the simplified dynamic model and torque distribution (eqs 7-18).
* :mod:`par4.control` -- fal, APD, ANPD, NANPD and the baselines (eqs 19-50).
* :mod:`par4.trajectories` -- references (eq 51 and the usual others).
* :mod:`par4.simulation.scenario` -- a run's configuration and its TOML file.
* :mod:`par4.simulation.loop` -- the one entry point, :func:`par4.simulation.loop.simulate`.
* :mod:`par4.simulation.engine` -- the compiled (numba) engine.
* :mod:`par4.simulation.results` -- the result type and the metrics.
* :mod:`par4.studies.batch` -- many runs on all cores.
* :mod:`par4.plants.mujoco` -- the independent MuJoCo plant.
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

if TYPE_CHECKING:  # what __getattr__ gives, typed for mypy and editors
    from par4.model.robot import DEFAULT_ROBOT, Robot

    __version__: str


def __getattr__(name: str):
    """``par4.Robot``, ``par4.DEFAULT_ROBOT`` and ``par4.__version__``, made on first use (PEP 562).

    ``import par4`` then costs neither NumPy nor importlib.metadata: the ``par4`` command imports what a
    command needs inside it, where a Ctrl-C is answered as an interruption
    (exit status 130), not with a traceback from an import.
    """
    if name in ("Robot", "DEFAULT_ROBOT"):
        from par4.model import robot

        return getattr(robot, name)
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
    return sorted(set(globals()) | {"Robot", "DEFAULT_ROBOT", "__version__"})


__all__ = [
    "__version__",
    "Robot",
    "DEFAULT_ROBOT",
    "ConfigError",
    "ForwardKinematicsError",
    "SimulationError",
    "SingularityWarning",
    "SingularPoseError",
    "UnreachablePoseError",
]
