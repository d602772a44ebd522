"""The closed-loop simulator (the NumPy reference engine) and the one entry point, :func:`simulate`.

The loop, at each controller sample t_k (every ``hold_steps`` integration
steps): read the reference, evaluate the model terms at the measured state,
ask the controller for the plate force F, distribute it to the motors with
tau = H^T F (eq 18), saturate, and hold the torque (zero-order hold) while
classical RK4 integrates the plant M X'' + C X' = J_m^T tau (eq 14).  With
continuous control (``control_dt = 0``) the controller is evaluated at every
RK4 stage instead.
"""

from __future__ import annotations


import numpy as np

from par4.model import dynamics
from par4.control import saturate
from par4.errors import UnreachablePoseError
from par4.errors import fmt_vector as _fmt
from par4.model.kinematics import SINGULAR_JQ, check_trajectory, reach_margin
from par4.simulation.results import SimulationResult
from par4.simulation.scenario import Scenario

__all__ = ["simulate", "initial_state", "check_reference", "check_start", "stop_message", "lyapunov", "rk4_step",
           "StopRun"]


class StopRun(Exception):
    """Raised inside a run to end it with a status (caught by the loop)."""

    def __init__(self, status: str, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def initial_state(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """X0, X0': on the reference at t = 0, or at rest at ``settings.start``."""
    s = scenario.settings
    if s.start is not None:
        return np.array(s.start, dtype=float), np.zeros(3)
    X, V, _ = scenario.trajectory.evaluate(0.0)
    return np.array(X, dtype=float), np.array(V, dtype=float)


def check_reference(scenario: Scenario) -> None:
    """Refuse a reference or start that the robot cannot reach (before anything runs)."""
    s = scenario.settings
    t = np.arange(s.n_steps + 1) * s.dt
    X, _, _ = scenario.trajectory.evaluate(t)
    check_trajectory(scenario.robot, t, X)
    check_start(scenario)


def check_start(scenario: Scenario) -> None:
    """Refuse a start the robot cannot reach."""
    X0, _ = initial_state(scenario)
    if not np.all(reach_margin(scenario.robot, X0) > 0):
        raise UnreachablePoseError(
            f"simulation.start = {list(map(float, X0))}: the plate cannot start there (unreachable)",
            pose=X0,
        )


def stop_message(status: str, t: float, X, *, arm: int = 0, value: float = 0.0, max_speed: float = 0.0) -> str:
    """The words of a stopped run, shared by every engine and plant.

    ``status`` is ``nonfinite`` (reported as diverged), ``diverged`` (speed
    ``value``), ``left_workspace`` (``arm``) or ``singular`` (``arm``, the
    normalised |J_q| ``value``).
    """
    if status == "nonfinite":
        return f"the state became non-finite at t = {t:.6g} s"
    if status == "diverged":
        return (f"plate speed {value:.4g} m/s exceeded max_speed = {max_speed:g} m/s "
                f"at t = {t:.6g} s, pose {_fmt(X)} m")
    if status == "left_workspace":
        return f"the plate left the reachable workspace at t = {t:.6g} s, pose {_fmt(X)} m (arm {arm} cannot reach it)"
    return f"arm {arm} reached a singularity at t = {t:.6g} s, pose {_fmt(X)} m (|J_q|/(l_A l_B) = {value:.3g})"


class _Loop:
    """State shared by the steps of one reference-engine run."""

    def __init__(self, scenario: Scenario):
        self.sc = scenario
        self.robot = scenario.robot
        self.ctrl = scenario.controller
        self.traj = scenario.trajectory
        self.s = scenario.settings

    def ref(self, t):
        X, V, A = self.traj.evaluate(t)
        return np.asarray(X), np.asarray(V), np.asarray(A)

    def model(self, t, X, V) -> dynamics.ModelState:
        """Model terms at a state, or StopRun if the state is no longer physical."""
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(V))):
            raise StopRun("diverged", stop_message("nonfinite", t, X))
        speed = float(np.linalg.norm(V))
        if speed > self.s.max_speed:
            raise StopRun("diverged", stop_message("diverged", t, X, value=speed, max_speed=self.s.max_speed))
        try:
            ms = dynamics.model_state(self.robot, X, V)
        except UnreachablePoseError:
            arm = int(np.argmin(reach_margin(self.robot, X))) + 1
            raise StopRun("left_workspace", stop_message("left_workspace", t, X, arm=arm)) from None
        # row i of J_m is s_i / D_i with |s_i| = l_B, so |D_i| / (l_A l_B) = 1 / (l_A |J_m,i|)
        norm = 1.0 / (self.robot.l_A * np.linalg.norm(ms.J, axis=1))
        if norm.min() < SINGULAR_JQ:
            arm = int(np.argmin(norm)) + 1
            raise StopRun("singular", stop_message("singular", t, X, arm=arm, value=float(norm.min())))
        return ms

    def command(self, t, X, V, ms):
        """Controller, distribution (eq 18), saturation: (tau_cmd, tau)."""
        ref = self.ref(t)
        F = self.ctrl.force(t, X, V, ref, ms)
        tau_cmd = dynamics.torque_distribution(ms.J) @ F
        return tau_cmd, saturate(tau_cmd, self.robot.tau_max, self.s.saturation)

    def accel(self, ms, V, tau):
        return np.linalg.solve(ms.M, ms.J.T @ tau - ms.C @ V)

    def deriv(self, t, X, V, tau):
        """(X', X'') with tau held, or evaluated now when tau is None (continuous control)."""
        ms = self.model(t, X, V)
        if tau is None:
            tau = self.command(t, X, V, ms)[1]
        return V, self.accel(ms, V, tau)


