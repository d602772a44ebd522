"""A user's controller whose law allocates an array (an exported law may not): for tests/test_export.py."""

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numba import njit

from par4.control import Controller, LinearGains


@njit
def allocating_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    e = np.empty(3)  # a heap allocation
    for i in range(3):
        e[i] = Xr[i] - X[i]
        F[i] = g[0, i] * e[i]


@dataclass(frozen=True)
class Allocating(Controller):
    gains: LinearGains = field(default_factory=LinearGains)
    name: ClassVar[str] = "allocating"
    law: ClassVar = allocating_law
