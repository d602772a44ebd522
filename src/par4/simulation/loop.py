"""The closed loop, written once, around any plant.

At each controller sample t_k (every ``hold`` integration steps): observe the
plant, evaluate the model terms at the true state (for the stop rules and
V(t)), measure, ask the controller's law for the plate force F at the
measured state, distribute it to the motors with tau = H^T F (eq 18),
saturate, delay (``delay`` samples), and hold the torque (zero-order hold)
while the plant advances.  Every sample records the state, the reference,
the torques, the joints, V(t) of eq (39) and its rate, and accumulates the
metrics.  With continuous control (``hold = 0``) the controller is evaluated
at every sample and, inside the model plant's RK4, at every stage.

The functions here are numba-compilable Python.  They call the controller's
law, the distribution and the plant through global names (``LAW``, ``POTENTIAL``, ``DISTRIBUTE``,
``PLANT_OBSERVE``, ...) that :mod:`par4.simulation.kernels` binds for each
controller and plant: compiled together for the simplified-model plant,
run by the interpreter around the MuJoCo plant (the laws still compiled),
or run entirely by the interpreter (``engine = "reference"``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import prange

from par4.compiling import scalar_law
from par4.control.saturation import saturate_torques
from par4.model.terms import LOADS_AT, add_load_force, checked_model_terms, joint_angle, load_torques_at

__all__ = [
    "command",
    "stateful_command",
    "first_nonfinite",
    "no_state_law",
    "no_state_update",
    "no_joint_update",
    "joint_reference",
    "stateless_placeholder",
    "STATE_NONFINITE",
    "lyapunov",
    "record",
    "accumulate_metrics",
    "error_metrics",
    "torque_metrics",
    "closed_loop",
    "loop_body",
    "work_buffers",
    "ensemble_loop",
    "nan_potential",
    "unmeasured_terms",
    "N_METRICS",
    "STOP_CODES",
    "LOOP_FUNCTIONS",
]

#: Length of the metrics vector the loop accumulates: sum e^2 (3), IAE (3),
#: ISE (3), max |e| (3), saturated samples (1), then per motor peak |tau| (n)
#: and sum tau^2 (n).
N_METRICS = 13
#: Status codes a loop returns (0 is "completed"); codes above 3 carry the plant's own message.
STOP_CODES = {
    0: "completed",
    1: "diverged",
    2: "left_workspace",
    3: "singular",
    4: "constraint_violated",
    5: "plant_error",
    6: "left_workspace",
    7: "diverged",
}
#: The stop code of a law whose state became non-finite (info: t, X (3), the entry, its value).
STATE_NONFINITE = 7

# Names bound per controller and plant by par4.simulation.kernels (placeholders here).
LAW: Any = None
POTENTIAL: Any = None
DISTRIBUTE: Any = None
PLANT_OBSERVE: Any = None
PLANT_JOINTS: Any = None
PLANT_MEASURE: Any = None
PLANT_ACCEL: Any = None
PLANT_CHECK: Any = None
PLANT_STEP: Any = None
PLANT_NEW: Any = None
PLANT_MEASURES = True  # PlantType.measures, bound per plant
MEASURED_TERMS: Any = None  # the model terms at a measured state: terms.checked_model_terms, or unmeasured_terms
# A law with a state (par4.control.Controller.update), bound per controller like LAW: STATEFUL is a constant,
# so numba drops the stateful branch of a stateless law's kernel before typing it (its code is unchanged).
STATEFUL = False
STATE_LAW: Any = None  # law(..., F, s)
UPDATE: Any = None  # update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s)
UPDATE_AFTER = True  # the update runs after the command (True) or before it (False)
# A law on the motor angles (Controller.output = "torque"): law(t, q, q', q_d, q_d', g, tau, s) writes the motor
# torques, the distribution skipped; update(t, h, q, q', q_d, q_d', g, tau_cmd, tau, s).  The reference angles
# and rates are columns 9.. of the reference table (loop.joint_reference).
TORQUE_LAW = False


def command(consts, g, sat, t, X, V, ref, row, J, M, C, G, y, F, tau_cmd, tau):
    """Controller law at (t, X, V) with the model terms (J, M, C) there, the distribution, saturation.

    ``DISTRIBUTE`` is the distribution strategy (:mod:`par4.control.distribution`,
    eq 18 by default); consts[9] is its setting.  F is zeroed first: a law
    that leaves a component unwritten gives 0 there, never the memory's last
    value (par4's own laws write all three, and LLVM drops these stores).
    """
    F[0] = 0.0
    F[1] = 0.0
    F[2] = 0.0
    LAW(t, X, V, ref[row, 0:3], ref[row, 3:6], ref[row, 6:9], M, C, g, F)
    # gravity and friction feed-forward of a model-based law (consts holds loads only for a robot with them,
    # terms.load_constants; entry LOADS_AT + 3 says the law compensates); tau_cmd is scratch until DISTRIBUTE
    if consts.shape[0] > LOADS_AT and consts[LOADS_AT + 3] != 0.0:
        W = load_torques_at(consts, X, V, J, tau_cmd)
        add_load_force(J, tau_cmd, W, F)
    DISTRIBUTE(J, F, consts[6], consts[9], tau_cmd)
    saturate_torques(sat, consts[6], tau_cmd, tau)


def stateful_command(consts, g, sat, t, h, X, V, ref, row, J, M, C, qc, qdc, qa, F, tau_cmd, tau, s):
    """:func:`command` for a law with a state ``s``: its update once per control sample, before or after.

    ``h`` is the control period [s].  An update before the command sees the
    previous sample's F, tau_cmd and tau (zeros at the first sample), one
    after it this sample's.  Returns the first entry of ``s`` that is not
    finite after the sample, or -1.  A law on the motor angles
    (``TORQUE_LAW``) sees the angles ``qa`` (from qc's cos q, sin q) and rates
    ``qdc`` at the controller's state, the reference's angles and rates
    (columns 9.. of ``ref``), and writes the torques: no distribution.
    """
    if TORQUE_LAW:
        m = tau.shape[0]
        for i in range(m):
            qa[i] = joint_angle(qc[0, i], qc[1, i])
        qr = ref[row, 9 : 9 + m]
        qdr = ref[row, 9 + m : 9 + 2 * m]
        if not UPDATE_AFTER:
            UPDATE(t, h, qa, qdc, qr, qdr, g, tau_cmd, tau, s)
        for i in range(m):
            tau_cmd[i] = 0.0
        STATE_LAW(t, qa, qdc, qr, qdr, g, tau_cmd, s)
        if consts.shape[0] > LOADS_AT and consts[LOADS_AT + 3] != 0.0:
            # the loads' feed-forward in motor torques: each motor's own load tau_L, and the plate's weight W
            # distributed by eq (18) (tau is scratch until the saturation writes it)
            W = load_torques_at(consts, X, V, J, tau)
            for i in range(m):
                tau_cmd[i] += tau[i]
            F[0] = 0.0
            F[1] = 0.0
            F[2] = W
            DISTRIBUTE(J, F, consts[6], consts[9], tau)
            for i in range(m):
                tau_cmd[i] += tau[i]
        saturate_torques(sat, consts[6], tau_cmd, tau)
        if UPDATE_AFTER:
            UPDATE(t, h, qa, qdc, qr, qdr, g, tau_cmd, tau, s)
        return first_nonfinite(s)
    if not UPDATE_AFTER:
        UPDATE(t, h, X, V, ref[row, 0:3], ref[row, 3:6], ref[row, 6:9], M, C, J, g, F, tau_cmd, tau, s)
    F[0] = 0.0
    F[1] = 0.0
    F[2] = 0.0
    STATE_LAW(t, X, V, ref[row, 0:3], ref[row, 3:6], ref[row, 6:9], M, C, g, F, s)
    if consts.shape[0] > LOADS_AT and consts[LOADS_AT + 3] != 0.0:  # as in command: the loads fed forward
        W = load_torques_at(consts, X, V, J, tau_cmd)
        add_load_force(J, tau_cmd, W, F)
    DISTRIBUTE(J, F, consts[6], consts[9], tau_cmd)
    saturate_torques(sat, consts[6], tau_cmd, tau)
    if UPDATE_AFTER:
        UPDATE(t, h, X, V, ref[row, 0:3], ref[row, 3:6], ref[row, 6:9], M, C, J, g, F, tau_cmd, tau, s)
    return first_nonfinite(s)


def joint_reference(geo, consts, ref, out):
    """The reference's motor angles and rates at every row of a reference table: out[r] = (q (m), q' (m)).

    The model's inverse kinematics (:func:`par4.model.terms.checked_model_terms`, the elbows-outward
    branch) at the row's X_d, X_d'; q' = J_m X_d' (eq 5).
    """
    m = geo.shape[0]
    q, qd, jdv, jqn = np.empty((2, m)), np.empty(m), np.empty(m), np.empty(m)
    J, Jd, M, C = np.empty((m, 3)), np.empty((m, 3)), np.empty((3, 3)), np.empty((3, 3))
    X, V, info = np.empty(3), np.empty(3), np.zeros(2)
    for r in range(ref.shape[0]):
        for i in range(3):
            X[i] = ref[r, i]
            V[i] = ref[r, 3 + i]
        checked_model_terms(geo, consts, X, V, q, qd, jdv, J, Jd, M, C, jqn, info)
        for i in range(m):
            out[r, i] = joint_angle(q[0, i], q[1, i])
            out[r, m + i] = qd[i]


def first_nonfinite(s):
    """The index of the first entry of ``s`` that is not finite, or -1."""
    for i in range(s.shape[0]):
        if not math.isfinite(s[i]):
            return i
    return -1


def no_state_law(t, X, V, Xr, Vr, Ar, M, C, g, F, s):
    """``STATE_LAW`` of a stateless law's kernel (in the branch numba drops): nothing."""
    return None


