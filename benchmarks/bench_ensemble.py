"""Single-run us/step and ensemble us per sample-step, beside floor kernels, measured in one run.

* single run: par4's compiled loop with full recording (``run_arrays``), and
  the floor kernel of ``bench_step.py`` (same algorithm, nothing recorded,
  reference computed inline);
* ensemble: ``run_group`` on prepared samples (the kernel and its packing;
  metrics only, no series; the per-sample set-up, ``engine.prepare``, is
  timed apart) for B samples (starts spread over 1 mm) against
  B = 1, 8, 64, 256, 1024 and 1 or 2 threads, with each kernel beside a
  floor written here:

  - the lockstep kernel (``kernel="lockstep"``: samples in lockstep, loops
    over the samples vectorised) beside ``floor_lockstep``, the same loop in
    the same layout with nothing recorded, no stop checks, one robot and one
    gain set, the reference inline, on the same chunks and threads;
  - the per-sample kernel (each sample through the single-run loop) beside
    the bench_step floor kernel for each sample under the same ``prange``;
* ``--compile``: the ensemble kernel's compile time, cold (empty
  NUMBA_CACHE_DIR) and cached, each in a fresh process.

The machine is shared: compare the ratios within one run, not the absolute
numbers across runs.

Usage: python benchmarks/bench_ensemble.py [--duration 0.1] [--repeat 3] [--compile]
"""

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_step import floor_kernel  # noqa: E402

from par4.compiling import unrolling  # noqa: E402
from par4.control import make_controller  # noqa: E402
from par4.control.laws import fal_sloped  # noqa: E402
from par4.model.terms import (  # noqa: E402
    EQ15_ZERO,
    GRAM_ZERO,
    arm_row,
    closure,
    cofactor_solve,
    constants,
    elbows_out_cs,
    geometry,
    gram_add,
    mass_coriolis_add,
    mass_coriolis_entries,
    mass_entries,
)
from par4.simulation.engine import (
    ReferenceCache,  # noqa: E402
    prepare,  # noqa: E402
    run_arrays,  # noqa: E402
)
from par4.simulation.ensemble import LOCKSTEP_CHUNK, run_ensemble, run_group  # noqa: E402
from par4.simulation.lockstep import LANE_OPTIONS  # noqa: E402
from par4.simulation.scenario import Scenario  # noqa: E402

BATCHES = (1, 8, 64, 256, 1024)


@njit(cache=True, parallel=True)
def floor_ensemble(geo, consts, ctrl, gains, dt, n, X0, V0, amp, w, ph, cz, chunk, out):
    """The floor kernel for each sample (start X0[b]), chunks of samples over threads."""
    B = X0.shape[0]
    nchunks = (B + chunk - 1) // chunk
    for c in prange(nchunks):
        for b in range(c * chunk, min(B, (c + 1) * chunk)):
            out[b] = floor_kernel(geo, consts, ctrl, gains, dt, n, X0[b], V0[b], amp, w, ph, cz)


@njit(cache=True, error_model="numpy", inline="always")
def _soa_arm(geo, i, R_tp, R_b, l_A, l_B, inv_2lA, x, y, z, vx, vy, vz):
    """Arm i's rows of J_m and J_m' at one sample's state (the model's laws, no checks)."""
    ux, uy = geo[i, 0], geo[i, 1]
    dx, dy, a, K, rho2 = closure(ux, uy, R_tp, R_b, l_A, l_B, inv_2lA, x, y, z)
    cq, sq, wq = elbows_out_cs(a, z, K, 1.0 / rho2, rho2 - K * K)
    j0, j1, j2, d0, d1, d2, _, _, jdv = arm_row(ux, uy, l_A, dx, dy, z, K, cq, sq, wq, vx, vy, vz)
    return j0, j1, j2, d0, d1, d2, jdv


