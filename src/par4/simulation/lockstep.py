"""The lockstep ensemble: B samples of one law on the RK4 model plant, advanced together, step by step.

The state of the samples of a chunk is held as arrays over the samples
(structure of arrays: X[r, b], J[i, r, b], ...).  Each phase of a step is
a loop over the samples whose body composes the model's scalar laws
(:func:`par4.model.terms.closure`, :func:`~par4.model.terms.elbows_out_cs`,
:func:`~par4.model.terms.arm_row`, :func:`~par4.model.terms.cofactor_solve`)
without a branch or a call, so LLVM vectorises it: four (AVX2) samples per
instruction.  The controller's law, the distribution, the saturation and
the metrics are the functions the single run calls, called for each sample
on its columns (``X[:, b]``, ``J[:, :, b]``).

A sample's arithmetic is the single run's operation for operation (the
same formulas in the same order, IEEE arithmetic without contraction), so
every sample equals :func:`par4.simulation.engine.simulate` on its scenario
bit for bit, whatever the batch size, the chunking or the thread count.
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

import numpy as np
from numba import njit

from par4.control.saturation import saturate_torques
from par4.model.terms import (
    EQ15_ZERO,
    NONFINITE,
    SINGULAR_JQ,
    arm_row,
    closure,
    cofactor_solve,
    elbows_out_cs,
    mass_coriolis_add,
    mass_coriolis_entries,
)
from par4.simulation.loop import accumulate_metrics

__all__ = [
    "lane_terms",
    "lane_accel",
    "lane_mass_coriolis",
    "lane_command",
    "lockstep_body",
    "lockstep_chunk",
    "noalias_option",
    "stop_lanes",
    "LANE_OPTIONS",
    "LOCKSTEP_FUNCTIONS",
]

LAW = DISTRIBUTE = None  # bound per controller by par4.simulation.kernels


@cache
def noalias_option() -> dict:
    """numba's ``noalias`` flag (array arguments do not overlap) as a decorator option, where numba has it.

    numba sets the flag itself on the bodies of its parallel loops but has no
    decorator option for it, so par4 maps one.  Without it LLVM must check at
    run time that the dozen arrays of a loop over the samples do not overlap,
    gives up (too many checks) and leaves the loop scalar.  The lockstep
    kernel's arrays are separate allocations, so the promise holds.
    """
    try:
        from numba.core.cpu import CPUTargetOptions
        from numba.core.options import TargetOptions

        if not hasattr(CPUTargetOptions, "par4_noalias"):
            CPUTargetOptions.par4_noalias = TargetOptions.Mapping("noalias")  # type: ignore[attr-defined]
        return {"par4_noalias": True}
    except (ImportError, AttributeError):  # another numba: correct, only slower
        return {}


#: How the loops over the samples compile: no reference counting, arrays that do not overlap.  They
#: are called, not inlined: a call serves a whole chunk of samples, and the law-independent ones
#: compile once for every controller.
LANE_OPTIONS = {"cache": True, "error_model": "numpy", "_nrt": False, **noalias_option()}


@njit(**LANE_OPTIONS)
def lane_terms(geo, cs, X, V, J, Jd, M, C, jqn, rat, wv, wi, code, arm, val, arms, L):
    """The model terms of :func:`par4.model.terms.checked_model_terms` for L samples; code[b] 0 or a stop.

    geo (m, 6, L) and cs (12, L) are the samples' robots (the loop's consts, 1 / (l_A l_B), 0.5 / l_A);
    X, V (3, L); J, Jd (m, 3, L); M, C (3, 3, L); jqn, rat (m, L), wv, wi (L,) work arrays.  code, arm and val
    get, per sample, the status code and (arm, value) of the first failed
    check in the single run's order: not finite, an arm that cannot reach
    (the first), singular (the worst arm, the first of equals), too fast.
    """
    m = geo.shape[0]
    for b in range(L):
        fin = (
            math.isfinite(X[0, b])
            & math.isfinite(X[1, b])
            & math.isfinite(X[2, b])
            & math.isfinite(V[0, b])
            & math.isfinite(V[1, b])
            & math.isfinite(V[2, b])
        )
        code[b] = 0 if fin else 1
        arm[b] = 0.0 if fin else NONFINITE
        val[b] = 0.0
        wv[b] = math.inf
        wi[b] = 0.0
    for i in range(m):
        for b in range(L):
            R_tp, R_b, l_A, l_B = cs[0, b], cs[1, b], cs[2, b], cs[3, b]
            ux, uy, uz = geo[i, 0, b], geo[i, 1, b], geo[i, 2, b]
            x, y, z = X[0, b], X[1, b], X[2, b]
            a, c, K, rho2 = closure(ux, uy, uz, R_tp, R_b, l_A, l_B, cs[11, b], x, y, z)  # cs[11] = 0.5 / l_A
            inv_rho2 = 1.0 / rho2
            disc = rho2 - K * K
            cq, sq = elbows_out_cs(a, c, K, inv_rho2, disc)
            j0, j1, j2, d0, d1, d2, qdi, D = arm_row(
                ux,
                uy,
                uz,
                geo[i, 3, b],
                geo[i, 4, b],
                geo[i, 5, b],
                R_tp,
                l_A,
                x,
                y,
                z,
                V[0, b],
                V[1, b],
                V[2, b],
                cq,
                sq,
            )
            J[i, 0, b] = j0
            J[i, 1, b] = j1
            J[i, 2, b] = j2
            Jd[i, 0, b] = d0
            Jd[i, 1, b] = d1
            Jd[i, 2, b] = d2
            jqn[i, b] = abs(D) * cs[10, b]  # cs[10] = 1 / (l_A l_B)
            # -1 where the arm reaches, else the single run's value (K / rho)^2 (NaN for rho = 0)
            rat[i, b] = -1.0 if (disc >= 0.0) & (rho2 > 0.0) else K * K * inv_rho2
    # the checks in a loop of their own: with them, LLVM leaves the loop above scalar
    for i in range(m):
        for b in range(L):
            first = (not (rat[i, b] < 0.0)) & (code[b] == 0)
            code[b] = 2 if first else code[b]
            arm[b] = i + 1.0 if first else arm[b]
            val[b] = rat[i, b] if first else val[b]
            lower = jqn[i, b] < wv[b]
            wv[b] = jqn[i, b] if lower else wv[b]
            wi[b] = i + 0.0 if lower else wi[b]
    for b in range(L):
        sing = (code[b] == 0) & (wv[b] < SINGULAR_JQ)
        code[b] = 3 if sing else code[b]
        arm[b] = wi[b] + 1.0 if sing else arm[b]
        val[b] = wv[b] if sing else val[b]
        sp = math.sqrt(V[0, b] * V[0, b] + V[1, b] * V[1, b] + V[2, b] * V[2, b])
        fast = (code[b] == 0) & (sp > cs[7, b])
        code[b] = 1 if fast else code[b]
        arm[b] = -1.0 if fast else arm[b]
        val[b] = sp if fast else val[b]
    lane_mass_coriolis(J, Jd, cs, M, C, arms, L)


@njit(**LANE_OPTIONS)
def lane_mass_coriolis(J, Jd, cs, M, C, arms, L):
    """M and C of eq (15) for L samples, by the single run's ``terms.mass_coriolis_add`` / ``_entries``.

    ``arms`` is a tuple with one entry per arm: its length is a constant of
    the compiled code, so LLVM unrolls the sum over the arms and vectorises
    the loop over the samples with the 15 sums in registers (a runtime arm
    count leaves the sums in memory, three times slower).
    """
    for b in range(L):
        s = EQ15_ZERO
        for i in range(len(arms)):
            s = mass_coriolis_add(s, J[i, 0, b], J[i, 1, b], J[i, 2, b], Jd[i, 0, b], Jd[i, 1, b], Jd[i, 2, b])
        e = mass_coriolis_entries(s, cs[4, b], cs[5, b])
        M[0, 0, b], M[0, 1, b], M[0, 2, b], M[1, 1, b], M[1, 2, b], M[2, 2, b] = e[0], e[1], e[2], e[3], e[4], e[5]
        M[1, 0, b], M[2, 0, b], M[2, 1, b] = e[1], e[2], e[4]
        C[0, 0, b], C[0, 1, b], C[0, 2, b] = e[6], e[7], e[8]
        C[1, 0, b], C[1, 1, b], C[1, 2, b] = e[9], e[10], e[11]
        C[2, 0, b], C[2, 1, b], C[2, 2, b] = e[12], e[13], e[14]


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
def stop_lanes(live, code, arm, val, kept, t, X, samples, codes, info, L):
    """Stop each running sample whose code is not 0 (``kept`` samples; info: t, X, arm, value); returns how many run."""
    running = 0
    for b in range(L):
        if live[b] != 0 and code[b] != 0:
            live[b] = 0
            samples[b] = kept
            codes[b] = code[b]
            info[0, b] = t
            info[1, b], info[2, b], info[3, b] = X[0, b], X[1, b], X[2, b]
            info[4, b], info[5, b] = arm[b], val[b]
        running += live[b]
    return running


def lane_command(cs, g, sat, t, X, V, refs, ri, row, J, M, C, F, tau_cmd, tau, L):
    """The law, the distribution and the saturation of each sample, on its columns (as ``loop.command``)."""
    for b in range(L):
        ref = refs[ri[b]]
        LAW(
            t,
            X[:, b],
            V[:, b],
            ref[row, 0:3],
            ref[row, 3:6],
            ref[row, 6:9],
            M[:, :, b],
            C[:, :, b],
            g[:, :, b],
            F[:, b],
        )
        DISTRIBUTE(J[:, :, b], F[:, b], cs[6, b], cs[9, b], tau_cmd[:, b])
        saturate_torques(sat[b], cs[6, b], tau_cmd[:, b], tau[:, b])


def lockstep_body(
    work, geo, cs, g, sat, dt, n, hold, refs, ri, X, V, live, metrics, prev, info, samples, codes, arms, L
):
    """n + 1 samples of L lanes in lockstep, on preallocated buffers; returns the number of steps taken.

    ``live`` (L,) is 1 for a running sample; a stop sets it to 0 and writes
    samples[b], codes[b] and info[:, b] (t, X (3), arm, value) as the single
    run does.  ``metrics`` (N_METRICS + 2m, L) and ``prev`` (6, L) accumulate.
    """
    Xs, Vs, J, Jd, M, C, jqn, rat, wv, wi, code, arm, val, F, tau_cmd, tau, rhs, acc, kx, kv = work
    k = n * 0
    while k <= n:
        t = k * dt
        row = 2 * k
        lane_terms(geo, cs, X, V, J, Jd, M, C, jqn, rat, wv, wi, code, arm, val, arms, L)
        if stop_lanes(live, code, arm, val, k, t, X, samples, codes, info, L) == 0:
            return k
        if hold == 0 or k % hold == 0:
            lane_command(cs, g, sat, t, X, V, refs, ri, row, J, M, C, F, tau_cmd, tau, L)
        lane_accel(J, M, C, V, tau, rhs, acc, L)
        for b in range(L):
            if live[b] != 0:
                accumulate_metrics(
                    k, dt, cs[6, b], X[:, b], tau_cmd[:, b], tau[:, b], refs[ri[b]], row, metrics[:, b], prev[:, b]
                )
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
            for r in range(3):
                for b in range(L):
                    Xs[r, b] = X[r, b] + h * kx[s - 1, r, b]
                    Vs[r, b] = V[r, b] + h * kv[s - 1, r, b]
            lane_terms(geo, cs, Xs, Vs, J, Jd, M, C, jqn, rat, wv, wi, code, arm, val, arms, L)
            stop_lanes(live, code, arm, val, k + 1, t + h, Xs, samples, codes, info, L)
            if hold == 0:
                lane_command(
                    cs, g, sat, t + h, Xs, Vs, refs, ri, row + (1 if s < 3 else 2), J, M, C, F, tau_cmd, tau, L
                )
            lane_accel(J, M, C, Vs, tau, rhs, acc, L)
            for r in range(3):
                for b in range(L):
                    kx[s, r, b] = Vs[r, b]
                    kv[s, r, b] = acc[r, b]
        for r in range(3):
            for b in range(L):
                xn = X[r, b] + dt / 6 * (kx[0, r, b] + 2 * kx[1, r, b] + 2 * kx[2, r, b] + kx[3, r, b])
                vn = V[r, b] + dt / 6 * (kv[0, r, b] + 2 * kv[1, r, b] + 2 * kv[2, r, b] + kv[3, r, b])
                X[r, b] = xn if live[b] != 0 else X[r, b]
                V[r, b] = vn if live[b] != 0 else V[r, b]
        k += 1
    return k


def lockstep_chunk(geo, consts, g, sat, dt, n, hold, refs, ri, X0, V0, lo, hi, metrics, info, samples, codes, arms):
    """Samples lo..hi - 1 in lockstep; sample-major inputs and outputs (rows lo..hi - 1 written).

    geo (B, m, 6), consts (B, 10), g (B, k, 3), sat (B,), refs (R, rows, 9)
    and ri (B,) the sample's table; X0, V0 (B, 3).  metrics (B, N_METRICS + 2m),
    info (B, 6), samples and codes (B,) receive each sample's figures and stop.
    ``arms`` is a tuple of one entry per arm (its length specialises the
    compiled kernel: :func:`lane_mass_coriolis`).

    NumPy packs the chunk into the lanes' layout (samples innermost) and
    unpacks the figures; :func:`lockstep_body`, compiled without the GIL, runs
    it (:mod:`par4.simulation.ensemble` runs chunks on threads).  Packing in
    NumPy rather than in numba saves compiling it (about 1.5 s of a cold
    lockstep kernel); the values are the same copies.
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
        np.empty((m, 3, L)),
        np.empty((3, 3, L)),
        np.empty((3, 3, L)),
        np.empty((m, L)),
        np.empty((m, L)),
        np.empty(L),
        np.empty(L),
        np.zeros(L, dtype=np.int64),
        np.empty(L),
        np.empty(L),
        np.empty((3, L)),
        np.zeros((m, L)),
        np.zeros((m, L)),
        np.empty((3, L)),
        np.empty((3, L)),
        np.empty((4, 3, L)),
        np.empty((4, 3, L)),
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
LOCKSTEP_FUNCTIONS = (lane_command, lockstep_body, lockstep_chunk)
