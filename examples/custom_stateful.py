"""A controller with memory of your own: a task-space PID with anti-windup, compiled into par4's loop.

Run it from the repository root::

    par4 simulate --controller examples.custom_stateful:ClampedPID --start -0.145,0,-0.53 --record-state
    par4 compare --controllers apd,pid,examples.custom_stateful:ClampedPID

or from Python::

    from par4.simulation import simulate, Scenario
    from examples.custom_stateful import ClampedPID, ClampedPIDGains
    res = simulate(Scenario(controller=ClampedPID(ClampedPIDGains(ki=1e5))), record_state=True)
    res.state            # (N, 3): the integral of each axis's error after every sample

A law with a state has three parts besides its gains:

* the state's size, ``state_size(robot)`` (and, optionally, its initial value,
  ``initial_state(robot, X0, V0)``, zeros by default, and the names of its
  entries, ``state_labels(robot)``): a plain float64 vector whose layout the
  class documents;
* the law, ``law(t, X, V, Xr, Vr, Ar, M, C, g, F, s)``, which reads the state
  ``s`` and writes the plate force F (as a stateless law does);
* the update, ``update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s)``,
  which writes ``s`` once per control sample of period h, after the command
  (``update_order = "after"``: it sees this sample's force F, the torques
  the distribution asked for, tau_cmd, and those the saturation left, tau)
  or before it (``"before"``: the previous sample's).

par4 owns the state: one per run, one per sample of an ensemble; the same
law runs compiled, in the lockstep ensemble, under ``--engine reference`` and
around the MuJoCo plant.  A state that becomes NaN or infinite stops the run
with the controller's name and the time.

This PID integrates e = X_d - X and, while a motor saturates, clamps the
integral to ``zmax`` (a simple anti-windup: the integral cannot run away):

    F = M X_d'' + C X_d' + K_p e + K_d e' + K_i z,    z += h e  (|z| <= zmax while saturated)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from numba import njit

from par4.control import Controller, Gains, linear_potential, register


@dataclass(frozen=True)
class ClampedPIDGains(Gains):
    """Gains of :class:`ClampedPID`.

    Parameters
    ----------
    kp, kd : float or 3 floats
        PD gains [N/m], [N s/m].
    ki : float or 3 floats
        Integral gain [N/(m s)].
    zmax : float or 3 floats
        The integral's bound while a motor saturates [m s].
    """

    kp: Any = 2e4
    kd: Any = 150.0
    ki: Any = 2e5
    zmax: Any = 1e-4
    limits: ClassVar = {
        "kp": {"positive": True},
        "kd": {"positive": True},
        "ki": {"nonneg": True},
        "zmax": {"positive": True},
    }


@njit(cache=True)
def clamped_pid_law(t, X, V, Xr, Vr, Ar, M, C, g, F, s):
    """F = M X_d'' + C X_d' + K_p e + K_d e' + K_i z; s[i] is axis i's integral z."""
    for i in range(3):
        F[i] = g[0, i] * (Xr[i] - X[i]) + g[1, i] * (Vr[i] - V[i]) + g[2, i] * s[i]
    for r in range(3):
        f = 0.0
        for c in range(3):
            f += M[r, c] * Ar[c] + C[r, c] * Vr[c]
        F[r] += f


@njit(cache=True)
def clamped_pid_update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s):
    """z += h e; clamped to +-zmax on a sample where the saturation changed a torque."""
    saturated = False
    for i in range(tau.shape[0]):
        if tau[i] != tau_cmd[i]:
            saturated = True
    for i in range(3):
        z = s[i] + h * (Xr[i] - X[i])
        if saturated:
            z = min(max(z, -g[3, i]), g[3, i])
        s[i] = z


@register
@dataclass(frozen=True)
class ClampedPID(Controller):
    """A PID whose integral is clamped while the motors saturate (an example of a user's law with a state)."""

    gains: ClampedPIDGains = field(default_factory=ClampedPIDGains)
    name: ClassVar[str] = "clamped_pid"
    law: ClassVar = clamped_pid_law
    potential: ClassVar = linear_potential
    update: ClassVar = clamped_pid_update
    update_order: ClassVar[str] = "after"

    def state_size(self, robot) -> int:
        """3 entries: the integral of e per axis [m s]."""
        return 3

    def state_labels(self, robot) -> list[str]:
        return ["z_x", "z_y", "z_z"]