@njit(**LANE_OPTIONS)
def _soa_terms(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, X, V, J, M, C, arms, L):
    """J_m, M and C of L samples in one pass over the samples (the lockstep layout), no checks."""
    inv_2lA = 0.5 / l_A
    for b in range(L):
        x, y, z, vx, vy, vz = X[0, b], X[1, b], X[2, b], V[0, b], V[1, b], V[2, b]
        e = EQ15_ZERO
        for i in range(len(arms)):  # a compile-time arm count (as lockstep.lane_terms)
            j0, j1, j2, d0, d1, d2, _ = _soa_arm(geo, i, R_tp, R_b, l_A, l_B, inv_2lA, x, y, z, vx, vy, vz)
            e = mass_coriolis_add(e, j0, j1, j2, d0, d1, d2)
            J[i, 0, b], J[i, 1, b], J[i, 2, b] = j0, j1, j2
        e = mass_coriolis_entries(e, I_tot, M_tot)
        M[0, 0, b], M[0, 1, b], M[0, 2, b], M[1, 1, b], M[1, 2, b], M[2, 2, b] = e[0], e[1], e[2], e[3], e[4], e[5]
        M[1, 0, b], M[2, 0, b], M[2, 1, b] = e[1], e[2], e[4]
        C[0, 0, b], C[0, 1, b], C[0, 2, b] = e[6], e[7], e[8]
        C[1, 0, b], C[1, 1, b], C[1, 2, b] = e[9], e[10], e[11]
        C[2, 0, b], C[2, 1, b], C[2, 2, b] = e[12], e[13], e[14]


@njit(**LANE_OPTIONS)
def _soa_stage(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, X, V, tau, acc, arms, L):
    """An RK4 stage under a held command for L samples, in one pass, nothing stored (as lockstep.lane_stage)."""
    inv_2lA = 0.5 / l_A
    for b in range(L):
        x, y, z, vx, vy, vz = X[0, b], X[1, b], X[2, b], V[0, b], V[1, b], V[2, b]
        g = GRAM_ZERO
        f0 = f1 = f2 = 0.0
        for i in range(len(arms)):
            j0, j1, j2, _, _, _, jdv = _soa_arm(geo, i, R_tp, R_b, l_A, l_B, inv_2lA, x, y, z, vx, vy, vz)
            g = gram_add(g, j0, j1, j2)
            ti = tau[i, b] - I_tot * jdv
            f0 += j0 * ti
            f1 += j1 * ti
            f2 += j2 * ti
        e = mass_entries(g, I_tot, M_tot)
        acc[0, b], acc[1, b], acc[2, b] = cofactor_solve(e[0], e[1], e[2], e[1], e[3], e[4], e[2], e[4], e[5],
                                                         f0, f1, f2)


@njit(**LANE_OPTIONS)
def _soa_accel(J, M, C, V, tau, acc, L):
    m = J.shape[0]
    for b in range(L):
        f0 = f1 = f2 = 0.0
        for i in range(m):
            f0 += J[i, 0, b] * tau[i, b]
            f1 += J[i, 1, b] * tau[i, b]
            f2 += J[i, 2, b] * tau[i, b]
        r0 = f0 - (C[0, 0, b] * V[0, b] + C[0, 1, b] * V[1, b] + C[0, 2, b] * V[2, b])
        r1 = f1 - (C[1, 0, b] * V[0, b] + C[1, 1, b] * V[1, b] + C[1, 2, b] * V[2, b])
        r2 = f2 - (C[2, 0, b] * V[0, b] + C[2, 1, b] * V[1, b] + C[2, 2, b] * V[2, b])
        acc[0, b], acc[1, b], acc[2, b] = cofactor_solve(M[0, 0, b], M[0, 1, b], M[0, 2, b], M[1, 0, b], M[1, 1, b],
                                                         M[1, 2, b], M[2, 0, b], M[2, 1, b], M[2, 2, b], r0, r1, r2)


