"""Cost of one closed-loop RK4 step on the paper's scenario, measured in one run.

* par4's compiled loop, full recording (every series the result holds);
* the floor: an allocation-free numba kernel of the same loop (model,
  controller, distribution, saturation, RK4, inline sinusoid) that records
  nothing, written here;
* the same loop run by the interpreter (``engine = "reference"``);
* a user's controller (``examples/custom_controller.py``) against APD;
* the MuJoCo plant; how the compiled cost grows with the horizon and the step.

Usage: python benchmarks/bench_step.py [--reference-steps N] [--repeat N]
"""

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

from par4.control import ANPD, APD
from par4.control.laws import anpd_law, apd_law
from par4.model.terms import constants, geometry, held_acceleration, model_terms, pinv_torques, plate_acceleration
from par4.simulation import simulate
from par4.simulation.scenario import Scenario

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@njit(cache=True)
def floor_kernel(geo, consts, ctrl, gains, dt, n, X0, V0, amp, w, ph, cz):
    """The same closed loop with nothing recorded and the reference computed inline.

    The same algorithm as the engine: trig-free inverse kinematics
    (``terms.model_terms``), eq (18) by ``terms.pinv_torques``, clipping, RK4
    whose first stage reuses the sample's model terms; like the engine, the
    stepping runs without reference counting on buffers allocated here.
    """
    m = geo.shape[0]
    work = (np.empty((2, m)), np.empty(m), np.empty(m), np.empty((m, 3)), np.empty((m, 3)), np.empty((3, 3)),
            np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(3), np.zeros(m), np.zeros(m), X0.copy(), V0.copy(),
            np.empty(3), np.empty(3), np.empty((4, 3)), np.empty((4, 3)), np.zeros(2), np.zeros(3), np.zeros(3),
            np.zeros(3), np.empty(m))
    return floor_body(work, geo, consts, ctrl, gains, dt, n, amp, w, ph, cz)


@njit(cache=True, _nrt=False)
def floor_body(work, geo, consts, ctrl, gains, dt, n, amp, w, ph, cz):
    """The floor's steps on preallocated buffers (no allocation, no reference counting)."""
    R_tp, R_b, l_A, l_B, I_tot, M_tot, tau_max = consts[0], consts[1], consts[2], consts[3], consts[4], consts[5], \
        consts[6]
    m = geo.shape[0]
    q, qd, jqn, J, Jd, M, C, F, rhs, acc, tau_cmd, tau, X, V, Xs, Vs, kx, kv, info, Xr, Vr, Ar, jdv = work
    for k in range(n):
        t = k * dt
        th = w * t + ph
        Xr[0] = amp * math.sin(th)
        Xr[2] = cz
        Vr[0] = amp * w * math.cos(th)
        Ar[0] = -amp * w * w * math.sin(th)
        if model_terms(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, X, V, q, qd, jdv, J, Jd, M, C, jqn, info) != 0:
            return k
        if ctrl == 0:
            apd_law(t, X, V, Xr, Vr, Ar, M, C, gains, F)
        else:
            anpd_law(t, X, V, Xr, Vr, Ar, M, C, gains, F)
        pinv_torques(J, F, tau_cmd)
        for i in range(m):
            tau[i] = min(max(tau_cmd[i], -tau_max), tau_max)
        plate_acceleration(J, M, C, V, tau, rhs, acc)
        for i in range(3):
            kx[0, i] = V[i]
            kv[0, i] = acc[i]
        for s in range(1, 4):
            h = 0.5 * dt if s < 3 else dt
            for i in range(3):
                Xs[i] = X[i] + h * kx[s - 1, i]
                Vs[i] = V[i] + h * kv[s - 1, i]
            if model_terms(geo, R_tp, R_b, l_A, l_B, I_tot, M_tot, Xs, Vs, q, qd, jdv, J, Jd, M, C, jqn, info,
                           False) != 0:  # a held stage: J_m, M and J_m' X' only (the model plant's)
                return k
            held_acceleration(J, M, jdv, I_tot, tau, rhs, acc)
            for i in range(3):
                kx[s, i] = Vs[i]
                kv[s, i] = acc[i]
        for i in range(3):
            X[i] += dt / 6 * (kx[0, i] + 2 * kx[1, i] + 2 * kx[2, i] + kx[3, i])
            V[i] += dt / 6 * (kv[0, i] + 2 * kv[1, i] + 2 * kv[2, i] + kv[3, i])
    return n