def lyapunov(robot, ctrl, ms: dynamics.ModelState, X, V, A, ref) -> tuple[float, float]:
    """V of eq (39) and its time derivative along the motion (X'' = A), from the model terms ms.

    V' = e'^T M e'' + 1/2 e'^T M' e' + e'^T K_p(e) e, with M' = I_tot (J_m'^T J_m + J_m^T J_m').
    """
    Xr, Vr, Ar = ref
    e, ed, edd = Xr - X, Vr - V, Ar - A
    Md = robot.I_tot * (ms.Jd.T @ ms.J + ms.J.T @ ms.Jd)
    return (0.5 * ed @ ms.M @ ed + ctrl.potential(e),
            ed @ ms.M @ edd + 0.5 * ed @ Md @ ed + ctrl.potential_rate(e, ed))


def _record(loop: _Loop, ms, t, X, V, tau_cmd, tau):
    """One recorded sample: everything the result holds at (t, X, V) under tau; ms is the model there."""
    A = loop.accel(ms, V, tau)
    ref = loop.ref(t)
    lyap, lyap_rate = lyapunov(loop.robot, loop.ctrl, ms, X, V, A, ref)
    return (t, X, V, A, *ref, tau_cmd, tau, ms.q, ms.qd, lyap, lyap_rate)


def rk4_step(deriv, t, X, V, dt, k1=None):
    """One classical RK4 step of X' = V, V' = deriv(t, X, V)[1]; k1 may be given (already known)."""
    k1x, k1v = k1 if k1 is not None else deriv(t, X, V)
    k2x, k2v = deriv(t + dt / 2, X + dt / 2 * k1x, V + dt / 2 * k1v)
    k3x, k3v = deriv(t + dt / 2, X + dt / 2 * k2x, V + dt / 2 * k2v)
    k4x, k4v = deriv(t + dt, X + dt * k3x, V + dt * k3v)
    return (X + dt / 6 * (k1x + 2 * k2x + 2 * k3x + k4x),
            V + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v))


_SHAPES = [(), (3,), (3,), (3,), (3,), (3,), (3,), (4,), (4,), (4,), (4,), (), ()]


def _pack(rows, status, message, config) -> SimulationResult:
    if rows:
        arr = [np.array(c, dtype=float) for c in zip(*rows)]
    else:
        arr = [np.zeros((0,) + sh) for sh in _SHAPES]
    names = SimulationResult.SERIES
    return SimulationResult(**dict(zip(names, arr)), status=status, message=message, config=config)


