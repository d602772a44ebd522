"""Running a scenario: the checks before a run, the loop on the chosen plant, the result.

:func:`simulate` is the one entry point.  It refuses a reference or a start
the robot cannot reach (checked compiled over the whole reference grid),
picks the plant (:data:`par4.plants.PLANTS`) and how to run the loop
(:mod:`par4.simulation.kernels`), runs it into preallocated buffers, and
returns a :class:`~par4.simulation.results.SimulationResult` that keeps
every sample up to a stop.

The reference trajectory is tabulated before the loop with the trajectory's
own vectorised ``evaluate`` at every sample and RK4 half step (2N + 3
points): the loop then sees the very same reference values whatever runs it,
and any trajectory object, a user's included, runs compiled.
"""

from __future__ import annotations

import math

import numpy as np

from par4.control.distribution import DISTRIBUTION_CODES, DISTRIBUTIONS, check_distribution
from par4.control.saturation import saturation_code
from par4.errors import ConfigError, UnreachablePoseError
from par4.errors import fmt_vector as _fmt
from par4.model.kinematics import check_trajectory
from par4.model.terms import NONFINITE, constants, first_unreachable, geometry, load_constants
from par4.plants import plant_for
from par4.simulation.kernels import check_law, interpreted, joint_reference_table, loop_for
from par4.simulation.loop import N_METRICS, STATE_NONFINITE, STOP_CODES
from par4.simulation.results import Metrics, SimulationResult
from par4.simulation.scenario import Scenario
from par4.trajectories import TRAJECTORIES, Custom

__all__ = [
    "simulate",
    "run_arrays",
    "kernel_metrics",
    "run_metrics",
    "reference_table",
    "initial_state",
    "check_reference",
    "check_start",
    "stop_message",
    "STATUS_CODES",
    "RunOutput",
    "Prepared",
    "ReferenceCache",
    "REFERENCE_CACHE",
    "prepare",
    "finish",
    "new_outputs",
]

#: Status names of the loop's stop codes.
STATUS_CODES = STOP_CODES


#: The trajectories whose ``evaluate_into`` fills the reference table directly (par4's own, checked by its tests).
_OWN_TRAJECTORIES = (*TRAJECTORIES.values(), Custom)


def reference_table(trajectory, dt: float, n: int) -> np.ndarray:
    """(2n + 3, 9): X, V, A at t = k dt (row 2k) and k dt + dt/2 (row 2k + 1).

    par4's own trajectories write into the table's columns
    (``evaluate_into``); any other trajectory's ``evaluate`` is checked and
    copied in once.
    """
    k = np.arange(n + 2, dtype=float)
    t = np.empty(2 * n + 3)
    t[0::2] = k * dt
    t[1::2] = k[:-1] * dt + dt / 2
    table = np.empty((len(t), 9))
    if type(trajectory) in _OWN_TRAJECTORIES:
        trajectory.evaluate_into(t, table[:, 0:3], table[:, 3:6], table[:, 6:9])
    else:
        table[:, 0:3], table[:, 3:6], table[:, 6:9] = _evaluated(trajectory, t)
    return table


def _evaluated(trajectory, t: np.ndarray) -> tuple:
    """``trajectory.evaluate(t)`` for an array of times, checked: (X, X', X''), each of shape (len(t), 3)."""
    what = f"trajectory {type(trajectory).__name__}: evaluate(t) for {len(t)} times"
    try:
        out = trajectory.evaluate(t)
        X, V, A = (np.asarray(a, dtype=float) for a in out)
    except (TypeError, ValueError) as exc:
        raise ConfigError(
            f"{what} must return three arrays (X, X', X''), each of shape ({len(t)}, 3); it gave {exc}"
        ) from None
    for name, a in (("X", X), ("X'", V), ("X''", A)):
        if a.shape != (len(t), 3):
            raise ConfigError(f"{what} returned {name} of shape {a.shape}; expected ({len(t)}, 3): a row per time")
    return X, V, A


