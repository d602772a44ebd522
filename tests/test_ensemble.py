"""The ensemble kernel: each sample equals its single run, whatever the batch, chunking or threads."""

from dataclasses import replace
from pathlib import Path

import numba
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


def _same(a, b, rtol=0.0):
    assert a.status == b.status and a.samples == b.samples and a.message == b.message
    if rtol:
        np.testing.assert_allclose(a.metrics, b.metrics, rtol=rtol)
    else:
        np.testing.assert_array_equal(a.metrics, b.metrics)


@pytest.mark.parametrize("ctrl", ["apd", "anpd"])
def test_each_sample_equals_its_single_run(ctrl):
    scs = _samples(ctrl)
    # one kernel call per distribution (the strategy is compiled into it) and hold; the rest varies per sample
    groups = {(s.settings.distribution, s.settings.hold_steps) for s in scs}
    assert len({ensemble_key(s) for s in scs}) == len(groups)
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
        control_dt=1e-3, saturation="none", max_speed=20.0
    )
    slow = sc.replace(max_speed=1e-3, start=(-0.149, 0.0, -0.53))  # stops at once: speed limit
    scs = [sc, diverging, sc.replace(start=(-0.147, 0.0, -0.53)), slow, sc]
    ens = run_ensemble(scs, threads=2, chunk=1)
    assert [r.status for r in ens] == ["completed", "diverged", "completed", "diverged", "completed"]
    assert ens[1].samples < ens[0].samples and "max_speed" in ens[1].message
    for sc_, r in zip(scs, ens):
        _same(r, run_arrays(sc_))


def test_groups_fallbacks_and_refusals():
    sc = BASE.replace(controller=make_controller("apd"))
    scs = [
        sc,
        sc.replace(dt=5e-5),
        sc.replace(start=(0.0, 0.0, -0.2)),
        sc.replace(engine="reference", duration=5e-4),
        sc,
    ]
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

    from par4.errors import PerformanceWarning

    sc = BASE.replace(controller=AllocPD(), duration=0.005)
    with pytest.warns(PerformanceWarning, match=r"controller law .*alloc_law allocates"):  # said, once
        single = run_arrays(sc)
    assert single.status == "completed"
    ens = run_ensemble([sc, sc.replace(start=(-0.148, 0.0, -0.53))])
    _same(ens[0], single)
    assert ens[1].status == "completed"


# ---- the lockstep kernel: samples advanced together, vectorised --------------------------------


#: Lockstep against the single run: bit for bit, or the issue's 1e-12 relative where numba vectorises a
#: law's transcendental functions with SVML (par4.simulation.lockstep's notes; not the case here).
SINGLE_RTOL = 1e-12 if numba.config.USING_SVML else 0.0


def _lockstep_vs_single(scs, **kw):
    ens = run_ensemble(scs, kernel="lockstep", **kw)
    for sc, r in zip(scs, ens):
        assert r.arrays is None
        _same(r, run_arrays(sc), rtol=SINGLE_RTOL)
    return ens


@pytest.mark.parametrize("ctrl", ["apd", "anpd", "nanpd", "napd", "ctc"])
def test_lockstep_equals_the_single_run_bit_for_bit(ctrl):
    scs = [s for s in _samples(ctrl) if s.settings.hold_steps == 1]
    _lockstep_vs_single(scs, threads=2, chunk=3)