def _run_fixed_step(scenario: Scenario) -> SimulationResult:
    loop = _Loop(scenario)
    s = scenario.settings
    dt, n, hold = s.dt, s.n_steps, s.hold_steps
    X, V = initial_state(scenario)
    rows = []
    status, message = "completed", f"completed {n} RK4 steps of {dt:g} s"
    tau_cmd = tau = None
    k = 0
    try:
        while True:
            t = k * dt
            ms = loop.model(t, X, V)
            if hold == 0 or k % hold == 0:
                tau_cmd, tau = loop.command(t, X, V, ms)
            rows.append(_record(loop, ms, t, X, V, tau_cmd, tau))
            if k == n:
                break
            held = None if hold == 0 else tau
            # classical RK4, torque held over the step (ZOH) or re-evaluated per stage;
            # the first stage is the sample just recorded (its X'' under tau)
            X, V = rk4_step(lambda tt, x, v: loop.deriv(tt, x, v, held), t, X, V, dt, k1=(V, rows[-1][3]))
            k += 1
    except StopRun as stop:
        status, message = stop.status, stop.message + f"; kept {len(rows)} samples up to t = {len(rows) and rows[-1][0]:.6g} s"
    return _pack(rows, status, message, scenario.to_dict())


def _run_adaptive(scenario: Scenario) -> SimulationResult:
    """scipy's solve_ivp with continuous control; results sampled on the dt grid.

    Integrated in chunks of 100 samples so that a failure keeps what was done.
    """
    from scipy.integrate import solve_ivp

    loop = _Loop(scenario)
    s = scenario.settings
    grid = np.arange(s.n_steps + 1) * s.dt
    X, V = initial_state(scenario)
    y = np.concatenate([X, V])

    def rhs(t, yy):
        xd, vd = loop.deriv(t, yy[:3], yy[3:], None)
        return np.concatenate([xd, vd])

    rows = []
    status, message = "completed", f"completed with {s.method} (rtol {s.rtol:g}, atol {s.atol:g})"
    try:
        ms = loop.model(0.0, X, V)
        rows.append(_record(loop, ms, 0.0, X, V, *loop.command(0.0, X, V, ms)))
        for i0 in range(0, len(grid) - 1, 100):
            seg = grid[i0 : i0 + 101]
            sol = solve_ivp(rhs, (seg[0], seg[-1]), y, method=s.method, t_eval=seg, rtol=s.rtol, atol=s.atol)
            if not sol.success:
                raise StopRun("diverged", f"{s.method} failed at t = {sol.t[-1]:.6g} s: {sol.message}")
            for j in range(1, sol.y.shape[1]):
                Xj, Vj, tj = sol.y[:3, j], sol.y[3:, j], sol.t[j]
                msj = loop.model(tj, Xj, Vj)
                rows.append(_record(loop, msj, tj, Xj, Vj, *loop.command(tj, Xj, Vj, msj)))
            y = sol.y[:, -1]
    except StopRun as stop:
        status, message = stop.status, stop.message
    return _pack(rows, status, message, scenario.to_dict())


def simulate(scenario: Scenario | None = None, **changes) -> SimulationResult:
    """Run one closed loop.

    Parameters
    ----------
    scenario : Scenario, optional
        The default is the paper's scenario with ANPD.
    **changes
        Shortcuts for ``scenario.replace(...)``: ``controller=``,
        ``trajectory=``, ``robot=`` or any :class:`~par4.simulation.scenario.Settings`
        field (``duration=``, ``dt=``, ``engine=``, ...).

    Returns
    -------
    SimulationResult
        Check ``result.status`` (``completed``, ``diverged``,
        ``left_workspace``, ``singular``, ...): a run that goes bad stops at
        the first bad step and keeps every sample before it.

    Raises
    ------
    UnreachablePoseError
        If the reference or the start leaves the reachable workspace.
    ConfigError
        For bad settings.
    """
    scenario = (scenario or Scenario()).replace(**changes) if changes else (scenario or Scenario())
    s = scenario.settings
    if s.plant == "model" and s.method == "rk4" and s.engine == "compiled":
        from par4.simulation.engine import simulate_compiled

        return simulate_compiled(scenario)  # checks the reference itself, compiled
    check_reference(scenario)
    if s.plant == "mujoco":
        from par4.plants.mujoco import simulate_mujoco

        return simulate_mujoco(scenario, scenario.mujoco)
    if s.method != "rk4":
        return _run_adaptive(scenario)
    return _run_fixed_step(scenario)
