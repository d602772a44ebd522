"""par4: simulation and control of Delta/Par4-like parallel robots.

The pieces, each in its own module:

* :mod:`par4.robot` -- the robot description (Table 1).
* :mod:`par4.kinematics` -- inverse/forward kinematics and Jacobians (eqs 1-6).
* :mod:`par4.dynamics` -- the simplified dynamic model and torque distribution (eqs 7-18).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("par4")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.1.0"

from par4.errors import (  # noqa: E402
    ConfigError,
    ForwardKinematicsError,
    SimulationError,
    SingularityWarning,
    SingularPoseError,
    UnreachablePoseError,
)
from par4.robot import DEFAULT_ROBOT, Robot  # noqa: E402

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
