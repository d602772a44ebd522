"""Cycle time: the shortest period of a time-scaled trajectory within the torque limits.

A trajectory X(t) of base period T0 is run k times slower, X_k(t) = X(t / k),
period T = k T0 (for ``pick_and_place`` all six segment times scale
together).  Then X_k' = X'/k and X_k'' = X''/k^2, and the plate force of the
simplified model, F = M X'' + C X' (eq 15, C linear in X'), scales exactly as
1/k^2.  The motor torques tau = dist(F) (eq 18 or another strategy of
:mod:`par4.control.distribution`) scale the same way for every strategy that
is positively homogeneous in F (``pinv``, ``minmax``, ``saturation_aware``),
so the shortest period is exact:

    T = T0 sqrt(P0 / tau_max),    P0 = max_t max_i |tau_i(t)| at k = 1.

``saturation_aware`` gives the commanded force exactly iff ``minmax`` is
within the limits, so its period is ``minmax``'s.

With gravity (and with ``preload``, whose internal torque does not scale)
the torque at sample t is dist(c F_d(t) + F_g(t)), c = 1/k^2.  Each
strategy's largest |tau_i| is convex in F, so the set of feasible c is an
interval [0, c*] and bisection on c finds c* (to a relative 1e-12).

Gravity g [m/s^2] acts along -z on the translating mass
M_tot = m_tp + payload + n m_f / 2 (eq 10) and on the half-forearm masses
lumped at the elbows (assumption 3 of the paper's section 3), giving the
equivalent plate force F_g = M_tot g e_z + J_m^T g_q with
g_q,i = (m_f / 2) g l_A cos q_i.  The arms' own weight is left out: Table 1
gives their inertia I_arm but not their mass or centre of mass.

The peak over a cycle is taken on ``n_samples`` uniform samples of the base
cycle (the same normalised instants for every k), so the scaling law holds
to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from par4.control.distribution import (
    DISTRIBUTION_CODES,
    check_distribution,
    distribute_code,
)
from par4.errors import ConfigError

__all__ = [
    "G0",
    "CycleLoads",
    "TimeScaled",
    "base_period",
    "cycle_loads",
    "peak_torque",
    "rescaled",
    "scenario_at_period",
    "shortest_period",
]

#: Standard gravity [m/s^2], the unit of ``peak_acceleration_g``.
G0 = 9.80665


@dataclass(frozen=True)
class TimeScaled:
    """A trajectory run ``k`` times slower: X(t / k), X'(t / k) / k, X''(t / k) / k^2.

    Parameters
    ----------
    trajectory : object with ``evaluate(t) -> (X, V, A)``
        The base trajectory.
    k : float
        Time-scale factor (> 0); k > 1 is slower.
    """

    trajectory: Any
    k: float = 1.0

    @property
    def period(self) -> float:
        """k times the base trajectory's cycle [s] (:func:`base_period`)."""
        return self.k * base_period(self.trajectory)

    def evaluate(self, t):
        """(X, V, A) of the scaled trajectory at t [s]: shapes (..., 3)."""
        X, V, A = self.trajectory.evaluate(np.asarray(t, dtype=float) / self.k)
        return X, V / self.k, A / self.k**2


def base_period(traj) -> float:
    """One cycle of a trajectory [s]: ``period``, 1/``frequency``, or t0 + ``move_time``."""
    if hasattr(traj, "period"):
        return float(traj.period)
    if hasattr(traj, "frequency"):
        return 1.0 / float(traj.frequency)
    if hasattr(traj, "move_time"):
        return float(getattr(traj, "t0", 0.0)) + float(traj.move_time)
    raise ConfigError(f"trajectory {traj!r}: no period, frequency or move_time to define a cycle")


def rescaled(traj, k: float):
    """The same built-in trajectory with its time axis stretched by k (a new instance).

    ``pick_and_place``: both segment times times k; ``sinusoid`` and
    ``circle``: frequency / k; ``p2p``: move_time and t0 times k.  Equal to
    ``TimeScaled(traj, k)`` at every t.

    Raises
    ------
    ConfigError
        For a trajectory without such parameters (use :class:`TimeScaled`).
    """
    from dataclasses import replace

    name = getattr(traj, "name", "")
    if name == "pick_and_place":
        return replace(traj, vertical_time=traj.vertical_time * k, horizontal_time=traj.horizontal_time * k)
    if name in ("sinusoid", "circle"):
        return replace(traj, frequency=traj.frequency / k)
    if name == "p2p":
        return replace(traj, move_time=traj.move_time * k, t0=traj.t0 * k)
    raise ConfigError(
        f"trajectory {name or traj!r}: no time parameters to rescale; accepted: pick_and_place, sinusoid, circle, p2p"
    )


