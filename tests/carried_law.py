"""A user's law with a state updated before the command, from the last sample's F, tau_cmd and tau.

For tests/test_export_stateful.py: its update reads what the loop carries
from one sample to the next, so an exported step that did not carry them
would differ from the simulation.
"""

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numba import njit

from par4.control import Controller, LinearGains


@njit
def carried_law(t, X, V, Xr, Vr, Ar, M, C, g, F, s):
    for i in range(3):
        F[i] = g[0, i] * (Xr[i] - X[i]) + g[1, i] * (Vr[i] - V[i]) - 0.25 * s[i]
    F[0] += 0.1 * s[3]


@njit
def carried_update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s):
    for i in range(3):
        s[i] = 0.5 * s[i] + 0.5 * F[i]  # the last sample's force, filtered
    s[3] = tau[0] + 0.5 * tau_cmd[1] + 1e3 * h * (Xr[2] - X[2])


@dataclass(frozen=True)
class Carried(Controller):
    gains: LinearGains = field(default_factory=LinearGains)
    name: ClassVar[str] = "carried"
    law: ClassVar = carried_law
    update: ClassVar = carried_update
    update_order: ClassVar[str] = "before"

    def state_size(self, robot) -> int:
        return 4

    def initial_state(self, robot, X0, V0) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, 1.0 + X0[2]])
