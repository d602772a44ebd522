"""The ensemble kernel: each sample equals its single run, whatever the batch, chunking or threads."""

from dataclasses import replace

import numpy as np
import pytest

from par4.control import make_controller
from par4.errors import UnreachablePoseError
from par4.simulation.engine import run_arrays
from par4.simulation.ensemble import ensemble_key, run_ensemble
from par4.simulation.scenario import Scenario

BASE = Scenario().replace(duration=0.02)


def _samples(ctrl="apd"):
    """Samples of one study that differ in robot, gains, start, saturation, hold, distribution and speed limit."""
    sc = Scenario(controller=make_controller(ctrl)).replace(duration=0.02)
    out = [
        sc,
        sc.replace(start=(-0.148, 0.0, -0.53)),
        sc.replace(start=(-0.145, 0.001, -0.531), saturation="scale"),
        replace(sc, robot=replace(sc.robot, m_tp=sc.robot.m_tp * 1.3)),
        replace(sc, controller=make_controller(ctrl, {"kp": 3e4, "kd": 200.0})).replace(saturation="none"),
        sc.replace(control_dt=1e-3, start=(-0.146, 0.0, -0.53)),
        replace(sc, trajectory=replace(sc.trajectory, amplitude=0.12)),
        sc.replace(distribution="preload", preload=0.5) if sc.robot.n > 3 else sc,
    ]
    return out


def _same(a, b):
    assert a.status == b.status and a.samples == b.samples and a.message == b.message
    np.testing.assert_array_equal(a.metrics, b.metrics)


@pytest.mark.parametrize("ctrl", ["apd", "anpd"])
def test_each_sample_equals_its_single_run(ctrl):
    scs = _samples(ctrl)
    # one kernel per distribution (the strategy is compiled into it); the rest varies per sample
    assert len({ensemble_key(s) for s in scs}) == len({s.settings.distribution for s in scs})
    ens = run_ensemble(scs, keep_series=True)
    for sc, r in zip(scs, ens):
        s = run_arrays(sc)
        _same(r, s)
        for k, v in s.arrays.items():
            np.testing.assert_array_equal(r.arrays[k], v, err_msg=k)


def test_bit_identical_for_any_batch_chunking_threads():
    scs = _samples("apd")
    ref = run_ensemble(scs, threads=1, chunk=len(scs))
    for threads, chunk in ((1, 1), (2, 1), (2, 3), (2, None)):
        for r, a in zip(ref, run_ensemble(scs, threads=threads, chunk=chunk)):
            _same(r, a)
    for sub in (scs[:1], scs[2:5]):
        start = scs.index(sub[0])
        for i, r in enumerate(run_ensemble(sub, threads=2, chunk=1)):
            _same(ref[start + i], r)


def test_a_stopping_sample_keeps_its_status_the_others_go_on():
    sc = BASE.replace(controller=make_controller("apd"))
    diverging = replace(sc, controller=make_controller("apd", {"kd": 3e4})).replace(
        control_dt=1e-3, saturation="none", max_speed=20.0)
    slow = sc.replace(max_speed=1e-3, start=(-0.149, 0.0, -0.53))  # stops at once: speed limit
    scs = [sc, diverging, sc.replace(start=(-0.147, 0.0, -0.53)), slow, sc]
    ens = run_ensemble(scs, threads=2, chunk=1)
    assert [r.status for r in ens] == ["completed", "diverged", "completed", "diverged", "completed"]
    assert ens[1].samples < ens[0].samples and "max_speed" in ens[1].message
    for sc_, r in zip(scs, ens):
        _same(r, run_arrays(sc_))


def test_groups_fallbacks_and_refusals():
    sc = BASE.replace(controller=make_controller("apd"))
    scs = [sc, sc.replace(dt=5e-5), sc.replace(start=(0.0, 0.0, -0.2)), sc.replace(engine="reference", duration=5e-4),
           sc]
    assert ensemble_key(scs[0]) != ensemble_key(scs[1]) and ensemble_key(scs[3]) is None
    ens = run_ensemble(scs)
    assert isinstance(ens[2], UnreachablePoseError)
    for i in (0, 1, 3, 4):
        _same(ens[i], run_arrays(scs[i]))
    assert ens[0].arrays is None


def alloc_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    """A user's law that allocates: the loop falls back to numba's reference counting."""
    e = np.zeros(3)
    for i in range(3):
        e[i] = Xr[i] - X[i]
        F[i] = g[0, i] * e[i] + g[1, i] * (Vr[i] - V[i])


def test_a_law_that_allocates_runs_single_and_in_the_ensemble():
    from dataclasses import dataclass, field
    from typing import Any, ClassVar

    from par4.control import Controller, Gains

    @dataclass(frozen=True)
    class AllocGains(Gains):
        kp: Any = 2e4
        kd: Any = 150.0

    @dataclass(frozen=True)
    class AllocPD(Controller):
        gains: AllocGains = field(default_factory=AllocGains)
        name: ClassVar[str] = "alloc_pd_test"
        law: ClassVar = alloc_law

    sc = BASE.replace(controller=AllocPD(), duration=0.005)
    single = run_arrays(sc)
    assert single.status == "completed"
    ens = run_ensemble([sc, sc.replace(start=(-0.148, 0.0, -0.53))])
    _same(ens[0], single)
    assert ens[1].status == "completed"