@njit(cache=True, error_model="numpy", nogil=True)
def floor_lockstep(geo, consts, ctrl, gains, dt, n, X0, V0, amp, w, ph, cz, arms):
    """The lockstep floor: the same closed loop for the samples X0 (3, L) in the lockstep layout.

    Model terms with the samples innermost, APD or ANPD, eq (18), clipping and
    RK4 whose first stage reuses the sample's terms and whose other stages are
    one pass over the samples each (terms and X'' in registers); nothing recorded, no stop
    checks, one robot and one gain set for every sample, the sinusoid inline.
    """
    R_tp, R_b, l_A, l_B, I_tot, M_tot, tau_max = (consts[0], consts[1], consts[2], consts[3], consts[4], consts[5],
                                                   consts[6])
    m = geo.shape[0]
    L = X0.shape[1]
    X, V = X0.copy(), V0.copy()
    Xs, Vs = np.empty((3, L)), np.empty((3, L))
    J, M, C = np.empty((m, 3, L)), np.empty((3, 3, L)), np.empty((3, 3, L))
    tau, acc = np.zeros((m, L)), np.empty((3, L))
    kx, kv = np.empty((4, 3, L)), np.empty((4, 3, L))
    for k in range(n):
        t = k * dt
        th = w * t + ph
        xr, zr = amp * math.sin(th), cz
        vr = amp * w * math.cos(th)
        ar = -amp * w * w * math.sin(th)
        _soa_terms(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, X, V, J, M, C, arms, L)
        for b in range(L):
            e0, e1, e2 = xr - X[0, b], 0.0 - X[1, b], zr - X[2, b]
            d0, d1, d2 = vr - V[0, b], -V[1, b], -V[2, b]
            if ctrl == 0:
                F0 = gains[0, 0] * e0 + gains[1, 0] * d0
                F1 = gains[0, 1] * e1 + gains[1, 1] * d1
                F2 = gains[0, 2] * e2 + gains[1, 2] * d2
            else:
                F0 = (gains[0, 0] * fal_sloped(e0, gains[2, 0], gains[4, 0], gains[6, 0])
                      + gains[1, 0] * fal_sloped(d0, gains[3, 0], gains[5, 0], gains[7, 0]))
                F1 = (gains[0, 1] * fal_sloped(e1, gains[2, 1], gains[4, 1], gains[6, 1])
                      + gains[1, 1] * fal_sloped(d1, gains[3, 1], gains[5, 1], gains[7, 1]))
                F2 = (gains[0, 2] * fal_sloped(e2, gains[2, 2], gains[4, 2], gains[6, 2])
                      + gains[1, 2] * fal_sloped(d2, gains[3, 2], gains[5, 2], gains[7, 2]))
            F0 += M[0, 0, b] * ar + C[0, 0, b] * vr
            F1 += M[1, 0, b] * ar + C[1, 0, b] * vr
            F2 += M[2, 0, b] * ar + C[2, 0, b] * vr
            a00 = a01 = a02 = a11 = a12 = a22 = 0.0
            for i in range(m):
                a00 += J[i, 0, b] * J[i, 0, b]
                a01 += J[i, 0, b] * J[i, 1, b]
                a02 += J[i, 0, b] * J[i, 2, b]
                a11 += J[i, 1, b] * J[i, 1, b]
                a12 += J[i, 1, b] * J[i, 2, b]
                a22 += J[i, 2, b] * J[i, 2, b]
            y0, y1, y2 = cofactor_solve(a00, a01, a02, a01, a11, a12, a02, a12, a22, F0, F1, F2)
            for i in range(m):
                tau[i, b] = min(max(J[i, 0, b] * y0 + J[i, 1, b] * y1 + J[i, 2, b] * y2, -tau_max), tau_max)
        _soa_accel(J, M, C, V, tau, acc, L)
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
            _soa_stage(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, Xs, Vs, tau, acc, arms, L)
            for r in range(3):
                for b in range(L):
                    kx[s, r, b] = Vs[r, b]
                    kv[s, r, b] = acc[r, b]
        for r in range(3):
            for b in range(L):
                X[r, b] += dt / 6 * (kx[0, r, b] + 2 * kx[1, r, b] + 2 * kx[2, r, b] + kx[3, r, b])
                V[r, b] += dt / 6 * (kv[0, r, b] + 2 * kv[1, r, b] + 2 * kv[2, r, b] + kv[3, r, b])
    return X


def floor_lockstep_threads(fargs, n, X0, tail, chunk, threads):
    """The lockstep floor over chunks of samples on threads, as the ensemble runs its kernel."""
    parts = [np.ascontiguousarray(X0[lo : lo + chunk].T) for lo in range(0, len(X0), chunk)]
    zeros = [np.zeros_like(p) for p in parts]
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(lambda pv: floor_lockstep(*fargs, n, pv[0], pv[1], *tail, (0,) * fargs[0].shape[0]), zip(parts, zeros)))


def best_of(f, repeat):
    """(best wall time, best CPU time of the process, all threads) over ``repeat`` calls [s]."""
    wall = cpu = math.inf
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        f()
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return wall, cpu


