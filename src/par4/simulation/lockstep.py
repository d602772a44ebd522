"""The lockstep ensemble: B samples of one law on the RK4 model plant, advanced together, step by step.

The state of the samples of a chunk is held as arrays over the samples
(structure of arrays: X[r, b], J[i, r, b], ...).  Each phase of a step is
a loop over the samples whose body composes the model's scalar laws
(:func:`par4.model.terms.closure`, :func:`~par4.model.terms.elbows_out_cs`,
:func:`~par4.model.terms.arm_row`, :func:`~par4.model.terms.cofactor_solve`)
without a branch or a call, so LLVM vectorises it: four (AVX2) or eight
(AVX-512) samples per instruction.  Under a held command an RK4 stage is
one such loop (:func:`lane_stage`: the terms, their checks and X'' of a
sample in registers); at a controller sample the terms are stored for the
law (:func:`lane_terms`).  The metrics are the single run's per-axis and
per-motor updates in loops over the samples (:func:`lane_metrics`), and so
are eq (18) and the saturation (:func:`lane_pinv`, :func:`lane_saturate`).
The controller's law (and a distribution other than eq (18)) is the
function the single run calls, called for each sample on copies of its
columns held on the stack (:func:`lane_command`): a user's law is any
code; where it calls nothing without a vector version (APD does; ANPD's
``pow`` has none here) its loop over the samples vectorises too.

A sample's arithmetic is the single run's operation for operation (the
same formulas in the same order, IEEE arithmetic without contraction), so
every sample equals :func:`par4.simulation.engine.simulate` on its scenario
bit for bit, whatever the batch size, the chunking or the thread count.
Where numba uses Intel's SVML (with Intel's ``intel-cmplr-lib-rt``
installed, which par4 does not install), LLVM may turn a law's
transcendental functions in a vectorised loop into SVML calls, which round
differently from the scalar libm calls of the single run: a sample then
agrees with its single run to 1e-12 relative on a non-chaotic
run, not bit for bit (the tests allow that there; not measured on this
machine, whose numba has no SVML).

A sample that stops (not finite, unreachable, singular, too fast) keeps its
status, sample count and the words of its stop; its lanes go on computing
on its frozen state, masked, until every sample of the chunk has stopped or
the horizon is reached.  Only metrics are kept (no series): a sample's
series come from the single-run loop (:mod:`par4.simulation.ensemble`).

Like :mod:`par4.simulation.loop`, the functions here call the controller
through global names (``LAW``, ``DISTRIBUTE``) that
:func:`par4.simulation.kernels.lockstep_for` binds.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import numpy as np
from numba import njit

from par4.compiling import local_matrix, local_vector, target_option
from par4.control.saturation import limited_torque
from par4.model.terms import (
    EQ15_ZERO,
    GRAM_ZERO,
    NONFINITE,
    SINGULAR_JQ,
    arm_row,
    closure,
    cofactor_solve,
    elbows_out_cs,
    gram_add,
    gram_solve,
    mass_coriolis_add,
    mass_coriolis_entries,
    mass_entries,
    too_fast,
)
from par4.simulation.loop import error_metrics, torque_metrics

__all__ = [
    "compile_lanes",
    "lane_arm",
    "lane_terms",
    "lane_stage",
    "lane_accel",
    "lane_command",
    "lane_stateful_command",
    "lane_reference",
    "lane_pinv",
    "lane_saturate",
    "lane_metrics",
    "lockstep_body",
    "lockstep_chunk",
    "noalias_option",
    "stop_lanes",
    "state_check",
    "arm_checks",
    "sample_checks",
    "LANE_OPTIONS",
    "LOCKSTEP_FUNCTIONS",
]

LAW: Any = None  # bound per controller by par4.simulation.kernels
DISTRIBUTE: Any = None
# a law with a state (par4.simulation.loop.stateful_command): bound per controller; STATEFUL is a constant, so the
# stateless kernels drop its branch before typing it
STATEFUL = False
STATE_LAW: Any = None
UPDATE: Any = None
UPDATE_AFTER = True
PINV = False  # whether DISTRIBUTE is eq (18), par4.control.distribution.pinv (bound with it)


@cache
def noalias_option() -> dict:
    """numba's ``noalias`` flag (array arguments do not overlap) as a decorator option, where numba has it.

    numba sets the flag itself on the bodies of its parallel loops but has no
    decorator option for it, so par4 maps one while it compiles the lockstep
    functions (:func:`par4.compiling.target_option`, :data:`NOALIAS`): numba's
    option table is as it was outside that block.  Without the flag LLVM
    must check at run time that the dozen arrays of a loop over the samples
    do not overlap, gives up (too many checks) and leaves the loop scalar.
    The lockstep kernel's arrays are separate allocations, so the promise
    holds.
    """
    with target_option(*NOALIAS) as known:
        return {NOALIAS[0]: True} if known else {}


#: The decorator option :func:`noalias_option` maps, and numba's flag it sets.
NOALIAS = ("par4_noalias", "noalias")


#: How the loops over the samples compile: no reference counting, arrays that do not overlap.  They
#: are called, not inlined: a call serves a whole chunk of samples, and the law-independent ones
#: compile once for every controller.
LANE_OPTIONS = {"cache": True, "error_model": "numpy", "_nrt": False, **noalias_option()}


@njit(cache=True, inline="always", error_model="numpy")
def state_check(x, y, z, vx, vy, vz):
    """The first check of :func:`par4.model.terms.model_terms`, branch-free: (code, arm, value) 0 or not finite."""
    fin = (
        math.isfinite(x)
        & math.isfinite(y)
        & math.isfinite(z)
        & math.isfinite(vx)
        & math.isfinite(vy)
        & math.isfinite(vz)
    )
    return (0 if fin else 1), (0.0 if fin else NONFINITE), 0.0


@njit(cache=True, inline="always", error_model="numpy")
def arm_checks(code, arm, val, wv, wi, i, reaches, ratio, jq):
    """Arm i's checks folded into a sample's, branch-free: the first arm that cannot reach, the worst |J_q,ii|.

    (code, arm, val) is the sample's stop so far, (wv, wi) its smallest
    |J_q,ii| / (l_A l_B) and the arm of it (the first of equals), ``ratio``
    the single run's value for an unreachable arm, (K / rho)^2.
    """
    first = (not reaches) & (code == 0)
    lower = (jq < wv) | (i == 0)  # from arm 0 on, as model_terms (a NaN at arm 0 stays the worst)
    return (
        2 if first else code,
        i + 1.0 if first else arm,
        ratio if first else val,
        jq if lower else wv,
        i + 0.0 if lower else wi,
    )


@njit(cache=True, inline="always", error_model="numpy")
def sample_checks(code, arm, val, wv, wi, vx, vy, vz, speed2_limit):
    """The last checks of a sample after its arms (:func:`arm_checks`): singular (the worst arm), then too fast.

    Too fast compares the squared speed with ``speed2_limit``
    (:func:`par4.model.terms.squared_speed_limit`) and keeps it as the
    value: :func:`stop_lanes` takes the square root of a stop's (arm -1).
    """
    sing = (code == 0) & (wv < SINGULAR_JQ)
    code, arm, val = (3 if sing else code), (wi + 1.0 if sing else arm), (wv if sing else val)
    over, sp2 = too_fast(vx, vy, vz, speed2_limit)
    fast = (code == 0) & over
    return (1 if fast else code), (-1.0 if fast else arm), (sp2 if fast else val)


@njit(cache=True, inline="always", error_model="numpy")
def lane_arm(geo, cs, b, i, x, y, z, vx, vy, vz):
    """Arm i of sample b at its state: its rows of J_m and J_m', J_m,i' X' and its checks' inputs.

    Returns (J (3), J' (3), J_m,i' X', reaches, (K / rho)^2, |J_q,ii| / (l_A l_B)):
    the model's laws (:func:`par4.model.terms.closure`,
    :func:`~par4.model.terms.elbows_out_cs`, :func:`~par4.model.terms.arm_row`)
    on the sample's robot, ``cs[:, b]``.  Where only J and J' X' are used
    (:func:`lane_stage`), LLVM drops the rest.
    """
    R_tp, R_b, l_A, l_B = cs[0, b], cs[1, b], cs[2, b], cs[3, b]
    ux, uy = geo[i, 0, b], geo[i, 1, b]
    dx, dy, a, K, rho2 = closure(ux, uy, R_tp, R_b, l_A, l_B, cs[11, b], x, y, z)  # cs[11] = 0.5 / l_A
    inv_rho2 = 1.0 / rho2
    disc = rho2 - K * K
    cq, sq, w = elbows_out_cs(a, z, K, inv_rho2, disc)
    j0, j1, j2, d0, d1, d2, qdi, D, jdv = arm_row(ux, uy, l_A, dx, dy, z, K, cq, sq, w, vx, vy, vz)
    # cs[10] = 1 / (l_A l_B)
    return j0, j1, j2, d0, d1, d2, jdv, (disc >= 0.0) & (rho2 > 0.0), K * K * inv_rho2, abs(D) * cs[10, b]


@njit(**LANE_OPTIONS)
def lane_terms(geo, cs, X, V, J, M, C, code, arm, val, arms, L):
    """J_m, M and C of :func:`par4.model.terms.checked_model_terms` for L samples; code[b] 0 or a stop.

    geo (m, 6, L) and cs (12, L) are the samples' robots (the loop's consts,
    1 / (l_A l_B), 0.5 / l_A); X, V (3, L); J (m, 3, L) and M, C (3, 3, L)
    are written.  code, arm and val get, per sample, the status code and
    (arm, value) of the first failed check in the single run's order: not
    finite, an arm that cannot reach (the first), singular (the worst arm,
    the first of equals), too fast.  One pass over the samples: eq (15)'s
    sums stay in registers (``arms``, one entry per arm, makes the arm loop
    unroll so the sample loop vectorises: :func:`par4.compiling.unrolling`).
    """
    for b in range(L):
        x, y, z, vx, vy, vz = X[0, b], X[1, b], X[2, b], V[0, b], V[1, b], V[2, b]
        cd, ar, vl = state_check(x, y, z, vx, vy, vz)
        wv, wi = math.inf, 0.0
        s = EQ15_ZERO
        for i in range(len(arms)):
            j0, j1, j2, d0, d1, d2, _, reaches, ratio, jq = lane_arm(geo, cs, b, i, x, y, z, vx, vy, vz)
            cd, ar, vl, wv, wi = arm_checks(cd, ar, vl, wv, wi, i, reaches, ratio, jq)
            s = mass_coriolis_add(s, j0, j1, j2, d0, d1, d2)
            J[i, 0, b] = j0
            J[i, 1, b] = j1
            J[i, 2, b] = j2
        code[b], arm[b], val[b] = sample_checks(cd, ar, vl, wv, wi, vx, vy, vz, cs[7, b])
        e = mass_coriolis_entries(s, cs[4, b], cs[5, b])
        M[0, 0, b], M[0, 1, b], M[0, 2, b], M[1, 1, b], M[1, 2, b], M[2, 2, b] = e[0], e[1], e[2], e[3], e[4], e[5]
        M[1, 0, b], M[2, 0, b], M[2, 1, b] = e[1], e[2], e[4]
        C[0, 0, b], C[0, 1, b], C[0, 2, b] = e[6], e[7], e[8]
        C[1, 0, b], C[1, 1, b], C[1, 2, b] = e[9], e[10], e[11]
        C[2, 0, b], C[2, 1, b], C[2, 2, b] = e[12], e[13], e[14]


@njit(**LANE_OPTIONS)
def lane_stage(geo, cs, X, V, h, kx_prev, kv_prev, Xs, kx, kv, tau, code, arm, val, arms, L):
    """One RK4 stage under a held command for L samples: its state, the checks of :func:`lane_terms`, X'' (eq 14).

    The stage's state is (X + h kx_prev, V + h kv_prev); the model terms and
    X'' = M^-1 J_m^T (tau - I_tot J_m' X') of each sample in one pass over
    the samples, every term in registers (nothing of J_m or M is stored, J_m'
    and C are never formed): the single run's operations in its order (its
    RK4 stage, then the values of :func:`par4.model.terms.checked_model_terms`
    and :func:`~par4.model.terms.held_acceleration`).  Writes the stage's
    position to ``Xs`` (a stop's pose), its velocity to ``kx`` and its X''
    to ``kv`` (the stage's slopes: one pass where three were).
    """
    for b in range(L):
        x = X[0, b] + h * kx_prev[0, b]
        y = X[1, b] + h * kx_prev[1, b]
        z = X[2, b] + h * kx_prev[2, b]
        vx = V[0, b] + h * kv_prev[0, b]
        vy = V[1, b] + h * kv_prev[1, b]
        vz = V[2, b] + h * kv_prev[2, b]
        Xs[0, b], Xs[1, b], Xs[2, b] = x, y, z
        kx[0, b], kx[1, b], kx[2, b] = vx, vy, vz
        cd, ar, vl = state_check(x, y, z, vx, vy, vz)
        wv, wi = math.inf, 0.0
        g = GRAM_ZERO
        f0 = f1 = f2 = 0.0
        I_tot = cs[4, b]
        for i in range(len(arms)):
            j0, j1, j2, _, _, _, jdv, reaches, ratio, jq = lane_arm(geo, cs, b, i, x, y, z, vx, vy, vz)
            cd, ar, vl, wv, wi = arm_checks(cd, ar, vl, wv, wi, i, reaches, ratio, jq)
            g = gram_add(g, j0, j1, j2)
            ti = tau[i, b] - I_tot * jdv
            f0 += j0 * ti
            f1 += j1 * ti
            f2 += j2 * ti
        code[b], arm[b], val[b] = sample_checks(cd, ar, vl, wv, wi, vx, vy, vz, cs[7, b])
        e = mass_entries(g, I_tot, cs[5, b])
        kv[0, b], kv[1, b], kv[2, b] = cofactor_solve(e[0], e[1], e[2], e[1], e[3], e[4], e[2], e[4], e[5], f0, f1, f2)


def compile_lanes(m: int) -> None:
    """Compile (or load) :func:`lane_terms`, :func:`lane_stage` and :func:`lane_pinv` for m arms now, on no sample.

    Their loops over the samples vectorise only with the arm loop unrolled,
    so they are compiled inside :func:`par4.compiling.unrolling` (a call of
    one of them outside it, from a user's script, would compile and cache a
    scalar version, which later kernels would load: correct, slower); the rest
    of the kernel, the user's law included, compiles outside it, with
    LLVM's usual limits.  The arrays have the kernel's types, so the kernel
    then finds these compilations.
    """
    X = np.zeros((3, 0))
    geo, cs, J, M = np.zeros((m, 6, 0)), np.zeros((12, 0)), np.zeros((m, 3, 0)), np.zeros((3, 3, 0))
    code, arm, tau = np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((m, 0))
    lane_terms(geo, cs, X, X, J, M, M, code, arm, arm, (0,) * m, 0)
    lane_stage(geo, cs, X, X, 0.0, X, X, X, X, X, tau, code, arm, arm, (0,) * m, 0)
    lane_pinv(J, X, tau, (0,) * m, 0)


@njit(**LANE_OPTIONS)
def lane_accel(J, M, C, V, tau, rhs, acc, L):
    """X'' = M^-1 (J_m^T tau - C X') (eq 14) for L samples, as :func:`par4.model.terms.plate_acceleration`."""
    m = J.shape[0]
    for r in range(3):
        for b in range(L):
            rhs[r, b] = 0.0
        for i in range(m):
            for b in range(L):
                rhs[r, b] += J[i, r, b] * tau[i, b]
        for b in range(L):
            rhs[r, b] = rhs[r, b] - (C[r, 0, b] * V[0, b] + C[r, 1, b] * V[1, b] + C[r, 2, b] * V[2, b])
    for b in range(L):
        acc[0, b], acc[1, b], acc[2, b] = cofactor_solve(
            M[0, 0, b],
            M[0, 1, b],
            M[0, 2, b],
            M[1, 0, b],
            M[1, 1, b],
            M[1, 2, b],
            M[2, 0, b],
            M[2, 1, b],
            M[2, 2, b],
            rhs[0, b],
            rhs[1, b],
            rhs[2, b],
        )


@njit(**LANE_OPTIONS)
def lane_metrics(k, dt, cs, X, tau_cmd, tau, R, live, metrics, prev, satd, L):
    """Sample k added to the metrics of each running sample, as ``loop.accumulate_metrics`` (its laws).

    The same per-axis and per-motor updates (:func:`par4.simulation.loop.error_metrics`,
    :func:`~par4.simulation.loop.torque_metrics`) in loops over the samples,
    a stopped sample's metrics kept; ``satd`` (L,) is work.
    """
    m = tau.shape[0]
    for r in range(3):
        for b in range(L):
            s2, iae, ise, emax, ae, e2 = error_metrics(
                k,
                dt,
                R[r, b] - X[r, b],
                metrics[r, b],
                metrics[3 + r, b],
                metrics[6 + r, b],
                metrics[9 + r, b],
                prev[r, b],
                prev[3 + r, b],
            )
            on = live[b] != 0
            metrics[r, b] = s2 if on else metrics[r, b]
            metrics[3 + r, b] = iae if on else metrics[3 + r, b]
            metrics[6 + r, b] = ise if on else metrics[6 + r, b]
            metrics[9 + r, b] = emax if on else metrics[9 + r, b]
            prev[r, b] = ae if on else prev[r, b]
            prev[3 + r, b] = e2 if on else prev[3 + r, b]
    for b in range(L):
        satd[b] = 0.0
    for i in range(m):
        for b in range(L):
            peak, sq, sat = torque_metrics(
                cs[6, b], tau_cmd[i, b], tau[i, b], metrics[13 + i, b], metrics[13 + m + i, b], satd[b] != 0.0
            )
            on = live[b] != 0
            metrics[13 + i, b] = peak if on else metrics[13 + i, b]
            metrics[13 + m + i, b] = sq if on else metrics[13 + m + i, b]
            satd[b] = 1.0 if sat else 0.0
    for b in range(L):
        metrics[12, b] = metrics[12, b] + 1.0 if (live[b] != 0) & (satd[b] != 0.0) else metrics[12, b]


@njit(**LANE_OPTIONS)
def stop_lanes(live, code, arm, val, kept, t, X, samples, codes, info, L):
    """Stop each running sample whose code is not 0 (``kept`` samples; info: t, X, arm, value); returns how many run.

    A speed stop (arm -1) holds the squared speed (:func:`sample_checks`): its value is the square root.
    """
    running = 0
    hits = 0
    for b in range(L):  # branch-free, so it vectorises: most calls stop no sample and end here
        hits += (live[b] != 0) & (code[b] != 0)
        running += live[b]
    if hits == 0:
        return running
    running = 0
    for b in range(L):
        if live[b] != 0 and code[b] != 0:
            live[b] = 0
            samples[b] = kept
            codes[b] = code[b]
            info[0, b] = t
            info[1, b], info[2, b], info[3, b] = X[0, b], X[1, b], X[2, b]
            info[4, b], info[5, b] = arm[b], (math.sqrt(val[b]) if arm[b] == -1.0 else val[b])
        running += live[b]
    return running


@njit(**LANE_OPTIONS)
def lane_pinv(J, F, tau_cmd, arms, L):
    """Eq (18), tau = J_m (J_m^T J_m)^-1 F, for L samples, as :func:`par4.model.terms.pinv_torques` (its laws).

    The Gram sums and the torques over a compile-time arm count (``arms``):
    one vectorised loop over the samples (compiled under
    :func:`par4.compiling.unrolling`, :func:`compile_lanes`).
    """
    for b in range(L):
        a = GRAM_ZERO
        for i in range(len(arms)):
            a = gram_add(a, J[i, 0, b], J[i, 1, b], J[i, 2, b])
        y0, y1, y2 = gram_solve(a, F[0, b], F[1, b], F[2, b])
        for i in range(len(arms)):
            tau_cmd[i, b] = J[i, 0, b] * y0 + J[i, 1, b] * y1 + J[i, 2, b] * y2


@njit(**LANE_OPTIONS)
def lane_saturate(sat, cs, tau_cmd, tau, peak, L):
    """Each sample's torques limited in its mode ``sat[b]``, as ``saturate_torques`` (its law, ``limited_torque``)."""
    m = tau_cmd.shape[0]
    for b in range(L):
        peak[b] = 0.0
    for i in range(m):
        for b in range(L):
            at = abs(tau_cmd[i, b])
            peak[b] = at if at > peak[b] else peak[b]
    for i in range(m):
        for b in range(L):
            tau[i, b] = limited_torque(sat[b], cs[6, b], peak[b], tau_cmd[i, b])


@njit(**LANE_OPTIONS)
def lane_reference(refs, ri, row, R, L):
    """R[:, b] = row ``row`` of sample b's reference table (X_d, X_d', X_d''), for L samples.

    The tables (R, rows, 9) are gathered once a sample, so that the law's
    and the metrics' loops over the samples read the reference in order (a
    vector gather in those loops costs more, and its cost changed from one
    process to the next with where the arrays happened to lie).
    """
    for b in range(L):
        k = ri[b]
        for j in range(9):
            R[j, b] = refs[k, row, j]


def lane_command(cs, g, sat, t, X, V, R, J, M, C, F, tau_cmd, tau, peak, arms, L):
    """The law, the distribution and the saturation of each sample (as ``loop.command``).

    The law runs per sample on copies of its columns (``X[:, b]``, ``M[:, :,
    b]``, the reference's row, ...) held in arrays on the stack
    (:func:`par4.compiling.local_vector`): inlined, the law's loads and
    stores then stay in registers and the loop over the samples vectorises
    where the law calls no function without a vector version (APD's and
    CTC's do; ANPD's ``pow`` does not).  The copies are the same values, so
    the law's arithmetic is unchanged.  Eq (18), the default distribution,
    and the saturation run over the samples (:func:`lane_pinv`,
    :func:`lane_saturate`); another distribution runs per sample.  ``PINV``
    (bound per kernel) says which.
    """
    x, v, xr, vr, ar, f = (
        local_vector(3),
        local_vector(3),
        local_vector(3),
        local_vector(3),
        local_vector(3),
        local_vector(3),
    )
    m, c = local_matrix(3, 3), local_matrix(3, 3)
    for b in range(L):
        for r in range(3):
            x[r], v[r] = X[r, b], V[r, b]
            xr[r], vr[r], ar[r] = R[r, b], R[3 + r, b], R[6 + r, b]
            f[r] = 0.0  # as loop.command: an unwritten component is 0
            for j in range(3):
                m[r, j], c[r, j] = M[r, j, b], C[r, j, b]
        LAW(t, x, v, xr, vr, ar, m, c, g[:, :, b], f)
        F[0, b], F[1, b], F[2, b] = f[0], f[1], f[2]
        if not PINV:
            DISTRIBUTE(J[:, :, b], F[:, b], cs[6, b], cs[9, b], tau_cmd[:, b])
    if PINV:
        lane_pinv(J, F, tau_cmd, arms, L)
    lane_saturate(sat, cs, tau_cmd, tau, peak, L)


def lane_stateful_command(cs, g, sat, t, h, X, V, R, J, M, C, F, tau_cmd, tau, peak, S, code, arm, val, arms, L):
    """:func:`lane_command` for a law with a state: each sample's update, law and state check, as the single run.

    ``S`` (L, state size) holds the samples' states (row b is sample b's
    vector, C-contiguous as a single run's); the update of sample b runs
    before its law or after its saturation (``UPDATE_AFTER``) on its own
    columns, the operations of :func:`par4.simulation.loop.stateful_command`
    in their order.  A sample whose state is not finite gets code 7 (the
    single run's ``STATE_NONFINITE``), the entry as ``arm`` and its value.
    """
    x, v, xr, vr, ar, f = (
        local_vector(3),
        local_vector(3),
        local_vector(3),
        local_vector(3),
        local_vector(3),
        local_vector(3),
    )
    m, c = local_matrix(3, 3), local_matrix(3, 3)
    for b in range(L):
        for r in range(3):
            x[r], v[r] = X[r, b], V[r, b]
            xr[r], vr[r], ar[r] = R[r, b], R[3 + r, b], R[6 + r, b]
            f[r] = F[r, b]  # the previous sample's force, for an update before the command
            for j in range(3):
                m[r, j], c[r, j] = M[r, j, b], C[r, j, b]
        if not UPDATE_AFTER:
            UPDATE(t, h, x, v, xr, vr, ar, m, c, J[:, :, b], g[:, :, b], f, tau_cmd[:, b], tau[:, b], S[b])
        for r in range(3):
            f[r] = 0.0
        STATE_LAW(t, x, v, xr, vr, ar, m, c, g[:, :, b], f, S[b])
        F[0, b], F[1, b], F[2, b] = f[0], f[1], f[2]
        if not PINV:
            DISTRIBUTE(J[:, :, b], F[:, b], cs[6, b], cs[9, b], tau_cmd[:, b])
    if PINV:
        lane_pinv(J, F, tau_cmd, arms, L)
    lane_saturate(sat, cs, tau_cmd, tau, peak, L)
    for b in range(L):
        if UPDATE_AFTER:
            for r in range(3):
                x[r], v[r] = X[r, b], V[r, b]
                xr[r], vr[r], ar[r] = R[r, b], R[3 + r, b], R[6 + r, b]
                f[r] = F[r, b]
                for j in range(3):
                    m[r, j], c[r, j] = M[r, j, b], C[r, j, b]
            UPDATE(t, h, x, v, xr, vr, ar, m, c, J[:, :, b], g[:, :, b], f, tau_cmd[:, b], tau[:, b], S[b])
        s = S[b]
        for i in range(s.shape[0]):
            if not math.isfinite(s[i]):
                code[b], arm[b], val[b] = 7, i + 0.0, s[i]
                break


def lockstep_body(
    work, geo, cs, g, sat, dt, n, hold, refs, ri, X, V, live, metrics, prev, info, samples, codes, arms, L
):
    """n + 1 samples of L lanes in lockstep, on preallocated buffers; returns the number of steps taken.

    ``live`` (L,) is 1 for a running sample; a stop sets it to 0 and writes
    samples[b], codes[b] and info[:, b] (t, X (3), arm, value) as the single
    run does.  ``metrics`` (N_METRICS + 2m, L) and ``prev`` (6, L) accumulate.
    """
    Xs, Vs, J, M, C, code, arm, val, satd, peak, F, tau_cmd, tau, rhs, acc, kx, kv, R, S = work  # S: the states
    k = n * 0
    while k <= n:
        t = k * dt
        row = 2 * k
        # at a sample the terms are stored and X'' is eq (14) with C, as the single run's loop does at every
        # sample (its plant's accel hook), commanded or not
        lane_terms(geo, cs, X, V, J, M, C, code, arm, val, arms, L)
        if stop_lanes(live, code, arm, val, k, t, X, samples, codes, info, L) == 0:
            return k
        lane_reference(refs, ri, row, R, L)
        if hold == 0 or k % hold == 0:
            if STATEFUL:  # a law with a state (a constant per kernel): its stop after the sample's update
                lane_stateful_command(
                    cs, g, sat, t, hold * dt, X, V, R, J, M, C, F, tau_cmd, tau, peak, S, code, arm, val, arms, L
                )
                if stop_lanes(live, code, arm, val, k, t, X, samples, codes, info, L) == 0:
                    return k
            else:
                lane_command(cs, g, sat, t, X, V, R, J, M, C, F, tau_cmd, tau, peak, arms, L)
        lane_accel(J, M, C, V, tau, rhs, acc, L)
        lane_metrics(k, dt, cs, X, tau_cmd, tau, R, live, metrics, prev, satd, L)
        if k == n:
            for b in range(L):
                if live[b] != 0:
                    live[b] = 0
                    samples[b] = k + 1
                    codes[b] = 0
            return k
        # RK4: the first stage is the sample just recorded
        for r in range(3):
            for b in range(L):
                kx[0, r, b] = V[r, b]
                kv[0, r, b] = acc[r, b]
        for s in range(1, 4):
            h = 0.5 * dt if s < 3 else dt
            if hold == 0:  # continuous control: the law at every stage
                for r in range(3):
                    for b in range(L):
                        Xs[r, b] = X[r, b] + h * kx[s - 1, r, b]
                        Vs[r, b] = V[r, b] + h * kv[s - 1, r, b]
                lane_terms(geo, cs, Xs, Vs, J, M, C, code, arm, val, arms, L)
                stop_lanes(live, code, arm, val, k + 1, t + h, Xs, samples, codes, info, L)
                lane_reference(refs, ri, row + (1 if s < 3 else 2), R, L)
                lane_command(cs, g, sat, t + h, Xs, Vs, R, J, M, C, F, tau_cmd, tau, peak, arms, L)
                lane_accel(J, M, C, Vs, tau, rhs, acc, L)
                for r in range(3):
                    for b in range(L):
                        kx[s, r, b] = Vs[r, b]
                        kv[s, r, b] = acc[r, b]
            else:  # the command held: the stage's state, terms, X'' and slopes in one pass, nothing else stored
                lane_stage(geo, cs, X, V, h, kx[s - 1], kv[s - 1], Xs, kx[s], kv[s], tau, code, arm, val, arms, L)
                stop_lanes(live, code, arm, val, k + 1, t + h, Xs, samples, codes, info, L)
        for r in range(3):
            for b in range(L):
                xn = X[r, b] + dt / 6 * (kx[0, r, b] + 2 * kx[1, r, b] + 2 * kx[2, r, b] + kx[3, r, b])
                vn = V[r, b] + dt / 6 * (kv[0, r, b] + 2 * kv[1, r, b] + 2 * kv[2, r, b] + kv[3, r, b])
                X[r, b] = xn if live[b] != 0 else X[r, b]
                V[r, b] = vn if live[b] != 0 else V[r, b]
        k += 1
    return k


def lockstep_chunk(
    geo, consts, g, sat, dt, n, hold, refs, ri, X0, V0, lo, hi, metrics, info, samples, codes, arms, state0=None
):
    """Samples lo..hi - 1 in lockstep; sample-major inputs and outputs (rows lo..hi - 1 written).

    geo (B, m, 6), consts (B, 10), g (B, k, 3), sat (B,), refs (R, rows, 9)
    and ri (B,) the sample's table; X0, V0 (B, 3).  metrics (B, N_METRICS + 2m),
    info (B, 6), samples and codes (B,) receive each sample's figures and stop.
    ``arms`` is a tuple of one entry per arm (its length specialises the
    compiled kernel: :func:`lane_terms`).  ``state0`` (B, state size): the
    samples' initial states, for a law with a state (read, not written).

    NumPy packs the chunk into the lanes' layout (samples innermost) and
    unpacks the figures; :func:`lockstep_body`, compiled without the GIL, runs
    it (:mod:`par4.simulation.ensemble` runs chunks on threads).  Packing in
    NumPy rather than in numba saves compiling it (a shorter cold
    compilation); the values are the same copies.
    """
    m = geo.shape[1]
    if len(arms) != m:
        raise ValueError("arms: one entry per arm of the robot")
    nm = metrics.shape[1]
    L = hi - lo
    c = consts[lo:hi]
    gs = np.ascontiguousarray(geo[lo:hi].transpose(1, 2, 0), dtype=float)
    cs = np.empty((consts.shape[1] + 2, L))
    cs[: consts.shape[1]] = c.T
    cs[consts.shape[1]] = 1.0 / (c[:, 2] * c[:, 3])
    cs[consts.shape[1] + 1] = 0.5 / c[:, 2]
    gg = np.ascontiguousarray(g[lo:hi].transpose(1, 2, 0), dtype=float)
    X = np.ascontiguousarray(X0[lo:hi].T, dtype=float)
    V = np.ascontiguousarray(V0[lo:hi].T, dtype=float)
    work = (
        np.empty((3, L)),
        np.empty((3, L)),
        np.empty((m, 3, L)),
        np.empty((3, 3, L)),
        np.empty((3, 3, L)),
        np.zeros(L, dtype=np.int64),
        np.empty(L),
        np.empty(L),
        np.empty(L),
        np.empty(L),
        np.zeros((3, L)),  # F: zeros, what an update before the first command sees
        np.zeros((m, L)),
        np.zeros((m, L)),
        np.empty((3, L)),
        np.empty((3, L)),
        np.empty((4, 3, L)),
        np.empty((4, 3, L)),
        np.empty((9, L)),
        np.zeros((L, 0)) if state0 is None else np.array(state0[lo:hi], dtype=float),
    )
    live = np.ones(L, dtype=np.int64)
    met = np.zeros((nm, L))
    prev = np.zeros((6, L))
    inf = np.zeros((6, L))
    smp = np.zeros(L, dtype=np.int64)
    cod = np.zeros(L, dtype=np.int64)
    lockstep_body(
        work,
        gs,
        cs,
        gg,
        np.ascontiguousarray(sat[lo:hi]),
        dt,
        n,
        hold,
        refs,
        np.ascontiguousarray(ri[lo:hi]),
        X,
        V,
        live,
        met,
        prev,
        inf,
        smp,
        cod,
        arms,
        L,
    )
    metrics[lo:hi] = met.T
    info[lo:hi] = inf.T
    samples[lo:hi] = smp
    codes[lo:hi] = cod


#: The functions specialised together per controller (:func:`par4.simulation.kernels.lockstep_for`).
LOCKSTEP_FUNCTIONS = (lane_command, lane_stateful_command, lockstep_body, lockstep_chunk)
