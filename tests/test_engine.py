"""One loop, three ways to run it: compiled against interpreted, series by series; custom controllers."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numba.extending import overload

from par4.control import CONTROLLERS, make_controller
from par4.simulation import simulate
from par4.simulation.engine import kernel_metrics, run_arrays
from par4.simulation.results import compute_metrics
from par4.simulation.scenario import Scenario
from par4.trajectories import TRAJECTORIES, Custom, make_trajectory

ROOT = Path(__file__).resolve().parents[1]
SERIES = ("X", "V", "A", "X_ref", "V_ref", "A_ref", "tau_cmd", "tau", "q", "qd", "lyapunov", "lyapunov_rate")
BUILTINS = ("apd", "anpd", "nanpd", "napd", "ctc")


def assert_same_run(a, b, rtol=1e-10):
    """Agreement to rtol relative to each series' own scale over the whole run.

    For V(t) and V'(t) the scale also includes the run's kinetic-energy scale:
    when tracking is exact to rounding, V itself is rounding noise.
    """
    assert a.status == b.status and len(a.t) == len(b.t)
    np.testing.assert_array_equal(a.t, b.t)
    ke = 0.5 * 5.0 * float(np.max(np.sum(a.V_ref**2, axis=1)))
    for k in SERIES:
        x, y = getattr(a, k), getattr(b, k)
        scale = float(np.max(np.abs(x)))
        if k.startswith("lyapunov"):
            scale = max(scale, ke * (1.0 if k == "lyapunov" else 1e3))
        err = float(np.max(np.abs(x - y))) if x.size else 0.0
        assert err <= rtol * max(scale, 1e-300), f"{k}: {err:.3e} vs scale {scale:.3e}"


def _offset_start(tr):
    X0 = np.asarray(tr.evaluate(0.0)[0])
    return tuple(X0 + np.array([0.003, -0.002, 0.002]))


@pytest.mark.parametrize("ctrl", BUILTINS)
@pytest.mark.parametrize("sat", ["clip", "scale", "none"])
def test_compiled_matches_interpreted(ctrl, sat):
    # an offset start makes every controller saturate under clip/scale; without
    # saturation start on the reference (the stiff nonlinear laws amplify rounding
    # from an offset at 18 kN)
    tr = make_trajectory("sinusoid")
    start = _offset_start(tr) if sat != "none" else None
    sc = Scenario(controller=make_controller(ctrl), trajectory=tr).replace(duration=0.01, saturation=sat, start=start)
    a = simulate(sc, engine="reference")
    assert a.status == "completed"
    assert_same_run(a, simulate(sc, engine="compiled"))


@pytest.mark.parametrize("traj", list(TRAJECTORIES))
def test_compiled_matches_interpreted_trajectories(traj, tmp_path):
    if traj == "file":  # a path read from a file: the circle, sampled every 5 ms
        t = np.arange(0.0, 1.0 + 1e-9, 0.005)
        X, _, _ = make_trajectory("circle").evaluate(t)
        np.savetxt(tmp_path / "p.csv", np.c_[t, X], delimiter=",", header="t,x,y,z", comments="")
        tr = make_trajectory(f"file:{tmp_path / 'p.csv'}")
    else:
        tr = make_trajectory(traj)
    sc = Scenario(controller=make_controller("anpd"), trajectory=tr).replace(duration=0.01, start=_offset_start(tr))
    assert_same_run(simulate(sc, engine="reference"), simulate(sc, engine="compiled"))


@pytest.mark.parametrize("ctrl", ["apd", "nanpd", "ctc"])
@pytest.mark.parametrize("control_dt", [0.0, 2e-4])
def test_compiled_matches_interpreted_control_rates(ctrl, control_dt):
    sc = Scenario(controller=make_controller(ctrl)).replace(duration=0.01, control_dt=control_dt)
    assert_same_run(simulate(sc, engine="reference"), simulate(sc, engine="compiled"))


def test_custom_trajectory_runs_compiled():
    def pos(t):
        t = np.asarray(t)
        return np.stack([0.05 * np.sin(4 * t), 0.03 * np.cos(3 * t) - 0.03, -0.55 + 0 * t], axis=-1)

    def vel(t):
        t = np.asarray(t)
        return np.stack([0.2 * np.cos(4 * t), -0.09 * np.sin(3 * t), 0 * t], axis=-1)

    def acc(t):
        t = np.asarray(t)
        return np.stack([-0.8 * np.sin(4 * t), -0.27 * np.cos(3 * t), 0 * t], axis=-1)

    sc = Scenario(controller=make_controller("apd"), trajectory=Custom(pos, vel, acc)).replace(duration=0.01)
    assert_same_run(simulate(sc, engine="reference"), simulate(sc, engine="compiled"))


@pytest.mark.parametrize("ctrl", ["apd", "anpd"])
def test_kernel_metrics_equal_metrics_of_the_series(ctrl):
    sc = Scenario(controller=make_controller(ctrl)).replace(duration=0.05, start=(-0.147, 0.001, -0.531))
    r = run_arrays(sc)
    res = simulate(sc)
    a = kernel_metrics(r.metrics, r.samples).to_dict()
    b = compute_metrics(res, 90.0).to_dict()
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-300, err_msg=k)


# ---- a user's controller --------------------------------------------------


@pytest.fixture(scope="module")
def sliding():
    sys.path.insert(0, str(ROOT))
    from examples.custom_controller import SlidingGains, SlidingPD

    yield SlidingPD, SlidingGains
    sys.path.remove(str(ROOT))


def _closed_form_sliding(res, gains):
    """The law of the example, recomputed in NumPy from the recorded series (an independent check)."""
    from par4.model import dynamics

    g = {k: np.array(v) for k, v in gains.to_dict().items()}
    F = []
    for k in range(len(res.t)):
        e, ed = res.X_ref[k] - res.X[k], res.V_ref[k] - res.V[k]
        ms = dynamics.model_state(dynamics.Robot(), res.X[k], res.V[k])
        s = np.clip((ed + g["lam"] * e) / g["phi"], -1, 1)
        F.append(g["kp"] * e + g["kd"] * ed + g["ks"] * s + ms.M @ res.A_ref[k] + ms.C @ res.V_ref[k])
    return np.array(F)


def test_custom_controller_runs_compiled_and_agrees_with_interpreted(sliding):
    SlidingPD, SlidingGains = sliding
    sc = Scenario(controller=SlidingPD(SlidingGains(ks=20.0))).replace(duration=0.02, start=(-0.147, 0.001, -0.531))
    a = simulate(sc)
    b = simulate(sc, engine="reference")
    assert a.status == "completed"
    assert_same_run(b, a, rtol=1e-10)
    # the plate force the kernel distributed is the example's law
    from par4.model import kinematics

    F_kernel = np.array([kinematics.jacobian(sc.robot, X).T @ tc for X, tc in zip(a.X, a.tau_cmd)])
    np.testing.assert_allclose(F_kernel, _closed_form_sliding(a, sc.controller.gains), rtol=1e-9, atol=1e-8)


def test_custom_controller_by_import_path_in_toml_cli_compare_and_batch(tmp_path, sliding, monkeypatch):
    from par4.cli import main

    monkeypatch.chdir(ROOT)
    path = "examples.custom_controller:SlidingPD"
    cfg = tmp_path / "s.toml"
    cfg.write_text(
        f'[simulation]\nduration = 0.01\n\n[controllers."{path}"]\nks = 12.0\n\n'
        f'[compare]\ncontrollers = ["apd", "{path}"]\n'
    )
    assert main(["simulate", "--controller", path, "--config", str(cfg), "--json"]) == 0
    assert main(["compare", "--config", str(cfg), "--json"]) == 0
    assert (
        main(
            ["batch", "--config", str(cfg), "--grid", f"controller=apd,{path}", "--workers", "1", "--duration", "0.005"]
        )
        == 0
    )
    from par4.simulation.scenario import load_scenario_file

    loaded = load_scenario_file(cfg)
    assert loaded["gains"][path] == {"ks": 12.0}
    ctrl = make_controller(path, loaded["gains"][path])
    assert ctrl.gains.ks == (12.0,) * 3 and ctrl.to_dict()["name"] == "sliding_pd"


def test_custom_controller_on_the_mujoco_plant(sliding):
    SlidingPD, _ = sliding
    sc = Scenario(controller=SlidingPD()).replace(duration=0.005, plant="mujoco")
    a = simulate(sc)
    b = simulate(sc.replace(plant="model"))
    assert a.status == "completed"
    np.testing.assert_allclose(a.X, b.X, atol=1e-7)


def test_plain_python_law_is_compiled_for_the_user():
    from dataclasses import dataclass, field
    from typing import ClassVar

    from numba.core.dispatcher import Dispatcher

    from par4.control import Controller, LinearGains

    def pd_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
        for i in range(3):
            F[i] = g[0, i] * (Xr[i] - X[i]) + g[1, i] * (Vr[i] - V[i])

    @dataclass(frozen=True)
    class MyPD(Controller):
        gains: LinearGains = field(default_factory=LinearGains)
        name: ClassVar[str] = "my_pd"
        law: ClassVar = pd_law

    assert isinstance(MyPD.laws()[0], Dispatcher)
    sc = Scenario(controller=MyPD()).replace(duration=0.01)
    a, b = simulate(sc), simulate(sc.replace(controller=make_controller("napd")))
    np.testing.assert_array_equal(a.X, b.X)  # the same law as NAPD, bit for bit
    assert np.all(np.isnan(a.lyapunov))  # no potential declared: V(t) is not defined


def helper_not_compiled(x):
    return x


def untyped_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    for i in range(3):
        F[i] = helper_not_compiled(g[0, i]) * (Xr[i] - X[i])


def past_the_gains_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    for i in range(3):
        F[i] = g[5, i] * (Xr[i] - X[i])  # LinearGains has two rows


def dict_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    d = {"kp": 0, "kd": 1}  # a dict needs reference counting: the loop is compiled again with it
    for i in range(3):
        F[i] = g[d["kp"], i] * (Xr[i] - X[i]) + g[d["kd"], i] * (Vr[i] - V[i])


def clip1(x):
    """In Python a stub (None); numba compiles its @overload (a law may differ from Python where numba does)."""


@overload(clip1)
def _clip1_numba(x):
    return lambda x: min(max(x, -1e-3), 1e-3)


def overloaded_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    for i in range(3):
        F[i] = g[0, i] * clip1(Xr[i] - X[i]) + g[1, i] * (Vr[i] - V[i])


def make_user_controller(law_fn, name):
    """A controller class of this module (a user's, to par4) with linear gains around ``law_fn``."""
    from dataclasses import dataclass, field

    from par4.control import Controller, LinearGains

    return dataclass(frozen=True)(
        type(
            name,
            (Controller,),
            {
                "__annotations__": {"gains": LinearGains},
                "gains": field(default_factory=LinearGains),
                "name": name.lower(),
                "law": law_fn,
                "__module__": __name__,
            },
        )
    )


def returning_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    return g[0] * (Xr - X)


def rebinding_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    F = g[0] * (Xr - X)  # noqa: F841 - the mistake under test: F rebound, the caller's F never written


def state_writing_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    X[0] = 0.0
    for i in range(3):
        F[i] = g[0, i] * (Xr[i] - X[i]) + g[1, i] * (Vr[i] - V[i])


def importing_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    import math

    for i in range(3):
        F[i] = g[0, i] * (Xr[i] - X[i]) + 0.0 * math.sin(t)


def late_index_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    k = 5 if t > 0 else 0  # past the gains only after the start, where check_law does not look
    for i in range(3):
        F[i] = g[k, i] * (Xr[i] - X[i])


def test_law_mistakes_numba_or_python_find_later_are_one_line_naming_the_law():

    from par4.errors import ConfigError

    with pytest.raises(ConfigError, match=r"importing_law: numba cannot compile it: Use of unsupported opcode"):
        simulate(Scenario(controller=make_user_controller(importing_law, "Importing")()), duration=0.001)
    from par4.errors import LawError

    with pytest.raises(LawError, match=r"late_index_law raised IndexError during the run: index 5") as info:
        late = Scenario(controller=make_user_controller(late_index_law, "LateIndex")())
        simulate(late, duration=0.001, engine="reference")
    assert isinstance(info.value.__cause__, IndexError)  # the law's own exception, for a debugger


def test_a_law_that_writes_its_inputs_is_refused_and_one_that_writes_no_force_gives_none():

    from par4.errors import ConfigError

    # writing the state would corrupt the compiled run: refused at its start, where the inputs are read-only
    with pytest.raises(ConfigError, match=r"StateWriting: .*state_writing_law writes into one of its inputs"):
        simulate(Scenario(controller=make_user_controller(state_writing_law, "StateWriting")()), duration=0.001)
    # a law that writes nothing into F (it returns its force, or rebinds F) runs with F zeroed before each call:
    # no force, the same on every run, never the memory's last contents
    for law_fn, name in ((returning_law, "Returning"), (rebinding_law, "Rebinding")):
        runs = [simulate(Scenario(controller=make_user_controller(law_fn, name)()), duration=0.002) for _ in range(2)]
        assert all(r.metrics().peak_torque == 0.0 for r in runs), name
        np.testing.assert_array_equal(runs[0].X, runs[1].X)


def test_a_users_law_that_cannot_run_is_refused_with_its_name(tmp_path, monkeypatch, capsys):
    from dataclasses import dataclass
    from typing import ClassVar

    from par4.cli import main
    from par4.control import Controller
    from par4.errors import ConfigError

    def law5(t, X, V, g, F):
        pass

    def star_law(*args):
        pass

    # refused when the class is defined: the wrong arity, and *args (which numba's inliner cannot take)
    for law_fn, words in (
        (law5, r"takes law5\(t, X, V, g, F\); par4 calls law\(t, X, V, Xr, Vr"),
        (star_law, r"takes star_law\(\*args\); numba compiles no \*args"),
    ):
        with pytest.raises(ConfigError, match=rf"Bad.law: {words}"):

            @dataclass(frozen=True)
            class Bad(Controller):
                name: ClassVar[str] = "bad"
                law: ClassVar = law_fn

    # compiled code would read past g without a word; plain Python says IndexError, refused before the run
    with pytest.raises(ConfigError, match=r"PastGains: .*past_the_gains_law failed .*IndexError.*g has 2 rows"):
        simulate(Scenario(controller=make_user_controller(past_the_gains_law, "PastGains")()), duration=0.001)
    # what numba cannot compile: one line that names the law and says how par4 calls it
    with pytest.raises(ConfigError, match=r"untyped_law: numba cannot compile it: .*helper_not_compiled.*@njit"):
        simulate(Scenario(controller=make_user_controller(untyped_law, "Untyped")()), duration=0.001)
    # in an ensemble, each of its samples is an entry with the refusal; the other groups keep their runs
    from par4.simulation.ensemble import run_ensemble

    bad = Scenario(controller=make_user_controller(untyped_law, "Untyped")()).replace(duration=0.001)
    entries = run_ensemble([bad, bad.replace(start=(-0.148, 0.0, -0.53)), Scenario().replace(duration=0.001)])
    assert all(isinstance(e, ConfigError) and "untyped_law" in str(e) for e in entries[:2])
    assert entries[2].status == "completed"
    # a law that Python cannot run but numba can (an @overload) is not refused: only IndexError is
    overloaded = Scenario(controller=make_user_controller(overloaded_law, "Overloaded")())
    assert simulate(overloaded, duration=0.002).status == "completed"
    # a law that needs reference counting runs (the loop compiled again with it), as NAPD's law
    a = simulate(Scenario(controller=make_user_controller(dict_law, "DictPD")()), duration=0.002)
    b = simulate(Scenario(controller=make_controller("napd")), duration=0.002)
    np.testing.assert_array_equal(a.X, b.X)
    # and from the command line: exit 2 and one line, no traceback
    (tmp_path / "mylaws.py").write_text(
        "from dataclasses import dataclass\nfrom typing import ClassVar\nfrom par4.control import Controller\n"
        "def law5(t, X, V, g, F):\n    pass\n"
        "@dataclass(frozen=True)\nclass BadSig(Controller):\n    name: ClassVar[str] = 'badsig'\n"
        "    law: ClassVar = law5\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert main(["simulate", "--controller", "mylaws:BadSig", "--duration", "0.001"]) == 2
    err = capsys.readouterr().err
    assert "BadSig.law: takes law5(t, X, V, g, F)" in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_bad_controller_specs_are_refused():
    from par4.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown; choose one of apd"):
        make_controller("lqr")
    with pytest.raises(ConfigError, match="cannot import module 'no_such_mod'"):
        make_controller("no_such_mod:X")
    with pytest.raises(ConfigError, match="has no attribute 'Nope'"):
        make_controller("par4.control:Nope")
    with pytest.raises(ConfigError, match="is not a par4.control.Controller subclass"):
        make_controller("par4.control:fal")


def test_kernel_cache_is_used_by_a_new_process(tmp_path):
    """A second process loads the kernel; the first, cold, compiles the kernel and the reference check only.

    The functions compiled at the top level are printed (a callee compiled
    for one of them is not): the loop and the reference check, never the
    kinematics' batch functions nor a law the start's conditioning check
    runs as Python (compiling them for that check cost a cold run about 1 s).
    """
    code = (
        "from numba.core import event\n"
        "mods, depth = set(), [0]\n"
        "class Top(event.Listener):\n"
        "    def on_start(self, e): depth[0] += 1\n"
        "    def on_end(self, e):\n"
        "        depth[0] -= 1\n"
        "        f = e.data['dispatcher'].py_func\n"
        "        if depth[0] == 0: mods.add(f.__module__ + ':' + f.__name__.split('__')[0])\n"
        "event.register('numba:compile', Top())\n"
        "from par4.simulation import simulate, Scenario\n"
        "from par4.control import make_controller\n"
        "from par4.simulation import kernels\n"
        "simulate(Scenario(controller=make_controller('napd')), duration=0.001)\n"
        "f = list(kernels._loops.values())[0]\n"
        "print(sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values()), *sorted(mods))\n"
    )
    env = {"NUMBA_CACHE_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"}
    first = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    second = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    hits, misses, *modules = first.stdout.split()
    assert (hits, misses) == ("0", "1"), first.stdout + first.stderr
    assert modules == ["par4.model.terms:first_unreachable", "par4.simulation.loop:loop_body"], modules
    assert second.stdout.split() == ["1", "0"], second.stdout + second.stderr


def test_every_builtin_is_registered_like_a_users():
    from par4.control import Controller

    for name in BUILTINS:
        cls = CONTROLLERS[name]
        assert issubclass(cls, Controller) and cls.key() == name
        law, pot = cls.laws()
        assert law is not None and pot is not None


def test_reference_tables_of_builtin_trajectories_are_reused_and_bounded():
    from par4.errors import UnreachablePoseError
    from par4.simulation.engine import REFERENCE_CACHE, ReferenceCache, prepare

    REFERENCE_CACHE.clear()
    sc = Scenario(controller=make_controller("apd")).replace(duration=0.01)
    first = simulate(sc)
    p = prepare(sc)
    assert REFERENCE_CACHE.get(ReferenceCache.key(sc)) is p.ref  # the checked table, kept
    again = simulate(sc)
    assert np.array_equal(first.X, again.X) and first.full_metrics == again.full_metrics
    # a result's reference rows are views of the kept table, not copies, and read-only: no result can change it
    assert np.shares_memory(again.X_ref, p.ref) and not again.X_ref.flags.writeable
    # another robot, dt or horizon is another table
    assert ReferenceCache.key(sc.replace(dt=5e-5)) != ReferenceCache.key(sc)
    # a user's trajectory object is tabulated afresh every time (its functions may change)
    custom = Custom(
        lambda t: np.stack([np.zeros_like(t), np.zeros_like(t), -0.53 + 0 * t], axis=-1),
        lambda t: np.zeros(np.shape(t) + (3,)),
        lambda t: np.zeros(np.shape(t) + (3,)),
    )
    assert ReferenceCache.key(sc.replace(trajectory=custom)) is None
    # an unreachable reference is refused every time, never kept
    far = sc.replace(trajectory=make_trajectory("sinusoid", {"amplitude": 2.0}))
    for _ in range(2):
        with pytest.raises(UnreachablePoseError):
            simulate(far)
    assert REFERENCE_CACHE.get(ReferenceCache.key(far)) is None
    # least recently used tables go first, beyond the byte budget
    small = ReferenceCache(max_bytes=4000)
    for i in range(6):
        small.put(("k", i), np.zeros(100))  # 800 bytes each: the sixth is over the budget
    assert small.get(("k", 0)) is None and small.get(("k", 1)) is not None and small.get(("k", 5)) is not None
    small.put(("big", 0), np.zeros(1000))  # over a quarter of the budget: not kept
    assert small.get(("big", 0)) is None


@pytest.mark.parametrize("m", [0.0, 5e-324, 1e-3, 0.1, 2.0, 100.0, 3.7e153, 1.4e154, 1e300, 1.7976931348623157e308])
def test_the_squared_speed_limit_stops_where_the_speed_would(m):
    """sqrt(v2) > max_speed exactly when v2 > squared_speed_limit(max_speed), at and around the bound."""
    import math

    from par4.model.terms import squared_speed_limit

    s2 = squared_speed_limit(m)
    assert math.sqrt(s2) <= m < math.sqrt(math.nextafter(s2, math.inf))
    near = [s2, m * m, min(m * m * (1 + 2**-52), 1.7976931348623157e308)]
    for v in list(near):
        x = v
        for _ in range(4):
            x = math.nextafter(x, math.inf)
            near.append(x)
        x = v
        for _ in range(4):
            x = math.nextafter(x, -math.inf)
            near.append(x)
    for v2 in near + [0.0, math.inf]:
        if v2 >= 0:
            assert (math.sqrt(v2) > m) == (v2 > s2), (m, v2)
    assert squared_speed_limit(math.inf) == math.inf


def test_a_speed_stop_reports_the_speed():
    """The stop's value is |X'| where the limit broke (an RK4 stage here), the same on the single run and in lockstep."""
    import re

    from par4.simulation.ensemble import run_ensemble

    sc = Scenario().replace(start=(-0.149, 0.0, -0.53), max_speed=0.05, duration=0.05)
    res = simulate(sc)
    found = re.search(r"plate speed ([0-9.e+-]+) m/s exceeded max_speed = 0.05 m/s at t = ([0-9.e+-]+) s", res.message)
    assert found, res.message
    speed, t = float(found.group(1)), float(found.group(2))
    assert speed > 0.05 and res.t[-1] < t <= res.t[-1] + sc.settings.dt
    assert np.sqrt(np.sum(res.V[-1] ** 2)) <= 0.05  # the last sample kept was within the limit
    ens = run_ensemble([sc] * 4, kernel="lockstep")
    assert all(e.message == res.message and e.samples == len(res.t) for e in ens)


_GLOBAL_LAW = """
from dataclasses import dataclass, field
from typing import ClassVar
from par4.control import Controller, LinearGains

KP = 2e4


def law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    for i in range(3):
        F[i] = KP * (Xr[i] - X[i]) + g[1, i] * (Vr[i] - V[i])


@dataclass(frozen=True)
class GlobalPD(Controller):
    gains: LinearGains = field(default_factory=LinearGains)
    name: ClassVar[str] = "global_pd"
    law: ClassVar = law
"""

_RUN_GLOBAL = """
import sys
import globlaw
if len(sys.argv) > 1:
    globlaw.KP = float(sys.argv[1])
from par4.simulation import Scenario, simulate
for engine in ("compiled", "reference"):
    r = simulate(Scenario(controller=globlaw.GlobalPD()), duration=0.005, start=(-0.148, 0, -0.53), engine=engine)
    print(repr(r.metrics().rmse))
"""


def test_a_cached_kernel_is_not_reused_for_a_law_whose_module_constant_changed(tmp_path):
    # numba compiles a law's module globals in as constants; the kernel's cache key holds their values
    (tmp_path / "globlaw.py").write_text(_GLOBAL_LAW)
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "NUMBA_CACHE_DIR": str(tmp_path / "cache")}

    def run(*argv):
        out = subprocess.run(
            [sys.executable, "-c", _RUN_GLOBAL, *argv], capture_output=True, text=True, env=env, timeout=300
        )
        assert out.returncode == 0, out.stderr
        compiled, reference = out.stdout.split()
        assert compiled == reference  # the compiled kernel computes what the module says now
        return compiled

    assert run("1e3") != run()  # the second process must not load the first one's kernel


_FAULTS = """
import resource
from par4.control import make_controller
from par4.simulation import Scenario
from par4.simulation.budget import keep_freed_memory
from par4.simulation.engine import run_arrays
keep_freed_memory()  # opt-in, as the par4 command does (PAR4_MALLOC_TUNING=0 still refuses)
sc = Scenario(controller=make_controller("apd"))
run_arrays(sc.replace(duration=1e-3))
out = []
for i in range(5):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    run_arrays(sc)
    out.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(*out[2:])
"""


def test_a_run_reuses_the_pages_of_the_last_runs_series():
    """With glibc, a process's later runs fault no output page in again (budget.keep_freed_memory).

    Without the tuning (PAR4_MALLOC_TUNING=0) each 1 s run of the paper's
    scenario faults its 3 MB of series in anew, about 650 pages.
    """
    if not (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith("glibc"):
        pytest.skip("the allocator tuning is glibc's")

    def faults(**env):
        p = subprocess.run(
            [sys.executable, "-c", _FAULTS], capture_output=True, text=True, check=True, env={**os.environ, **env}
        )
        return [int(v) for v in p.stdout.split()]

    tuned, untuned = faults(), faults(PAR4_MALLOC_TUNING="0")
    if min(untuned) < 100:
        pytest.skip(f"this C library keeps the pages without the tuning too ({untuned} faults a run)")
    assert max(tuned) <= 20 and max(tuned) * 4 < min(untuned), (tuned, untuned)


def test_a_run_of_a_registered_user_controller_re_runs_from_its_scenario_toml(tmp_path, sliding, monkeypatch):
    """scenario.toml names a user's registered controller by its import path: a fresh process re-runs it."""
    import subprocess
    import sys

    from par4.cli import main

    monkeypatch.chdir(ROOT)
    out = tmp_path / "run"
    args = ["--controller", "examples.custom_controller:SlidingPD", "--duration", "0.005"]
    assert main(["simulate", *args, "--out", str(out)]) == 0
    text = (out / "scenario.toml").read_text()
    assert 'name = "examples.custom_controller:SlidingPD"' in text
    again = tmp_path / "again"
    code = "import sys; from par4.cli import main; sys.exit(main(sys.argv[1:]))"
    p = subprocess.run(
        [sys.executable, "-c", code, "simulate", "--config", str(out / "scenario.toml"), "--out", str(again)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stderr
    a, b = np.load(out / "timeseries.npz"), np.load(again / "timeseries.npz")
    np.testing.assert_array_equal(a["tau"], b["tau"])
    assert make_controller("apd").import_key() == "apd"


def test_one_controller_file_imported_under_two_module_names_registers_once(monkeypatch):
    """examples.custom_controller and custom_controller (examples/ on the path) are one definition: accepted;
    another class under a taken name is still refused."""
    from dataclasses import dataclass
    from typing import ClassVar

    from par4.control import register
    from par4.errors import ConfigError

    monkeypatch.syspath_prepend(str(ROOT / "examples"))
    monkeypatch.chdir(ROOT)
    a = make_controller("examples.custom_controller:SlidingPD")
    b = make_controller("custom_controller:SlidingPD")
    assert type(a).__module__ != type(b).__module__ and type(a).__qualname__ == type(b).__qualname__

    @dataclass(frozen=True)
    class Other(type(a)):
        name: ClassVar[str] = "sliding_pd"

    with pytest.raises(ConfigError, match="already registered"):
        register(Other)
