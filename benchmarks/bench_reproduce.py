"""`par4 reproduce` with a cold numba cache (as after a fresh install) and again warm.

The cold run uses an empty NUMBA_CACHE_DIR, so every kernel is compiled; the
warm run loads them from that cache.  Usage: python benchmarks/bench_reproduce.py
"""

import os
import subprocess
import sys
import tempfile
import time


def run(env, out):
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "par4.cli", "reproduce", "--out", out, "--quiet"], check=True, env=env,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main():
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        cold = run(env, out)
        warm = run(env, out)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import par4.simulation.engine, par4.paper.reproduce, matplotlib.pyplot"], check=True, env=env)
        imports = time.perf_counter() - t0
    print(f"{'par4 reproduce':<40} {'s':>8}")
    print(f"{'cold (empty numba cache: compiles)':<40} {cold:>8.2f}")
    print(f"{'warm (cached kernels)':<40} {warm:>8.2f}")
    print(f"{'  of which imports (python, numba, mpl)':<40} {imports:>8.2f}")
    print(f"compilation = cold - warm = {cold - warm:.2f} s ({(cold - warm) / cold:.0%} of the cold run)")


if __name__ == "__main__":
    main()
