"""Excitation trajectories: periodic motions that make the identification well conditioned.

Each plate axis follows a finite Fourier series (the standard form of
excitation design, Swevers et al. 1997),

    X_a(t) = c_a + w(t) sum_{h=1..H} [A_ah sin(h omega t) + B_ah cos(h omega t)] / h,   omega = 2 pi / T,

with a fade w(t) (a quintic from 0 to 1 over ``fade`` s at the start and back
at the end) so that the motion starts and ends at rest at the centre c.  The
coefficients minimise the condition number of the stacked, column-scaled
regressor of :mod:`par4.identification.core` along the motion (the nominal
robot's model, with gravity of standard g if the robot has none, so the
gravity columns are those of the robot in the lab), subject to: every pose in the
nominal workspace (:class:`par4.model.kinematics.NominalWorkspace`, the
cylinder of 0.3 m radius, z in [-0.63, -0.53] m) with
|J_q,ii| / (l_A l_B) >= 0.2 on every arm, the speed below ``max_speed`` and the minimum-norm motor
torques of the model below (1 - margin) tau_max.  Constraint violations are a
penalty; the optimiser is CMA-ES (the ``cmaes`` package, which optuna's
CmaEsSampler uses) or, without it, scipy's Powell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from par4.errors import ConfigError
from par4.identification.core import STANDARD_GRAVITY, nominal_parameters, regressor
from par4.model.kinematics import NominalWorkspace
from par4.model.robot import Robot, load_robot

__all__ = ["Excitation", "excite", "fourier_path", "batch_inverse_kinematics"]

#: The smallest |J_q,ii| / (l_A l_B) an excitation may reach on any arm (a margin from the singular arm, 0).
MIN_JQ = 0.2


def batch_inverse_kinematics(robot: Robot, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q (N, n) on the elbows-outward branch, q_i = atan2(c_i, a_i) + acos(K_i / rho_i), and |J_q,ii| / (l_A l_B).

    Unreachable samples give NaN.
    """
    u = robot.u
    d = X[:, None, :] + (robot.R_tp - robot.R_b) * u[None]
    a = np.einsum("kij,ij->ki", d, u)
    c = X[:, 2:3] * np.ones(robot.n)
    K = (np.einsum("kij,kij->ki", d, d) + robot.l_A**2 - robot.l_B**2) / (2 * robot.l_A)
    rho = np.sqrt(a * a + c * c)
    with np.errstate(invalid="ignore"):
        q = np.arctan2(c, a) + np.arccos(K / rho)
        jq = np.sqrt(np.maximum(rho * rho - K * K, 0.0)) / robot.l_B  # |D| / (l_A l_B) = w / l_B (terms.arm_row)
    q = np.where(np.abs(K) <= rho, q, np.nan)
    return q, jq


def fourier_path(coef: np.ndarray, centre, period: float, duration: float, fade: float, t: np.ndarray):
    """X, X', X'' (N, 3) of the module docstring's series; coef (3, H, 2) = (A, B) per axis and harmonic."""
    H = coef.shape[1]
    w = 2 * np.pi / period
    h = np.arange(1, H + 1)
    ph = np.outer(t, h) * w  # (N, H)
    s, c = np.sin(ph), np.cos(ph)
    A, B = coef[..., 0], coef[..., 1]  # (3, H)
    f = (s @ (A / h).T) + (c @ (B / h).T)
    fd = w * ((c @ A.T) - (s @ B.T))
    fdd = -(w**2) * ((s @ (A * h).T) + (c @ (B * h).T))
    # the fade: quintic ramps at both ends
    r1 = np.clip(t / fade, 0, 1)
    r2 = np.clip((duration - t) / fade, 0, 1)

    def quint(x):
        return x**3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2, 60 * x * (1 - x) * (1 - 2 * x)

    s1, d1, dd1 = quint(r1)
    s2, d2, dd2 = quint(r2)
    g = s1 * s2
    gd = d1 / fade * s2 - s1 * d2 / fade
    gdd = dd1 / fade**2 * s2 - 2 * d1 * d2 / fade**2 + s1 * dd2 / fade**2
    X = np.asarray(centre)[None] + g[:, None] * f
    V = gd[:, None] * f + g[:, None] * fd
    Acc = gdd[:, None] * f + 2 * gd[:, None] * fd + g[:, None] * fdd
    return X, V, Acc


