"""The plant interface: what the closed loop needs of a plant, and the registry of plants.

A plant is described by a :class:`PlantType`: a name, six hook functions the
loop of :mod:`par4.simulation.loop` calls, and how to build the plant's
state for a scenario.  The hooks (``plant`` is whatever :meth:`PlantType.build`
returned; arrays are float64; a code is 0 to go on, or a stop code)::

    observe(plant, X, V)                      # true plate state -> X, V (3,)
    joints(plant, k, q, qd, o_q, o_qd)        # record joint angles/rates of sample k
    measure(plant, k, t, X, V, Xm, Vm) -> c   # -1: the controller sees (X, V); 0: it sees (Xm, Vm)
    accel(plant, J, M, C, V, tau, rhs, acc)   # plate acceleration under tau -> acc (3,)
    check(plant, k, t) -> code                # after recording sample k (e.g. constraint error)
    step(plant, k, t, dt, hold, geo, consts, g, sat, ref, X, V, acc, tau_cmd, tau, info) -> code

A plant whose hooks are numba-compilable (``compiled = True``) runs inside
one compiled kernel; the others run the same loop under the interpreter,
with the controller's law still compiled.  A hook that must evaluate the
controller inside its step (continuous control) calls the global name
``COMMAND``, which the loop binds to its own command function.

Codes 1-3 are the loop's own (diverged, left_workspace, singular; ``info``
holds time, pose, arm, value); codes 4 and above carry a message the plant
gives through :meth:`PlantType.stop_message`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from par4.errors import ConfigError

__all__ = ["PlantType", "PLANTS", "register_plant", "plant_type", "HOOKS"]

#: The hook names every plant provides.
HOOKS = ("observe", "joints", "measure", "accel", "check", "step")


@dataclass(frozen=True)
class PlantType:
    """One kind of plant.

    Parameters
    ----------
    name : str
        Registry key (``Settings.plant``).
    hooks : dict
        The six functions of :data:`HOOKS`.
    build : callable
        ``build(scenario, X0, V0) -> plant``: the plant's state, at (X0, V0).
    compiled : bool
        Whether the hooks compile with numba (the loop then runs compiled).
    check_scenario : callable
        ``check_scenario(scenario)`` raises ConfigError for settings the plant cannot run.
    delay : callable
        ``delay(scenario) -> int``: controller samples between a command and its application.
    stop_message : callable
        ``stop_message(plant, code) -> str`` for codes >= 4.
    status : callable
        ``status(plant, code) -> str`` for codes >= 4.
    extras : callable
        ``extras(plant, samples) -> dict`` of extra result fields (e.g. ``constraint_violation``).
    completed : callable
        ``completed(scenario) -> str``: the message of a run that completed.
    new : numba function or None
        ``new(X0, V0, n) -> plant``: the plant's state built inside compiled
        code; a plant that has one runs in the ensemble kernel
        (:mod:`par4.simulation.ensemble`).
    measures : bool
        Whether the ``measure`` hook may give the controller a state other
        than the true one (sensor noise, encoders).  False (its ``measure``
        always returns -1) lets the compiled loop leave out the model terms
        at a measured state.
    """

    name: str
    hooks: dict[str, Callable]
    build: Callable
    compiled: bool = False
    check_scenario: Callable = field(default=lambda scenario: None)
    delay: Callable = field(default=lambda scenario: 0)
    stop_message: Callable = field(default=lambda plant, code: f"the plant stopped with code {code}")
    status: Callable = field(default=lambda plant, code: "plant_error")
    extras: Callable = field(default=lambda plant, samples: {})
    completed: Callable = field(default=lambda scenario: "completed")
    new: Any = None
    measures: bool = True

    def __post_init__(self) -> None:
        missing = [h for h in HOOKS if h not in self.hooks]
        if missing:
            raise ConfigError(f"plant {self.name!r}: missing hooks {', '.join(missing)}; a plant provides {HOOKS}")


#: The registry of plants, by name (filled by :mod:`par4.plants`).
PLANTS: dict[str, Any] = {}


def register_plant(kind: PlantType) -> PlantType:
    """Add a plant to :data:`PLANTS` under its name."""
    PLANTS[kind.name] = kind
    return kind


def plant_type(name: str) -> PlantType:
    """The registered plant of that name; ConfigError naming the plants that exist."""
    if name not in PLANTS:
        raise ConfigError(f"simulation.plant = {name!r}: choose one of {', '.join(PLANTS)}")
    return PLANTS[name]
