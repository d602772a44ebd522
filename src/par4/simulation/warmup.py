"""Compile (or load from numba's cache) the kernels a user will run, once, ahead of the first run.

numba compiles each controller's closed loop the first time it runs in an
installation (the cold compilation of docs/performance.md) and caches it beside the
package; later processes load it in a fraction of a second.  :func:`warm_up`
pays that first cost up front, as ``par4 warmup`` does after an install.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

__all__ = ["WarmupStep", "warmup_steps", "warm_up", "KERNELS"]

#: The kinds of kernel :func:`warm_up` can prepare: the single run on the simplified model (compiled
#: engine), the lockstep ensemble on it, and the loop around the MuJoCo plant (the laws compiled).
KERNELS = ("single", "lockstep", "mujoco")


@dataclass(frozen=True)
class WarmupStep:
    """One kernel to prepare: a controller (a registered name) and a kind of :data:`KERNELS`."""

    controller: str
    kernel: str

    @property
    def label(self) -> str:
        return f"{self.controller} ({self.kernel})"


def warmup_steps(controllers: Iterable[str] | None = None, kernels: Iterable[str] = KERNELS) -> list[WarmupStep]:
    """The steps for these controllers (default: every registered one) and kernel kinds, checked."""
    from par4.control import CONTROLLERS
    from par4.errors import ConfigError

    names = list(CONTROLLERS) if controllers is None else list(controllers)
    for c in names:
        if c not in CONTROLLERS:
            raise ConfigError(f"controller {c!r}: choose from {', '.join(CONTROLLERS)}")
    kinds = list(kernels)
    for k in kinds:
        if k not in KERNELS:
            raise ConfigError(f"kernel {k!r}: choose from {', '.join(KERNELS)}")
    return [WarmupStep(c, k) for c in names for k in kinds]


def _run_step(step: WarmupStep) -> None:
    from par4.control import make_controller
    from par4.simulation.engine import simulate
    from par4.simulation.ensemble import run_ensemble
    from par4.simulation.scenario import Scenario

    sc = Scenario(controller=make_controller(step.controller)).replace(duration=2e-3)
    if step.kernel == "single":
        simulate(sc)
    elif step.kernel == "lockstep":
        start = sc.settings.start
        other = None if start is None else tuple(v + 1e-3 * (i == 0) for i, v in enumerate(start))
        run_ensemble([sc, sc.replace(start=other) if other else sc], kernel="lockstep")
    else:
        simulate(sc, plant="mujoco")


def warm_up(
    steps: list[WarmupStep], progress: Callable[[int, int, WarmupStep, float], None] | None = None
) -> list[tuple[WarmupStep, float]]:
    """Run each step's kernel once on a 2 ms run; returns (step, seconds) in order.

    ``progress(i, n, step, seconds)`` is called after each of the n steps.
    """
    done = []
    for i, step in enumerate(steps, 1):
        t0 = time.perf_counter()
        _run_step(step)
        dt = time.perf_counter() - t0
        done.append((step, dt))
        if progress is not None:
            progress(i, len(steps), step, dt)
    return done