@dataclass(frozen=True)
class Excitation:
    """An optimised excitation: its coefficients, the sampled path and its figures of merit."""

    coef: np.ndarray
    centre: tuple
    period: float
    duration: float
    fade: float
    t: np.ndarray
    X: np.ndarray
    condition_number: float
    peak_torque: float
    peak_speed: float
    min_jq: float
    evaluations: int

    def save(self, path: str | Path) -> Path:
        """Write ``t,x,y,z`` (CSV, or Parquet for ``.parquet``) at 1 ms; ``--trajectory file:PATH`` runs it."""
        from par4.io import write_atomic

        p = Path(path)
        if p.suffix.lower() in (".parquet", ".pq"):
            import io

            import pyarrow as pa
            import pyarrow.parquet as pq

            buf = io.BytesIO()
            pq.write_table(pa.table({"t": self.t, "x": self.X[:, 0], "y": self.X[:, 1], "z": self.X[:, 2]}), buf)
            return write_atomic(p, buf.getvalue())
        lines = ["t,x,y,z"] + [",".join(repr(float(v)) for v in row) for row in np.column_stack([self.t, self.X])]
        return write_atomic(p, "\n".join(lines) + "\n")


def _evaluate(robot, coef, centre, period, duration, fade, t, max_speed, tau_lim, theta, fixed_cols):
    X, V, A = fourier_path(coef, centre, period, duration, fade, t)
    q, jq = batch_inverse_kinematics(robot, X)
    bad = ~np.all(np.isfinite(q), axis=1)
    if bad.any():
        return 1e6 + 1e5 * bad.mean(), None
    dt = 1e-4
    Xp, _, _ = fourier_path(coef, centre, period, duration, fade, t + dt)
    Xm, _, _ = fourier_path(coef, centre, period, duration, fade, t - dt)
    qp, _ = batch_inverse_kinematics(robot, Xp)
    qm, _ = batch_inverse_kinematics(robot, Xm)
    if not (np.all(np.isfinite(qp)) and np.all(np.isfinite(qm))):
        return 1e6, None
    qd = (qp - qm) / (2 * dt)
    qdd = (qp - 2 * q + qm) / dt**2
    from par4.identification.core import batch_jacobian

    J = batch_jacobian(robot, X, q)
    Y = regressor(robot, X, A, q, qd, qdd, J)
    F = np.einsum("kap,p->ka", Y, theta)
    G = np.einsum("kna,knb->kab", J, J)
    tau = np.einsum("kna,ka->kn", J, np.linalg.solve(G, F[..., None])[..., 0])
    peak = float(np.abs(tau).max())
    speed = float(np.sqrt((V**2).sum(axis=1)).max())
    mjq = float(jq.min())
    pen = 0.0
    pen += max(0.0, peak / tau_lim - 1.0) * 1e4
    pen += max(0.0, speed / max_speed - 1.0) * 1e4
    pen += max(0.0, MIN_JQ / max(mjq, 1e-9) - 1.0) * 1e4
    ws = NominalWorkspace()
    rr = np.hypot(X[:, 0], X[:, 1])
    zb = ws.z_top - ws.height
    out = np.maximum.reduce([rr - ws.radius, X[:, 2] - ws.z_top, zb - X[:, 2], np.zeros(len(X))])
    pen += float(out.max()) / 0.001 * 1e2  # 100 per mm outside the nominal workspace
    M = Y.reshape(-1, Y.shape[2])[:, fixed_cols]
    nrm = np.linalg.norm(M, axis=0)
    if not np.all(nrm > 0):
        return 1e6, None
    sv = np.linalg.svd(M / nrm, compute_uv=False)
    cond = float(sv[0] / sv[-1])
    return cond + pen, (cond, peak, speed, mjq, X)