def scenario_at_period(arms, trajectory, result: dict, cycles: float = 2.0) -> dict:
    """A scenario table (TOML-ready) that runs ``trajectory`` at the period of ``result``.

    For ``par4 compare --config``: the robot (payload added to m_tp, the
    simplified model's plate), the rescaled trajectory and ``cycles`` periods
    of simulation with ``clip`` saturation and the result's distribution
    (and preload).  The robot has the set's arms
    (any n >= 3); a set with a removed motor (a passive arm) has no such
    robot: the closed loop drives every arm.

    Raises
    ------
    ConfigError
        For an arm set with passive arms or an infeasible result.  A result
        with gravity gives the robot that gravity (m_g = M_tot, m_e = m_f / 2:
        the masses the period was computed with).
    """
    if arms.passive:
        removed = ", ".join(str(i + 1) for i in arms.passive)
        raise ConfigError(
            f"robot {arms.name!r}: the motor of arm {removed} is removed, and the closed loop drives every arm's "
            "motor; write the scenario for a robot whose arms all have motors (par4, delta3 or a robot file)"
        )
    if not result.get("feasible", False):
        raise ConfigError("no feasible period to write a scenario for")
    traj = rescaled(trajectory, result["time_scale"])
    changes = {"m_tp": arms.arms.m_tp + arms.payload}
    if result.get("gravity", 0.0):  # the model's gravity, on the masses the period was computed with
        changes["gravity"] = float(result["gravity"])
    robot = arms.arms.replace(**changes).to_dict()
    sim = {"duration": float(cycles * result["period"]), "saturation": "clip"}
    dist = result.get("distribution", "pinv")
    if dist != "pinv":  # the period holds for the distribution it was computed with
        sim["distribution"] = dist
        if dist == "preload":
            sim["preload"] = float(result.get("setting", 0.0))
    return {"robot": robot, "trajectory": traj.to_dict(), "simulation": sim}


@dataclass(frozen=True)
class CycleLoads:
    """Plate loads over one base cycle (k = 1), sampled at ``t``.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Sample times [s] in [0, T0).
    X, A : ndarray, shape (N, 3)
        Plate position [m] and acceleration [m/s^2].
    J : ndarray, shape (N, m, 3)
        J_m of the m driven motors [rad/m].
    F_dyn : ndarray, shape (N, 3)
        M X'' + C X' at k = 1 [N] (eq 15, payload included).
    F_grav : ndarray, shape (N, 3)
        Equivalent plate force of gravity [N] (zeros without gravity).
    T0 : float
        Base period [s].
    """

    t: np.ndarray
    X: np.ndarray
    A: np.ndarray
    J: np.ndarray
    F_dyn: np.ndarray
    F_grav: np.ndarray
    T0: float


def cycle_loads(arms, trajectory, gravity: float = 0.0, n_samples: int = 2000) -> CycleLoads:
    """Sample a cycle and compute the plate forces of the simplified model.

    Parameters
    ----------
    arms : ArmSet
        The robot with its payload (:mod:`par4.analysis.arms`).
    trajectory : object with ``evaluate``
        Base trajectory; its cycle is :func:`base_period`.
    gravity : float
        g [m/s^2] along -z (0: the paper's no-gravity model).
    n_samples : int
        Uniform samples of the cycle.
    """
    from par4.model.kinematics import (
        check_trajectory,
        inverse_kinematics,
        jacobian,
        jacobian_dot,
    )
    from par4.model.terms import joint_load

    if isinstance(gravity, bool) or not isinstance(gravity, (int, float)) or not math.isfinite(gravity):
        raise ConfigError(f"gravity = {gravity!r}: expected a finite number [m/s^2]")
    if not isinstance(n_samples, int) or n_samples < 10:
        raise ConfigError(f"n_samples = {n_samples!r}: expected an integer >= 10")
    T0 = base_period(trajectory)
    t = np.arange(n_samples) * (T0 / n_samples)
    X, V, A = trajectory.evaluate(t)
    check_trajectory(arms, t, X)
    act = arms.active
    J_all = np.empty((n_samples, int(act.sum()), 3))
    F_dyn = np.empty((n_samples, 3))
    F_grav = np.zeros((n_samples, 3))
    ez = np.array([0.0, 0.0, 1.0])
    w_e = arms.m_f / 2 * gravity * arms.l_A
    for k in range(n_samples):
        q = inverse_kinematics(arms, X[k])
        J = jacobian(arms, X[k], q)
        Jd = jacobian_dot(arms, X[k], V[k], q)
        # eq (15): M X'' + C X' = M_tot X'' + I_tot J^T (J X'' + J' X')
        F_dyn[k] = arms.M_tot * A[k] + arms.I_tot * (J.T @ (J @ A[k] + Jd @ V[k]))
        if gravity:  # the model's gravity (par4.model.terms.joint_load): w_e = g m_e l_A, m_e = m_f / 2
            g_q = np.array([joint_load(w_e, c, 0.0, 0.0, 0.0) for c in np.cos(q)])
            F_grav[k] = arms.M_tot * gravity * ez + J.T @ g_q
        J_all[k] = J[act]
    return CycleLoads(t, X, A, J_all, F_dyn, F_grav, T0)


