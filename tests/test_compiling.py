"""par4.compiling: numba's inliner made faster compiles the same code."""

import contextlib
import functools
import json
import os
import subprocess
import sys

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from par4.compiling import scalar_law

SCRIPT = r"""
import json, sys
import numpy as np
from par4 import compiling
compiling.install()  # opt-in, as the par4 command does (PAR4_NUMBA_FIXES=0 still refuses)
from par4.model.dynamics import mass_matrix, coriolis_matrix
from par4.model.kinematics import joint_jacobians, inverse_kinematics
from par4.model.robot import Robot
r = Robot()
out = {"installed": list(compiling.installed())}
rng = np.random.default_rng(3)
vals = []
for _ in range(20):
    X = np.r_[rng.uniform(-0.2, 0.2, 2), rng.uniform(-0.6, -0.45)]
    V = rng.normal(0, 1, 3)
    for a in (inverse_kinematics(r, X), *joint_jacobians(r, X), mass_matrix(r, X), coriolis_matrix(r, X, V)):
        vals.extend(np.asarray(a, dtype=float).ravel().tolist())
out["values"] = [v.hex() for v in vals]
print(json.dumps(out))
"""


def _run(tmp_path, fixes: str) -> dict:
    env = {**os.environ, "PAR4_NUMBA_FIXES": fixes, "NUMBA_CACHE_DIR": str(tmp_path / f"cache{fixes}")}
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_the_fixed_inliner_compiles_the_same_numbers_as_numbas_own(tmp_path):
    fixed, plain = _run(tmp_path, "1"), _run(tmp_path, "0")
    assert plain["installed"] == []
    if numba.__version__.startswith("0.68."):
        # the numba whose source par4 knows
        assert fixed["installed"] == [
            "one_copy",
            "no_second_copy",
            "ir_cache",
            "flag_values",
            "bit_set_liveness",
            "direct_list_vars",
            "light_blas_check",
            "optimise_once",
            "fewer_collections",
        ]
    assert fixed["values"] == plain["values"]  # bit for bit, cold compilations in fresh processes


def test_the_second_copy_is_dropped_only_where_numbas_callers_discard_it(monkeypatch):
    from par4 import compiling

    if not numba.__version__.startswith("0.68."):
        pytest.skip("the check reads numba 0.68's source")
    assert compiling._copy_is_discarded()
    # a caller that keeps the copy (a pattern par4 does not know) turns the fix off
    monkeypatch.setitem(compiling._INLINER_CALLERS, "numba.core.typed_passes", "kept = inline_worker.inline_ir(")
    assert not compiling._copy_is_discarded()


def test_flags_compare_as_their_full_values():
    """The faster __eq__ of numba's flags agrees with comparing every option's value (numba's own test)."""
    from numba.core.compiler import Flags

    from par4 import compiling

    if "flag_values" not in compiling.install():
        pytest.skip("numba's flags have a source par4 does not know")
    names = sorted(Flags.options)
    bools = [k for k in names if isinstance(Flags.options[k].default, bool)]
    rng = np.random.default_rng(0)
    for _ in range(300):
        a, b = Flags(), Flags()
        for f in (a, b):
            for k in rng.choice(bools, size=int(rng.integers(0, 6)), replace=False):
                default = Flags.options[k].default
                setattr(f, k, (not default) if rng.random() < 0.5 else default)  # the default stored, or not
        full = {k: getattr(a, k) for k in names} == {k: getattr(b, k) for k in names}
        assert (a == b) is full
        assert (a != b) is not full
        if full:
            assert hash(a) == hash(b)


@functools.cache
def _numbas_live_map():
    """numba's own compute_live_map, from a fresh copy of its module (par4 replaces the one numba uses)."""
    import importlib.util

    from par4 import compiling

    if "bit_set_liveness" not in compiling.install():
        pytest.skip("numba's compute_live_map has a source par4 does not know")
    spec = importlib.util.find_spec("numba.core.analysis")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.compute_live_map is not compiling._live_map
    return mod.compute_live_map


