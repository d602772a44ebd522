"""The compiled engine: the whole closed loop of one run in one numba kernel.

It runs exactly the loop of :mod:`par4.simulation.loop` (same model, controllers,
distribution, saturation, RK4, stop rules and recording), written as scalar
loops over preallocated buffers so that a step allocates nothing.  The NumPy
engine stays the reference it is tested against (``tests/test_engine.py``).

The reference trajectory is tabulated before the loop, with the trajectory's
own vectorised ``evaluate`` at every sample and RK4 half step (2N + 1 points).
This costs a few hundred microseconds for a 10,000-step run (a few percent of
the run), gives the kernel the very reference values the NumPy engine sees,
and lets any trajectory object, user-defined ones included, run compiled.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from par4.control import CONTROLLERS, SATURATION_MODES
from par4.model.kinematics import SINGULAR_JQ
from par4.simulation.results import Metrics, SimulationResult
from par4.simulation.scenario import Scenario

__all__ = ["simulate_compiled", "controller_code", "pack_gains", "reference_table", "run_kernel", "STATUS_CODES"]

#: Kernel status codes.
STATUS_CODES = {0: "completed", 1: "diverged", 2: "left_workspace", 3: "singular"}
_NONFINITE = -2  # "arm" code of a non-finite state (a speed stop uses -1)

_CTRL_IDS = {name: i for i, name in enumerate(CONTROLLERS)}  # apd anpd nanpd napd ctc
_SAT_IDS = {m: i for i, m in enumerate(SATURATION_MODES)}  # clip scale none


def controller_code(controller) -> int:
    """The kernel's integer code of a registered controller."""
    return _CTRL_IDS[controller.name]


def pack_gains(controller) -> np.ndarray:
    """(6, 3) array: kp, kd, alpha1, alpha2, delta1, delta2 (ones where unused)."""
    g = controller.gains
    out = np.ones((6, 3))
    out[0], out[1] = g.kp, g.kd
    if controller.nonlinear:
        out[2], out[3], out[4], out[5] = g.alpha1, g.alpha2, g.delta1, g.delta2
    return out


def geometry(robot) -> np.ndarray:
    """(4, 6) per arm: u_i (3) and P_Ai (3)."""
    g = np.zeros((4, 6))
    g[:, :3] = robot.u
    g[:, 3:] = robot.P_A
    return g


def reference_table(trajectory, dt: float, n: int) -> np.ndarray:
    """(2n + 3, 9): X, V, A at t = k dt (row 2k) and k dt + dt/2 (row 2k + 1)."""
    k = np.arange(n + 2, dtype=float)
    t = np.empty(2 * n + 3)
    t[0::2] = k * dt
    t[1::2] = k[:-1] * dt + dt / 2
    X, V, A = trajectory.evaluate(t)
    return np.ascontiguousarray(np.hstack([X, V, A]))


# ---- scalar physics -------------------------------------------------------


@njit(cache=True, inline="always")
def _fal(x, alpha, delta):
    ax = abs(x)
    if ax > delta:
        return ax**alpha * (1.0 if x > 0 else -1.0)
    if delta > 0:
        return x * delta ** (alpha - 1.0)
    return 0.0


@njit(cache=True, inline="always")
def _fal_integral(x, alpha, delta):
    ax = abs(x)
    if ax > delta:
        d1 = delta ** (alpha + 1.0) if delta > 0 else 0.0
        return 0.5 * d1 + (ax ** (alpha + 1.0) - d1) / (alpha + 1.0)
    if delta > 0:
        return 0.5 * ax * ax * delta ** (alpha - 1.0)
    return 0.0


