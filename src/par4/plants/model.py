"""The simplified-model plant: M X'' + C X' = J_m^T tau (eq 14), integrated by classical RK4.

Its hooks compile with numba, so the whole closed loop around it runs as one
kernel.  The plant's state is a tuple: the plate state P (2, 3) (position and
velocity) and the work buffers of one RK4 step, so a step allocates nothing.

The torque is held over the step (zero-order hold) or, with continuous
control (``hold = 0``), re-evaluated at every RK4 stage through ``COMMAND``.
RK4's first stage is the sample the loop has just recorded (X'' under tau).

:data:`ADAPTIVE` is the same model integrated by scipy's adaptive solvers
(DOP853, Radau) with continuous control, to check RK4; it runs under the
interpreter.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from par4.model.terms import (
    LOADS_AT,
    checked_model_terms,
    constants,
    held_acceleration,
    held_checked_terms,
    joint_angle,
    load_constants,
    load_torques,
    load_torques_at,
    loaded_held_acceleration,
    loaded_plate_acceleration,
    plate_acceleration,
)
from par4.plants.base import PlantType

__all__ = ["MODEL", "ADAPTIVE", "build_model_plant", "AdaptiveModel"]

COMMAND: Any = None  # bound to the loop's command function by par4.simulation.kernels


def build_model_plant(scenario, X0, V0):
    """(P, work buffers) at (X0, V0), allocated by NumPy (the same code the ensemble kernel compiles)."""
    # new_model_state's Python source: a single run then compiles no constructor (0.3-0.5 s of a cold run)
    state = new_model_state.py_func(
        np.ascontiguousarray(X0, dtype=float), np.ascontiguousarray(V0, dtype=float), scenario.robot.n
    )
    return state[:18] + (model_loads(scenario.robot),)


def model_loads(robot) -> np.ndarray:
    """The plant's gravity and friction: ``consts`` with the load entries (terms.LOADS_AT), or [0.] without."""
    if not robot.has_loads:
        return np.zeros(1)
    return np.concatenate([constants(robot), [0.0, 0.0], load_constants(robot)])


@njit(cache=True, inline="always", error_model="numpy")
def loaded(L):
    """Whether the plant's load array (the state's last entry, :func:`model_loads`) has gravity or friction."""
    return L.shape[0] > LOADS_AT and L[LOADS_AT] != 0.0