def test_lockstep_runs_a_users_controller_and_any_number_of_arms(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    from examples.custom_controller import SlidingPD

    from par4.model.robot import load_robot

    sc = BASE.replace(controller=SlidingPD())
    _lockstep_vs_single([sc, sc.replace(start=(-0.148, 0.0, -0.53))])
    for robot in (load_robot("delta3"), replace(BASE.robot, alpha=tuple(2 * np.pi * i / 5 for i in range(5)))):
        r3 = replace(BASE, robot=robot)
        _lockstep_vs_single([r3, r3.replace(start=(-0.149, 0.001, -0.53)), r3.replace(saturation="scale")], chunk=2)


_VECTORISED = """
import re
from par4.control import make_controller
from par4.simulation.ensemble import run_ensemble
from par4.simulation import kernels
from par4.simulation.lockstep import lane_pinv, lane_stage, lane_terms
from par4.simulation.scenario import Scenario

s = Scenario(controller=make_controller("apd")).replace(duration=1e-3)
run_ensemble([s.replace(start=(-0.15 + 1e-4 * i, 0.0, -0.53)) for i in range(4)], kernel="lockstep")
from par4.compiling import lane_width
reg = "zmm" if lane_width() == 8 else "ymm"
for f in (lane_terms, lane_stage, lane_pinv):
    print(f.__name__, [len(re.findall(r"vdivpd\\s+%" + reg, a)) for a in f.inspect_asm().values()])


def own_body(asm, name):
    # the instructions of the function itself, not of the callees linked into its module
    start = re.search(r"^(_ZN4par4\\S*" + name + r"\\S*):$", asm, re.M)
    return asm[start.end() : asm.index(".Lfunc_end", start.end())]


command = kernels.lockstep_for(s.controller.law).__globals__["lane_command"]  # the one compiled for s
vector = r"v(sub|mul)pd\\s+[^\\n]*%[yz]mm"
print("lane_command", [len(re.findall(vector, own_body(a, "lane_command"))) for a in command.inspect_asm().values()])
"""


def test_the_kernel_runs_the_vectorised_lane_functions(tmp_path):
    """A first lockstep run (cold cache) compiles lane_terms, lane_stage and lane_pinv once each, vectorised.

    They vectorise only under par4.compiling.unrolling (their arm loops
    unrolled), which the kernel enters before its first call for an arm
    count: 256-bit (or, with AVX-512, 512-bit) divisions in each one's assembly (none when compiled
    outside it), and no second compilation for another argument type.  APD's law, called on copies
    of each sample's columns on the stack (lane_command), vectorises too: its errors are vector
    subtractions.
    """
    import ast
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", _VECTORISED], env=env, capture_output=True, text=True, check=True)
    counts = {line.split()[0]: ast.literal_eval(line.split(" ", 1)[1]) for line in out.stdout.splitlines()}
    assert set(counts) == {"lane_terms", "lane_stage", "lane_pinv", "lane_command"}, out.stdout
    for name, per_signature in counts.items():
        assert len(per_signature) == 1 and per_signature[0] > 0, (name, per_signature)


def test_lockstep_continuous_and_held_control():
    for ctrl in ("apd", "anpd"):
        sc = BASE.replace(controller=make_controller(ctrl))
        for cdt in (0.0, 1e-3):
            group = [sc.replace(control_dt=cdt), sc.replace(control_dt=cdt, start=(-0.147, 0.0, -0.53))]
            _lockstep_vs_single(group)


def test_lockstep_stops_each_sample_on_its_own_with_the_single_runs_words():
    sc = BASE.replace(controller=make_controller("apd"), duration=0.05, saturation="none")
    wild = replace(sc, controller=make_controller("apd", {"kp": 3e8, "kd": 10.0})).replace(start=(-0.149, 0.0, -0.53))
    scs = [
        sc,
        wild.replace(max_speed=1e9),  # unstable: leaves the workspace
        wild,  # unstable: too fast first
        sc.replace(max_speed=1e-3, start=(-0.149, 0.0, -0.53)),  # too fast at once
        sc.replace(start=(-0.146, 0.0, -0.53)),
    ]
    ens = _lockstep_vs_single(scs, chunk=8)
    assert [r.status for r in ens] == ["completed", "left_workspace", "diverged", "diverged", "completed"]
    assert ens[1].samples < ens[0].samples and "arm 1 cannot reach" in ens[1].message
    assert ens[3].samples <= 1 and "max_speed" in ens[3].message


def test_lockstep_stops_under_a_held_command_with_any_arm_count():
    """Stops in the middle of a hold (1 kHz and 3.3 kHz control at 10 kHz steps) and under continuous control,
    for 3, 4 and 5 arms and the preload distribution: every sample equals its single run, stops included."""
    from par4.model.robot import load_robot

    five = replace(BASE.robot, alpha=tuple(2 * np.pi * i / 5 for i in range(5)))
    for robot in (BASE.robot, load_robot("delta3"), five):
        sc = replace(BASE, robot=robot).replace(duration=0.03, saturation="none")
        wild = replace(sc, controller=make_controller("apd", {"kp": 3e7, "kd": 10.0}))
        scs = [
            sc.replace(control_dt=1e-3),
            wild.replace(control_dt=1e-3),  # unstable under the hold: stops between controller samples
            wild.replace(control_dt=3e-4, start=(-0.149, 0.0, -0.53)),
            sc.replace(control_dt=0.0, start=(-0.148, 0.0, -0.53)),
            wild.replace(control_dt=0.0),
        ]
        if robot.n == 4:  # preload needs a null space and is compiled for 3 or 4 motors
            scs.append(sc.replace(control_dt=1e-3, distribution="preload", preload=0.5))
        ens = _lockstep_vs_single(scs, chunk=4)
        stopped = [r for r in ens if r.status != "completed"]
        assert stopped and all(r.samples % 10 for r in stopped[:1]), [(r.status, r.samples) for r in ens]


def test_lockstep_bit_identical_for_any_chunking_and_threads():
    base = BASE.replace(controller=make_controller("anpd"))
    scs = [base.replace(start=(-0.15 + 4e-3 * i / 13, 1e-4 * (i % 3), -0.53)) for i in range(14)]
    ref = run_ensemble(scs, kernel="lockstep", threads=1, chunk=14)
    for threads, chunk in ((1, 1), (2, 5), (2, 64), (2, None)):
        for a, b in zip(ref, run_ensemble(scs, kernel="lockstep", threads=threads, chunk=chunk)):
            _same(a, b)
    per_sample = run_ensemble(scs, kernel="per-sample")
    for a, b in zip(ref, per_sample):
        _same(a, b)


def test_lockstep_refuses_what_it_cannot_run():
    with pytest.raises(ValueError, match="lockstep"):
        run_ensemble([BASE], kernel="lockstep", keep_series=True)
    with pytest.raises(ValueError, match="kernel 'fast'"):
        run_ensemble([BASE], kernel="fast")


def _edge_state(robot, angle):
    """The last reachable pose on a horizontal ray from the axis (z = -0.53): an arm there is stretched (singular)."""
    from par4.model.terms import closure, geometry

    geo = geometry(robot)
    d = np.array([np.cos(angle), np.sin(angle)])

    def reachable(s):
        for u in geo[:, :2]:
            _, _, a, K, rho2 = closure(
                *u, robot.R_tp, robot.R_b, robot.l_A, robot.l_B, 0.5 / robot.l_A, s * d[0], s * d[1], -0.53
            )
            if not K * K < rho2:
                return False
        return True

    lo, hi = 0.0, 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if reachable(mid) else (lo, mid)
    return np.array([lo * d[0], lo * d[1], -0.53])


def test_lane_terms_equal_the_single_runs_terms_and_checks_on_any_state():
    """The lockstep model terms and held stages against the single run's, state by state: values, codes, arms."""
    from par4.compiling import unrolling
    from par4.model.terms import checked_model_terms, constants, geometry, held_acceleration
    from par4.simulation.lockstep import lane_stage, lane_terms

    rng = np.random.default_rng(7)
    for robot in (BASE.robot, replace(BASE.robot, alpha=tuple(2 * np.pi * i / 3 for i in range(3)))):
        m = robot.n
        consts = np.append(constants(robot, 2.0), [0.0, 0.0])
        states = [np.r_[rng.uniform(-0.3, 0.3, 2), rng.uniform(-0.7, -0.4), rng.normal(0, 1.0, 3)] for _ in range(40)]
        states += [np.r_[_edge_state(robot, a), 0.0, 0.0, 0.0] for a in np.linspace(0, 2 * np.pi, 7)]  # singular
        states += [np.r_[0.0, 0.0, -0.2, 0.0, 0.0, 0.0], np.r_[np.nan, 0.0, -0.53, 0.0, 0.0, 0.0]]  # unreachable, NaN
        states += [np.r_[-0.15, 0.0, -0.53, 3.0, 0.0, 0.0]]  # too fast
        L = len(states)
        S = np.array(states).T.copy()
        X, V = np.ascontiguousarray(S[:3]), np.ascontiguousarray(S[3:])
        tau = rng.normal(0.0, 20.0, (m, L))
        geo = np.ascontiguousarray(np.repeat(geometry(robot)[:, :, None], L, 2))
        cs = np.empty((12, L))
        cs[:10] = consts[:, None]
        cs[10] = 1.0 / (robot.l_A * robot.l_B)
        cs[11] = 0.5 / robot.l_A
        J, M, C = np.empty((m, 3, L)), np.empty((3, 3, L)), np.empty((3, 3, L))
        code, arm, val = np.zeros(L, dtype=np.int64), np.empty(L), np.empty(L)
        acc, scode, sarm, sval = np.empty((3, L)), np.zeros(L, dtype=np.int64), np.empty(L), np.empty(L)
        with unrolling():  # as the kernel compiles them (vectorised)
            lane_terms(geo, cs, X, V, J, M, C, code, arm, val, (0,) * m, L)
            zero, Xs, Vs = np.zeros((3, L)), np.empty((3, L)), np.empty((3, L))
            lane_stage(geo, cs, X, V, 0.5, zero, zero, Xs, Vs, acc, tau, scode, sarm, sval, (0,) * m, L)
        np.testing.assert_array_equal(scode, code)
        np.testing.assert_array_equal(Xs, X)  # the stage's state: X + h 0 (NaN stays NaN)
        np.testing.assert_array_equal(Vs, V)
        codes, speed_stops = set(), 0
        for b in range(L):
            q, qd, jdv, Jb, Jdb = np.empty((2, m)), np.empty(m), np.empty(m), np.empty((m, 3)), np.empty((m, 3))
            Mb, Cb, jq, info = np.empty((3, 3)), np.empty((3, 3)), np.empty(m), np.zeros(2)
            c = checked_model_terms(
                geometry(robot), consts, X[:, b].copy(), V[:, b].copy(), q, qd, jdv, Jb, Jdb, Mb, Cb, jq, info
            )
            assert code[b] == c, b
            codes.add(c)
            if c == 0:
                np.testing.assert_array_equal(J[:, :, b], Jb)
                np.testing.assert_array_equal(M[:, :, b], Mb)
                np.testing.assert_array_equal(C[:, :, b], Cb)
                ab = np.empty(3)
                held_acceleration(Jb, Mb, jdv, robot.I_tot, tau[:, b].copy(), np.empty(3), ab)
                np.testing.assert_array_equal(acc[:, b], ab)  # a held stage's X'' (eq 14), in one pass
                np.testing.assert_allclose(jdv, Jdb @ V[:, b], rtol=1e-12, atol=1e-12 * np.abs(Jdb @ V[:, b]).max())
            else:  # a speed stop (arm -1) holds the squared speed: stop_lanes reports its square root
                reported = np.sqrt(val[b]) if arm[b] == -1.0 else val[b]
                assert (arm[b], reported) == (info[0], info[1]), b
                reported = np.sqrt(sval[b]) if sarm[b] == -1.0 else sval[b]
                assert (sarm[b], reported) == (info[0], info[1]), b
                speed_stops += arm[b] == -1.0
        assert codes == {0, 1, 2, 3} and speed_stops > 0


def test_the_lockstep_kernel_refuses_an_arm_count_that_is_not_the_robots():
    from par4.control.distribution import DISTRIBUTIONS
    from par4.simulation.engine import prepare
    from par4.simulation.kernels import lockstep_for

    p = prepare(BASE)
    kernel = lockstep_for(p.law, DISTRIBUTIONS["pinv"])
    m = p.geo.shape[0]
    args = (
        p.geo[None],
        p.consts[None],
        p.gains[None],
        np.array([p.sat]),
        1e-4,
        2,
        1,
        p.ref[None],
        np.zeros(1, dtype=np.int64),
        p.X0[None],
        p.V0[None],
        0,
        1,
        np.zeros((1, 13 + 2 * m)),
        np.zeros((1, 6)),
        np.zeros(1, dtype=np.int64),
        np.zeros(1, dtype=np.int64),
    )
    with pytest.raises(ValueError, match="one entry per arm"):
        kernel(*args, (0,) * (m - 1))
    kernel(*args, (0,) * m)  # the right count runs


def test_a_kernel_runs_only_the_hold_it_was_built_for():
    """The model plant's stage terms are bound per kernel (held or continuous): the other hold is refused."""
    from par4.simulation.engine import prepare
    from par4.simulation.ensemble import run_group
    from par4.simulation.kernels import loop_for

    p = prepare(BASE)
    held = loop_for(p.law, p.potential, p.kind, "compiled", p.distribution, False)
    with pytest.raises(ValueError, match="hold = 0: this kernel was built for a held command"):
        held(None, p.geo, p.consts, p.gains, p.sat, 1e-4, 2, 0)
    continuous = loop_for(p.law, p.potential, p.kind, "compiled", p.distribution, True)
    with pytest.raises(ValueError, match="hold = 1: this kernel was built for continuous control"):
        continuous(None, p.geo, p.consts, p.gains, p.sat, 1e-4, 2, 1)
    with pytest.raises(ValueError, match="do not mix"):
        run_group([p, prepare(BASE.replace(control_dt=0.0))], kernel="per-sample")