@njit(cache=True, inline="always")
def _model(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, X, V, q, qd, J, Jd, M, C, jqn, info):
    """q, q', J_m, J_m', M, C at (X, V).  Returns 0 or a status code (info: arm, value).

    Inlined at numba's IR level (as are the 3x3 solve and the acceleration):
    called as a function, its 17 array arguments cost about 0.1 us a call,
    a quarter of a step.
    """
    for i in range(3):
        if not (math.isfinite(X[i]) and math.isfinite(V[i])):
            info[0] = _NONFINITE
            info[1] = 0.0
            return 1
    for i in range(4):
        ux, uy, uz = geo[i, 0], geo[i, 1], geo[i, 2]
        dx = X[0] + (R_tp - R_b) * ux
        dy = X[1] + (R_tp - R_b) * uy
        dz = X[2] + (R_tp - R_b) * uz
        a = dx * ux + dy * uy + dz * uz
        c = dz
        K = (dx * dx + dy * dy + dz * dz + l_A * l_A - l_B * l_B) / (2.0 * l_A)
        rho = math.hypot(a, c)
        ratio = K / rho
        if not (abs(ratio) <= 1.0):
            info[0] = i + 1
            info[1] = ratio
            return 2
        qi = math.atan2(c, a) + math.acos(ratio)
        q[i] = qi
        cq, sq = math.cos(qi), math.sin(qi)
        # s = P_C - P_B, b = dP_B/dq, ell = P_B - P_A
        ex, ey, ez = l_A * cq * ux, l_A * cq * uy, l_A * sq
        sx = X[0] + R_tp * ux - (geo[i, 3] + ex)
        sy = X[1] + R_tp * uy - (geo[i, 4] + ey)
        sz = X[2] + R_tp * uz - (geo[i, 5] + ez)
        bx, by, bz = -l_A * sq * ux, -l_A * sq * uy, l_A * cq
        D = sx * bx + sy * by + sz * bz
        jqn[i] = abs(D) / (l_A * l_B)
        J[i, 0], J[i, 1], J[i, 2] = sx / D, sy / D, sz / D
        qdi = (sx * V[0] + sy * V[1] + sz * V[2]) / D
        qd[i] = qdi
        sdx, sdy, sdz = V[0] - bx * qdi, V[1] - by * qdi, V[2] - bz * qdi
        Dd = sdx * bx + sdy * by + sdz * bz - (sx * ex + sy * ey + sz * ez) * qdi
        f = Dd / (D * D)
        Jd[i, 0], Jd[i, 1], Jd[i, 2] = sdx / D - sx * f, sdy / D - sy * f, sdz / D - sz * f
    worst = 0
    for i in range(1, 4):
        if jqn[i] < jqn[worst]:
            worst = i
    if jqn[worst] < SINGULAR_JQ:
        info[0] = worst + 1
        info[1] = jqn[worst]
        return 3
    for r in range(3):
        for col in range(3):
            m = 0.0
            cc = 0.0
            for i in range(4):
                m += J[i, r] * J[i, col]
                cc += J[i, r] * Jd[i, col]
            M[r, col] = I_tot * m + (M_tot if r == col else 0.0)
            C[r, col] = I_tot * cc
    return 0


@njit(cache=True)
def _checked_model(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, max_speed, X, V, q, qd, J, Jd, M, C, jqn, sinfo):
    """:func:`_model` plus the speed limit: 0 or a status code (sinfo: arm or -1, value)."""
    code = _model(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, X, V, q, qd, J, Jd, M, C, jqn, sinfo)
    if code == 0:
        sp = math.sqrt(V[0] * V[0] + V[1] * V[1] + V[2] * V[2])
        if sp > max_speed:
            sinfo[0] = -1.0
            sinfo[1] = sp
            return 1
    return code


@njit(cache=True, inline="always")
def _solve3(A, b, out):
    """out = A^-1 b for a 3x3 matrix (cofactors; A is SPD here)."""
    a00, a01, a02 = A[0, 0], A[0, 1], A[0, 2]
    a10, a11, a12 = A[1, 0], A[1, 1], A[1, 2]
    a20, a21, a22 = A[2, 0], A[2, 1], A[2, 2]
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    c10 = a02 * a21 - a01 * a22
    c11 = a00 * a22 - a02 * a20
    c12 = a01 * a20 - a00 * a21
    c20 = a01 * a12 - a02 * a11
    c21 = a02 * a10 - a00 * a12
    c22 = a00 * a11 - a01 * a10
    b0, b1, b2 = b[0], b[1], b[2]
    out[0] = (c00 * b0 + c10 * b1 + c20 * b2) / det
    out[1] = (c01 * b0 + c11 * b1 + c21 * b2) / det
    out[2] = (c02 * b0 + c12 * b1 + c22 * b2) / det