@njit(cache=True, error_model="numpy")
def new_model_state(X0, V0, n):
    """The plant's state at (X0, V0) for an n-armed robot: P (2, 3) and the RK4 step's buffers."""
    P = np.empty((2, 3))
    for i in range(3):
        P[0, i] = X0[i]
        P[1, i] = V0[i]
    return (
        P,
        np.empty(3),
        np.empty(3),
        np.empty((4, 3)),
        np.empty((4, 3)),
        np.empty((2, n)),
        np.empty(n),
        np.empty((n, 3)),
        np.empty((n, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty(n),
        np.empty((3, 3)),
        np.empty(3),
        np.empty(3),
        np.empty(3),
        np.zeros(2),
        np.empty(n),
        np.zeros(1),  # the loads (model_loads): none; build_model_plant puts a robot's there
    )


def model_observe(plant, X, V):
    """The state is the plate's (X, X')."""
    P = plant[0]
    for i in range(3):
        X[i] = P[0, i]
        V[i] = P[1, i]


def model_joints(plant, k, q, qd, o_q, o_qd):
    """Joint angles and rates from the inverse kinematics at the sample (q holds cos q, sin q)."""
    for i in range(qd.shape[0]):
        o_q[k, i] = joint_angle(q[0, i], q[1, i])
        o_qd[k, i] = qd[i]


def model_measure(plant, k, t, X, V, Xm, Vm):
    """The controller sees the exact state."""
    return -1


def model_accel(plant, J, M, C, V, tau, rhs, acc):
    """X'' = M^-1 (J_m^T tau - C X'), eq (14); with the robot's gravity and friction, their terms too."""
    L = plant[18]
    if loaded(L):  # plant[11] (|J_q| per arm) is free between steps: the loads' buffer
        W = load_torques_at(L, plant[0][0], V, J, plant[11])
        loaded_plate_acceleration(J, M, C, V, tau, plant[11], W, rhs, acc)
    else:
        plate_acceleration(J, M, C, V, tau, rhs, acc)


def model_check(plant, k, t):
    """Nothing to check: the model's loops close by construction."""
    return 0


#: The model terms at an RK4 stage after the first: bound per kernel (par4.simulation.kernels.loop_for) to
#: held_checked_terms (a held command: J_m, M and J_m' X' only) or, for continuous control (hold 0, the law at
#: every stage), to checked_model_terms.  A binding rather than a branch on the hold: numba compiles one
#: copy of the inlined terms, without J_m' and C where they are not needed.
STAGE_TERMS = held_checked_terms
#: Whether the kernel runs the law at every RK4 stage (continuous control, hold 0): bound per kernel with
#: STAGE_TERMS.  A constant, so that numba drops the other branch before typing it: a held kernel does not
#: compile the command at the stages (a shorter cold compilation); the kernel refuses the other hold.
CONTINUOUS = False


def model_step(plant, k, t, dt, hold, geo, consts, g, sat, ref, X, V, acc, tau_cmd, tau, info):
    """One classical RK4 step from (X, V); stage s at t + c_s dt reads reference row 2k + {1, 1, 2}."""
    P, Xs, Vs, kx, kv, q, qd, J, Jd, M, C, jqn, G, y, F, rhs, sinfo, jdv, L = (
        plant[0],
        plant[1],
        plant[2],
        plant[3],
        plant[4],
        plant[5],
        plant[6],
        plant[7],
        plant[8],
        plant[9],
        plant[10],
        plant[11],
        plant[12],
        plant[13],
        plant[14],
        plant[15],
        plant[16],
        plant[17],
        plant[18],
    )
    with_loads = loaded(L)
    row = 2 * k
    for i in range(3):
        kx[0, i] = V[i]
        kv[0, i] = acc[i]
    for s in range(1, 4):
        h = 0.5 * dt if s < 3 else dt
        for i in range(3):
            Xs[i] = X[i] + h * kx[s - 1, i]
            Vs[i] = V[i] + h * kv[s - 1, i]
        code = STAGE_TERMS(geo, consts, Xs, Vs, q, qd, jdv, J, Jd, M, C, jqn, sinfo)
        if code != 0:
            info[0] = t + h
            info[1], info[2], info[3] = Xs[0], Xs[1], Xs[2]
            info[4], info[5] = sinfo[0], sinfo[1]
            return code
        if CONTINUOUS:  # hold == 0 (kernels.loop_for binds it)
            srow = row + (1 if s < 3 else 2)
            COMMAND(consts, g, sat, t + h, Xs, Vs, ref, srow, J, M, C, G, y, F, tau_cmd, tau)
            if with_loads:  # jqn is free after the stage's check: the loads' buffer
                W = load_torques(L, q, qd, jqn)
                loaded_plate_acceleration(J, M, C, Vs, tau, jqn, W, rhs, acc)
            else:
                plate_acceleration(J, M, C, Vs, tau, rhs, acc)
        elif with_loads:
            W = load_torques(L, q, qd, jqn)
            loaded_held_acceleration(J, M, jdv, consts[4], tau, jqn, W, rhs, acc)
        else:  # the command held: eq (14) without C (the lockstep kernel's held stage)
            held_acceleration(J, M, jdv, consts[4], tau, rhs, acc)
        for i in range(3):
            kx[s, i] = Vs[i]
            kv[s, i] = acc[i]
    for i in range(3):
        P[0, i] = X[i] + dt / 6 * (kx[0, i] + 2 * kx[1, i] + 2 * kx[2, i] + kx[3, i])
        P[1, i] = V[i] + dt / 6 * (kv[0, i] + 2 * kv[1, i] + 2 * kv[2, i] + kv[3, i])
    return 0


def _completed(scenario) -> str:
    s = scenario.settings
    return f"completed {s.n_steps} RK4 steps of {s.dt:g} s"


#: The simplified-model plant with RK4.
MODEL = PlantType(
    name="model",
    hooks={
        "observe": model_observe,
        "joints": model_joints,
        "measure": model_measure,
        "accel": model_accel,
        "check": model_check,
        "step": model_step,
    },
    build=build_model_plant,
    compiled=True,
    completed=_completed,
    new=new_model_state,
    measures=False,
)


# ---- the adaptive check: scipy's solvers, continuous control ---------------


class _Stop(Exception):
    def __init__(self, code: int, t: float, X, sinfo):
        super().__init__(code)
        self.code, self.t, self.X, self.sinfo = code, t, np.array(X), np.array(sinfo)


class AdaptiveModel:
    """The simplified model under scipy's ``solve_ivp`` (DOP853 or Radau), continuous control.

    The run is integrated in chunks of 100 samples (so a failure keeps what
    was done), each chunk sampled on the dt grid; the loop reads one grid
    state per step.
    """

    CHUNK = 100
    ref_fn: Any = None  # the reference's row function, set by the builder
    index: int = 0  # the next grid state of the chunk to read

    def __init__(self, scenario, X0, V0):
        s = scenario.settings
        self.method, self.rtol, self.atol = s.method, s.rtol, s.atol
        self.grid = np.arange(s.n_steps + 1) * s.dt
        self.y = np.concatenate([X0, V0]).astype(float)
        self.states: np.ndarray | None = None
        self.start = 0
        self.message = ""
        self.loads = model_loads(scenario.robot)
        n = scenario.robot.n
        self.buf = (
            np.empty((2, n)),
            np.empty(n),
            np.empty((n, 3)),
            np.empty((n, 3)),
            np.empty((3, 3)),
            np.empty((3, 3)),
            np.empty(n),
            np.empty((3, 3)),
            np.empty(3),
            np.empty(3),
            np.empty(n),
            np.empty(n),
            np.empty(3),
            np.zeros(2),
            np.empty(3),
            np.empty(n),
        )

    def derivative(self, t, yy, geo, consts, g, sat, ref_fn, command):
        q, qd, J, Jd, M, C, jqn, G, y, F, tau_cmd, tau, rhs, sinfo, acc, jdv = self.buf
        X, V = np.ascontiguousarray(yy[:3]), np.ascontiguousarray(yy[3:])
        code = checked_model_terms(geo, consts, X, V, q, qd, jdv, J, Jd, M, C, jqn, sinfo)
        if code != 0:
            raise _Stop(code, t, X, sinfo)
        command(consts, g, sat, t, X, V, ref_fn(t), 0, J, M, C, G, y, F, tau_cmd, tau)
        if self.loads.shape[0] > LOADS_AT:
            W = load_torques(self.loads, q, qd, jqn)
            loaded_plate_acceleration(J, M, C, V, tau, jqn, W, rhs, acc)
        else:
            plate_acceleration(J, M, C, V, tau, rhs, acc)
        return np.concatenate([V, acc])


def _ref_row(trajectory):
    def row(t):
        Xr, Vr, Ar = trajectory.evaluate(t)
        return np.ascontiguousarray(np.concatenate([Xr, Vr, Ar])[None, :], dtype=float)

    return row


def adaptive_observe(plant, X, V):
    """The state on the grid: the initial state, then the solver's sample."""
    y = plant.y if plant.states is None else plant.states[:, plant.index]
    X[:] = y[:3]
    V[:] = y[3:]


def adaptive_accel(plant, J, M, C, V, tau, rhs, acc):
    """X'' at a grid sample: eq (14), with the robot's gravity and friction where it has them."""
    if plant.loads.shape[0] > LOADS_AT:
        X = plant.y if plant.states is None else plant.states[:3, plant.index]
        W = load_torques_at(plant.loads, X, V, J, plant.buf[6])
        loaded_plate_acceleration(J, M, C, V, tau, plant.buf[6], W, rhs, acc)
    else:
        plate_acceleration(J, M, C, V, tau, rhs, acc)


def adaptive_step(plant, k, t, dt, hold, geo, consts, g, sat, ref, X, V, acc, tau_cmd, tau, info):
    """Advance to the next grid point, integrating a new chunk when the current one is used up."""
    from scipy.integrate import solve_ivp

    if plant.states is not None and plant.index + 1 < plant.states.shape[1]:
        plant.index += 1
        return 0
    seg = plant.grid[plant.start : plant.start + plant.CHUNK + 1]
    y0 = plant.y if plant.states is None else plant.states[:, -1]
    ref_fn = plant.ref_fn
    try:
        sol = solve_ivp(
            lambda tt, yy: plant.derivative(tt, yy, geo, consts, g, sat, ref_fn, COMMAND),
            (seg[0], seg[-1]),
            y0,
            method=plant.method,
            t_eval=seg,
            rtol=plant.rtol,
            atol=plant.atol,
        )
    except _Stop as stop:
        info[0] = stop.t
        info[1], info[2], info[3] = stop.X[0], stop.X[1], stop.X[2]
        info[4], info[5] = stop.sinfo[0], stop.sinfo[1]
        return stop.code
    if not sol.success:
        plant.message = f"{plant.method} failed at t = {sol.t[-1]:.6g} s: {sol.message}"
        return 5
    plant.states = sol.y
    plant.index = 1
    plant.start += plant.CHUNK
    return 0


def _build_adaptive(scenario, X0, V0):
    p = AdaptiveModel(scenario, X0, V0)
    p.ref_fn = _ref_row(scenario.trajectory)
    p.index = 0
    return p


def _adaptive_completed(scenario) -> str:
    s = scenario.settings
    return f"completed with {s.method} (rtol {s.rtol:g}, atol {s.atol:g})"


#: The simplified model under scipy's adaptive solvers (selected by ``Settings.method``).
ADAPTIVE = PlantType(
    name="model-adaptive",
    hooks={
        "observe": adaptive_observe,
        "joints": model_joints,
        "measure": model_measure,
        "accel": adaptive_accel,
        "check": model_check,
        "step": adaptive_step,
    },
    build=_build_adaptive,
    compiled=False,
    stop_message=lambda plant, code: plant.message,
    status=lambda plant, code: "diverged",
    completed=_adaptive_completed,
)
