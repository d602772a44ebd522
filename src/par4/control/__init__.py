"""Controllers: Han's fal gain (eq 20), APD/ANPD (eq 49), NANPD (eq 50), the baselines, saturation.

* :mod:`par4.control.laws` -- the laws themselves (compiled functions);
* :mod:`par4.control.controllers` -- gains, the Controller base, the registry;
* :mod:`par4.control.saturation` -- torque limits.
"""

from par4.control.controllers import (
    ADRC,
    ANPD,
    APD,
    CONTROLLERS,
    CTC,
    DEFAULT_CONTROLLERS,
    NANPD,
    NAPD,
    PID,
    ADRCGains,
    Controller,
    Gains,
    JointGains,
    JointPD,
    JointPID,
    LinearGains,
    ModelTerms,
    NonlinearGains,
    PIDGains,
    make_controller,
    register,
    resolve_controller,
)
from par4.control.laws import fal, fal_integral, fal_potential, linear_potential, nonlinear_gain
from par4.control.saturation import SATURATION_MODES, saturate

__all__ = [
    "fal",
    "fal_integral",
    "nonlinear_gain",
    "linear_potential",
    "fal_potential",
    "Gains",
    "LinearGains",
    "NonlinearGains",
    "ModelTerms",
    "Controller",
    "APD",
    "ANPD",
    "NANPD",
    "NAPD",
    "CTC",
    "PID",
    "PIDGains",
    "ADRC",
    "ADRCGains",
    "JointGains",
    "JointPD",
    "JointPID",
    "CONTROLLERS",
    "DEFAULT_CONTROLLERS",
    "register",
    "resolve_controller",
    "make_controller",
    "SATURATION_MODES",
    "saturate",
]