@njit(cache=True)
def _command(ctrl, gains, sat, tau_max, X, V, ref, row, J, M, C, F, tmp, G, tau_cmd, tau):
    """Controller force, tau = J (J^T J)^-1 F (eq 18), saturation."""
    for i in range(3):
        e = ref[row, i] - X[i]
        ed = ref[row, 3 + i] - V[i]
        kp, kd = gains[0, i], gains[1, i]
        if ctrl == 1 or ctrl == 2:  # anpd, nanpd: k_p fal(e) + k_d fal(e')
            tmp[i] = kp * _fal(e, gains[2, i], gains[4, i]) + kd * _fal(ed, gains[3, i], gains[5, i])
        elif ctrl == 4:  # ctc: X_d'' + K_d e' + K_p e (multiplied by M below)
            tmp[i] = ref[row, 6 + i] + kd * ed + kp * e
        else:  # apd, napd
            tmp[i] = kp * e + kd * ed
    for r in range(3):
        f = 0.0
        if ctrl == 0 or ctrl == 1:  # augmented: + M X_d'' + C X_d'
            for c in range(3):
                f += M[r, c] * ref[row, 6 + c] + C[r, c] * ref[row, 3 + c]
            F[r] = tmp[r] + f
        elif ctrl == 4:
            for c in range(3):
                f += M[r, c] * tmp[c] + C[r, c] * V[c]
            F[r] = f
        else:
            F[r] = tmp[r]
    # G = J^T J, then y = G^-1 F, tau = J y
    for r in range(3):
        for c in range(3):
            g = 0.0
            for i in range(4):
                g += J[i, r] * J[i, c]
            G[r, c] = g
    _solve3(G, F, tmp)
    peak = 0.0
    for i in range(4):
        t_i = J[i, 0] * tmp[0] + J[i, 1] * tmp[1] + J[i, 2] * tmp[2]
        tau_cmd[i] = t_i
        if abs(t_i) > peak:
            peak = abs(t_i)
    for i in range(4):
        if sat == 0:
            tau[i] = min(max(tau_cmd[i], -tau_max), tau_max)
        elif sat == 1 and peak > tau_max:
            tau[i] = tau_cmd[i] * (tau_max / peak)
        else:
            tau[i] = tau_cmd[i]


@njit(cache=True, inline="always")
def _accel(J, M, C, V, tau, rhs, out):
    for r in range(3):
        rhs[r] = (J[0, r] * tau[0] + J[1, r] * tau[1] + J[2, r] * tau[2] + J[3, r] * tau[3]) - (
            C[r, 0] * V[0] + C[r, 1] * V[1] + C[r, 2] * V[2]
        )
    _solve3(M, rhs, out)


@njit(cache=True)
def _lyapunov(ctrl, gains, I_tot, X, V, acc, ref, row, M, J, Jd):
    """V = 1/2 e'^T M e' + potential(e) (eq 39) and V' = e'^T M e'' + 1/2 e'^T M' e' + e'^T K_p(e) e."""
    lyap = 0.0
    lyapd = 0.0
    for r in range(3):
        er = ref[row, 3 + r] - V[r]
        mr = 0.0
        mdr = 0.0
        for c in range(3):
            ec = ref[row, 3 + c] - V[c]
            mr += M[r, c] * ec
            # M' = I_tot (Jd^T J + J^T Jd)
            s = 0.0
            for i in range(4):
                s += Jd[i, r] * J[i, c] + J[i, r] * Jd[i, c]
            mdr += I_tot * s * ec
        lyap += 0.5 * er * mr
        lyapd += (ref[row, 6 + r] - acc[r]) * mr + 0.5 * er * mdr
        e = ref[row, r] - X[r]
        if ctrl == 1 or ctrl == 2:
            lyap += gains[0, r] * _fal_integral(e, gains[2, r], gains[4, r])
            lyapd += gains[0, r] * _fal(e, gains[2, r], gains[4, r]) * er
        else:
            lyap += 0.5 * gains[0, r] * e * e
            lyapd += gains[0, r] * e * er
    return lyap, lyapd