class ReferenceCache:
    """The last checked reference tables of this process, by (robot, trajectory, dt, steps), up to ``max_bytes``.

    A table and its reach check cost a sizeable share of a short run
    (docs/performance.md); scripts, ``compare``, grids and tuning run
    one trajectory many times.  Only par4's own trajectories are kept (pure
    functions of their fields); a user's trajectory object is tabulated
    afresh every time.  The tables are shared with every later run of the
    same key (``Prepared.ref``): nothing may write into them (a result gets
    copies of its rows).  ``REFERENCE_CACHE.max_bytes = 0`` keeps none.

    ``any_trajectory=True`` keeps user trajectories too: for the samples of
    one ensemble call, which share one trajectory object while it runs
    (:func:`par4.simulation.ensemble.run_ensemble`).
    """

    def __init__(self, max_bytes: int = 32 * 2**20, *, any_trajectory: bool = False):
        import threading
        from collections import OrderedDict

        self.max_bytes = max_bytes
        self.any_trajectory = any_trajectory
        self._tables: OrderedDict = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    @staticmethod
    def key(scenario: Scenario, any_trajectory: bool = False):
        """The table's key, or None where it must not be kept (a user's trajectory, unless ``any_trajectory``)."""
        from par4.trajectories import TRAJECTORIES

        tr = scenario.trajectory
        if not any_trajectory and type(tr) not in TRAJECTORIES.values():
            return None
        key = (scenario.robot, tr, scenario.settings.dt, scenario.settings.n_steps)
        try:
            hash(key)
        except TypeError:
            return None
        return key

    def get(self, key):
        """The table, most recently used first; None if it is not kept."""
        with self._lock:
            ref = self._tables.get(key)
            if ref is not None:
                self._tables.move_to_end(key)
            return ref

    def put(self, key, ref: np.ndarray) -> None:
        """Keep a checked table, dropping the least recently used beyond ``max_bytes``."""
        with self._lock:
            if ref.nbytes > self.max_bytes // 4 or key in self._tables:
                return
            self._tables[key] = ref
            self._bytes += ref.nbytes
            while self._bytes > self.max_bytes:
                _, old = self._tables.popitem(last=False)
                self._bytes -= old.nbytes

    def clear(self) -> None:
        """Forget every table."""
        with self._lock:
            self._tables.clear()
            self._bytes = 0


#: The process's reference tables (:class:`ReferenceCache`), used by :func:`prepare`.
REFERENCE_CACHE = ReferenceCache()