@njit(cache=True)
def _peak(code, Js, Fd, Fg, c, tau_max, setting):
    """Largest |tau_i| over samples of dist(c F_d + F_g), the smallest s, and the argmax sample and motor."""
    N, m = Js.shape[0], Js.shape[1]
    tau = np.empty(m)
    F = np.empty(3)
    peak = 0.0
    smin = 1.0
    kk = 0
    ii = 0
    for k in range(N):
        for j in range(3):
            F[j] = c * Fd[k, j] + Fg[k, j]
        s = distribute_code(code, Js[k], F, tau_max, setting, tau)
        smin = min(smin, s)
        for i in range(m):
            a = abs(tau[i])
            if a > peak:
                peak = a
                kk = k
                ii = i
    return peak, smin, kk, ii


def peak_torque(
    loads: CycleLoads, distribution: str, c: float = 1.0, tau_max: float = math.inf, setting: float = 0.0
) -> tuple[float, float, int, int]:
    """Peak |tau_i| [N m] over the cycle at c = 1/k^2, with the smallest force fraction s.

    Returns (peak, s_min, sample index, motor index); ``tau_max`` matters only
    for ``saturation_aware``.
    """
    key = check_distribution(distribution, loads.J.shape[1], setting)
    p, s, k, i = _peak(
        DISTRIBUTION_CODES[key], loads.J, loads.F_dyn, loads.F_grav, float(c), float(tau_max), float(setting)
    )
    return float(p), float(s), int(k), int(i)


def shortest_period(
    arms,
    trajectory=None,
    distribution: str = "pinv",
    *,
    gravity: float = 0.0,
    setting: float = 0.0,
    n_samples: int = 2000,
    loads: CycleLoads | None = None,
) -> dict:
    """Shortest period of the time-scaled trajectory with every |tau_i| <= tau_max.

    Parameters
    ----------
    arms : ArmSet
        The robot, payload included (:func:`par4.analysis.arms.arm_set`).
    trajectory : object with ``evaluate``, optional
        Default: ``PickAndPlace()`` (25/305/25 mm, trajectories.py).
    distribution : str
        A name of :data:`par4.control.distribution.DISTRIBUTIONS`.
    gravity : float
        g [m/s^2] along -z; 0 for the paper's model.
    setting : float
        The strategy's setting (the preload [N m]).
    n_samples : int
        Samples of the cycle.
    loads : CycleLoads, optional
        Precomputed :func:`cycle_loads` (reused across distributions).

    Returns
    -------
    dict
        ``period`` [s], ``cycles_per_minute``, ``peak_acceleration_g`` (largest
        |X''| at that period over G0), ``time_scale`` k = T / T0,
        ``base_period`` T0 [s], ``peak_torque`` [N m] at the period,
        ``limiting_motor`` (1-based among the driven motors),
        ``limiting_time`` [s] into the cycle at the period, ``method``
        (``exact`` or ``bisection``), ``feasible`` (False when gravity or
        preload alone exceed tau_max: no period works).
    """
    from par4.trajectories import PickAndPlace

    trajectory = PickAndPlace() if trajectory is None else trajectory
    key = check_distribution(distribution, arms.n_motors, setting)
    if loads is None:
        loads = cycle_loads(arms, trajectory, gravity, n_samples)
    tau_max = float(arms.tau_max)
    homogeneous = key != "preload" or setting == 0.0
    exact = homogeneous and not np.any(loads.F_grav)
    check = "minmax" if key == "saturation_aware" else key  # the same feasibility (module notes)
    out = {
        "distribution": key,
        "setting": float(setting),
        "payload": float(arms.payload),
        "gravity": float(gravity),
        "robot": arms.name,
        "n_motors": arms.n_motors,
        "tau_max": tau_max,
        "base_period": loads.T0,
        "n_samples": len(loads.t),
    }
    if exact:
        P0, _, _, _ = peak_torque(loads, check, 1.0, math.inf, setting)
        c = tau_max / P0
        method = "exact"
    else:
        p_static, _, _, _ = peak_torque(loads, check, 0.0, math.inf, setting)
        if p_static > tau_max:
            return {
                **out,
                "period": math.inf,
                "cycles_per_minute": 0.0,
                "peak_acceleration_g": 0.0,
                "feasible": False,
                "method": "bisection",
                "peak_torque": p_static,
                "reason": f"gravity/preload alone need {p_static:.4g} N m > tau_max",
            }
        lo, hi = 0.0, 1.0

        def ok(c):
            return peak_torque(loads, check, c, math.inf, setting)[0] <= tau_max

        while ok(hi):
            lo, hi = hi, hi * 4.0
            if hi > 1e12:
                raise RuntimeError("shortest_period: no torque limit reached (zero acceleration?)")
        while hi - lo > 1e-12 * hi:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        c = lo
        method = "bisection"
    k = 1.0 / math.sqrt(c)
    peak, _, ks, im = peak_torque(loads, check, c, math.inf, setting)
    T = k * loads.T0
    a_peak = float(np.max(np.linalg.norm(loads.A, axis=1))) / k**2
    return {
        **out,
        "period": T,
        "cycles_per_minute": 60.0 / T,
        "peak_acceleration_g": a_peak / G0,
        "time_scale": k,
        "peak_torque": peak,
        "limiting_motor": im + 1,
        "limiting_time": float(loads.t[ks]) * k,
        "method": method,
        "feasible": True,
    }