@njit(cache=True)
def _scratch():
    """Work buffers of one model evaluation: q, q', J, J', M, C, G, |J_q| normalised, F, tmp."""
    return (np.empty(4), np.empty(4), np.empty((4, 3)), np.empty((4, 3)), np.empty((3, 3)), np.empty((3, 3)),
            np.empty((3, 3)), np.empty(4), np.empty(3), np.empty(3))


@njit(cache=True)
def control_sample(geo, consts, ctrl, gains, sat, X, V, ref, row, tau_cmd, tau, info):
    """One controller sample at a measured state (for external plants): 0 or a status code."""
    q, qd, J, Jd, M, C, G, jqn, F, tmp = _scratch()
    code = _model(geo, consts[0], consts[1], consts[2], consts[3], consts[4], consts[5], X, V, q, qd, J, Jd, M, C,
                  jqn, info)
    if code != 0:
        return code
    _command(ctrl, gains, sat, consts[6], X, V, ref, row, J, M, C, F, tmp, G, tau_cmd, tau)
    return 0


@njit(cache=True)
def lyapunov_sample(geo, consts, ctrl, gains, X, V, A, ref, row, out):
    """V(t) and V'(t) of the simplified model at a plant state with acceleration A: out = (V, V')."""
    q, qd, J, Jd, M, C, _, jqn, _, _ = _scratch()
    info = np.zeros(2)
    code = _model(geo, consts[0], consts[1], consts[2], consts[3], consts[4], consts[5], X, V, q, qd, J, Jd, M, C,
                  jqn, info)
    if code != 0:
        return code
    out[0], out[1] = _lyapunov(ctrl, gains, consts[4], X, V, A, ref, row, M, J, Jd)
    return 0


