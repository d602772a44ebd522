"""A batch of one-second runs at dt = 1e-4 s on 1 worker and on all cores, in one run.

Usage: python benchmarks/bench_batch.py [--runs 1000]
"""

import argparse
import os
import time

import numpy as np

from par4.studies.batch import grid, run_batch
from par4.control import APD
from par4.simulation.scenario import Scenario


def scenarios(n):
    # n start points around the reference start, APD, the paper's scenario
    xs = np.linspace(-0.155, -0.145, n)
    return grid(Scenario(controller=APD()), {"simulation.start": [(float(x), 0.0, -0.53) for x in xs]})


def timed(items, workers):
    t0 = time.perf_counter()
    res = run_batch(items, workers=workers)
    return time.perf_counter() - t0, res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1000)
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    timed(scenarios(4), 1)  # load the compiled kernel
    print(f"batch of one-second runs (10,000 RK4 steps each), {cores} cores\n")
    print(f"{'runs':>6} {'workers':>8} {'s':>8} {'ms/run':>8} {'runs/s':>8}")
    for n in (10, 100, a.runs):
        items = scenarios(n)
        t1, r1 = timed(items, 1)
        tn, rn = timed(items, cores)
        assert r1.rows == rn.rows, "rows must be bit-identical whatever the workers"
        for w, t in ((1, t1), (cores, tn)):
            print(f"{n:>6} {w:>8} {t:>8.2f} {t / n * 1e3:>8.2f} {n / t:>8.1f}")
        print(f"{'':>6} speed-up on {cores} cores: {t1 / tn:.2f}x (target >= 1.8 at 1000 runs)\n")


if __name__ == "__main__":
    main()
