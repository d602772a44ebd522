"""The ensemble: many samples of one study advanced by compiled, threaded kernels.

:func:`run_ensemble` takes a list of scenarios.  Those that share a
controller law, distribution, dt, horizon, number of arms, hold and the
compiled RK4 model plant form a group; each group runs in one kernel call;
every other scenario runs alone (:func:`~par4.simulation.engine.run_arrays`).

Two kernels, the same numbers:

* **lockstep** (:mod:`par4.simulation.lockstep`, the default wherever it
  applies: metrics only, no delay): the samples of a chunk advance together,
  their state held as arrays over the samples, the loops over the samples
  vectorised by LLVM; chunks run on threads;
* **per-sample** (:func:`par4.simulation.loop.ensemble_loop`): each sample
  through the very loop a single run uses, series recorded with
  ``keep_series``; chunks of samples over numba's threads.

Per sample: the robot, the gains, the start, the reference (samples with
equal robot, trajectory, dt and horizon share one table, tabulated and
checked for reachability once), the saturation, the distribution's setting
and the speed limit.  Each sample keeps its own status (a sample that
diverges, leaves the workspace or reaches a singularity stops; the others go
on) and its metrics vector (the layout of
:data:`par4.simulation.loop.N_METRICS` + 2n).

Both kernels compute each sample with the single run's arithmetic, operation
for operation, so a sample's numbers equal those of
:func:`~par4.simulation.engine.simulate` on the same scenario bit for bit,
whatever the kernel, the batch size, the chunking or the number of threads
(``tests/test_ensemble.py``).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

from par4.errors import ConfigError
from par4.simulation.engine import ReferenceCache, RunOutput, finish, prepare, run_arrays
from par4.simulation.kernels import COMPILE_ERRORS, ensemble_for, lockstep_for, user_functions
from par4.simulation.loop import N_METRICS
from par4.simulation.scenario import Scenario

__all__ = ["run_ensemble", "run_together", "ensemble_key", "run_group", "KERNELS", "LOCKSTEP_CHUNK", "LOCKSTEP_MIN"]

#: The ensemble kernels run_group can use ("auto": lockstep wherever it applies).
KERNELS = ("auto", "lockstep", "per-sample")
#: Samples a lockstep chunk advances together (its buffers stay in the L2 cache).
LOCKSTEP_CHUNK = 64
#: Fewest samples of a group for which "auto" picks the lockstep kernel: with one sample its vector
#: loops cost more than the per-sample kernel; from 8 samples far less (docs/performance.md).
LOCKSTEP_MIN = 4

_SERIES = ("t", "X", "V", "A", "tau_cmd", "tau", "q", "qd", "lyapunov", "lyapunov_rate")


def ensemble_key(scenario: Scenario):
    """The group a scenario runs in, or None when it must run alone.

    Samples of a group share the law (the controller class), the distribution,
    dt, the number of steps, of arms and of steps per controller sample; the
    plant is the compiled RK4 model.
    """
    s = scenario.settings
    if s.engine != "compiled" or s.method != "rk4" or s.plant != "model":
        return None
    if (
        scenario.robot.has_loads or scenario.controller.output == "torque"
    ):  # gravity or friction, or a law on the motor angles: the single-run loop
        return None
    law, potential = type(scenario.controller).laws()
    key: tuple = (
        id(law),
        id(potential),
        s.distribution,
        float(s.dt),
        int(s.n_steps),
        int(scenario.robot.n),
        scenario.controller.packed_gains().shape,
        int(s.hold_steps),
    )
    ctrl = scenario.controller
    if ctrl.stateful:  # a law with a state: its update, when it runs and its state's size too
        key += (id(ctrl.state_update()), ctrl.update_order, int(ctrl.state_size(scenario.robot)))
    return key


def lockstep_applies(prepared: list, keep_series: bool = False) -> bool:
    """Whether samples of one group can run in the lockstep kernel: metrics only, one hold, no delay."""
    return not keep_series and len({p.hold for p in prepared}) == 1 and all(p.delay == 0 for p in prepared)


def run_group(
    prepared: list,
    *,
    keep_series: bool = False,
    threads: int | None = None,
    chunk: int | None = None,
    kernel: str = "auto",
) -> list[RunOutput]:
    """One ensemble kernel call for prepared samples of one group (:func:`ensemble_key`).

    Parameters
    ----------
    prepared : list of par4.simulation.engine.Prepared
        The samples, all of one group.
    keep_series : bool
        Record and return every sample's series (memory: B (n + 1) (13 + 4 m) floats).
    threads : int, optional
        numba threads (default: numba's, all cores).
    chunk : int, optional
        Samples per parallel task (default: :data:`LOCKSTEP_CHUNK` lanes for
        the lockstep kernel, about 4 tasks per thread for the other).
    kernel : str
        ``"lockstep"`` (:mod:`par4.simulation.lockstep`: samples in lockstep,
        vectorised; metrics only, one hold, no delay), ``"per-sample"`` (each
        sample through the single-run loop) or ``"auto"`` (lockstep where it
        applies, for :data:`LOCKSTEP_MIN` samples or more).  Both give the
        single run's numbers bit for bit.

    Returns
    -------
    list of RunOutput
        In input order; ``arrays`` is None without ``keep_series``.
    """
    B = len(prepared)
    p0 = prepared[0]
    s0 = p0.scenario.settings
    n, dt, m = s0.n_steps, s0.dt, p0.geo.shape[0]
    N = n + 1
    refs: list = []
    seen: dict = {}
    ref_index = np.empty(B, dtype=np.int64)
    for b, p in enumerate(prepared):
        key = id(p.ref)  # samples prepared with shared tables share the very array
        if key in seen:
            ref_index[b] = seen[key]
            continue
        seen[key] = len(refs)
        ref_index[b] = len(refs)
        refs.append(p.ref)
    # np.array of a list of equal-shaped arrays: what np.stack gives, in half the time (a group's samples share
    # the arm count and the gains' shape, ensemble_key)
    geo = _packed([p.geo for p in prepared])
    consts = _packed([p.consts for p in prepared])
    g = _packed([p.gains for p in prepared])
    sat = np.array([p.sat for p in prepared], dtype=np.int64)
    hold = np.array([p.hold for p in prepared], dtype=np.int64)
    delay = np.array([p.delay for p in prepared], dtype=np.int64)
    X0 = _packed([p.X0 for p in prepared])
    V0 = _packed([p.V0 for p in prepared])
    if kernel not in KERNELS:
        raise ConfigError(f"kernel {kernel!r}: unknown; choose one of {', '.join(KERNELS)}")
    if len({int(h) == 0 for h in hold}) > 1:  # ensemble_key groups by the hold
        raise ConfigError("samples of one group: continuous control (hold 0) and held commands do not mix")
    lockstep = lockstep_applies(prepared, keep_series)
    if kernel == "lockstep" and not lockstep:
        raise ConfigError("kernel 'lockstep' runs metrics only (no keep_series), one hold and no delay")
    lockstep = lockstep and (kernel == "lockstep" or (kernel == "auto" and B >= LOCKSTEP_MIN))
    nt = threads or numba.get_num_threads()
    if lockstep:
        chunk = int(chunk or min(LOCKSTEP_CHUNK, max(4, -(-B // nt))))
    else:
        chunk = int(chunk or max(1, -(-B // (4 * nt))))
    nt = max(1, min(nt, -(-B // chunk)))  # no more threads than chunks: idle ones would only wait
    if lockstep:
        return _run_lockstep(prepared, geo, consts, g, sat, int(hold[0]), refs, ref_index, X0, V0, nt, chunk)
    if p0.update is not None:  # the per-sample kernel runs stateless laws: a law with a state runs sample by sample
        return [_single(p.scenario, keep_series) for p in prepared]
    rows = B if keep_series else 0
    ser = {
        k: (
            np.empty((rows, N))
            if k in ("t", "lyapunov", "lyapunov_rate")
            else np.empty((rows, N, 3 if k in ("X", "V", "A") else m))
        )
        for k in _SERIES
    }
    metrics = np.zeros((B, N_METRICS + 2 * m))
    info = np.zeros((B, 6))
    samples = np.zeros(B, dtype=np.int64)
    codes = np.zeros(B, dtype=np.int64)
    per_sample = ensemble_for(p0.law, p0.potential, p0.kind, p0.distribution, p0.hold == 0)
    before = numba.get_num_threads()
    numba.set_num_threads(nt)
    try:
        per_sample(
            geo,
            consts,
            g,
            sat,
            dt,
            n,
            hold,
            delay,
            np.ascontiguousarray(np.stack(refs)),
            ref_index,
            X0,
            V0,
            chunk,
            keep_series,
            ser["t"],
            ser["X"],
            ser["V"],
            ser["A"],
            ser["tau_cmd"],
            ser["tau"],
            ser["q"],
            ser["qd"],
            ser["lyapunov"],
            ser["lyapunov_rate"],
            metrics,
            info,
            samples,
            codes,
        )
    finally:
        numba.set_num_threads(before)
    done = _completed_words(prepared)
    out = []
    for b, (p, ns, code) in enumerate(zip(prepared, samples.tolist(), codes.tolist())):
        arrays = {k: v[b] for k, v in ser.items()} if keep_series else None
        out.append(finish(p, None, arrays, ns, code, metrics[b], info[b], done))
    return out


def _packed(arrays: list) -> np.ndarray:
    """The samples' arrays of one shape, one row each: float64, C-contiguous (as ``np.stack`` would give them)."""
    return np.array(arrays, dtype=float)  # arrays of different shapes: NumPy's ValueError, as np.stack raised


def _completed_words(prepared: list) -> str:
    """The words of a completed sample of the group: its samples share the plant, dt and the steps (ensemble_key)."""
    p0 = prepared[0]
    return p0.kind.completed(p0.scenario)


def _run_lockstep(prepared, geo, consts, g, sat, hold, refs, ref_index, X0, V0, nt, chunk) -> list[RunOutput]:
    p0 = prepared[0]
    s0 = p0.scenario.settings
    B, m = len(prepared), p0.geo.shape[0]
    metrics = np.zeros((B, N_METRICS + 2 * m))
    info = np.zeros((B, 6))
    samples = np.zeros(B, dtype=np.int64)
    codes = np.zeros(B, dtype=np.int64)
    kernel = lockstep_for(p0.law, p0.distribution, p0.update, p0.update_after)
    table = np.ascontiguousarray(np.stack(refs))
    args = (geo, consts, g, sat, s0.dt, s0.n_steps, hold, table, ref_index, X0, V0)
    arms = (0,) * m  # its length specialises the compiled kernel (lockstep.lane_terms)
    if p0.update is not None:  # a law with a state: the samples' initial states, one row each
        states = _packed([p.state0 for p in prepared])
        kernel = _with_states(kernel, states)
    bounds = [(lo, min(B, lo + chunk)) for lo in range(0, B, chunk)]
    kernel(*args, 0, 0, metrics, info, samples, codes, arms)  # no sample: compiles or loads it once, before the threads
    if nt == 1 or len(bounds) == 1:
        for lo, hi in bounds:
            kernel(*args, lo, hi, metrics, info, samples, codes, arms)
    else:
        pool = ThreadPoolExecutor(max_workers=nt)  # the kernel releases the GIL
        try:

            def chunk_run(lo: int, hi: int) -> None:
                kernel(*args, lo, hi, metrics, info, samples, codes, arms)

            futures = [pool.submit(chunk_run, lo, hi) for lo, hi in bounds]
            for f in futures:
                f.result()
        finally:  # on Ctrl-C the chunks running finish, the others never start
            pool.shutdown(wait=True, cancel_futures=True)
    done = _completed_words(prepared)
    rows = list(metrics)  # one view a sample, made at once
    return [
        finish(p, None, None, ns, code, rows[b], info[b], done)
        for b, (p, ns, code) in enumerate(zip(prepared, samples.tolist(), codes.tolist()))
    ]


def _with_states(kernel, states):
    """The lockstep kernel of a law with a state, given the samples' initial states (``state0``)."""

    def run(*args):
        return kernel(*args, states)

    return run


def run_ensemble(
    scenarios: list[Scenario],
    *,
    keep_series: bool = False,
    threads: int | None = None,
    chunk: int | None = None,
    kernel: str = "auto",
) -> list:
    """Run many scenarios: the ensemble kernel for each group that shares a law, dt and horizon.

    Parameters
    ----------
    scenarios : list of Scenario
    keep_series : bool
        Also return each sample's series.
    threads, chunk : int, optional
    kernel : str
        See :func:`run_group`.

    Returns
    -------
    list
        In input order, one RunOutput per scenario (``status``, ``message``,
        ``metrics`` (N_METRICS + 2n,), ``samples``, ``arrays`` with
        ``keep_series``), or the exception that refused the scenario at set-up.
    """
    out: list = [None] * len(scenarios)
    groups: dict = {}
    tables = ReferenceCache(2**62, any_trajectory=True)  # tables checked once per (robot, trajectory, dt, steps)
    for i, sc in enumerate(scenarios):
        key = ensemble_key(sc)
        if key is None:
            try:
                out[i] = _single(sc, keep_series)
            except Exception as exc:  # noqa: BLE001
                out[i] = exc
            continue
        try:
            p = prepare(sc, tables)
        except Exception as exc:  # noqa: BLE001 - a refused sample is an entry, never a lost one
            out[i] = exc
            continue
        groups.setdefault(key, []).append((i, p))
    for members in groups.values():
        try:
            results = run_group(
                [p for _, p in members], keep_series=keep_series, threads=threads, chunk=chunk, kernel=kernel
            )
        except COMPILE_ERRORS:  # a user's law or hook that allocates arrays (or does not compile): one run at a time
            p0 = members[0][1]
            if not user_functions(p0.law, p0.potential, *p0.kind.hooks.values()):
                raise  # par4's own kernel: a bug to see, not a slow path to hide
            results = [_single_or_error(p.scenario, keep_series) for _, p in members]
        for (i, _), r in zip(members, results):
            out[i] = r
    return out


def run_together(scenarios: list) -> list:
    """Metrics-only runs of the scenarios that can share an ensemble kernel, on this thread; None for the others.

    ``scenarios`` may hold None or exceptions (items that are not runs); they,
    the scenarios that must run alone (:func:`ensemble_key`), all of them when
    fewer than two could share, and all of them when the ensemble itself
    fails, get None, for the caller to run one by one with its own words.
    The others get :func:`run_ensemble`'s entry (a RunOutput or the exception
    that refused the sample), bit-identical to the run alone.  The one way
    ``par4 batch`` and the studies send a chunk's runs to the ensemble.
    """
    out: list = [None] * len(scenarios)
    group = [j for j, sc in enumerate(scenarios) if isinstance(sc, Scenario) and ensemble_key(sc)]
    if len(group) < 2:
        return out
    try:
        runs = run_ensemble([scenarios[j] for j in group], threads=1)
    except Exception:  # noqa: BLE001 - one by one instead
        return out
    for j, r in zip(group, runs):
        out[j] = r
    return out


def _single(sc: Scenario, keep_series: bool) -> RunOutput:
    r = run_arrays(sc)
    return r if keep_series else RunOutput(None, r.samples, r.status, r.message, r.metrics, r.extras)


def _single_or_error(sc: Scenario, keep_series: bool):
    """:func:`_single`, or the exception that refused the run (an entry, as for a refused sample)."""
    try:
        return _single(sc, keep_series)
    except Exception as exc:  # noqa: BLE001 - a refused sample is an entry, never a lost one
        return exc