def best_of(f, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return min(times)


def floor_time(sc, repeat):
    r, s = sc.robot, sc.settings
    tr = sc.trajectory
    args = (geometry(r), constants(r), 0 if sc.controller.name == "apd" else 1, sc.controller.packed_gains(), s.dt,
            s.n_steps, np.array([-0.15, 0.0, -0.53]), np.zeros(3), tr.amplitude, 2 * math.pi * tr.frequency,
            tr.phase, tr.centre[2])
    assert floor_kernel(*args) == s.n_steps
    return best_of(lambda: floor_kernel(*args), repeat)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reference-steps", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=7)
    a = ap.parse_args()
    print("per closed-loop RK4 step, paper's scenario (sinusoid, 1 s, dt = 1e-4 s, 10 kHz ZOH)\n")
    print(f"{'controller':<10} {'path':<34} {'us/step':>9} {'steps/s':>11} {'real-time x':>11}")
    for ctrl in (APD(), ANPD()):
        sc = Scenario(controller=ctrl)
        simulate(sc, duration=1e-3)  # compile / load
        n = sc.settings.n_steps
        t_comp = best_of(lambda: simulate(sc), a.repeat) / n
        t_floor = floor_time(sc, a.repeat) / n
        nref = a.reference_steps
        simulate(sc, engine="reference", duration=1e-4)
        t_ref = best_of(lambda: simulate(sc, engine="reference", duration=nref * 1e-4), 1) / nref
        for name, t in [("compiled, full recording", t_comp), ("floor kernel, no recording", t_floor),
                        ("interpreted (engine reference)", t_ref)]:
            print(f"{ctrl.name:<10} {name:<34} {t * 1e6:>9.3f} {1 / t:>11.0f} {1e-4 / t:>11.2f}")
        print(f"{'':<10} ratio compiled / floor = {t_comp / t_floor:.2f}  (target <= 1.3)")
        print(f"{'':<10} ratio interpreted / compiled = {t_ref / t_comp:.0f}\n")

    print("a user's controller (examples/custom_controller.py) against the built-in APD, interleaved")
    from examples.custom_controller import SlidingPD

    runs = {"apd": Scenario(controller=APD()), "sliding_pd": Scenario(controller=SlidingPD())}
    for sc in runs.values():
        simulate(sc, duration=1e-3)
    best = {k: math.inf for k in runs}
    for _ in range(a.repeat):
        for k, sc in runs.items():
            t0 = time.perf_counter()
            simulate(sc)
            best[k] = min(best[k], time.perf_counter() - t0)
    for k, t in best.items():
        print(f"{k:<10} {'compiled, full recording':<34} {t / 1e4 * 1e6:>9.3f}")
    print(f"{'':<10} ratio custom / APD = {best['sliding_pd'] / best['apd']:.2f}  (target <= 1.3)\n")

    print("MuJoCo plant (same model of the robot, RK4 at 1e-4 s, n loop constraints)")
    from par4.plants.mujoco import MujocoPlant

    sc = Scenario(controller=APD())
    plant = MujocoPlant(sc.robot)
    plant.reset([-0.15, 0.0, -0.53], [0.0, 0.0, 0.0])
    nmj = 5000
    t_mj = best_of(lambda: plant.step(np.zeros(sc.robot.n), nmj), 3) / nmj
    sc_mj = Scenario(controller=APD()).replace(plant="mujoco", duration=0.2)
    simulate(sc_mj, duration=1e-3)
    t_loop = best_of(lambda: simulate(sc_mj), 2) / sc_mj.settings.n_steps
    t_comp = best_of(lambda: simulate(Scenario(controller=APD())), 3) / 10000
    for name, t in [("mj_step alone (no controller)", t_mj), ("closed loop on MuJoCo, full recording", t_loop),
                    ("closed loop, par4 compiled engine", t_comp)]:
        print(f"{'apd':<10} {name:<38} {t * 1e6:>9.3f} {1 / t:>11.0f} {1e-4 / t:>11.2f}")
    print(f"{'':<10} par4 engine / mj_step alone: {t_mj / t_comp:.1f}x faster per step\n")

    print("compiled cost against the horizon and the step (APD, full recording, whole run incl. set-up)")
    print(f"{'duration [s]':>12} {'dt [s]':>8} {'steps':>8} {'ms/run':>9} {'us/step':>9}")
    sc = Scenario(controller=APD())
    for dur, dt in [(0.1, 1e-4), (1.0, 1e-4), (5.0, 1e-4), (1.0, 5e-5), (1.0, 2.5e-5), (1.0, 1e-5)]:
        t = best_of(lambda: simulate(sc, duration=dur, dt=dt), 3)
        n = int(round(dur / dt))
        print(f"{dur:>12g} {dt:>8g} {n:>8d} {t * 1e3:>9.2f} {t / n * 1e6:>9.3f}")


if __name__ == "__main__":
    main()
