"""Single-run us/step and ensemble us per sample-step, beside floor kernels, measured in one run.

* single run: par4's compiled loop with full recording (``run_arrays``), and
  the floor kernel of ``bench_step.py`` (same algorithm, nothing recorded,
  reference computed inline);
* ensemble: ``run_group`` on prepared samples (the kernel and its packing;
  metrics only, no series; the per-sample set-up, ``engine.prepare``, is
  timed apart) for B samples (starts
  spread over 1 mm) against B = 1, 8, 64, 256, 1024 and 1 or 2 numba
  threads, beside a floor written here: the bench_step floor kernel for each
  sample under the same ``prange`` over chunks;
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
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_step import floor_kernel  # noqa: E402

from par4.control import make_controller  # noqa: E402
from par4.model.terms import constants, geometry  # noqa: E402
from par4.simulation.engine import run_arrays  # noqa: E402
from par4.simulation.engine import prepare  # noqa: E402
from par4.simulation.ensemble import run_ensemble, run_group  # noqa: E402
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
        print(f"  {'B':>6} {'threads':>7} {'ensemble':>9} {'floor':>9} {'ens/floor':>9} {'ens CPU':>9} "
              f"{'floor CPU':>9} {'single/ens':>10}")
        for B in BATCHES:
            scs = [sc.replace(start=st) for st in starts(B)]
            t0 = time.perf_counter()
            prepared = [prepare(x) for x in scs]
            t_prep = (time.perf_counter() - t0) / B
            X0 = np.array(starts(B))
            V0 = np.zeros((B, 3))
            out = np.zeros(B, dtype=np.int64)
            for threads in (1, 2):
                chunk = max(1, -(-B // (4 * threads)))
                t_e, c_e = (v / (B * n) for v in best_of(lambda: run_group(prepared, threads=threads),
                                                         a.repeat))
                numba.set_num_threads(max(1, min(threads, -(-B // chunk))))  # as the ensemble does
                floor_ensemble(*fargs, n, X0, V0, *tail, chunk, out)
                t_f, c_f = (v / (B * n) for v in best_of(lambda: floor_ensemble(*fargs, n, X0, V0, *tail, chunk, out),
                                                         a.repeat))
                numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
                if threads == 1:
                    print(f"  {B:>6} set-up per sample (prepare: reference table, reach checks): {t_prep * 1e3:.2f} ms")
                print(f"  {B:>6} {threads:>7} {t_e * 1e6:>9.3f} {t_f * 1e6:>9.3f} {t_e / t_f:>9.2f} "
                      f"{c_e * 1e6:>9.3f} {c_f * 1e6:>9.3f} {t_single / t_e:>10.2f}")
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
