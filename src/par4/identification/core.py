"""Identification of the model's parameters from logs of motor angles and torques.

The plate's three equations of the model with gravity and friction
(``docs/model.md``) are linear in the parameters:

    J_m^T tau = M_tot X'' + I_tot J_m^T q'' + W e_z + w_e J_m^T cos q
                + sum_i b_i J_m,i^T q_i' + sum_i c_i J_m,i^T sign(q_i')  =  Y(X, X', X'') theta

(T = 1/2 M_tot |X'|^2 + 1/2 I_tot |q'|^2, eq 7-15, and J_m X'' + J_m' X' = q'').
Projected on the plate, the internal forces a redundant robot's torques hold
(tau in the null space of J_m^T, eq 18) drop out.  theta is

    M_tot        translating mass, plate + payload + n m_f / 2 (eq 10) [kg]
    I_tot        inertia about each motor axis (eq 8) [kg m^2]
    gravity      the weight on the plate, W = g m_g [N]
    gravity_elbow  the elbows' weight moment, w_e = g m_e l_A [N m]
    viscous_i    viscous friction of motor i [N m s/rad]
    coulomb_i    Coulomb friction of motor i [N m]

The pipeline: the angles are low-passed by a zero-phase Butterworth filter
(scipy.signal.filtfilt, order 4, cut-off ``cutoff`` Hz, 20 by default); the
plate pose by forward kinematics of the filtered angles; X'', q', q'' by
central differences of the filtered signals; J_m at each sample.  Both sides
of the equation, J_m^T tau and the regressor's columns, then pass through the
same filter (it is linear, so the equation holds filtered; the torques'
Coulomb steps and sign(q') are smoothed alike; sign(q') is q' / 1e-3 below
1e-3 rad/s, where a differentiated encoder's rate carries no sign); the ends (2 / cutoff s each)
are dropped and the samples decimated to about 10 cutoff Hz.  A log sampled
faster than 100 cutoff Hz is first low-passed at 5 cutoff (zero phase) and
thinned to about 50 cutoff Hz, which changes the fit by far less than its
uncertainty and makes a 10 kHz log ten times cheaper.  The rows are
weighted per axis by the inverse of an ordinary fit's residual RMS; the base
(identifiable) parameters are found by QR with column pivoting of the
column-scaled regressor; the bounded weighted least squares
(scipy.optimize.lsq_linear) keeps every parameter >= 0.  The standard
deviations come from sigma^2 (Y^T W Y)^-1 with the residual variance, each
inflated by sqrt(f_s / (2 cutoff)): the filtered residuals of neighbouring
samples are correlated, so only about N 2 cutoff / f_s of them are independent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from par4.identification.log import Log, LogError, read_log
from par4.model.robot import Robot, load_robot

__all__ = [
    "Identification",
    "Prepared",
    "prepare",
    "regressor",
    "parameter_names",
    "nominal_parameters",
    "identify",
    "predict",
    "robot_from_parameters",
    "batch_forward_kinematics",
    "batch_jacobian",
    "DEFAULT_CUTOFF",
    "STANDARD_GRAVITY",
    "RANK_TOLERANCE",
]

#: Default cut-off of the zero-phase low-pass filter [Hz].
DEFAULT_CUTOFF = 20.0
#: g [m/s^2] an identified robot file gets when the nominal robot has none.
STANDARD_GRAVITY = 9.80665
#: A parameter whose pivot in the QR of the column-scaled regressor is below this fraction of the first is
#: not identifiable from the data (its column is, to that precision, a combination of the others).
RANK_TOLERANCE = 1e-4

#: Joint rate [rad/s] below which the Coulomb column's sign(q') is linear, q' / SIGN_BAND: a rate at the
#: level of the differentiated encoders' noise carries no sign.
SIGN_BAND = 1e-3
#: The RMS a column of the regressor must reach to count as excited, by parameter kind (in the column's
#: units: m/s^2 for M_tot, rad/(m s^2) for I_tot, rad/(m s) for viscous, 1/m for Coulomb).
EXCITED = {"M_tot": 1e-3, "I_tot": 1e-3, "viscous": 1e-4, "coulomb": 1e-3, "gravity": 0.0, "gravity_elbow": 0.0}

_UNITS = {"M_tot": "kg", "I_tot": "kg m^2", "gravity": "N", "gravity_elbow": "N m", "payload": "kg"}


def parameter_names(n: int) -> list[str]:
    """theta's names for an n-motor robot (the module docstring: their meaning)."""
    return (
        ["M_tot", "I_tot", "gravity", "gravity_elbow"]
        + [f"viscous_{i + 1}" for i in range(n)]
        + [f"coulomb_{i + 1}" for i in range(n)]
    )


