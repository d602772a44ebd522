"""The unit of every series, metric and table column par4 writes: one table, used by every output.

A flat column name is the series or metric name, with ``_x``/``_y``/``_z`` for an axis or
``_1`` ... ``_n`` for a motor (``X_x``, ``tau_2``, ``rmse_z``, ``rms_torque_3``); :func:`unit` finds
its unit.  Files and tables write a column as ``name [unit]`` (:func:`label`) and JSON outputs carry a
``units`` map (:func:`units_of`).  ``docs/units.md`` lists the table.  A dimensionless figure (a
fraction, a count) has the unit ``1``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

__all__ = ["UNITS", "unit", "label", "units_of", "strip_unit"]

#: name -> unit (SI; "1": dimensionless).  Series of a run (``SimulationResult``), its metrics
#: (``Metrics``), the columns of a batch or study row, and the analyses' figures.
UNITS: dict[str, str] = {
    # time series of a run
    "t": "s",
    "X": "m",
    "V": "m/s",
    "A": "m/s^2",
    "X_ref": "m",
    "V_ref": "m/s",
    "A_ref": "m/s^2",
    "error": "m",
    "error_rate": "m/s",
    "tau_cmd": "N m",
    "tau": "N m",
    "q": "rad",
    "qd": "rad/s",
    "lyapunov": "J",
    "lyapunov_rate": "W",
    "constraint_violation": "m",
    # metrics of a run (eq 52 and the effort figures)
    "rmse": "m",
    "rmse_xz": "m",
    "rmse_axis": "m",
    "iae": "m s",
    "ise": "m^2 s",
    "max_abs_error": "m",
    "peak_torque": "N m",
    "peak_torque_motor": "N m",
    "rms_torque_motor": "N m",
    "rms_torque": "N m",
    "saturated_fraction": "1",
    "samples": "1",
    "final_time": "s",
    # analyses: force capability (par4 workspace, capability), cycle time (par4 cycle)
    "isotropic_force": "N",
    "isotropic_force_pinv": "N",
    "max_force": "N",
    "max_force_pinv": "N",
    "gain": "1",
    "direction_gain_mean": "1",
    "direction_gain_max": "1",
    "condition_number": "1",
    "reach_margin": "1",
    "reachable_fraction": "1",
    "tau_max": "N m",
    "z": "m",
    "summary_radius": "m",
    "period": "s",
    "cycles_per_minute": "1/min",
    "peak_acceleration": "m/s^2",
    "peak_acceleration_g": "g",
    "base_period": "s",
    "limiting_time": "s",
    "payload": "kg",
    "gravity": "m/s^2",
}

_SUFFIX = re.compile(r"^(.+)_([xyz]|\d+)$")
_LABELLED = re.compile(r"^(.*\S)\s*\[([^\[\]]*)\]$")


def unit(name: str) -> str | None:
    """The unit of a series, metric or column name (``X_x``: m, ``tau_3``: N m); None if unknown."""
    if name in UNITS:
        return UNITS[name]
    m = _SUFFIX.match(name)
    if m and m.group(1) in UNITS:
        return UNITS[m.group(1)]
    return None


def label(name: str) -> str:
    """``name [unit]`` (``X_x [m]``); the name alone where its unit is not known."""
    u = unit(name)
    return f"{name} [{u}]" if u is not None else name


def units_of(names: Iterable[str]) -> dict[str, str]:
    """The ``units`` map of a JSON output: each name of ``names`` whose unit is known -> its unit."""
    out = {}
    for n in names:
        u = unit(n)
        if u is not None:
            out[n] = u
    return out


def strip_unit(column: str) -> tuple[str, str | None]:
    """(name, unit) of a column header ``name [unit]`` (``("X_x", "m")``); (column, None) without one."""
    m = _LABELLED.match(column)
    return (m.group(1), m.group(2)) if m else (column, None)