@st.composite
def _cfgs(draw):
    """A random control-flow graph (back edges, self loops, unreachable blocks) with random uses and defines."""
    n = draw(st.integers(1, 12))
    nodes = sorted(draw(st.sets(st.integers(0, 200), min_size=n, max_size=n)))
    names = [f"v{i}" for i in range(draw(st.integers(1, 30)))]
    edges = draw(st.lists(st.tuples(st.sampled_from(nodes), st.sampled_from(nodes)), max_size=3 * n))
    use = {k: set(draw(st.lists(st.sampled_from(names), max_size=8))) for k in nodes}
    define = {k: set(draw(st.lists(st.sampled_from(names), max_size=8))) for k in nodes}
    return nodes, edges, use, define


@settings(max_examples=300, deadline=None)
@given(_cfgs())
def test_bit_set_liveness_is_numbas_liveness(graph):
    """The variables live at each block's entry, on bits, are numba's sets, key for key and in the same order."""
    from numba.core.controlflow import CFGraph

    from par4 import compiling

    nodes, edges, use, define = graph
    cfg = CFGraph()
    for k in nodes:
        cfg.add_node(k)
    for a, b in edges:
        cfg.add_edge(a, b)
    cfg.set_entry_point(nodes[0])
    cfg.process()
    blocks = {k: None for k in nodes}  # numba's function reads only the blocks' keys
    expected = _numbas_live_map()(cfg, blocks, use, define)
    got = compiling._live_map(cfg, blocks, use, define)
    assert got == expected and list(got) == list(expected)


def test_bit_set_liveness_on_a_kernels_ir():
    """On the IR of a real function (loops, branches, inlined callees): the same live sets as numba's."""
    from numba.core import analysis
    from numba.core.compiler import run_frontend

    from par4 import compiling

    numbas = _numbas_live_map()
    assert analysis.compute_live_map is compiling._live_map  # what numba's passes now call

    def f(a, n):
        s = 0.0
        for i in range(n):
            x = a[i]
            if x > 0:
                for j in range(i):
                    s += x * j
            else:
                while s > 1.0:
                    s *= 0.5
        return s

    ir = run_frontend(f)
    cfg = analysis.compute_cfg_from_blocks(ir.blocks)
    ud = analysis.compute_use_defs(ir.blocks)
    expected = numbas(cfg, ir.blocks, ud.usemap, ud.defmap)
    assert compiling._live_map(cfg, ir.blocks, ud.usemap, ud.defmap) == expected
    assert sum(map(len, expected.values())) > 10


@contextlib.contextmanager
def _numbas_list_vars():
    """numba's own Inst._rec_list_vars in place inside the block."""
    from numba.core import ir

    from par4 import compiling

    if "direct_list_vars" not in compiling.install():
        pytest.skip("numba's Inst._rec_list_vars has a source par4 does not know")
    fixed = ir.Inst._rec_list_vars
    ir.Inst._rec_list_vars = compiling._numbas_own["Inst._rec_list_vars"]
    try:
        yield
    finally:
        ir.Inst._rec_list_vars = fixed


def test_direct_list_vars_lists_numbas_variables_on_a_kernels_ir():
    """Every statement of the single-run loop's IR lists the same variables, in the same order, as with numba's."""
    from numba.core.compiler import run_frontend

    from par4.simulation import loop

    ir = run_frontend(loop.loop_body)
    stmts = [st for b in ir.blocks.values() for st in b.body]
    got = [[id(v) for v in st.list_vars()] for st in stmts]
    with _numbas_list_vars():
        expected = [[id(v) for v in st.list_vars()] for st in stmts]
    assert got == expected and len(stmts) > 200 and sum(map(len, got)) > 500


