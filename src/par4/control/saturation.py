"""Torque saturation, written once: per-motor clipping, direction-preserving scaling, or none."""

from __future__ import annotations

import numpy as np
from numba import njit

from par4.compiling import scalar_law
from par4.errors import ConfigError

__all__ = ["SATURATION_MODES", "saturation_code", "limited_torque", "saturate_torques", "saturate"]

#: How commanded torques are limited to tau_max (the kernel's integer code is the index).
SATURATION_MODES = ("clip", "scale", "none")


def saturation_code(mode: str) -> int:
    """The integer code of a saturation mode (its index in :data:`SATURATION_MODES`)."""
    if mode not in SATURATION_MODES:
        raise ConfigError(f"saturation {mode!r}: unknown; choose one of {', '.join(SATURATION_MODES)}")
    return SATURATION_MODES.index(mode)


@scalar_law
def limited_torque(code, tau_max, peak, tau_cmd):
    """One motor's torque under saturation mode ``code``, given the largest |tau_cmd| of all motors, ``peak``.

    ``clip`` (0): clipped to [-tau_max, tau_max] (a saturation block per
    motor; the direction of the plate force may change).  ``scale`` (1):
    scaled by tau_max / peak when peak > tau_max, the same factor for every
    motor (the force direction is kept).  ``none`` (2): unchanged.
    """
    if code == 0:
        return min(max(tau_cmd, -tau_max), tau_max)
    if code == 1 and peak > tau_max:
        return tau_cmd * (tau_max / peak)
    return tau_cmd


@njit(cache=True, inline="always", error_model="numpy")
def saturate_torques(code, tau_max, tau_cmd, tau):
    """tau = the limited tau_cmd (:func:`limited_torque` per motor); returns max |tau_cmd|."""
    n = tau_cmd.shape[0]
    peak = 0.0
    for i in range(n):
        if abs(tau_cmd[i]) > peak:
            peak = abs(tau_cmd[i])
    for i in range(n):
        tau[i] = limited_torque(code, tau_max, peak, tau_cmd[i])
    return peak


def saturate(tau: np.ndarray, tau_max: float, mode: str) -> np.ndarray:
    """Apply the torque limit to a torque vector (NumPy interface of :func:`saturate_torques`)."""
    code = saturation_code(mode)
    tau = np.ascontiguousarray(tau, dtype=float)
    out = np.empty_like(tau)
    saturate_torques(code, float(tau_max), tau, out)
    return out
