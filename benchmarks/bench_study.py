"""A study end to end: a 10,000-sample ensemble of one-second runs through ``par4 study run`` on the local Dask
cluster, and the overhead of Dask against a plain process pool at 1,000 runs, each measured in one run.

Usage: python benchmarks/bench_study.py [--samples 10000] [--overhead-runs 1000] [--skip-big] [--controller anpd]

Every run: ANPD (or ``--controller``) on the paper's sinusoid, 10,000 RK4 steps of 1e-4 s, started at
rest 5 mm off the reference with its start nudged by up to 1 nm (saturated:
the slowest case of the kernel's stop checks).  The floor printed beside
each figure is the lockstep ensemble kernel alone (64 runs through
``run_units``), timed in this run on one core: runs x (s/run) / cores.
"""

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import tomli_w


def spec(samples: int, controller: str = "anpd") -> dict:
    return {
        "study": {"kind": "ensemble", "name": "bench", "seed": 1, "samples": samples, "controllers": [controller],
                  "metrics": ["rmse", "rmse_xz", "peak_torque", "saturated_fraction"]},
        "scenario": {"simulation": {"duration": 1.0, "dt": 1e-4, "start": [-0.145, 0.0, -0.53]}},
        "distributions": {
            "simulation.start[0]": {"dist": "uniform", "low": -1e-9, "high": 1e-9, "mode": "offset"},
            "simulation.start[1]": {"dist": "uniform", "low": -1e-9, "high": 1e-9, "mode": "offset"},
        },
    }


def kernel_seconds_per_run(n: int = 64, controller: str = "anpd") -> tuple[float, float]:
    """Seconds per one-second run on one core: (single runs one by one, n runs in the lockstep ensemble)."""
    from par4.studies.runner import run_unit, run_units
    from par4.studies.spec import parse_study

    sp = parse_study(spec(n, controller))
    units = [("ensemble", 0, i, controller, -1, None) for i in range(n)]
    run_unit(sp, units[0])  # load the cached kernels
    run_units(sp, units[:8])  # load the lockstep kernel (groups of 4 or more)
    t0 = time.perf_counter()
    for u in units[:8]:
        run_unit(sp, u)
    single = (time.perf_counter() - t0) / 8
    t0 = time.perf_counter()
    rows = run_units(sp, units)
    lock = (time.perf_counter() - t0) / n
    assert [r["rmse"] for r in rows[:8]] == [run_unit(sp, u)["rmse"] for u in units[:8]]
    return single, lock


def end_to_end(samples: int, tmp: Path, controller: str = "anpd") -> tuple[float, float]:
    f = tmp / "big.toml"
    f.write_text(tomli_w.dumps(spec(samples, controller)))
    out = tmp / "big"
    par4 = [sys.executable, "-m", "par4.cli"]
    t0 = time.perf_counter()
    subprocess.run(par4 + ["study", "run", str(f), "--out", str(out), "--quiet"], check=True)
    t_run = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run(par4 + ["study", "report", str(out)], check=True, stdout=subprocess.DEVNULL)
    t_rep = time.perf_counter() - t0
    return t_run, t_rep


_ONE_STUDY = """
import json, sys, time
from par4.studies.study import run_study
spec, out, ex = json.loads(sys.argv[1]), sys.argv[2], sys.argv[3]
t0 = time.perf_counter()
run_study(spec, out, executor=ex, fork_workers=True)  # as par4 study run does
print(time.perf_counter() - t0)
"""


def overhead(runs: int, tmp: Path, reps: int = 3, controller: str = "anpd") -> dict:
    """Best of ``reps`` (interleaved): one study in a fresh process per executor, as ``par4 study run`` runs it
    (the clock starts after the imports they share: Dask's own import, its cluster's start and stop count), and
    ``reps`` studies one after another on one executor kept running (``run_study(executor=...)``), per study."""
    import json

    from par4.studies import load, run_study
    from par4.studies.runner import make_executor

    best: dict = {}
    frames = {}
    sj = json.dumps(spec(runs, controller))
    for r in range(reps):
        for ex in ("processes", "dask"):
            out = tmp / f"{ex}-{r}"
            p = subprocess.run([sys.executable, "-c", _ONE_STUDY, sj, str(out), ex], check=True, capture_output=True,
                               text=True)
            t = float(p.stdout.split()[-1])
            best[ex] = min(best.get(ex, t), t)
            frames[ex] = load(out)
            shutil.rmtree(out)
    assert frames["dask"].equals(frames["processes"]), "rows must be bit-identical whatever the executor"
    for kind in ("processes", "dask"):
        ex = make_executor(kind)
        try:
            for r in range(reps):
                out = tmp / f"kept-{kind}-{r}"
                t0 = time.perf_counter()
                run_study(spec(runs, controller), out, executor=ex)
                t = time.perf_counter() - t0
                best[f"kept {kind}"] = min(best.get(f"kept {kind}", t), t)
                assert load(out).equals(frames["dask"])
                shutil.rmtree(out)
        finally:
            ex.close()
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--overhead-runs", type=int, default=1000)
    ap.add_argument("--skip-big", action="store_true", help="only the overhead comparison")
    ap.add_argument("--controller", default="anpd", help="the law of every run (default anpd, the slowest: "
                    "saturated, its fal raises six errors to a power a step)")
    a = ap.parse_args()
    from par4.studies.runner import available_cores

    cores = available_cores()
    single, per = kernel_seconds_per_run(controller=a.controller)
    print(f"{a.controller}: {cores} cores; on one core, per one-second run: single runs {single * 1e3:.1f} ms "
          f"({single / 1e4 * 1e6:.2f} us/step), lockstep ensemble of 64 {per * 1e3:.1f} ms "
          f"({per / 1e4 * 1e6:.3f} us per sample-step); the floors below use the lockstep figure\n")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        n = a.overhead_runs
        b = overhead(n, tmp, controller=a.controller)
        floor = n * per / cores
        print(f"{n} runs, best of 3 (interleaved), one study per process, cluster or pool start included:")
        print(f"  plain process pool  {b['processes']:8.2f} s")
        print(f"  Dask local cluster  {b['dask']:8.2f} s   overhead {100 * (b['dask'] / b['processes'] - 1):+.1f} % "
              f"(target <= 10 %)")
        print(f"  kernel floor        {floor:8.2f} s")
        print(f"{n} runs, best of 3 studies on one executor kept running:")
        print(f"  plain process pool  {b['kept processes']:8.2f} s")
        print(f"  Dask local cluster  {b['kept dask']:8.2f} s   overhead "
              f"{100 * (b['kept dask'] / b['kept processes'] - 1):+.1f} %\n")
        if not a.skip_big:
            t_run, t_rep = end_to_end(a.samples, tmp, a.controller)
            floor = a.samples * per / cores
            print(f"{a.samples} samples end to end (par4 study run, local Dask cluster on {cores} cores):")
            print(f"  par4 study run      {t_run:8.1f} s   ({a.samples / t_run:.0f} runs/s; kernel floor {floor:.1f} s, "
                  f"study overhead {100 * (t_run / floor - 1):+.1f} %)")
            print(f"  par4 study report   {t_rep:8.1f} s")


if __name__ == "__main__":
    main()