def starts(B):
    x = -0.15 + 1e-3 * (np.arange(B) / max(B - 1, 1))
    return [(float(v), 0.0, -0.53) for v in x]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=0.1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--compile", action="store_true")
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores; numba threads available: {numba.config.NUMBA_NUM_THREADS}; "
          f"load average {os.getloadavg()[0]:.1f}\n")
    for name in ("apd", "anpd"):
        base = Scenario(controller=make_controller(name))
        sc1 = base  # the paper's scenario, 1 s
        run_arrays(sc1.replace(duration=1e-3))
        n1 = sc1.settings.n_steps
        t_single, c_single = (v / n1 for v in best_of(lambda: run_arrays(sc1), a.repeat))
        r, s, tr = sc1.robot, sc1.settings, sc1.trajectory
        fargs = (geometry(r), constants(r), 0 if name == "apd" else 1, sc1.controller.packed_gains(), s.dt)
        tail = (tr.amplitude, 2 * math.pi * tr.frequency, tr.phase, tr.centre[2])
        x0 = np.array([-0.15, 0.0, -0.53])
        floor_kernel(*fargs, 10, x0, np.zeros(3), *tail)
        t_floor1, c_floor1 = (v / n1 for v in best_of(lambda: floor_kernel(*fargs, n1, x0, np.zeros(3), *tail),
                                                       a.repeat))
        print(f"{name}: single run, 1 s at 1e-4 s (us/step: wall, CPU)")
        print(f"  compiled engine, full recording   {t_single * 1e6:8.3f} {c_single * 1e6:8.3f}")
        print(f"  floor kernel, nothing recorded    {t_floor1 * 1e6:8.3f} {c_floor1 * 1e6:8.3f}   engine / floor = "
              f"{t_single / t_floor1:.2f} (wall), {c_single / c_floor1:.2f} (CPU)")
        sc = base.replace(duration=a.duration)
        n = sc.settings.n_steps
        run_ensemble([sc.replace(duration=1e-3)], threads=1)
        print(f"  ensemble, {a.duration:g} s per sample ({n} steps), metrics only, us per sample-step "
              "(wall; CPU = all threads' CPU time per sample-step):")
        print(f"  {'B':>6} {'threads':>7} {'lockstep':>9} {'floor':>9} {'lock/flr':>9} {'per-smpl':>9} "
              f"{'floor':>9} {'per/flr':>9} {'lock CPU':>9} {'single/lock':>11}")
        for B in BATCHES:
            scs = [sc.replace(start=st) for st in starts(B)]
            t0 = time.perf_counter()
            tables = ReferenceCache(2**62, any_trajectory=True)
            prepared = [prepare(x, tables) for x in scs]
            t_prep = (time.perf_counter() - t0) / B
            X0 = np.array(starts(B))
            V0 = np.zeros((B, 3))
            out = np.zeros(B, dtype=np.int64)
            with unrolling():  # as the lockstep kernel compiles (its arm loops unrolled)
                floor_lockstep(*fargs, 2, X0[:1].T.copy(), V0[:1].T.copy(), *tail, (0,) * fargs[0].shape[0])
            for threads in (1, 2):
                ls_chunk = min(LOCKSTEP_CHUNK, max(4, -(-B // threads)))
                t_l, c_l = (v / (B * n) for v in best_of(lambda: run_group(prepared, threads=threads,
                                                                           kernel="lockstep"), a.repeat))
                t_lf, _ = (v / (B * n) for v in best_of(lambda: floor_lockstep_threads(fargs, n, X0, tail, ls_chunk,
                                                                                      threads), a.repeat))
                chunk = max(1, -(-B // (4 * threads)))
                t_e, c_e = (v / (B * n) for v in best_of(lambda: run_group(prepared, threads=threads,
                                                                           kernel="per-sample"), a.repeat))
                numba.set_num_threads(max(1, min(threads, -(-B // chunk))))  # as the ensemble does
                floor_ensemble(*fargs, n, X0, V0, *tail, chunk, out)
                t_f, c_f = (v / (B * n) for v in best_of(lambda: floor_ensemble(*fargs, n, X0, V0, *tail, chunk, out),
                                                         a.repeat))
                numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
                if threads == 1:
                    print(f"  {B:>6} set-up per sample (prepare: reference table, reach checks): {t_prep * 1e3:.2f} ms")
                print(f"  {B:>6} {threads:>7} {t_l * 1e6:>9.3f} {t_lf * 1e6:>9.3f} {t_l / t_lf:>9.2f} "
                      f"{t_e * 1e6:>9.3f} {t_f * 1e6:>9.3f} {t_e / t_f:>9.2f} {c_l * 1e6:>9.3f} {t_single / t_l:>11.2f}")
        print()
    if a.compile:
        code = ("import time; t0 = time.perf_counter(); from par4.simulation.ensemble import run_ensemble; "
                "from par4.simulation.scenario import Scenario; run_ensemble([Scenario().replace(duration=1e-3)]); "
                "print(time.perf_counter() - t0)")
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "NUMBA_CACHE_DIR": cache}
            times = [float(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                          check=True).stdout.split()[-1]) for _ in range(2)]
        print(f"first ensemble run (ANPD) incl. imports: cold (empty cache) {times[0]:.1f} s, cached {times[1]:.1f} s")


if __name__ == "__main__":
    main()
