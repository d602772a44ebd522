"""End to end against the kernel: the marginal cost per step of ``par4 simulate`` as a user runs it.

Two figures, each the slope between a short and a long run (so start-up,
imports and the kernel's load from numba's cache cancel out):

* the command: ``par4 simulate --controller apd --duration D`` in a fresh
  process, full recording, its table printed (wall time);
* the kernel: the compiled loop's call alone, in this process, on the same
  scenario (the stepping and the recording, nothing before or after).

Their ratio is the price of everything around the kernel that grows with the
run: the reference table, the result's series, the metrics, the printing.
Interleaved, best of ``--repeat``.

Usage: python benchmarks/bench_end_to_end.py [--short 2] [--long 20] [--repeat 5] [--controller apd]
"""

import argparse
import shutil
import subprocess
import sys
import time

import numpy as np


def command_seconds(controller: str, duration: float) -> float:
    exe = shutil.which("par4") or sys.exit("par4 is not on PATH: pip install . first")
    t0 = time.perf_counter()
    subprocess.run([exe, "simulate", "--controller", controller, "--duration", str(duration)], check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def kernel_seconds(controller: str, duration: float) -> float:
    from par4.control import make_controller
    from par4.simulation.engine import _mode, new_outputs, prepare
    from par4.simulation.kernels import loop_for
    from par4.simulation.loop import N_METRICS
    from par4.simulation.scenario import Scenario

    sc = Scenario(controller=make_controller(controller)).replace(duration=duration)
    p = prepare(sc)
    s, kind, m = sc.settings, p.kind, sc.robot.n
    run = loop_for(p.law, p.potential, kind, _mode(sc, kind), p.distribution, p.hold == 0)
    plant = kind.build(sc, p.X0, p.V0)
    out = new_outputs(s.n_steps + 1, m)
    metrics, info = np.zeros(N_METRICS + 2 * m), np.zeros(6)
    names = ("t", "X", "V", "A", "tau_cmd", "tau", "q", "qd", "lyapunov", "lyapunov_rate")
    t0 = time.perf_counter()
    run(plant, p.geo, p.consts, p.gains, p.sat, s.dt, s.n_steps, p.hold, p.delay, p.ref,
        *(out[k] for k in names), metrics, info)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", type=float, default=2.0)
    ap.add_argument("--long", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--controller", default="apd")
    a = ap.parse_args()
    from par4 import compiling

    compiling.install()  # as the par4 command does
    from par4.simulation.scenario import Settings

    steps = {d: Settings(duration=d).n_steps for d in (a.short, a.long)}
    kernel_seconds(a.controller, 0.01)  # compile or load
    command_seconds(a.controller, 0.01)
    best = {(w, d): np.inf for w in ("command", "kernel") for d in (a.short, a.long)}
    for _ in range(a.repeat):
        for d in (a.short, a.long):
            best["command", d] = min(best["command", d], command_seconds(a.controller, d))
            best["kernel", d] = min(best["kernel", d], kernel_seconds(a.controller, d))
    extra = steps[a.long] - steps[a.short]
    per = {w: (best[w, a.long] - best[w, a.short]) / extra * 1e6 for w in ("command", "kernel")}
    print(f"{a.controller}, {a.short:g} s and {a.long:g} s runs ({extra} steps apart), best of {a.repeat}")
    for w in ("command", "kernel"):
        print(f"  {w:<8} {best[w, a.short]:7.3f} s  {best[w, a.long]:7.3f} s   marginal {per[w]:.3f} us/step")
    print(f"  ratio command / kernel at the margin: {per['command'] / per['kernel']:.2f}  (target <= 1.3)")


if __name__ == "__main__":
    main()
