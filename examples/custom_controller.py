"""A controller of your own, run by par4 on every engine and plant: a PD with a sliding-mode term.

Run it from the repository root::

    par4 simulate --controller examples.custom_controller:SlidingPD --start -0.145,0,-0.53
    par4 compare --controllers apd,examples.custom_controller:SlidingPD

or from Python::

    from par4.simulation import simulate, Scenario
    from examples.custom_controller import SlidingPD, SlidingGains
    res = simulate(Scenario(controller=SlidingPD(SlidingGains(ks=10.0))))

The law adds to APD (eq 49 with constant gains) a switching term on the
sliding variable s = e' + lambda e, smoothed inside a boundary layer of
width phi so that the torque stays continuous:

    F = M X_d'' + C X_d' + K_p e + K_d e' + k_s sat(s / phi)

Two things make it a par4 controller: a gains dataclass (frozen, each field
a number or 3 numbers, one per axis) and a law with par4's signature,
``law(t, X, V, Xr, Vr, Ar, M, C, g, F)``, that writes the plate force F.
The law sees the gains as ``g``: row j is field j in declaration order,
column i is axis i.  par4 compiles the law into its loop (numba caches the
kernel on disk, keyed by this file's content).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from numba import njit

from par4.control import Controller, Gains, linear_potential, register


@dataclass(frozen=True)
class SlidingGains(Gains):
    """Gains of :class:`SlidingPD`.

    Parameters
    ----------
    kp, kd : float or 3 floats
        PD gains [N/m], [N s/m].
    lam : float or 3 floats
        Slope of the sliding surface s = e' + lam e [1/s].
    ks : float or 3 floats
        Switching gain [N].
    phi : float or 3 floats
        Boundary-layer width [m/s]: |s| < phi is linear, so the force stays continuous.
    """

    kp: Any = 2e4
    kd: Any = 150.0
    lam: Any = 100.0
    ks: Any = 5.0
    phi: Any = 0.01
    limits: ClassVar = {"kp": {"positive": True}, "kd": {"positive": True}, "lam": {"nonneg": True},
                        "ks": {"nonneg": True}, "phi": {"positive": True}}


@njit(cache=True)
def sliding_pd_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    """F = M X_d'' + C X_d' + K_p e + K_d e' + k_s sat((e' + lam e) / phi)."""
    for i in range(3):
        e = Xr[i] - X[i]
        ed = Vr[i] - V[i]
        s = (ed + g[2, i] * e) / g[4, i]
        s = min(max(s, -1.0), 1.0)
        F[i] = g[0, i] * e + g[1, i] * ed + g[3, i] * s
    for r in range(3):
        f = 0.0
        for c in range(3):
            f += M[r, c] * Ar[c] + C[r, c] * Vr[c]
        F[r] += f


@register
@dataclass(frozen=True)
class SlidingPD(Controller):
    """APD plus a boundary-layer sliding-mode term (an example of a user's controller)."""

    gains: SlidingGains = field(default_factory=SlidingGains)
    name: ClassVar[str] = "sliding_pd"
    law: ClassVar = sliding_pd_law
    # V(t) of eq (39) with the PD part's potential (the switching term is not in it)
    potential: ClassVar = linear_potential