@njit(cache=True)
def run_kernel(
    geo, consts, ctrl, gains, sat, dt, n, hold, X0, V0, ref,
    o_t, o_X, o_V, o_A, o_tc, o_tau, o_q, o_qd, o_lyap, o_lyapd, metrics, info,
):
    """The closed loop of one run.  Returns (samples recorded, status code).

    consts = (R_tp, R_b, l_A, l_B, I_tot, M_tot, tau_max, max_speed).
    metrics (accumulated in the loop): sum e^2 (3), IAE (3), ISE (3),
    max |e| (3), peak |tau| (4), sum tau^2 (4), saturated samples (1).
    info (on a stop): time, X (3), arm, value.
    """
    R_tp, R_b, l_A, l_B, I_tot, M_tot, tau_max, max_speed = (
        consts[0], consts[1], consts[2], consts[3], consts[4], consts[5], consts[6], consts[7],
    )
    q, qd, J, Jd, M, C, G, jqn, F, tmp = _scratch()
    rhs = np.empty(3)
    acc = np.empty(3)
    tau_cmd = np.zeros(4)
    tau = np.zeros(4)
    X = X0.copy()
    V = V0.copy()
    Xs = np.empty(3)
    Vs = np.empty(3)
    kx = np.empty((4, 3))
    kv = np.empty((4, 3))
    sinfo = np.zeros(2)
    for i in range(metrics.size):
        metrics[i] = 0.0
    prev_abs = np.zeros(3)
    prev_sq = np.zeros(3)
    k = 0
    while True:
        t = k * dt
        # model at the sample, controller (on a control sample), record
        code = _checked_model(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, max_speed, X, V, q, qd, J, Jd, M, C, jqn, sinfo)
        if code != 0:
            info[0] = t
            info[1], info[2], info[3] = X[0], X[1], X[2]
            info[4], info[5] = sinfo[0], sinfo[1]
            return k, code
        row = 2 * k
        if hold == 0 or k % hold == 0:
            _command(ctrl, gains, sat, tau_max, X, V, ref, row, J, M, C, F, tmp, G, tau_cmd, tau)
        _accel(J, M, C, V, tau, rhs, acc)
        # record
        o_t[k] = t
        for i in range(3):
            o_X[k, i] = X[i]
            o_V[k, i] = V[i]
            o_A[k, i] = acc[i]
        for i in range(4):
            o_tc[k, i] = tau_cmd[i]
            o_tau[k, i] = tau[i]
            o_q[k, i] = q[i]
            o_qd[k, i] = qd[i]
        lyap, lyapd = _lyapunov(ctrl, gains, I_tot, X, V, acc, ref, row, M, J, Jd)
        for r in range(3):
            e = ref[row, r] - X[r]
            # metrics
            ae = abs(e)
            metrics[r] += e * e
            if k > 0:
                metrics[3 + r] += 0.5 * (ae + prev_abs[r]) * dt
                metrics[6 + r] += 0.5 * (e * e + prev_sq[r]) * dt
            prev_abs[r] = ae
            prev_sq[r] = e * e
            if ae > metrics[9 + r]:
                metrics[9 + r] = ae
        o_lyap[k] = lyap
        o_lyapd[k] = lyapd
        satd = False
        for i in range(4):
            if abs(tau[i]) > metrics[12 + i]:
                metrics[12 + i] = abs(tau[i])
            metrics[16 + i] += tau[i] * tau[i]
            if abs(tau_cmd[i]) > tau_max * (1 + 1e-12):
                satd = True
        if satd:
            metrics[20] += 1.0
        if k == n:
            return k + 1, 0
        # RK4.  Stage 1 is the sample just recorded (X'' = acc under tau); stage s
        # at time t + c_s dt reads reference row 2k + {1, 1, 2}
        for i in range(3):
            kx[0, i] = V[i]
            kv[0, i] = acc[i]
        for s in range(1, 4):
            h = 0.5 * dt if s < 3 else dt
            for i in range(3):
                Xs[i] = X[i] + h * kx[s - 1, i]
                Vs[i] = V[i] + h * kv[s - 1, i]
            code = _checked_model(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, max_speed, Xs, Vs, q, qd, J, Jd, M, C,
                                  jqn, sinfo)
            if code != 0:
                info[0] = t + h
                info[1], info[2], info[3] = Xs[0], Xs[1], Xs[2]
                info[4], info[5] = sinfo[0], sinfo[1]
                return k + 1, code
            if hold == 0:
                srow = row + (1 if s < 3 else 2)
                _command(ctrl, gains, sat, tau_max, Xs, Vs, ref, srow, J, M, C, F, tmp, G, tau_cmd, tau)
            _accel(J, M, C, Vs, tau, rhs, acc)
            for i in range(3):
                kx[s, i] = Vs[i]
                kv[s, i] = acc[i]
        for i in range(3):
            X[i] = X[i] + dt / 6 * (kx[0, i] + 2 * kx[1, i] + 2 * kx[2, i] + kx[3, i])
            V[i] = V[i] + dt / 6 * (kv[0, i] + 2 * kv[1, i] + 2 * kv[2, i] + kv[3, i])
        k += 1


@njit(cache=True)
def first_unreachable(geo, consts, ref, n):
    """Index of the first grid sample (rows 0, 2, ..., 2n) some arm cannot reach, or -1."""
    R_tp, R_b, l_A, l_B = consts[0], consts[1], consts[2], consts[3]
    for k in range(n + 1):
        x, y, z = ref[2 * k, 0], ref[2 * k, 1], ref[2 * k, 2]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return k
        for i in range(4):
            ux, uy, uz = geo[i, 0], geo[i, 1], geo[i, 2]
            dx = x + (R_tp - R_b) * ux
            dy = y + (R_tp - R_b) * uy
            dz = z + (R_tp - R_b) * uz
            a = dx * ux + dy * uy + dz * uz
            K = (dx * dx + dy * dy + dz * dz + l_A * l_A - l_B * l_B) / (2.0 * l_A)
            rho = math.hypot(a, dz)
            if not (rho > 0 and abs(K) / rho < 1.0):
                return k
    return -1


