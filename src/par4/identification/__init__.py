"""Identification of the robot in front of you: excitation, logs, the fit, its uncertainty and validation.

:func:`identify` fits the model's parameters (masses, inertia, gravity,
friction) to logs of motor angles and torques (:mod:`par4.identification.log`);
:func:`excite` designs a periodic motion that makes the fit well conditioned.
"""

from par4.identification.core import DEFAULT_CUTOFF, Identification, identify, parameter_names, predict
from par4.identification.log import Log, LogError, read_log

__all__ = ["identify", "Identification", "parameter_names", "predict", "Log", "LogError", "read_log", "DEFAULT_CUTOFF"]
