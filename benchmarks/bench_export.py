"""The exported controller: replay agreement, in-the-loop RMSE, step timing, library sizes (docs/deploy.md).

Usage:
    PYTHONPATH=src python benchmarks/bench_export.py [--duration 0.2] [--counts 65536] [--control-dt 1e-3]

For every built-in law and the example user law (examples/custom_controller.py):
a MuJoCo run with encoders, the law exported for the host, replayed (max
|tau_lib - tau_sim| relative to the run's peak torque per motor, and the
fraction of rows equal bit for bit), run in the loop (its RMSE against the
in-process run's), and the host step timed over the replayed run by the C
replay tool (20 passes, the last one timed).  Then AArch64 (under qemu-user,
emulated timing) and Cortex-M7 builds of ANPD and their sizes, where the
cross toolchains are installed.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from par4.control import make_controller  # noqa: E402
from par4.export import (  # noqa: E402
    Library,
    benchmark,
    export_controller,
    qemu_aarch64,
    relative_error,
    replay,
    replay_native,
    replay_rows,
    run_in_loop,
)
from par4.plants.mujoco import MujocoOptions  # noqa: E402
from par4.simulation import Scenario, simulate  # noqa: E402

LAWS = ("apd", "anpd", "nanpd", "napd", "ctc", "custom_controller:SlidingPD")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=0.2)
    ap.add_argument("--counts", type=int, default=2**16)
    ap.add_argument("--control-dt", type=float, default=1e-3)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    print(f"MuJoCo plant, encoders {a.counts} counts/rev, control period {a.control_dt:g} s, {a.duration:g} s")
    print("law | replay rel. error | rows bit-exact | in-loop RMSE / in-process - 1 | host step med / p99 / worst [us]")
    scs = {}
    for i, name in enumerate(LAWS):
        sc = Scenario(controller=make_controller(name), mujoco=MujocoOptions(encoder_counts=a.counts))
        sc = sc.replace(plant="mujoco", duration=a.duration, control_dt=a.control_dt)
        scs[name] = sc
        run = simulate(sc)
        d = tmp / f"host{i}"
        export_controller(sc, d)
        t, q, tau = replay_rows(run)
        lt, _ = replay(Library(d), t, q)
        e = run_in_loop(d, sc)
        b = benchmark(d, t, q)
        print(
            f"{name} | {relative_error(lt, tau):.2e} | {np.mean(np.all(lt == tau, axis=1)):.0%} | "
            f"{e.metrics().rmse / run.metrics().rmse - 1:.1e} | "
            f"{b['median_us']:.3f} / {b['p99_us']:.3f} / {b['worst_us']:.3f}"
        )
    sc = scs["anpd"]
    run = simulate(sc)
    t, q, tau = replay_rows(run)
    for target in ("host", "aarch64-linux-gnu", "thumbv7em-none-eabihf"):
        d = tmp / target
        try:
            m = export_controller(sc, d, target)
        except Exception as exc:  # a missing toolchain
            print(f"{target}: not built ({exc})")
            continue
        s = m["sizes"]
        line = f"{target}: text {s['text']} B, data {s['data']} B, state {m['state_bytes']} B, needs {m['needs']}"
        if target == "aarch64-linux-gnu" and qemu_aarch64():
            at, _, _ = replay_native(d, t, q, emulator=qemu_aarch64())
            b = benchmark(d, t, q, emulator=qemu_aarch64())
            line += (
                f"; replay rel. error {relative_error(at, tau):.2e}; emulated step median {b['median_us']:.2f} us,"
                f" worst {b['worst_us']:.2f} us"
            )
        print(line)
    shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
