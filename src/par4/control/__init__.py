"""Controllers: Han's fal gain (eq 20), APD/ANPD (eq 49), NANPD (eq 50), the baselines, saturation."""

from par4.control.controllers import *  # noqa: F403
from par4.control.controllers import __all__  # noqa: F401