def _stop_message(code: int, info: np.ndarray, max_speed: float) -> str:
    from par4.simulation.loop import stop_message

    t, X, arm, val = info[0], info[1:4], int(info[4]), info[5]
    status = STATUS_CODES[code]
    if code == 1 and arm == _NONFINITE:
        status = "nonfinite"
    return stop_message(status, t, X, arm=arm, value=val, max_speed=max_speed)


def run_arrays(scenario: Scenario):
    """Run the kernel for a scenario; returns (arrays dict, samples, code, info, metrics vector)."""
    from par4.model.kinematics import check_trajectory
    from par4.simulation.loop import check_start, initial_state

    s = scenario.settings
    robot = scenario.robot
    n = s.n_steps
    N = n + 1
    ref = reference_table(scenario.trajectory, s.dt, n)
    consts = np.array([robot.R_tp, robot.R_b, robot.l_A, robot.l_B, robot.I_tot, robot.M_tot,
                       robot.tau_max, s.max_speed])
    geo = geometry(robot)
    # the reference must stay reachable (checked compiled; the message from the NumPy check)
    bad = first_unreachable(geo, consts, ref, n)
    if bad >= 0:
        check_trajectory(robot, np.array([bad * s.dt]), ref[2 * bad : 2 * bad + 1, 0:3])
    check_start(scenario)
    X0, V0 = initial_state(scenario)
    # every row up to the last recorded sample is written by the kernel
    out = {
        "t": np.empty(N), "X": np.empty((N, 3)), "V": np.empty((N, 3)), "A": np.empty((N, 3)),
        "tau_cmd": np.empty((N, 4)), "tau": np.empty((N, 4)), "q": np.empty((N, 4)),
        "qd": np.empty((N, 4)), "lyapunov": np.empty(N), "lyapunov_rate": np.empty(N),
    }
    metrics = np.zeros(21)
    info = np.zeros(6)
    samples, code = run_kernel(
        geo, consts, controller_code(scenario.controller), pack_gains(scenario.controller),
        _SAT_IDS[s.saturation], s.dt, n, s.hold_steps, X0, V0, ref,
        out["t"], out["X"], out["V"], out["A"], out["tau_cmd"], out["tau"], out["q"], out["qd"],
        out["lyapunov"], out["lyapunov_rate"], metrics, info,
    )
    out = {k: v[:samples] for k, v in out.items()}
    out["X_ref"] = ref[0 : 2 * samples : 2, 0:3].copy()
    out["V_ref"] = ref[0 : 2 * samples : 2, 3:6].copy()
    out["A_ref"] = ref[0 : 2 * samples : 2, 6:9].copy()
    return out, int(samples), int(code), info, metrics


def kernel_metrics(metrics: np.ndarray, samples: int) -> Metrics:
    """The metrics the kernel accumulated, as :class:`~par4.simulation.results.Metrics`."""
    n = max(samples, 1)
    se = metrics[0:3]
    return Metrics(
        rmse=float(math.sqrt(se.sum() / n)),
        rmse_xz=float(math.sqrt((se[0] + se[2]) / n)),
        rmse_axis=tuple(float(math.sqrt(v / n)) for v in se),
        iae=tuple(float(v) for v in metrics[3:6]),
        ise=tuple(float(v) for v in metrics[6:9]),
        max_abs_error=tuple(float(v) for v in metrics[9:12]),
        peak_torque=float(metrics[12:16].max()),
        peak_torque_motor=tuple(float(v) for v in metrics[12:16]),
        rms_torque_motor=tuple(float(math.sqrt(v / n)) for v in metrics[16:20]),
        saturated_fraction=float(metrics[20] / n),
    )


def simulate_compiled(scenario: Scenario) -> SimulationResult:
    """Run a scenario (model plant, RK4) with the compiled kernel."""
    s = scenario.settings
    arrays, samples, code, info, _ = run_arrays(scenario)
    if code == 0:
        status, message = "completed", f"completed {s.n_steps} RK4 steps of {s.dt:g} s"
    else:
        status = STATUS_CODES[code]
        last = arrays["t"][-1] if samples else 0.0
        message = _stop_message(code, info, s.max_speed) + f"; kept {samples} samples up to t = {last:.6g} s"
    return SimulationResult(**arrays, status=status, message=message, config=scenario.to_dict())