def initial_state(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """X0, X0': on the reference at t = 0, or at rest at ``settings.start``."""
    s = scenario.settings
    if s.start is not None:
        return np.array(s.start, dtype=float), np.zeros(3)
    X, V, _ = _evaluated(scenario.trajectory, np.zeros(1))  # an array of times, as the docs promise
    return X[0].copy(), V[0].copy()


def check_start(scenario: Scenario) -> None:
    """Refuse a start the robot cannot reach."""
    X0, _ = initial_state(scenario)
    table = np.zeros((3, 9))
    table[0, 0:3] = X0
    r = scenario.robot
    if first_unreachable(geometry(r), constants(r), table, 0) >= 0:  # the run's own compiled check
        raise UnreachablePoseError(
            f"simulation.start = {list(map(float, X0))}: the plate cannot start there (unreachable)",
            pose=X0,
        )


def _check_table(scenario: Scenario, ref: np.ndarray, geo, consts) -> None:
    n = scenario.settings.n_steps
    bad = first_unreachable(geo, consts, ref, n)
    if bad >= 0:
        t = np.array([bad * scenario.settings.dt])
        check_trajectory(scenario.robot, t, ref[2 * bad : 2 * bad + 1, 0:3])  # raises with the words
        raise ConfigError(
            f"robot.alpha = {list(scenario.robot.alpha)}: J_m is rank-deficient at t = {t[0]:.6g} s, pose "
            f"{_fmt(ref[2 * bad, 0:3])} m (the motors cannot push the plate in some direction); "
            "expected motor axes that span the plane"
        )


def check_reference(scenario: Scenario) -> None:
    """Refuse a reference or start that the robot cannot reach, before anything runs."""
    s = scenario.settings
    r = scenario.robot
    _check_table(scenario, reference_table(scenario.trajectory, s.dt, s.n_steps), geometry(r), constants(r))
    check_start(scenario)


def stop_message(status: str, t: float, X, *, arm: int = 0, value: float = 0.0, max_speed: float = 0.0) -> str:
    """The words of a run the loop stopped.

    ``status`` is ``nonfinite`` (reported as diverged), ``diverged`` (speed
    ``value``), ``left_workspace`` (``arm``) or ``singular`` (``arm``, the
    normalised |J_q| ``value``).
    """
    if status == "nonfinite":
        return f"the state became non-finite at t = {t:.6g} s"
    if status == "diverged":
        return f"plate speed {value:.4g} m/s exceeded max_speed = {max_speed:g} m/s at t = {t:.6g} s, pose {_fmt(X)} m"
    if status == "left_workspace":
        return f"the plate left the reachable workspace at t = {t:.6g} s, pose {_fmt(X)} m (arm {arm} cannot reach it)"
    return f"arm {arm} reached a singularity at t = {t:.6g} s, pose {_fmt(X)} m (|J_q|/(l_A l_B) = {value:.3g})"


class RunOutput:
    """What one loop run produced: arrays, samples, status, message, the metrics vector, plant extras."""

    def __init__(self, arrays, samples, status, message, metrics, extras):
        self.arrays, self.samples, self.status, self.message = arrays, samples, status, message
        self.metrics, self.extras = metrics, extras


def _mode(scenario: Scenario, kind) -> str:
    if scenario.settings.engine == "reference":
        return "interpreted"
    return "compiled" if kind.compiled else "hybrid"


class Prepared:
    """A scenario checked and packed for the loop: what :func:`run_arrays` and the ensemble pass to a kernel."""

    def __init__(
        self, scenario, kind, geo, consts, ref, X0, V0, law, potential, gains, sat, hold, delay, distribution=None
    ):
        self.scenario, self.kind, self.geo, self.consts, self.ref = scenario, kind, geo, consts, ref
        self.X0, self.V0, self.law, self.potential, self.gains = X0, V0, law, potential, gains
        self.sat, self.hold, self.delay = sat, hold, delay
        self.distribution = distribution if distribution is not None else DISTRIBUTIONS["pinv"]
        # a law with a state (par4.control.Controller.update): its update, when it runs, its initial state
        ctrl = scenario.controller
        self.update = ctrl.state_update()
        self.update_after = ctrl.update_order == "after"
        self.torque = ctrl.output == "torque"  # a law on the motor angles: it writes the torques
        self.state0 = ctrl.checked_state(scenario.robot, X0, V0) if self.update is not None else np.zeros(0)


def prepare(scenario: Scenario, tables: ReferenceCache | None = None) -> Prepared:
    """Check a scenario (reachable reference and start, distribution, plant) and pack it for the loop.

    The reference table and its reachability check are memoised by (robot,
    trajectory, dt, steps) in ``tables`` (a :class:`ReferenceCache`; the
    samples of :func:`par4.simulation.ensemble.run_ensemble` share one), by
    default :data:`REFERENCE_CACHE`; the table is then shared, read-only.
    """
    s = scenario.settings
    robot = scenario.robot
    kind = plant_for(scenario)
    kind.check_scenario(scenario)
    n = s.n_steps
    geo = geometry(robot)
    check_distribution(s.distribution, robot.n, s.preload, where="simulation.distribution")
    consts = np.append(constants(robot, s.max_speed), [DISTRIBUTION_CODES[s.distribution], s.preload])
    if robot.has_loads:  # gravity and friction: their entries after the ten (none otherwise: the same arrays)
        consts = np.append(consts, load_constants(robot, getattr(scenario.controller, "compensates", False)))
    memo = REFERENCE_CACHE if tables is None else tables
    key = memo.key(scenario, memo.any_trajectory)
    ref = None if key is None else memo.get(key)
    if ref is None:
        ref = reference_table(scenario.trajectory, s.dt, n)
        _check_table(scenario, ref, geo, consts)
        if key is not None:
            memo.put(key, ref)
    check_start(scenario)
    X0, V0 = initial_state(scenario)
    ctrl = scenario.controller
    if ctrl.stateful and (s.hold_steps == 0 or s.method != "rk4"):
        what = "simulation.control_dt = 0" if s.method == "rk4" else f"simulation.method = {s.method!r}"
        raise ConfigError(
            f"{what}: controller {ctrl.key()} has a state, updated once per control sample; "
            "continuous control (control_dt = 0, or method DOP853/Radau) has no samples: give control_dt > 0 "
            "(a whole multiple of dt) and method = rk4"
        )
    check_law(ctrl, X0, V0, ref[0], robot)  # a user's law: an index past its gains is refused here, not read compiled
    if ctrl.output == "torque":  # a law on the motor angles: the reference's angles and rates too, no distribution
        if s.distribution != "pinv":
            raise ConfigError(
                f"simulation.distribution = {s.distribution!r}: controller {ctrl.key()} writes the motor torques "
                "itself (a law on the motor angles), so no distribution runs; leave distribution at 'pinv'"
            )
        ref = joint_reference_table(geo, consts, ref)
    law, potential = type(ctrl).laws()
    return Prepared(
        scenario,
        kind,
        geo,
        consts,
        ref,
        X0,
        V0,
        law,
        potential,
        ctrl.packed_gains(),
        saturation_code(s.saturation),
        s.hold_steps,
        int(kind.delay(scenario)),
        DISTRIBUTIONS[s.distribution],
    )


def new_outputs(N: int, m: int) -> dict:
    """The loop's output buffers for N samples of an m-armed robot."""
    return {
        "t": np.empty(N),
        "X": np.empty((N, 3)),
        "V": np.empty((N, 3)),
        "A": np.empty((N, 3)),
        "tau_cmd": np.empty((N, m)),
        "tau": np.empty((N, m)),
        "q": np.empty((N, m)),
        "qd": np.empty((N, m)),
        "lyapunov": np.empty(N),
        "lyapunov_rate": np.empty(N),
    }


def finish(
    p: Prepared, plant, out: dict | None, samples: int, code: int, metrics, info, completed: str | None = None
) -> RunOutput:
    """The status, the words of a stop and the trimmed series of a run the loop returned.

    ``completed``: the words of a completed run when the caller has them
    (an ensemble's group, whose samples share the plant, dt and the steps,
    asks its plant once); by default the plant's ``completed(scenario)``.
    """
    scenario, kind, ref, s = p.scenario, p.kind, p.ref, p.scenario.settings
    samples, code = int(samples), int(code)
    if out is not None:
        out = {k: v[:samples] for k, v in out.items()}
        for name, cols in (("X_ref", slice(0, 3)), ("V_ref", slice(3, 6)), ("A_ref", slice(6, 9))):
            view = ref[0 : 2 * samples : 2, cols]  # the sample times' rows: no copy
            view.flags.writeable = False  # the table may be shared by later runs (ReferenceCache)
            out[name] = view
    if code == 0:
        status, message = "completed", (kind.completed(scenario) if completed is None else completed)
        if p.torque:
            message += "; the controller wrote the motor torques (a law on the motor angles: no force distribution)"
    else:
        if code == STATE_NONFINITE:  # the loop's own stop for a law with a state (before the plants' codes)
            ctrl = scenario.controller
            i = int(info[4])
            labels = ctrl.state_labels(scenario.robot)
            label = f" ({labels[i]})" if 0 <= i < len(labels) else ""
            status = "diverged"
            message = (
                f"controller {ctrl.key()}: its state became non-finite at t = {info[0]:.6g} s "
                f"(entry {i}{label} = {info[5]!r}), pose {_fmt(info[1:4])} m"
            )
        elif code >= 4:
            status, message = kind.status(plant, code), kind.stop_message(plant, code)
        else:
            status = STATUS_CODES[code]
            t, X, arm, val = info[0], info[1:4], int(info[4]), info[5]
            words = "nonfinite" if (code == 1 and arm == NONFINITE) else status
            message = stop_message(words, t, X, arm=arm, value=val, max_speed=s.max_speed)
        last = (samples - 1) * s.dt if samples else 0.0
        if out is not None:
            last = out["t"][-1] if samples else 0.0
        message += f"; kept {samples} samples up to t = {last:.6g} s"
    return RunOutput(out, samples, status, message, metrics, kind.extras(plant, samples))


def run_arrays(scenario: Scenario) -> RunOutput:
    """Run a scenario's loop into fresh buffers (no SimulationResult built)."""
    p = prepare(scenario)
    s, kind = scenario.settings, p.kind
    N = s.n_steps + 1
    m = scenario.robot.n
    mode = _mode(scenario, kind)
    run = loop_for(p.law, p.potential, kind, mode, p.distribution, p.hold == 0, p.update, p.update_after, p.torque)
    plant = kind.build(scenario, p.X0, p.V0)
    out = new_outputs(N, m)
    metrics = np.zeros(N_METRICS + 2 * m)
    info = np.zeros(6)
    stateful = () if p.update is None else (p.state0.copy(), _state_series(scenario, N, p.state0.size))
    samples, code = run(
        plant,
        p.geo,
        p.consts,
        p.gains,
        p.sat,
        s.dt,
        s.n_steps,
        p.hold,
        p.delay,
        p.ref,
        out["t"],
        out["X"],
        out["V"],
        out["A"],
        out["tau_cmd"],
        out["tau"],
        out["q"],
        out["qd"],
        out["lyapunov"],
        out["lyapunov_rate"],
        metrics,
        info,
        *stateful,
    )
    r = finish(p, plant, out, samples, code, metrics, info)
    if stateful and scenario.settings.record_state:
        r.extras["state"] = stateful[1][: r.samples].copy()
        r.extras["state_labels"] = tuple(scenario.controller.state_labels(scenario.robot))
    return r


def _state_series(scenario: Scenario, N: int, size: int) -> np.ndarray:
    """The buffer of a stateful law's recorded state, (N, size) with ``record_state``, else (0, size)."""
    return np.zeros((N if scenario.settings.record_state else 0, size))


def kernel_metrics(metrics: np.ndarray, samples: int) -> Metrics:
    """The metrics the loop accumulated, as :class:`~par4.simulation.results.Metrics`."""
    n = max(samples, 1)
    m = (metrics.size - N_METRICS) // 2
    se = metrics[0:3]
    peak = metrics[N_METRICS : N_METRICS + m]
    sq = metrics[N_METRICS + m : N_METRICS + 2 * m]
    return Metrics(
        rmse=float(math.sqrt(se.sum() / n)),
        rmse_xz=float(math.sqrt((se[0] + se[2]) / n)),
        rmse_axis=tuple(float(math.sqrt(v / n)) for v in se),
        iae=tuple(float(v) for v in metrics[3:6]),
        ise=tuple(float(v) for v in metrics[6:9]),
        max_abs_error=tuple(float(v) for v in metrics[9:12]),
        peak_torque=float(peak.max()),
        peak_torque_motor=tuple(float(v) for v in peak),
        rms_torque_motor=tuple(float(math.sqrt(v / n)) for v in sq),
        saturated_fraction=float(metrics[12] / n),
    )


def run_metrics(r: RunOutput, n_motors: int | None = None) -> Metrics:
    """The metrics of a run, as its loop accumulated them step by step: the one computation of par4's metrics.

    ``simulate``, ``compare``, ``batch``, the ensembles and the studies all
    report these, so one scenario gives bit-identical figures whichever way it
    runs (the lockstep ensemble's arithmetic is the single run's).  Fewer than
    two samples give :meth:`~par4.simulation.results.Metrics.empty`, with
    ``n_motors`` entries per motor (default: the run's motor count, which its
    metrics vector holds).
    """
    if r.samples < 2:
        if n_motors is None:
            n_motors = (np.asarray(r.metrics).size - N_METRICS) // 2
        return Metrics.empty(n_motors)
    return kernel_metrics(r.metrics, r.samples)


def _warn_if_ill_conditioned(scenario: Scenario) -> None:
    """A SingularityWarning when J_m is ill-conditioned at the run's start (cond > COND_WARN): nearly parallel
    motor axes, say, which the reference check (rank) lets through and which leave the plate a weak direction.

    J_m comes from the model's terms run as Python (:func:`par4.simulation.kernels.interpreted`): one pose
    does not need them compiled, and compiling the kinematics' batch functions for it would lengthen a cold
    run.  A start the terms refuse (not finite, out of reach, singular)
    gets no warning here: the run stops there with its status and words.  NumPy's floating-point warnings
    are off while they run, as in the compiled code (a start at 1e200 m overflows; the run says so)."""
    import warnings

    from par4.errors import SingularityWarning
    from par4.model.kinematics import COND_WARN, condition_number
    from par4.model.terms import model_terms

    r = scenario.robot
    m = r.n
    geo, c = geometry(r), constants(r)
    J = np.empty((m, 3))
    try:
        X0, _ = initial_state(scenario)
        e3, em, e33 = np.zeros(3), np.empty(m), np.empty((3, 3))
        args = (X0, e3, np.empty((2, m)), em, em.copy(), J, np.empty((m, 3)), e33, e33.copy(), em.copy(), np.zeros(2))
        with np.errstate(all="ignore"):
            if interpreted(model_terms)(geo, c[0], c[1], c[2], c[3], c[4], c[5], *args, False) != 0:
                return  # the run itself says what went wrong at its start
            cond = condition_number(J)
    except (ValueError, ArithmeticError):  # the run itself says what went wrong at its start
        return
    if cond > COND_WARN:
        warnings.warn(
            SingularityWarning(
                f"robot.alpha = {list(map(float, scenario.robot.alpha))}: cond(J_m) = {cond:.3g} > {COND_WARN:g} at "
                f"the start {_fmt(X0)} m: the motors can barely push the plate in one direction (the motor axes "
                "nearly parallel, or a pose near a singularity)"
            ),
            stacklevel=3,
        )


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
    scenario = scenario or Scenario()
    if changes:
        scenario = scenario.replace(**changes)
    _warn_if_ill_conditioned(scenario)  # before the run: under -W error nothing computed is lost
    r = run_arrays(scenario)
    state = {k: r.extras.pop(k) for k in ("state", "state_labels") if k in r.extras}  # thinned with the series
    extras = dict(r.extras)
    res = SimulationResult(
        **r.arrays,
        **state,
        status=r.status,
        message=r.message,
        config=scenario.to_dict(),
        full_metrics=run_metrics(r, scenario.robot.n),
        q_meas=extras.pop("q_meas", None),  # thinned with the series (``record_every``)
    )
    for k, v in extras.items():
        setattr(res, k, v)
    return res