def _values(draw, depth=0):
    from numba.core import ir

    loc = ir.Loc("f.py", 1)
    scope = ir.Scope(None, loc)
    leaf = st.one_of(
        st.builds(lambda n: ir.Var(scope, f"v{n}", loc), st.integers(0, 9)),
        st.builds(lambda x: ir.Const(x, loc), st.integers()),
        st.just(loc),
        st.integers(),
        st.text(max_size=3),
        st.none(),
        st.just(len),
        st.just(ir.UNDEFINED),
    )
    if depth >= 3:
        return draw(leaf)
    kids = st.lists(st.deferred(lambda: st.composite(lambda d: _values(d, depth + 1))()), max_size=4)
    kind = draw(st.integers(0, 4))
    if kind == 0:
        return draw(leaf)
    items = draw(kids)
    if kind == 1:
        return items
    if kind == 2:
        return tuple(items)
    if kind == 3:
        return {f"k{i}": v for i, v in enumerate(items)}
    return ir.Expr.build_tuple(items=items, loc=loc)  # an instruction holding the values


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_direct_list_vars_walks_nested_values_as_numba_does(data):
    from numba.core import ir

    val = data.draw(st.composite(_values)())
    loc = ir.Loc("f.py", 1)
    stmt = ir.Assign(value=ir.Const(0, loc), target=ir.Var(ir.Scope(None, loc), "t", loc), loc=loc)
    got = [id(v) for v in stmt._rec_list_vars(val)]
    with _numbas_list_vars():
        expected = [id(v) for v in stmt._rec_list_vars(val)]
    assert got == expected


BLAS_SCRIPT = r"""
import json, sys
import numpy as np
from numba import njit
from par4 import compiling
compiling.install()
import importlib.util
importlib.util.find_spec("numba.np.linalg")  # a search that imports nothing leaves the fix waiting
pending = "light_blas_check" in compiling.installed()
f = njit(lambda x: x + 1.0)
f(1.0)  # numba loads its registries: arraymath's check of BLAS runs
out = {"installed": list(compiling.installed()), "scipy_linalg_after_compile": "scipy.linalg" in sys.modules}
out["pending"] = pending
import numba.np.arraymath as am
out["have_blas"] = am._HAVE_BLAS
dot = njit(lambda a, b: np.dot(a, b))
a = np.arange(6.0).reshape(2, 3)
out["dot_ok"] = bool(np.array_equal(dot(a, a.T), a @ a.T))  # numba's linear algebra: its own check, scipy imported
out["scipy_linalg_after_dot"] = "scipy.linalg" in sys.modules
print(json.dumps(out))
"""


def test_numbas_blas_check_at_load_does_not_import_scipy_linalg(tmp_path):
    """numba loads its registries without scipy.linalg; np.dot still compiles (and then imports it) and agrees."""
    out = {}
    for fixes in ("1", "0"):
        env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / fixes), "PAR4_NUMBA_FIXES": fixes}
        res = subprocess.run([sys.executable, "-c", BLAS_SCRIPT], capture_output=True, text=True, env=env, check=True)
        out[fixes] = json.loads(res.stdout.strip().splitlines()[-1])
    fixed, numbas = out["1"], out["0"]
    if "light_blas_check" not in fixed["installed"]:
        pytest.skip("numba's BLAS check has a source par4 does not know")
    assert fixed["pending"] and fixed["scipy_linalg_after_compile"] is False
    assert numbas["scipy_linalg_after_compile"] is True  # numba's own check imports it
    assert fixed["have_blas"] == numbas["have_blas"]  # and finds what par4's finds
    assert fixed["dot_ok"] and fixed["scipy_linalg_after_dot"] and numbas["dot_ok"]


def test_the_blas_module_is_looked_for_where_scipy_is(tmp_path, monkeypatch):
    import importlib.machinery
    import importlib.util

    from par4 import compiling

    assert compiling._blas_module_present()  # the scipy installed here has it
    fake = tmp_path / "scipy"
    (fake / "linalg").mkdir(parents=True)
    spec = importlib.machinery.ModuleSpec("scipy", None, is_package=True)
    spec.submodule_search_locations = [str(fake)]
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: spec if name == "scipy" else None)
    assert not compiling._blas_module_present()
    (fake / "linalg" / f"cython_blas{importlib.machinery.EXTENSION_SUFFIXES[0]}").write_bytes(b"")
    assert compiling._blas_module_present()