def excite(
    robot: Robot | str | None = None,
    *,
    duration: float = 10.0,
    period: float | None = None,
    harmonics: int = 5,
    centre=(0.0, 0.0, -0.58),
    fade: float = 0.5,
    margin: float = 0.2,
    max_speed: float = 1.5,
    evaluations: int = 1500,
    seed: int = 0,
    samples: int = 400,
) -> Excitation:
    """Optimise an excitation (the module docstring) for ``robot`` (its nominal model).

    Parameters
    ----------
    duration : float
        Length of the motion [s] (10).
    period : float or None
        Period of the series [s]; None: duration / 2 (two periods, less the fades).
    harmonics : int
        Harmonics H per axis (5).
    centre : 3 floats
        Centre of the motion [m].
    margin : float
        Fraction of tau_max kept free (0.2: peak torques <= 0.8 tau_max).
    max_speed : float
        Largest plate speed [m/s] (1.5).
    evaluations : int
        Budget of objective evaluations of the optimiser.
    seed : int
        Seed of the optimiser (the result is deterministic for a seed).
    """
    rob = load_robot(robot)
    for name, v, lo in (("duration", duration, 4 * fade), ("fade", fade, 0.0), ("max_speed", max_speed, 0.0)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > lo):
            raise ConfigError(f"{name} = {v!r}: expected a number > {lo:g}")
    if not (isinstance(harmonics, int) and 1 <= harmonics <= 20):
        raise ConfigError(f"harmonics = {harmonics!r}: expected an integer from 1 to 20")
    if not (0 <= margin < 1):
        raise ConfigError(f"margin = {margin!r}: expected a fraction in [0, 1)")
    period = duration / 2 if period is None else float(period)
    if not (math.isfinite(period) and period > 0):
        raise ConfigError(f"period = {period!r}: expected a positive number of seconds")
    centre = tuple(float(c) for c in centre)
    q0, jq0 = batch_inverse_kinematics(rob, np.array([centre]))
    if not np.all(np.isfinite(q0)) or jq0.min() < MIN_JQ or not NominalWorkspace().contains(np.array(centre)):
        raise ConfigError(
            f"centre = {centre!r}: not inside the nominal workspace (radius 0.3 m about the base axis, "
            "z in [-0.63, -0.53] m) with every arm away from its singularity"
        )
    lab = rob if rob.gravity else rob.replace(gravity=STANDARD_GRAVITY)
    theta = nominal_parameters(lab)
    theta[4:] = np.maximum(theta[4:], 0.0)
    t = np.linspace(0.0, duration, samples)
    tau_lim = (1 - margin) * rob.tau_max
    cols = np.ones(theta.size, dtype=bool)
    H = harmonics
    scale = 0.05  # m: the coefficients' unit

    def f(x):
        coef = (x.reshape(3, H, 2)) * scale
        val, _ = _evaluate(rob, coef, centre, period, duration, fade, t, max_speed, tau_lim, theta, cols)
        return val

    x0 = np.zeros(3 * H * 2)
    x0[0] = x0[2 * H + 1] = x0[4 * H] = 0.5  # a small start inside the workspace
    used = 0
    try:
        from cmaes import CMA
    except ImportError:
        CMA = None
    if CMA is not None:
        opt = CMA(mean=x0, sigma=0.3, seed=seed)
        best, best_x = math.inf, x0
        while used < evaluations:
            sols = []
            for _ in range(opt.population_size):
                x = opt.ask()
                v = f(x)
                used += 1
                sols.append((x, v))
                if v < best:
                    best, best_x = v, x
            opt.tell(sols)
            if opt.should_stop():
                break
    else:
        from scipy.optimize import minimize

        res = minimize(f, x0, method="Powell", options={"maxfev": evaluations, "xtol": 1e-4})
        best_x, used = res.x, int(res.nfev)
    coef = best_x.reshape(3, H, 2) * scale
    val, info = _evaluate(rob, coef, centre, period, duration, fade, t, max_speed, tau_lim, theta, cols)
    if info is None or val > info[0] + 1e-9:
        raise ConfigError(
            "excite: no motion within the limits was found (torque, speed, workspace); lower the margin, "
            "raise max_speed or the number of evaluations"
        )
    cond, peak, speed, mjq, _ = info
    tt = np.round(np.arange(0.0, duration + 5e-4, 1e-3), 9)
    tt = tt[tt <= duration]
    X, _, _ = fourier_path(coef, centre, period, duration, fade, tt)
    return Excitation(coef, centre, period, duration, fade, tt, X, cond, peak, speed, mjq, used)