def stateless_placeholder(t, X, V, Xr, Vr, Ar, M, C, g, F):
    """``LAW`` of a stateful law's lockstep kernel, at the continuous-control stages it never runs: nothing."""
    return None


def no_joint_update(t, h, q, qd, qr, qdr, g, tau_cmd, tau, s):
    """The update of a law on the motor angles without a state: nothing."""
    return None


def no_state_update(t, h, X, V, Xr, Vr, Ar, M, C, J, g, F, tau_cmd, tau, s):
    """``UPDATE`` of a stateless law's kernel (in the branch numba drops): nothing."""
    return None


def lyapunov(I_tot, g, X, V, acc, ref, row, M, J, Jd, e, ed):
    """V = 1/2 e'^T M e' + P(e) (eq 39) and V' = e'^T M e'' + 1/2 e'^T M' e' + dP/dt.

    M' = I_tot (J_m'^T J_m + J_m^T J_m'); P is the controller's potential.
    """
    n = J.shape[0]
    kin = 0.0
    kin_rate = 0.0
    for r in range(3):
        er = ref[row, 3 + r] - V[r]
        mr = 0.0
        mdr = 0.0
        for c in range(3):
            ec = ref[row, 3 + c] - V[c]
            mr += M[r, c] * ec
            s = 0.0
            for i in range(n):
                s += Jd[i, r] * J[i, c] + J[i, r] * Jd[i, c]
            mdr += I_tot * s * ec
        kin += 0.5 * er * mr
        kin_rate += (ref[row, 6 + r] - acc[r]) * mr + 0.5 * er * mdr
        e[r] = ref[row, r] - X[r]
        ed[r] = er
    P, Pd = POTENTIAL(e, ed, g)
    return kin + P, kin_rate + Pd