ONCE_SCRIPT = r"""
import json, os, sys
from par4 import compiling
compiling.install()
if sys.argv[1] == "off":
    compiling.optimise_once = lambda qualname: None  # before the kernels module binds it
from par4.control import make_controller
from par4.simulation.engine import run_arrays
from par4.simulation.scenario import Scenario, Settings
sc = Scenario(controller=make_controller("anpd"), settings=Settings(duration=0.05))
r = run_arrays(sc)
vals = [float(v).hex() for a in r.arrays.values() for v in a.ravel()] + [float(v).hex() for v in r.metrics]
print(json.dumps({"once": sorted(compiling._OPTIMISED_ONCE), "values": vals}))
"""


def test_a_kernel_optimised_once_computes_the_same_numbers(tmp_path):
    """The single-run kernel without LLVM's function passes (optimise_once) gives the series bit for bit."""
    from par4 import compiling

    if "optimise_once" not in compiling.install():
        pytest.skip("numba's codegen has a source par4 does not know")
    out = {}
    for how in ("on", "off"):
        env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / how)}
        res = subprocess.run(
            [sys.executable, "-c", ONCE_SCRIPT, how], capture_output=True, text=True, env=env, check=True
        )
        out[how] = json.loads(res.stdout.strip().splitlines()[-1])
    assert [n.split("__")[0] for n in out["on"]["once"]] == ["loop_body"] and out["off"]["once"] == []
    assert out["on"]["values"] == out["off"]["values"]


def test_install_is_idempotent():
    from par4 import compiling

    first = compiling.install()
    assert compiling.install() == first == compiling.installed()


@pytest.mark.parametrize("sites", [1, 3])
def test_a_function_inlined_at_several_sites_stays_correct(sites):
    from numba import njit

    @njit(inline="always")
    def leaf(x):
        s = 0.0
        for i in range(3):
            s += x * i if x > 0 else -x
        return s

    if sites == 1:

        @njit
        def caller(x):
            return leaf(x)

        expect = caller.py_func(2.5)
    else:

        @njit
        def caller(x):
            return leaf(x) + 2.0 * leaf(x - 5.0) - leaf(x + 1.0)

        expect = caller.py_func(2.5)
    assert caller(2.5) == expect


@scalar_law
def _users_gain(e, ed, kp, kd):
    return kp * e + kd * ed


def _users_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    for i in range(3):
        F[i] = _users_gain(Xr[i] - X[i], Vr[i] - V[i], g[0, i], g[1, i])


def _helper_pd():
    from dataclasses import dataclass, field
    from typing import ClassVar

    from par4.control import Controller, LinearGains

    @dataclass(frozen=True)
    class HelperPD(Controller):
        gains: LinearGains = field(default_factory=LinearGains)
        name: ClassVar[str] = "helper_pd"
        law: ClassVar = _users_law

    return HelperPD()


TWINS = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import test_compiling as t
from par4 import compiling
compiling.install()
from par4.control import laws, make_controller
from par4.model import terms
from par4.simulation import kernels, simulate
from par4.simulation.scenario import Scenario
for c in (make_controller("apd"), t._helper_pd()):
    simulate(Scenario(controller=c), duration=3e-4)
print(json.dumps({f.py_func.__name__: len(kernels._called(f).signatures)
                  for f in (terms.closure, terms.arm_row, terms.gram_solve, laws.fal_sloped, t._users_gain)}))
