"""Scenario files written back: the effective scenario, every default filled in, as TOML.

``par4 simulate --out DIR`` writes ``DIR/scenario.toml`` with :func:`config_toml`;
``par4 simulate --config DIR/scenario.toml`` runs the same scenario again, bit
for bit (floats are written with ``repr``, which reads back exactly).
``par4 config show`` prints :func:`scenario_toml`.
"""

from __future__ import annotations

from typing import Any

from par4.control import resolve_controller
from par4.errors import ConfigError

__all__ = ["config_toml", "scenario_toml", "file_dict"]


def file_dict(config: dict, *, grid: dict | None = None, controllers: list | None = None) -> dict | None:
    """The scenario-file tables of a configuration (``Scenario.to_dict()``), or None if it cannot be one.

    A trajectory that is not registered (a user's object) has no file form.
    """
    from par4.trajectories import TRAJECTORIES

    traj = dict(config.get("trajectory") or {})
    if traj.get("name") not in TRAJECTORIES:
        return None
    ctrl = dict(config.get("controller") or {})
    name = ctrl.pop("name", "anpd")
    name = _file_name(name)  # a user's controller registered under a name: its import path
    out: dict[str, Any] = {
        "robot": dict(config["robot"]),
        "trajectory": traj,
        "simulation": {k: v for k, v in (config.get("simulation") or {}).items() if v is not None},
        "controller": {"name": name},
        "controllers": {name: ctrl} if ctrl else {},
    }
    if not out["controllers"]:
        del out["controllers"]
    if config.get("mujoco"):
        out["mujoco"] = dict(config["mujoco"])
    if controllers:
        out["compare"] = {"controllers": [_file_name(c) for c in controllers]}
    if grid:
        out["grid"] = {k: [list(v) if isinstance(v, tuple) else v for v in vals] for k, vals in grid.items()}
    return out


def config_toml(
    config: dict, *, grid: dict | None = None, controllers: list | None = None, header: str | None = None
) -> str | None:
    """TOML text of a configuration (``Scenario.to_dict()`` or a result's ``config``), or None."""
    import tomli_w

    d = file_dict(config, grid=grid, controllers=controllers)
    if d is None:
        return None
    version = config.get("par4_version", "")
    head = header or (
        f"# par4 {version} scenario: every setting in effect, defaults included.\n"
        "# Re-run it with: par4 simulate --config scenario.toml\n"
    )
    return head + "\n" + tomli_w.dumps(d)


def scenario_toml(scenario, **kw) -> str | None:
    """TOML text of a :class:`~par4.simulation.scenario.Scenario` (see :func:`config_toml`)."""
    return config_toml(scenario.to_dict(), **kw)


def _file_name(name: str) -> str:
    """A controller's name as a scenario file gives it (:meth:`par4.control.Controller.import_key`)."""
    try:
        return resolve_controller(name).import_key()
    except ConfigError:
        return name