def _kind(name: str) -> str:
    """viscous_2 -> viscous; other names are their own kind."""
    head, _, tail = name.rpartition("_")
    return head if tail.isdigit() else name


def unit(name: str) -> str:
    """The unit of a parameter."""
    if name.startswith("viscous"):
        return "N m s/rad"
    if name.startswith("coulomb"):
        return "N m"
    return _UNITS[name]


def nominal_parameters(robot: Robot) -> np.ndarray:
    """theta of a robot description (its gravity, gravity masses and friction)."""
    m_g, m_e = robot.gravity_masses
    return np.concatenate(
        [
            [robot.M_tot, robot.I_tot, robot.gravity * m_g, robot.gravity * m_e * robot.l_A],
            robot.per_motor("viscous"),
            robot.per_motor("coulomb"),
        ]
    )


def _elbows(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Elbow points P_B (N, n, 3) for joint angles q (N, n), eq (1)."""
    u = robot.u
    c, s = np.cos(q), np.sin(q)
    return robot.P_A[None] + robot.l_A * (c[..., None] * u[None] + s[..., None] * np.array([0.0, 0.0, 1.0]))


def batch_forward_kinematics(robot: Robot, q: np.ndarray, max_residual: float = 0.05, where: str = "log") -> np.ndarray:
    """Plate positions (N, 3) for joint angles (N, n): Gauss-Newton on the n sphere equations, all samples at once.

    The same equations as :func:`par4.model.kinematics.forward_kinematics`
    (|X - c_i| = l_B, c_i = P_Bi - R_tp u_i), least squares for measured
    (inconsistent) angles.  LogError where a sample's spheres miss by more
    than ``max_residual`` [m].
    """
    centres = _elbows(robot, q) - robot.R_tp * robot.u[None]
    X = centres.mean(axis=1) - np.array([0.0, 0.0, 0.9 * robot.l_B])
    for _ in range(30):
        r = X[:, None, :] - centres
        f = 0.5 * (np.einsum("kij,kij->ki", r, r) - robot.l_B**2) / robot.l_B
        Jf = r / robot.l_B
        step = np.linalg.solve(np.einsum("kia,kib->kab", Jf, Jf), np.einsum("kia,ki->ka", Jf, f)[..., None])[..., 0]
        X = X - step
        if np.abs(step).max() < 1e-14:
            break
    r = X[:, None, :] - centres
    res = np.abs(np.sqrt(np.einsum("kij,kij->ki", r, r)) - robot.l_B).max(axis=1)
    if not np.all(res <= max_residual):
        k = int(np.argmax(~(res <= max_residual)))
        raise LogError(
            f"{where}: the angles at sample {k + 1} close no plate pose (the spheres miss by {res[k]:.3g} m); "
            "expected angles of this robot (the --robot of the log)"
        )
    return X


def batch_jacobian(robot: Robot, X: np.ndarray, q: np.ndarray) -> np.ndarray:
    """J_m (N, n, 3) at plate positions X (N, 3) and joint angles q (N, n): row i = s_i / (s_i . b_i), eq (5)."""
    u = robot.u[None]
    c, s = np.cos(q)[..., None], np.sin(q)[..., None]
    ez = np.array([0.0, 0.0, 1.0])
    ell = robot.l_A * (c * u + s * ez)
    b = robot.l_A * (-s * u + c * ez)
    sv = X[:, None, :] + (robot.R_tp - robot.R_b) * u - ell
    D = np.einsum("kij,kij->ki", sv, b)
    return sv / D[..., None]


@dataclass(frozen=True)
class Prepared:
    """A log made ready for the fit: the decimated samples, their regressor and left-hand side."""

    t: np.ndarray  # (N,)
    X: np.ndarray  # (N, 3)
    q: np.ndarray  # (N, n)
    qd: np.ndarray  # (N, n)
    J: np.ndarray  # (N, n, 3)
    Y: np.ndarray  # (N, 3, p)
    y: np.ndarray  # (N, 3): J_m^T tau
    tau: np.ndarray  # (N, n), filtered
    fs: float  # sampling rate of the decimated samples [Hz]
    source: str


def regressor(robot: Robot, X, Xdd, q, qd, qdd, J) -> np.ndarray:
    """Y (N, 3, p) of the module docstring's equation, at N samples."""
    N, n = q.shape
    Jt = np.transpose(J, (0, 2, 1))  # (N, 3, n)
    cols = [
        Xdd,
        np.einsum("kan,kn->ka", Jt, qdd),
        np.tile([0.0, 0.0, 1.0], (N, 1)),
        np.einsum("kan,kn->ka", Jt, np.cos(q)),
    ]
    Y = np.empty((N, 3, 4 + 2 * n))
    for j, col in enumerate(cols):
        Y[:, :, j] = col
    Y[:, :, 4 : 4 + n] = Jt * qd[:, None, :]
    Y[:, :, 4 + n :] = Jt * np.clip(qd / SIGN_BAND, -1.0, 1.0)[:, None, :]
    return Y


def prepare(robot: Robot, log: Log, cutoff: float = DEFAULT_CUTOFF, decimate: int | None = None) -> Prepared:
    """Filter, differentiate, decimate a log and build its regressor (the module docstring's pipeline)."""
    from scipy.signal import butter, filtfilt

    fs = 1.0 / log.dt
    if not (isinstance(cutoff, (int, float)) and math.isfinite(cutoff) and 0 < cutoff < 0.45 * fs):
        raise LogError(
            f"cutoff = {cutoff!r} Hz: expected a frequency between 0 and 0.45 times the log's sampling rate "
            f"({0.45 * fs:.6g} Hz for {log.source!r})"
        )
    if decimate is None:
        decimate = max(1, int(fs // (10 * cutoff)))
    trim = int(math.ceil(2.0 / cutoff * fs))
    if log.t.size - 2 * trim < 50 * decimate:
        raise LogError(
            f"log {log.source!r}: {log.t.size} samples ({log.t[-1] - log.t[0]:.6g} s) are too few for a "
            f"{cutoff:g} Hz filter: it drops {2.0 / cutoff:.3g} s at each end and needs 50 samples after decimation"
        )
    qraw, tauraw, h = log.q, log.tau, log.dt
    pre = int(fs // (50 * cutoff))
    if pre >= 2:  # a fast log: anti-aliased (5 cutoff, zero phase) and thinned to about 50 cutoff first
        b0, a0 = butter(4, 5 * cutoff / (0.5 * fs))
        qraw = filtfilt(b0, a0, qraw, axis=0)[::pre]
        tauraw = filtfilt(b0, a0, tauraw, axis=0)[::pre]
        fs, h, trim = fs / pre, h * pre, int(math.ceil(trim / pre))
        decimate = max(1, decimate // pre)
        tgrid = log.t[::pre]
    else:
        tgrid = log.t
    b, a = butter(4, cutoff / (0.5 * fs))
    qf = filtfilt(b, a, qraw, axis=0)
    X = batch_forward_kinematics(robot, qf, where=f"log {log.source!r}")
    qd = np.gradient(qf, h, axis=0)
    qdd = np.gradient(qd, h, axis=0)
    Xdd = np.gradient(np.gradient(X, h, axis=0), h, axis=0)
    J = batch_jacobian(robot, X, qf)
    # both sides through the same filter (linear, so filt(Y) theta = filt(Y theta)): the torques' Coulomb
    # steps and the regressor's sign(q') are smoothed alike
    Y = filtfilt(b, a, regressor(robot, X, Xdd, qf, qd, qdd, J), axis=0)
    y = filtfilt(b, a, np.einsum("kna,kn->ka", J, tauraw), axis=0)
    tf = filtfilt(b, a, tauraw, axis=0)
    keep = slice(trim, tgrid.size - trim, decimate)
    X, qs, qd, J, Y, y, tf = X[keep], qf[keep], qd[keep], J[keep], Y[keep], y[keep], tf[keep]
    return Prepared(tgrid[keep], X, qs, qd, J, Y, y, tf, fs / decimate, log.source)


@dataclass
class Identification:
    """The identified parameters and how well the data determined them."""

    names: list[str]
    value: np.ndarray
    std: np.ndarray
    nominal: np.ndarray
    fixed: list[str]
    condition_number: float
    residual_rms: np.ndarray  # (3,) per plate axis [N]
    weights: np.ndarray  # (3,) the rows' weights per axis
    robot: Robot  # the identified robot description
    nominal_robot: Robot
    options: dict[str, Any]
    data: list[Prepared] = field(default_factory=list, repr=False)
    validation: dict[str, Any] | None = None

    def parameters(self) -> dict[str, dict[str, float]]:
        """{name: {value, std, relative, nominal, unit}} including the derived ``payload`` (M_tot - nominal)."""
        out: dict[str, dict[str, Any]] = {}
        for k, name in enumerate(self.names):
            v, s = float(self.value[k]), float(self.std[k])
            out[name] = {
                "value": v,
                "std": s,
                "relative": s / abs(v) if v else math.inf,
                "nominal": float(self.nominal[k]),
                "unit": unit(name),
                "fixed": name in self.fixed,
            }
        m = out["M_tot"]
        out["payload"] = {
            "value": m["value"] - m["nominal"],
            "std": m["std"],
            "relative": m["std"] / abs(m["value"] - m["nominal"]) if m["value"] != m["nominal"] else math.inf,
            "nominal": 0.0,
            "unit": "kg",
            "fixed": m["fixed"],
        }
        return out

    def summary(self) -> dict[str, Any]:
        """identification.json's content."""
        d: dict[str, Any] = {
            "parameters": self.parameters(),
            "condition_number": self.condition_number,
            "residual_rms": {a: float(v) for a, v in zip("xyz", self.residual_rms)},
            "options": self.options,
            "robot": self.robot.to_dict(),
            "nominal_robot": self.nominal_robot.to_dict(),
            "logs": [p.source for p in self.data],
            "samples": int(sum(p.t.size for p in self.data)),
        }
        if self.validation is not None:
            d["validation"] = self.validation
        return d


def predict(theta: np.ndarray, data: Prepared) -> np.ndarray:
    """The model's plate force Y theta (N, 3) on a prepared log [N]."""
    return np.einsum("kap,p->ka", data.Y, theta)


def prediction_errors(theta: np.ndarray, data: Prepared) -> dict[str, Any]:
    """RMS of measured minus predicted: plate force per axis [N], and motor torque in J_m's range [N m].

    The torque error compares the parts of the measured and predicted torques
    that move the plate (the minimum-norm torques of each plate force, eq 18);
    the internal torque a redundant robot may add is invisible to the model.
    """
    F = predict(theta, data)
    err = data.y - F
    G = np.einsum("kna,knb->kab", data.J, data.J)
    tau_err = np.einsum("kna,ka->kn", data.J, np.linalg.solve(G, err[..., None])[..., 0])
    return {
        "force_rms": {a: float(v) for a, v in zip("xyz", np.sqrt((err**2).mean(axis=0)))},
        "force_rms_total": float(np.sqrt((err**2).sum(axis=1).mean())),
        "torque_rms": float(np.sqrt((tau_err**2).mean())),
    }


def robot_from_parameters(nominal: Robot, names: list[str], theta: np.ndarray, gravity: float | None = None) -> Robot:
    """A robot description with the identified parameters; geometry, I_act and m_f from the nominal one.

    M_tot goes into m_tp (m_tp = M_tot - n m_f / 2), I_tot into I_arm
    (I_arm = I_tot - I_act - m_f l_A^2 / 2; I_act is lowered when that is
    negative), the weights into m_g = W / g and m_e = w_e / (g l_A) with g the
    nominal robot's gravity, else ``gravity``, else standard gravity.
    """
    p = dict(zip(names, theta))
    n = nominal.n
    m_tp = p["M_tot"] - n * nominal.m_f / 2
    if not m_tp > 0:
        raise LogError(
            f"identified M_tot = {p['M_tot']:.6g} kg is not above the forearms' lumped n m_f / 2 = "
            f"{n * nominal.m_f / 2:.6g} kg of the nominal robot: no plate mass m_tp > 0 gives it"
        )
    share = nominal.m_f * nominal.l_A**2 / 2
    I_act = min(nominal.I_act, max(p["I_tot"] - share, 0.0))
    I_arm = max(p["I_tot"] - share - I_act, 0.0)
    g = nominal.gravity or gravity or STANDARD_GRAVITY
    return nominal.replace(
        m_tp=float(m_tp),
        I_act=float(I_act),
        I_arm=float(I_arm),
        gravity=float(g),
        m_g=float(p["gravity"] / g),
        m_e=float(p["gravity_elbow"] / (g * nominal.l_A)),
        viscous=tuple(float(p[f"viscous_{i + 1}"]) for i in range(n)),
        coulomb=tuple(float(p[f"coulomb_{i + 1}"]) for i in range(n)),
    )


def identify(
    logs,
    robot: Robot | str | None = None,
    *,
    cutoff: float = DEFAULT_CUTOFF,
    decimate: int | None = None,
    fix: tuple[str, ...] | list[str] = (),
    gravity: float | None = None,
    validate=None,
) -> Identification:
    """Identify theta (the module docstring) from one or more logs of a robot whose geometry is ``robot``'s.

    Parameters
    ----------
    logs : path or Log, or a list of them
        The logs (:mod:`par4.identification.log`: ``par4 simulate --out``'s series or a CSV/Parquet file).
    robot : Robot, name or TOML file
        The nominal robot: its geometry (known), and its parameters as the
        nominal model the identified one is compared with.
    cutoff : float
        Cut-off of the zero-phase Butterworth low-pass [Hz] (20).
    decimate : int or None
        Keep every k-th filtered sample; None: down to about 10 cutoff Hz.
    fix : names
        Parameters held at the nominal robot's values (e.g. those a log cannot excite).
    gravity : float or None
        g for the identified robot file when the nominal robot has none (standard gravity).
    validate : path, Log or list, optional
        Held-out logs: their prediction errors, identified against nominal, go into ``validation``.

    Raises
    ------
    LogError
        For a bad log (:func:`par4.identification.log.read_log`), or a
        parameter the logs do not excite (named; ``fix`` holds it instead).
    """
    from scipy.linalg import qr
    from scipy.optimize import lsq_linear

    nominal = load_robot(robot)
    n = nominal.n
    names = parameter_names(n)
    p = len(names)
    bad_fix = [f for f in fix if f not in names]
    if bad_fix:
        raise LogError(f"fix = {bad_fix!r}: unknown parameter(s); the parameters are {', '.join(names)}")
    loglist = logs if isinstance(logs, (list, tuple)) else [logs]
    if not loglist:
        raise LogError("identify: no log given")
    data = [prepare(nominal, lg if isinstance(lg, Log) else read_log(lg, n), cutoff, decimate) for lg in loglist]
    Y = np.concatenate([d.Y for d in data])  # (N, 3, p)
    y = np.concatenate([d.y for d in data])  # (N, 3)
    theta0 = nominal_parameters(nominal)
    free = np.array([nm not in fix for nm in names])
    # the fixed parameters' part moves to the left-hand side
    yf = y - np.einsum("kap,p->ka", Y[:, :, ~free], theta0[~free])
    Yf = Y[:, :, free]
    fnames = [nm for nm, f in zip(names, free) if f]
    A = Yf.reshape(-1, Yf.shape[2])
    bvec = yf.reshape(-1)
    norms = np.linalg.norm(A, axis=0)
    rms = norms / math.sqrt(A.shape[0] / 3)
    dead = [nm for nm, v in zip(fnames, rms) if not v > max(EXCITED[_kind(nm)], 1e-300)]
    if dead:
        raise LogError(_unexcited(dead, data))
    # first pass: ordinary least squares, to weigh the axes by their residuals
    x0 = np.linalg.lstsq(A / norms, bvec, rcond=None)[0] / norms
    r0 = (bvec - A @ x0).reshape(-1, 3)
    sig = np.sqrt((r0**2).mean(axis=0))
    w = 1.0 / np.maximum(sig, 1e-12 * max(sig.max(), 1e-300))
    Aw = (Yf * w[None, :, None]).reshape(-1, Yf.shape[2])
    bw = (yf * w[None, :]).reshape(-1)
    nw = np.linalg.norm(Aw, axis=0)
    As = Aw / nw
    _, R, piv = qr(As, mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    rank = int(np.sum(d > RANK_TOLERANCE * d[0]))
    if rank < len(fnames):
        raise LogError(_unexcited([fnames[j] for j in piv[rank:]], data))
    sv = np.linalg.svd(As, compute_uv=False)
    cond = float(sv[0] / sv[-1])
    sol = lsq_linear(As, bw, bounds=(0.0, np.inf), method="bvls", tol=1e-12)
    xs = sol.x
    theta_free = xs / nw
    resid = bw - As @ xs
    m_rows, k = As.shape
    fs = data[0].fs
    inflation = max(1.0, fs / (2 * cutoff))
    s2 = float(resid @ resid) / max(m_rows - k, 1) * inflation
    cov = s2 * np.linalg.inv(As.T @ As) / np.outer(nw, nw)
    std_free = np.sqrt(np.clip(np.diag(cov), 0, None))
    theta = theta0.copy()
    theta[free] = theta_free
    std = np.zeros(p)
    std[free] = std_free
    res_axes = (yf - np.einsum("kap,p->ka", Yf, theta_free)).reshape(-1, 3)
    ident = robot_from_parameters(nominal, names, theta, gravity)
    out = Identification(
        names=names,
        value=theta,
        std=std,
        nominal=theta0,
        fixed=list(fix),
        condition_number=cond,
        residual_rms=np.sqrt((res_axes**2).mean(axis=0)),
        weights=w,
        robot=ident,
        nominal_robot=nominal,
        options={"cutoff": float(cutoff), "decimate": decimate, "fs": fs, "fix": list(fix), "filter": "butterworth-4"},
        data=data,
    )
    if validate is not None:
        out.validation = validation(out, validate, cutoff, decimate)
    return out


def validation(ident: Identification, logs, cutoff: float = DEFAULT_CUTOFF, decimate: int | None = None) -> dict:
    """Prediction errors on held-out logs: the identified model against the nominal one, and their ratio."""
    loglist = logs if isinstance(logs, (list, tuple)) else [logs]
    rows = []
    for lg in loglist:
        d = prepare(
            ident.nominal_robot, lg if isinstance(lg, Log) else read_log(lg, ident.nominal_robot.n), cutoff, decimate
        )
        e_id = prediction_errors(ident.value, d)
        e_nom = prediction_errors(ident.nominal, d)
        rows.append(
            {
                "log": d.source,
                "identified": e_id,
                "nominal": e_nom,
                "torque_ratio": e_nom["torque_rms"] / e_id["torque_rms"] if e_id["torque_rms"] else math.inf,
                "_data": d,
            }
        )
    return {"logs": rows}


def _unexcited(names: list[str], data: list[Prepared]) -> str:
    return (
        f"the log(s) {', '.join(repr(d.source) for d in data)} do not excite {', '.join(names)}: their regressor "
        "column(s) are zero or a combination of the others; record a richer motion (par4 excite), or hold them at "
        "the nominal robot's values (fix / --fix NAME)"
    )