"""


def test_the_single_run_kernel_calls_each_scalar_law_compiled_once(tmp_path):
    """Compiled cold, two kernels call one compilation of each of par4's scalar laws they use.

    The compiled loop calls twins of the scalar laws, each compiled on its
    own, shared by every controller's kernel; numbers are the same either way
    (every kernel is held bit for bit to the interpreted engine elsewhere).
    """
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    here = os.path.dirname(os.path.abspath(__file__))
    out = subprocess.run([sys.executable, "-c", TWINS, here], env=env, capture_output=True, text=True, check=True)
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    # APD's law calls no fal: its twin is never compiled; a user's module keeps its live globals (no twins)
    assert counts == {"closure": 1, "arm_row": 1, "gram_solve": 1, "fal_sloped": 0, "_users_gain": 0}, counts


def test_the_twins_of_a_module_name_each_other():
    """An inlined function that calls scalar laws is an inlined copy naming their twins; others are themselves."""
    from numba.core.dispatcher import Dispatcher

    from par4.compiling import is_scalar_law
    from par4.model import terms
    from par4.simulation import kernels, lockstep

    closure = kernels._called(terms.closure)
    assert is_scalar_law(terms.closure) and closure is not terms.closure and not is_scalar_law(closure)
    assert closure.targetoptions.get("inline") != "always"  # compiled on its own, called
    model_terms = kernels._called(terms.model_terms)
    assert model_terms.targetoptions["inline"] == "always" and not is_scalar_law(terms.model_terms)
    g = model_terms.py_func.__globals__
    assert g["closure"] is closure and g["arm_terms"] is kernels._called(terms.arm_terms)
    assert kernels._called(terms.arm_terms).py_func.__globals__["arm_row"] is kernels._called(terms.arm_row)
    assert kernels._called(terms.first_unreachable) is terms.first_unreachable  # not inlined: itself
    # the lockstep kernel's lane functions keep the originals
    assert lockstep.closure is terms.closure and isinstance(lockstep.lane_stage, Dispatcher)


def test_a_users_scalar_law_gives_the_same_numbers():
    from par4.control import make_controller
    from par4.simulation import simulate
    from par4.simulation.scenario import Scenario

    sc = Scenario(controller=_helper_pd()).replace(duration=0.01)
    a = simulate(sc)
    np.testing.assert_array_equal(a.X, simulate(sc.replace(controller=make_controller("napd"))).X)  # NAPD's law
    np.testing.assert_array_equal(a.X, simulate(sc, engine="reference").X)


def test_the_flags_fix_keeps_numbas_values_hash_and_equality():
    """Flags hashed and compared as numba does: the same dict of values, the same hash, the same equality."""
    from numba.core.compiler import Flags

    import par4.model.terms  # noqa: F401 - installs the fixes

    a, b, c = Flags(), Flags(), Flags()
    b.nrt = True
    b.error_model = "numpy"
    c.nrt = True
    c.error_model = "numpy"
    for f in (a, b, c):
        through_properties = {k: getattr(f, k) for k in f.options}  # numba's own values()
        assert f.values() == through_properties
        assert hash(f) == hash(tuple(sorted(through_properties)))
    assert b == c and a != b and len({a, b, c}) == 2
    c.inline = "always"
    assert b != c
    d = Flags()
    d.nrt = False  # stored, equal to the default: equal to a flags that stores nothing, as in numba
    assert d == a and d.values() == a.values()


def _late_law(t, X, V, Xr, Vr, Ar, M, C, g, F):
    for i in range(3):
        F[i] = _LATE_SCALE * _users_gain(Xr[i] - X[i], Vr[i] - V[i], g[0, i], g[1, i])  # noqa: F821 - set by the test


def test_a_law_compiled_later_reads_its_modules_globals_as_they_are_then():
    """A user's module may define names after a first compilation; a law compiled later sees them (no snapshot)."""
    from dataclasses import dataclass, field
    from typing import ClassVar

    from par4.control import Controller, LinearGains
    from par4.simulation import simulate
    from par4.simulation.scenario import Scenario

    simulate(Scenario(controller=_helper_pd()), duration=2e-3)  # the module's first kernel

    @dataclass(frozen=True)
    class LatePD(Controller):
        gains: LinearGains = field(default_factory=LinearGains)
        name: ClassVar[str] = "late_pd"
        law: ClassVar = _late_law

    globals()["_LATE_SCALE"] = 0.5  # defined after the first compilation
    try:
        sc = Scenario(controller=LatePD()).replace(duration=0.01)
        np.testing.assert_array_equal(simulate(sc).X, simulate(sc, engine="reference").X)
    finally:
        del globals()["_LATE_SCALE"]


def test_lane_width_follows_the_targets_avx512(monkeypatch):
    """512-bit lanes exactly where numba's target features include AVX-512 (else LLVM's own choice, 0)."""
    from numba.core import config

    from par4.compiling import lane_width

    monkeypatch.setattr(config, "CPU_FEATURES", "+avx2,+avx512f,+fma", raising=False)
    assert lane_width() == 8
    monkeypatch.setattr(config, "CPU_FEATURES", "+avx2,-avx512f,+fma", raising=False)
    assert lane_width() == 0