def record(
    k,
    t,
    dt,
    consts,
    X,
    V,
    acc,
    tau_cmd,
    tau,
    ref,
    row,
    lyap,
    lyapd,
    o_t,
    o_X,
    o_V,
    o_A,
    o_tc,
    o_tau,
    o_lyap,
    o_lyapd,
    metrics,
    prev,
):
    """Write sample k and accumulate its metrics (:func:`accumulate_metrics`)."""
    n = tau.shape[0]
    o_t[k] = t
    for i in range(3):
        o_X[k, i] = X[i]
        o_V[k, i] = V[i]
        o_A[k, i] = acc[i]
    for i in range(n):
        o_tc[k, i] = tau_cmd[i]
        o_tau[k, i] = tau[i]
    o_lyap[k] = lyap
    o_lyapd[k] = lyapd
    accumulate_metrics(k, dt, consts[6], X, tau_cmd, tau, ref, row, metrics, prev)


@scalar_law
def error_metrics(k, dt, e, s2, iae, ise, emax, prev_ae, prev_e2):
    """One axis's error metrics with sample k's error e added; returns (s2, iae, ise, emax, |e|, e^2).

    s2 = sum e^2, iae and ise the trapezoidal integrals of |e| and e^2 (from
    the previous sample's |e| and e^2, none before sample 1), emax = max |e|.
    """
    ae = abs(e)
    e2 = e * e
    later = k > 0
    return (
        s2 + e2,
        iae + 0.5 * (ae + prev_ae) * dt if later else iae,
        ise + 0.5 * (e2 + prev_e2) * dt if later else ise,
        ae if ae > emax else emax,
        ae,
        e2,
    )


