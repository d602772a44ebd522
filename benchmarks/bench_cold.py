"""What a process's first run costs, cold (empty numba cache) and cached, through the ``par4`` command and as a library.

Usage: python benchmarks/bench_cold.py [--controller apd] [--rounds 2] [--skip-cold] [--only NAME]

Every figure is a fresh process timed from its start to its exit, with a
NUMBA_CACHE_DIR of its own (empty for a cold figure, filled by the cold
process for the cached one):

* ``par4 simulate --controller C --duration 0.01`` (the console entry, which
  opts into ``par4.compiling.install()`` and ``budget.keep_freed_memory()``);
* a library process, ``simulate(Scenario(controller=make_controller(C)),
  duration=0.01)`` after ``import par4``, which leaves numba as it is;
* the same library process after ``par4.compiling.install()``;
* a library process's first lockstep ensemble (8 samples of 2 ms, started
  at rest 0-1 mm around (-0.145, 0, -0.53) m), without and with
  ``par4.compiling.install()``.

Then the cached single run's cost per step in a library process (1 s of the
paper's scenario, full recording, best of 9 in one process) without and with
``budget.keep_freed_memory()`` (glibc keeping a run's freed series for the
next).  Rounds alternate their order; the machine's load average is printed.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

LIBRARY = """
import sys
from par4.control import make_controller
from par4.simulation import Scenario, simulate
if sys.argv[2] == "1":
    import par4.compiling
    par4.compiling.install()
simulate(Scenario(controller=make_controller(sys.argv[1])), duration=0.01)
"""

LOCKSTEP = """
import sys
from par4.control import make_controller
if sys.argv[2] == "1":
    import par4.compiling
    par4.compiling.install()
from par4.simulation import Scenario
from par4.simulation.ensemble import run_ensemble
sc = Scenario(controller=make_controller(sys.argv[1])).replace(duration=2e-3)
run_ensemble([sc.replace(start=(-0.145 + 1.25e-4 * i, 0.0, -0.53)) for i in range(8)], kernel="lockstep")
"""

PER_STEP = """
import sys, time
from par4.control import make_controller
from par4.simulation import Scenario, simulate
if sys.argv[2] == "1":
    from par4.simulation.budget import keep_freed_memory
    keep_freed_memory()
sc = Scenario(controller=make_controller(sys.argv[1]))
simulate(sc, duration=1e-3)
best = float("inf")
for _ in range(9):
    t0 = time.perf_counter()
    simulate(sc)
    best = min(best, time.perf_counter() - t0)
print(best / sc.settings.n_steps * 1e6)
"""


def timed(cmd: list[str], cache: str) -> float:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache}
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def commands(controller: str) -> dict[str, list[str]]:
    py = sys.executable
    return {
        "par4 simulate (command)": [
            py,
            "-c",
            "from par4.cli import run; run()",
            "simulate",
            "--controller",
            controller,
            "--duration",
            "0.01",
        ],
        "library, numba as it is": [py, "-c", LIBRARY, controller, "0"],
        "library + compiling.install()": [py, "-c", LIBRARY, controller, "1"],
        "library, lockstep ensemble": [py, "-c", LOCKSTEP, controller, "0"],
        "library + install(), lockstep": [py, "-c", LOCKSTEP, controller, "1"],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--controller", default="apd")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--skip-cold", action="store_true", help="only the cached per-step figures")
    ap.add_argument("--only", help="only the rows of the cold table whose name contains this (e.g. lockstep)")
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f}; controller {a.controller}\n")
    cmds = commands(a.controller)
    if a.only:
        cmds = {k: v for k, v in cmds.items() if a.only in k}
    if not a.skip_cold:
        times: dict[str, list[tuple[float, float]]] = {k: [] for k in cmds}
        for r in range(a.rounds):
            order = list(cmds) if r % 2 == 0 else list(reversed(cmds))
            for k in order:
                with tempfile.TemporaryDirectory() as cache:
                    cold = timed(cmds[k], cache)
                    cached = timed(cmds[k], cache)
                times[k].append((cold, cached))
        print(f"{'process (start to exit, s)':<32} {'cold':>14} {'cached':>14}")
        for k, v in times.items():
            cold = ", ".join(f"{c:.2f}" for c, _ in v)
            cached = ", ".join(f"{w:.2f}" for _, w in v)
            print(f"{k:<32} {cold:>14} {cached:>14}")
        print()
    if a.only:
        return
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        run = [sys.executable, "-c", PER_STEP, a.controller]
        subprocess.run(run + ["0"], check=True, env=env, stdout=subprocess.DEVNULL)  # compile into the cache
        print("cached single run, 1 s at 1e-4 s, full recording, us/step (best of 9 in a process)")
        for r in range(a.rounds):
            order = ("0", "1") if r % 2 == 0 else ("1", "0")
            got = {}
            for flag in order:
                out = subprocess.run(run + [flag], check=True, env=env, capture_output=True, text=True).stdout
                got[flag] = float(out.split()[-1])
            print(f"  allocator as it is {got['0']:.3f}   with keep_freed_memory() {got['1']:.3f}")


if __name__ == "__main__":
    main()
