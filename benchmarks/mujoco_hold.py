"""Holding a point on the MuJoCo plant with gravity and a payload the laws are not told of: the offset each law keeps.

    PYTHONPATH=src python benchmarks/mujoco_hold.py [--duration 1.5] [--payload 0.5] [--gravity 9.81]

Prints, per controller, the final position error |e| [m] (the norm over the
three axes), the largest |e| over the last 0.2 s, and the time after which
|e| stays under 1e-5 m (n/a where it never does).
"""

from __future__ import annotations

import argparse

import numpy as np

from par4.control import make_controller
from par4.plants.mujoco import MujocoOptions
from par4.simulation import Scenario, simulate
from par4.trajectories import Sinusoid

POINT = (0.05, 0.02, -0.55)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1.5)
    ap.add_argument("--payload", type=float, default=0.5)
    ap.add_argument("--gravity", type=float, default=9.81)
    ap.add_argument("--controllers", default="apd,pid,adrc")
    a = ap.parse_args()
    opts = MujocoOptions(gravity=a.gravity, payload=a.payload)
    print(f"MuJoCo plant, gravity {a.gravity} m/s^2, payload {a.payload} kg, hold {POINT}, {a.duration} s, dt 1e-4")
    print(f"{'controller':<10} {'final |e| [m]':>14} {'max |e| last 0.2 s':>19} {'settled < 1e-5 m at [s]':>24}")
    for name in a.controllers.split(","):
        sc = Scenario(controller=make_controller(name), trajectory=Sinusoid(amplitude=0.0, centre=POINT), mujoco=opts)
        r = simulate(sc.replace(duration=a.duration, start=POINT, plant="mujoco"))
        e = np.linalg.norm(r.error, axis=1)
        tail = e[r.t >= r.t[-1] - 0.2]
        above = np.nonzero(e >= 1e-5)[0]
        if len(above) and above[-1] == len(e) - 1:
            settled = "n/a"
        else:
            settled = f"{r.t[above[-1] + 1] if len(above) else 0.0:.3f}"
        print(f"{name:<10} {e[-1]:>14.3e} {tail.max():>19.3e} {settled:>24}  ({r.status})", flush=True)


if __name__ == "__main__":
    main()