@scalar_law
def torque_metrics(tau_max, tau_cmd, tau, peak, sum_sq, saturated):
    """One motor's torque metrics with a sample added: (peak |tau|, sum tau^2, saturated so far or now).

    A sample is saturated when a commanded torque exceeds the limit (by more
    than 1e-12 relative: a torque at the limit is not).
    """
    at = abs(tau)
    return (at if at > peak else peak), sum_sq + tau * tau, saturated | (abs(tau_cmd) > tau_max * (1 + 1e-12))


def accumulate_metrics(k, dt, tau_max, X, tau_cmd, tau, ref, row, metrics, prev):
    """Add sample k to the metrics: sum e^2, trapezoidal IAE and ISE, max |e|, saturated samples, torques.

    ``prev`` (6,) carries |e| and e^2 of the previous sample for the trapezoids
    (:func:`error_metrics`, :func:`torque_metrics`).
    """
    n = tau.shape[0]
    for r in range(3):
        metrics[r], metrics[3 + r], metrics[6 + r], metrics[9 + r], prev[r], prev[3 + r] = error_metrics(
            k, dt, ref[row, r] - X[r], metrics[r], metrics[3 + r], metrics[6 + r], metrics[9 + r], prev[r], prev[3 + r]
        )
    satd = False
    for i in range(n):
        metrics[13 + i], metrics[13 + n + i], satd = torque_metrics(
            tau_max, tau_cmd[i], tau[i], metrics[13 + i], metrics[13 + n + i], satd
        )
    if satd:
        metrics[12] += 1.0


