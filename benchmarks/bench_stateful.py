"""Cost per step of the laws with a state (PID, ADRC) against APD: the single-run kernel and the lockstep ensemble.

    PYTHONPATH=src python benchmarks/bench_stateful.py [--duration 2.0] [--samples 64] [--repeat 5]

Each figure is the best of ``--repeat`` runs (kernels compiled or loaded
first): a single run's time per RK4 step (every series recorded), and one
lockstep ensemble call's time per sample-step on one thread (metrics only).
Prints the ratio to APD; the target is at most 1.3.
"""

from __future__ import annotations

import argparse
import time

from par4.control import make_controller
from par4.simulation import Scenario
from par4.simulation.engine import run_arrays
from par4.simulation.ensemble import run_ensemble


def _best(fn, repeat):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--controllers", default="apd,pid,adrc,anpd")
    a = ap.parse_args()
    names = a.controllers.split(",")
    single, lock = {}, {}
    for name in names:
        sc = Scenario(controller=make_controller(name)).replace(duration=a.duration, start=(-0.145, 0.0, -0.53))
        run_arrays(sc)
        single[name] = _best(lambda sc=sc: run_arrays(sc), a.repeat) / sc.settings.n_steps
        scs = [sc.replace(start=(-0.145, 0.0, -0.53 + 1e-4 * i), duration=a.duration / 4) for i in range(a.samples)]
        run_ensemble(scs[:4], kernel="lockstep", threads=1)
        n = scs[0].settings.n_steps * len(scs)
        lock[name] = _best(lambda scs=scs: run_ensemble(scs, kernel="lockstep", threads=1), a.repeat) / n
    print(f"{'law':<6} {'single run [ns/step]':>21} {'x APD':>6} {'lockstep [ns/sample-step]':>26} {'x APD':>6}")
    for name in names:
        print(
            f"{name:<6} {single[name] * 1e9:>21.0f} {single[name] / single['apd']:>6.2f} "
            f"{lock[name] * 1e9:>26.0f} {lock[name] / lock['apd']:>6.2f}"
        )


if __name__ == "__main__":
    main()