def test_local_arrays_hold_what_a_compiled_loop_writes_into_them():
    """local_vector and local_matrix: C-contiguous float64 arrays of a literal shape on the stack.

    Reused by each iteration of a loop (a law inlined into it reads and writes
    them), they hold what was written, and an array-valued law sees them as
    ordinary arrays (shape, strides, a row of a matrix, np.sum).
    """
    from numba import njit

    from par4.compiling import local_matrix, local_vector

    @njit(_nrt=False)
    def fill(A, out):
        v, m = local_vector(3), local_matrix(2, 3)
        for b in range(A.shape[1]):
            for r in range(3):
                v[r] = A[r, b]
                m[0, r], m[1, r] = 2.0 * A[r, b], -A[r, b]
            out[0, b] = v[0] * m[0, 1] + m[1, 2]  # elements of each
            out[1, b] = m.shape[0] * 10 + m.shape[1] + v.shape[0] * 100
            out[2, b] = m.strides[0] + m.strides[1] / 100.0 + v.strides[0] / 10000.0
            out[3, b] = m[1].sum()

    rng = np.random.default_rng(5)
    A = rng.normal(size=(3, 17))
    out = np.empty((4, 17))
    fill(A, out)
    np.testing.assert_array_equal(out[0], A[0] * 2.0 * A[1] - A[2])
    np.testing.assert_array_equal(out[1], 323.0)
    np.testing.assert_array_equal(out[2], 24.0 + 0.08 + 0.0008)
    np.testing.assert_allclose(out[3], -A.sum(axis=0), rtol=1e-15)


def test_a_local_array_needs_a_literal_positive_bounded_size():
    from numba import njit
    from numba.core.errors import TypingError

    from par4.compiling import local_vector

    @njit
    def sized(n):
        return local_vector(n)[0]

    @njit
    def empty():
        return local_vector(0).shape[0]

    @njit
    def huge():  # more than LOCAL_ARRAY_MAX elements: refused rather than a stack overflow
        return local_vector(5000).shape[0]

    for f, args in ((sized, (3,)), (empty, ()), (huge, ())):
        with pytest.raises(TypingError):
            f(*args)


def test_the_collector_runs_less_during_a_compilation_and_as_before_after_it():
    """While numba compiles the young generation's threshold is COMPILE_GC_THRESHOLD; afterwards the process's own."""
    import gc

    from numba import njit
    from numba.core import event

    from par4 import compiling

    assert "fewer_collections" in compiling.install()
    seen = []

    class Watch(event.Listener):  # registered after par4's: sees the threshold par4 set at the start
        def on_start(self, ev):
            seen.append(gc.get_threshold()[0])

        def on_end(self, ev):
            pass

    watch = Watch()
    event.register("numba:compile", watch)
    before = gc.get_threshold()
    try:
        gc.set_threshold(1234, *before[1:])

        @njit
        def f(x):
            return x + 1

        assert f(1) == 2
        assert seen and seen[0] == compiling.COMPILE_GC_THRESHOLD, seen
        assert gc.get_threshold()[0] == 1234  # the process's own, put back
    finally:
        event.unregister("numba:compile", watch)
        gc.set_threshold(*before)


def test_fewer_collections_nests_and_restores_on_error():
    import gc

    from par4.compiling import COMPILE_GC_THRESHOLD, fewer_collections

    before = gc.get_threshold()
    try:
        gc.set_threshold(900, *before[1:])
        with pytest.raises(KeyError):
            with fewer_collections():
                assert gc.get_threshold()[0] == COMPILE_GC_THRESHOLD
                with fewer_collections():
                    pass
                assert gc.get_threshold()[0] == COMPILE_GC_THRESHOLD  # the inner block leaves it to the outer
                raise KeyError("stop")
        assert gc.get_threshold() == (900, *before[1:])
    finally:
        gc.set_threshold(*before)