def work_buffers(m, delay):
    """The work buffers of :func:`loop_body` for an m-armed robot and a delay line of ``delay`` samples.

    NumPy code that numba compiles too: :func:`closed_loop` allocates them
    inside the kernel (the per-sample ensemble), a single run allocates them
    with NumPy (:mod:`par4.simulation.kernels`), so its kernel is
    :func:`loop_body` alone.
    """
    return (
        np.empty((2, m)),
        np.empty(m),
        np.empty(m),
        np.empty((m, 3)),
        np.empty((m, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty(3),
        np.zeros(3),  # F: zeros, what an update before the first command sees
        np.empty(3),
        np.empty(3),
        np.empty(3),
        np.empty(3),
        np.zeros(6),
        np.empty(3),
        np.empty(3),
        np.empty(3),
        np.empty(3),
        np.empty((m, 3)),
        np.empty((m, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((2, m)),
        np.empty(m),
        np.empty(m),
        np.zeros(m),
        np.zeros(m),
        np.zeros(m),
        np.zeros((delay + 1, m)),
        np.zeros(2),
        np.empty(m),
        np.empty(m),
        np.zeros(0),
        np.zeros((0, 0)),
    )


def closed_loop(
    plant,
    geo,
    consts,
    g,
    sat,
    dt,
    n,
    hold,
    delay,
    ref,
    o_t,
    o_X,
    o_V,
    o_A,
    o_tc,
    o_tau,
    o_q,
    o_qd,
    o_lyap,
    o_lyapd,
    metrics,
    info,
):
    """Run the loop for n steps of dt.  Returns (samples recorded, status code).

    Runs stateless laws only (the per-sample ensemble): a single run of a law
    with a state passes its state in the work buffers (:class:`par4.simulation.kernels`).

    consts = (R_tp, R_b, l_A, l_B, I_tot, M_tot, tau_max, squared speed limit, distribution code,
    distribution setting); ``g``
    the packed gains; ``sat`` the saturation code; ``ref`` the reference
    table (rows 2k at t_k, 2k + 1 at t_k + dt/2); ``delay`` the applied
    torque's delay in controller samples.  ``info`` on a stop: time, X (3),
    arm, value.

    Allocates the loop's work buffers (:func:`work_buffers`) and runs :func:`loop_body` on them.
    """
    return loop_body(
        plant,
        work_buffers(geo.shape[0], delay),
        geo,
        consts,
        g,
        sat,
        dt,
        n,
        hold,
        delay,
        ref,
        o_t,
        o_X,
        o_V,
        o_A,
        o_tc,
        o_tau,
        o_q,
        o_qd,
        o_lyap,
        o_lyapd,
        metrics,
        info,
    )


def loop_body(
    plant,
    work,
    geo,
    consts,
    g,
    sat,
    dt,
    n,
    hold,
    delay,
    ref,
    o_t,
    o_X,
    o_V,
    o_A,
    o_tc,
    o_tau,
    o_q,
    o_qd,
    o_lyap,
    o_lyapd,
    metrics,
    info,
):
    """:func:`closed_loop` on preallocated work buffers; it allocates nothing.

    Compiled without numba's reference counting (``_nrt=False``,
    :func:`par4.simulation.kernels.loop_for`): every array it touches is
    owned by its caller, and the atomic increments and decrements of
    reference counts on the arrays passed between the inlined laws, model
    terms and hooks were most of a step's cost.
    """
    (
        q,
        qd,
        jqn,
        J,
        Jd,
        M,
        C,
        G,
        y,
        F,
        rhs,
        acc,
        e,
        ed,
        prev,
        X,
        V,
        Xm,
        Vm,
        Jm,
        Jdm,
        Mm,
        Cm,
        qm,
        qdm,
        jqnm,
        tau_cmd,
        tau,
        tau_new,
        queue,
        sinfo,
        jdv,
        qa,
        state,
        o_state,
    ) = work  # q, qm: cos q, sin q (terms.model_terms); jdv: J_m' X' (unused: X'' at a sample is eq 14 with C)
    # state: a stateful law's state (its length 0 otherwise); o_state (N or 0, len(state)): its recorded series
    m = geo.shape[0]
    samples = n * 0  # 0, typed like n (a literal 0 would make numba compile the callees twice)
    k = n * 0
    while True:
        t = k * dt
        row = 2 * k
        PLANT_OBSERVE(plant, X, V)
        code = checked_model_terms(geo, consts, X, V, q, qd, jdv, J, Jd, M, C, jqn, sinfo)
        if code != 0:
            info[0] = t
            info[1], info[2], info[3] = X[0], X[1], X[2]
            info[4], info[5] = sinfo[0], sinfo[1]
            return k, code
        if hold == 0 or k % hold == 0:
            code = PLANT_MEASURE(plant, k, t, X, V, Xm, Vm)
            if code > 0:
                info[0] = t
                return k, code
            # the controller sees the true state (code < 0: its terms are reused) or a measured one
            Xc, Vc, Jc, Mc, Cc = X, V, J, M, C
            Qc, QDc = q, qd  # the joint angles (cos q, sin q) and rates there, for a law on the motor angles
            if PLANT_MEASURES and code == 0:  # a constant per plant: numba drops the branch for the model
                code = MEASURED_TERMS(geo, consts, Xm, Vm, qm, qdm, jdv, Jm, Jdm, Mm, Cm, jqnm, sinfo)
                if code != 0:
                    info[0] = t
                    info[1], info[2], info[3] = Xm[0], Xm[1], Xm[2]
                    info[4], info[5] = sinfo[0], sinfo[1]
                    return k, code
                Xc, Vc, Jc, Mc, Cc = Xm, Vm, Jm, Mm, Cm
                Qc, QDc = qm, qdm
            # one call site: each inlined copy of the law is compiled again (cold compilation time)
            if STATEFUL:  # a law with a state (a constant per kernel: numba drops this branch for the others)
                bad = stateful_command(
                    consts, g, sat, t, hold * dt, Xc, Vc, ref, row, Jc, Mc, Cc, Qc, QDc, qa, F, tau_cmd, tau_new, state
                )
                if bad >= 0:
                    info[0] = t
                    info[1], info[2], info[3] = Xc[0], Xc[1], Xc[2]
                    info[4], info[5] = bad, state[bad]
                    return k, STATE_NONFINITE
            else:
                command(consts, g, sat, t, Xc, Vc, ref, row, Jc, Mc, Cc, G, y, F, tau_cmd, tau_new)
            # delay line: the torque applied now is the one computed `delay` samples ago
            w = samples % (delay + 1)
            for i in range(m):
                queue[w, i] = tau_new[i]
            r = (samples + 1) % (delay + 1)
            for i in range(m):
                tau[i] = queue[r, i]
            samples += 1
        PLANT_ACCEL(plant, J, M, C, V, tau, rhs, acc)
        lyap, lyapd = lyapunov(consts[4], g, X, V, acc, ref, row, M, J, Jd, e, ed)
        record(
            k,
            t,
            dt,
            consts,
            X,
            V,
            acc,
            tau_cmd,
            tau,
            ref,
            row,
            lyap,
            lyapd,
            o_t,
            o_X,
            o_V,
            o_A,
            o_tc,
            o_tau,
            o_lyap,
            o_lyapd,
            metrics,
            prev,
        )
        if STATEFUL:
            if o_state.shape[0] > 0:  # --record-state: the state after sample k's update
                for i in range(state.shape[0]):
                    o_state[k, i] = state[i]
        PLANT_JOINTS(plant, k, q, qd, o_q, o_qd)
        code = PLANT_CHECK(plant, k, t)
        if code != 0:
            info[0] = t
            return k + 1, code
        if k == n:
            return k + 1, 0
        code = PLANT_STEP(plant, k, t, dt, hold, geo, consts, g, sat, ref, X, V, acc, tau_cmd, tau, info)
        if code != 0:
            return k + 1, code
        k += 1


def ensemble_loop(
    geo,
    consts,
    g,
    sat,
    dt,
    n,
    hold,
    delay,
    refs,
    ref_index,
    X0,
    V0,
    chunk,
    keep,
    s_t,
    s_X,
    s_V,
    s_A,
    s_tc,
    s_tau,
    s_q,
    s_qd,
    s_lyap,
    s_lyapd,
    metrics,
    info,
    samples,
    codes,
):
    """:func:`closed_loop` for B samples of one law, dt and horizon, threads over chunks of samples.

    Sample b has its own robot (geo[b] (m, 6), consts[b]), gains g[b],
    saturation sat[b], hold[b], delay[b], reference refs[ref_index[b]] and
    start (X0[b], V0[b]); it writes metrics[b], info[b], samples[b] and its
    status codes[b], and stops on its own (the others go on).  The series
    s_* (B, n + 1, ...) are written only with ``keep``; otherwise each chunk
    records into its own scratch rows, reused sample after sample.  Chunks of
    ``chunk`` samples run in parallel (``prange``); a sample's arithmetic is
    that of :func:`closed_loop` alone, so results do not depend on the batch
    size, the chunking or the number of threads.
    """
    B = X0.shape[0]
    m = geo.shape[1]
    N = n + 1
    nchunks = (B + chunk - 1) // chunk
    for c in prange(nchunks):
        o_t, o_X, o_V, o_A = np.empty(N), np.empty((N, 3)), np.empty((N, 3)), np.empty((N, 3))
        o_tc, o_tau, o_q, o_qd = np.empty((N, m)), np.empty((N, m)), np.empty((N, m)), np.empty((N, m))
        o_lyap, o_lyapd = np.empty(N), np.empty(N)
        for b in range(c * chunk, min(B, (c + 1) * chunk)):
            plant = PLANT_NEW(X0[b], V0[b], m)
            if keep:
                k, code = closed_loop(
                    plant,
                    geo[b],
                    consts[b],
                    g[b],
                    sat[b],
                    dt,
                    n,
                    hold[b],
                    delay[b],
                    refs[ref_index[b]],
                    s_t[b],
                    s_X[b],
                    s_V[b],
                    s_A[b],
                    s_tc[b],
                    s_tau[b],
                    s_q[b],
                    s_qd[b],
                    s_lyap[b],
                    s_lyapd[b],
                    metrics[b],
                    info[b],
                )
            else:
                k, code = closed_loop(
                    plant,
                    geo[b],
                    consts[b],
                    g[b],
                    sat[b],
                    dt,
                    n,
                    hold[b],
                    delay[b],
                    refs[ref_index[b]],
                    o_t,
                    o_X,
                    o_V,
                    o_A,
                    o_tc,
                    o_tau,
                    o_q,
                    o_qd,
                    o_lyap,
                    o_lyapd,
                    metrics[b],
                    info[b],
                )
            samples[b] = k
            codes[b] = code


def unmeasured_terms(geo, consts, X, V, q, qd, jdv, J, Jd, M, C, jqn, info):
    """Bound as ``MEASURED_TERMS`` for plants whose controller sees the true state; never called.

    numba inlines a kernel's callees before it drops the branch that would
    call it, so binding the full model terms there would inline a third copy
    of them for nothing (cold compilation time).
    """
    return 0


def nan_potential(e, ed, g):
    """The potential of a controller that declares none: V(t) is then not defined (NaN)."""
    return math.nan, math.nan


#: The functions of the loop, specialised together per controller and plant.
LOOP_FUNCTIONS = (
    command,
    stateful_command,
    first_nonfinite,
    lyapunov,
    accumulate_metrics,
    record,
    work_buffers,
    loop_body,
    closed_loop,
)
