"""Specialising the one loop for a controller and a plant: compiled, or run by the interpreter.

The loop's functions (:data:`par4.simulation.loop.LOOP_FUNCTIONS`) and the
plant's hooks call the controller's law and the plant through global names.
:func:`loop_for` makes copies of those functions whose globals bind the
names, under a name that carries a fingerprint of the law's and the plant's
source files, and compiles them with ``numba.njit(cache=True)``.  The
fingerprint is why numba's on-disk cache works for any controller, a user's
included: a changed law gets a new kernel, an unchanged one loads in
milliseconds.

Three ways to run the same source (``mode``):

* ``"compiled"``: loop, laws and plant in one numba kernel (plants whose hooks compile);
* ``"hybrid"``: the loop under the interpreter, every law and helper compiled
  (the MuJoCo plant, whose hooks call MuJoCo's Python API);
* ``"interpreted"``: everything, laws included, run by the Python interpreter
  (``engine = "reference"``): it checks that the compiled code computes what
  its Python source says, and lets a debugger step through a law.
"""

from __future__ import annotations

import hashlib
import inspect
import types
from dataclasses import fields
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from numba.core.dispatcher import Dispatcher
from numba.core.errors import NumbaError, UnsupportedBytecodeError

from par4.compiling import is_scalar_law, optimise_once, target_option, unrolling
from par4.control.distribution import DISTRIBUTIONS
from par4.errors import ConfigError, LawError, PerformanceWarning
from par4.model import terms as _terms_module
from par4.simulation import lockstep as _lockstep_module
from par4.simulation import loop as _loop_module

__all__ = [
    "loop_for",
    "COMPILE_ERRORS",
    "ensemble_for",
    "lockstep_for",
    "interpreted",
    "check_law",
    "user_functions",
    "MODES",
    "joint_reference_table",
    "law_globals",
]

#: How the loop can run.
MODES = ("compiled", "hybrid", "interpreted")

_PAR4 = Path(__file__).resolve().parents[1]


def _sources_digest() -> str:
    h = hashlib.sha1()
    for sub in ("model", "control", "plants", "simulation"):
        for f in sorted((_PAR4 / sub).glob("*.py")):
            h.update(f.read_bytes())
    return h.hexdigest()


_PAR4_DIGEST = _sources_digest()

_interp_cache: dict[int, object] = {}
_building: set[int] = set()  # the dispatchers whose interpreted copies are being built
_placeholders: list[tuple[dict, str, int]] = []  # (globals, name, key): entries that got a placeholder


def interpreted(obj):
    """The Python-interpreted version of a numba function, its callees interpreted too.

    Module-level globals that are numba functions, or par4 modules holding
    them, are replaced recursively; anything else is kept.  A function met
    again while its own copy is being built (a module's functions refer to
    each other) gets a placeholder, which is replaced by the finished copy
    once the outermost call is done, so that nothing compiled is left in
    the copies.
    """
    if isinstance(obj, Dispatcher):
        key = id(obj)
        if key not in _interp_cache:
            outermost = not _building
            py = obj.py_func
            _interp_cache[key] = py  # break cycles while the copy is built
            _building.add(key)
            try:
                _interp_cache[key] = _with_globals(py, _interpreted_globals(py.__globals__), py.__name__)
            except BaseException:
                del _interp_cache[key]
                raise
            finally:
                _building.discard(key)
                if outermost:
                    for g, name, k in _placeholders:
                        if k in _interp_cache:
                            g[name] = _interp_cache[k]
                    _placeholders.clear()
        return _interp_cache[key]
    if isinstance(obj, types.FunctionType):
        return _with_globals(obj, _interpreted_globals(obj.__globals__), obj.__name__)
    return obj


@cache
def _module_proxy(modname: str):
    import importlib

    mod = importlib.import_module(modname)
    proxy = types.ModuleType(modname + "[interpreted]")
    for k, v in vars(mod).items():
        setattr(proxy, k, v)
    for k, v in vars(mod).items():
        if isinstance(v, Dispatcher):
            setattr(proxy, k, interpreted(v))
            if id(v) in _building:
                _placeholders.append((vars(proxy), k, id(v)))
    return proxy


def _interpreted_globals(g: dict) -> dict:
    out = {}
    for k, v in g.items():
        if isinstance(v, Dispatcher):
            out[k] = interpreted(v)
            if id(v) in _building:
                _placeholders.append((out, k, id(v)))
        elif isinstance(v, types.ModuleType) and v.__name__.startswith("par4."):
            out[k] = _module_proxy(v.__name__)
        else:
            out[k] = v
    return out


def _with_globals(f, g: dict, name: str):
    code = f.__code__.replace(co_name=name, co_qualname=name)
    new = types.FunctionType(code, g, name, f.__defaults__, f.__closure__)
    new.__module__ = f.__module__
    new.__qualname__ = name
    new.__doc__ = f.__doc__
    return new


def _fingerprint(*funcs) -> str:
    h = hashlib.sha1(_PAR4_DIGEST.encode())
    for f in funcs:
        py = getattr(f, "py_func", f)
        h.update(f"{py.__module__}:{py.__qualname__}".encode())
        try:
            h.update(Path(inspect.getfile(py)).read_bytes())
        except (OSError, TypeError):
            h.update(py.__code__.co_code)
        if not _is_par4(getattr(py, "__globals__", {})):
            _hash_user_globals(py, h, set())
    return h.hexdigest()[:12]


#: Values numba compiles into a kernel as constants when a law names them as globals.
_CONSTANT_TYPES = (bool, int, float, complex, str, bytes, type(None))


def _is_constant(v) -> bool:
    """A value numba compiles in as a constant: a number, a string, a NumPy scalar, or a (nested) tuple of them."""
    if isinstance(v, (*_CONSTANT_TYPES, np.generic)):
        return True
    return isinstance(v, tuple) and all(_is_constant(e) for e in v)


def _hash_user_globals(py, h, seen: set) -> None:
    """Fold into ``h`` what a user's function reads from its module: numba freezes it into the compiled code.

    The values of the globals it names (numbers, strings, tuples of them,
    arrays: numba compiles them in as constants) and, for each function it
    calls from a module outside par4, that function's source file and, in
    turn, what it reads.  So a kernel cached on disk is not loaded for a law
    whose module constant or helper module changed since it was compiled.
    """
    if id(py) in seen:
        return
    seen.add(id(py))
    g = getattr(py, "__globals__", {})
    codes, names = [py.__code__], []
    while codes:  # the function's code and the code objects nested in it (comprehensions, inner functions)
        c = codes.pop()
        names.extend(c.co_names)
        codes.extend(k for k in c.co_consts if isinstance(k, types.CodeType))
    for name in sorted(set(names)):
        if name not in g:
            continue
        v = g[name]
        if _is_constant(v):
            h.update(f"{name}={type(v).__name__}:{v!r};".encode())
        elif isinstance(v, np.ndarray):
            h.update(f"{name}:{v.dtype}{v.shape};".encode() + np.ascontiguousarray(v).tobytes())
        else:
            f = getattr(v, "py_func", v)
            if isinstance(f, types.FunctionType) and not _is_par4(f.__globals__):
                try:
                    h.update(Path(inspect.getfile(f)).read_bytes())
                except (OSError, TypeError):
                    h.update(f.__code__.co_code)
                _hash_user_globals(f, h, seen)


_loops: dict[tuple, object] = {}


def _inlined(f, tag: str, called: bool = False):
    """A copy of a law or potential compiled to be inlined into the kernel (its own globals kept).

    With ``called``, the scalar laws a law of par4 calls are their compiled twins (:func:`_called`);
    a user's law keeps its module's globals (read when it compiles; :func:`_fingerprint` hashes them).
    """
    py = getattr(f, "py_func", f)
    g = _rebound(py.__globals__) if called and _is_par4(py.__globals__) else py.__globals__
    return njit(cache=True, error_model="numpy", inline="always")(_with_globals(py, g, f"{py.__name__}__{tag}"))


#: What numba raises for code it cannot compile: its errors, and an unsupported opcode (``import`` inside a law),
#: which is not one of them.
COMPILE_ERRORS = (NumbaError, UnsupportedBytecodeError)

_twins: dict[int, object] = {}
#: Options of a function called only from compiled code: numba builds no CPython or C entry point for it (it
#: would unbox every argument, and building it lengthens a twin's compilation).
_CALLED_ONLY = {"no_cpython_wrapper": True, "no_cfunc_wrapper": True}
_rebound_modules: dict[int, tuple[dict, dict]] = {}


def _is_inlined(v) -> bool:
    return isinstance(v, Dispatcher) and v.targetoptions.get("inline") == "always"


def _is_par4(g: dict) -> bool:
    """Whether globals ``g`` are those of one of par4's own modules (whose names do not change after import)."""
    name = g.get("__name__")
    return isinstance(name, str) and (name == "par4" or name.startswith("par4."))


def _called(d):
    """The twin of an inlined numba function of par4, in whose callees the scalar laws are called, not inlined.

    A scalar law (:func:`par4.compiling.scalar_law`) becomes a copy compiled
    on its own (``<name>__called``): LLVM inlines it where it is called, so
    the instructions are the same, and numba types and lowers it once rather
    than at every call site (a shorter cold compilation).  A
    twin has no Python entry point (``_CALLED_ONLY``): call it only from
    compiled code.  Another inlined function becomes a copy, still inlined,
    whose globals name the twins (:func:`_rebound`); any other function,
    and any function of a module outside par4 (a user's module, whose
    globals may change between two compilations: its laws keep reading them
    live), is itself.
    """
    if not _is_inlined(d) or not _is_par4(d.py_func.__globals__):
        return d
    twin = _twins.get(id(d))
    if twin is None:
        _rebound(d.py_func.__globals__)  # twins every inlined function of d's module
        twin = _twins.get(id(d), d)
    return twin


def _rebound(g: dict) -> dict:
    """A module's globals with each inlined numba function replaced by its twin (made here for those defined here).

    The twins of a module's functions share this one dict, so the functions
    of a module that call each other call each other's twins.  Only for
    par4's modules (:func:`_is_par4`): a copy of the globals is fixed.
    """
    if not _is_par4(g):
        raise ValueError(f"{g.get('__name__')!r}: only par4's modules have twins")
    entry = _rebound_modules.get(id(g))
    if entry is not None:
        return entry[1]
    out = dict(g)
    _rebound_modules[id(g)] = (g, out)  # g kept alive: its id stays its own
    inlined = [(k, v) for k, v in g.items() if _is_inlined(v)]
    for _, v in inlined:
        py = v.py_func
        if py.__globals__ is g and id(v) not in _twins:
            copy = _with_globals(py, out, f"{py.__name__}__called")
            if is_scalar_law(v):  # called only from compiled code: no CPython or C entry point
                _twins[id(v)] = njit(cache=True, error_model="numpy", **_CALLED_ONLY)(copy)  # type: ignore[call-overload]
            else:
                opts = {k: o for k, o in v.targetoptions.items() if k != "nopython"}
                _twins[id(v)] = njit(cache=True, **opts)(copy)
    for k, v in inlined:
        out[k] = _called(v)  # one imported from another module is twinned there
    return out


@cache
def _nan_potential():
    # one dispatcher, so that the kernels of laws without a potential are found again in _loops
    return njit(cache=True)(_loop_module.nan_potential)


@cache
def _joint_reference():
    return njit(cache=True, error_model="numpy")(_loop_module.joint_reference)


def joint_reference_table(geo, consts, ref) -> np.ndarray:
    """The reference table with the motor angles and rates of every row appended (columns 9 .. 9 + 2m)."""
    m = geo.shape[0]
    out = np.empty((ref.shape[0], 2 * m))
    _joint_reference()(geo, consts, ref, out)
    return np.ascontiguousarray(np.hstack([ref, out]))


@cache
def _no_state(f):
    # the stateless kernel's STATE_LAW and UPDATE (never called: numba drops loop.STATEFUL's branch)
    return njit(cache=True, error_model="numpy", inline="always")(f)


@cache
def _unmeasured():
    return njit(cache=True, error_model="numpy", inline="always")(_loop_module.unmeasured_terms)


def law_globals(law, update=None, update_after: bool = True, torque: bool = False, wrap=None, placeholder=None):
    """The loop's names for a controller's law: ``LAW``, or ``STATEFUL``, ``STATE_LAW``, ``UPDATE``, ... of a state.

    A stateless law binds ``LAW`` (and the placeholders of the branch numba
    drops as ``STATE_LAW`` and ``UPDATE``); a law with a state binds
    ``STATEFUL``, ``UPDATE_AFTER``, ``TORQUE_LAW``, ``STATE_LAW`` and
    ``UPDATE``, which :func:`par4.simulation.loop.stateful_command` reads.
    ``wrap`` makes the bound copy of a law or update (compiled to be inlined,
    say), ``placeholder`` that of a placeholder; both are the function itself
    by default.  Used by :func:`loop_for` and by :mod:`par4.export`.
    """
    wrap = wrap or (lambda f: f)
    placeholder = placeholder or (lambda f: f)
    if update is None:
        return {
            "LAW": wrap(law),
            "STATE_LAW": placeholder(_loop_module.no_state_law),
            "UPDATE": placeholder(_loop_module.no_state_update),
        }
    # a law with a state: loop.stateful_command calls STATE_LAW and UPDATE (loop.STATEFUL)
    return {
        "STATEFUL": True,
        "UPDATE_AFTER": bool(update_after),
        "TORQUE_LAW": bool(torque),
        "STATE_LAW": wrap(law),
        "UPDATE": wrap(update),
    }


_globals: dict[tuple, dict] = {}


def loop_for(
    law,
    potential,
    plant,
    mode: str = "compiled",
    distribution=None,
    continuous: bool = False,
    update=None,
    update_after: bool = True,
    torque: bool = False,
):
    """The closed-loop function specialised for a law, a potential and a plant type.

    Parameters
    ----------
    law, potential : numba functions
        The controller's law and potential (``potential`` None records NaN as V).
    plant : par4.plants.base.PlantType
    distribution : numba function, optional
        The distribution strategy (eq 18's ``pinv`` by default).
    mode : str
        One of :data:`MODES`.
    update : numba function, optional
        The update of a law with a state (:class:`par4.control.Controller`),
        run ``update_after`` the command or before it; the law then takes the
        state.  A stateful kernel runs sampled control only.
    torque : bool
        The law is on the motor angles and writes the torques
        (``Controller.output = "torque"``; it has an ``update``).

    Returns
    -------
    callable
        ``closed_loop(plant_state, geo, consts, g, sat, dt, n, hold, delay, ref, *outputs, metrics, info)``.
    """
    if potential is None:
        potential = _nan_potential()
    if distribution is None:
        distribution = DISTRIBUTIONS["pinv"]
    continuous = bool(continuous)
    if update is not None and continuous:
        raise ValueError("a law with a state runs sampled control only (hold >= 1), not continuous control")
    key: tuple = (id(law), id(potential), id(distribution), plant.name, mode, continuous)
    if update is not None:  # a stateless law's key is unchanged
        key += (id(update), bool(update_after), bool(torque))
    if key in _loops:
        return _loops[key]
    hooks = plant.hooks
    stateful = () if update is None else (update,)
    tag = _fingerprint(law, potential, distribution, *stateful, *hooks.values()) + ("c" if continuous else "")
    if update is not None:
        tag += ("sa" if update_after else "sb") + ("q" if torque else "")
    jit_all = mode == "compiled"
    jit_helpers = mode in ("compiled", "hybrid")
    if jit_all and not plant.compiled:
        raise ConfigError(f"plant {plant.name!r} cannot run compiled; use mode 'hybrid'")

    def prepare(f):
        return f if mode != "interpreted" else interpreted(f)

    def make(nrt: bool, suffix: str):
        g: dict = {}
        # globals of the hook modules, then the loop's (the loop's names win)
        for h in hooks.values():
            g.update(_interpreted_globals(h.__globals__) if mode == "interpreted" else h.__globals__)
        g.update(_interpreted_globals(vars(_loop_module)) if mode == "interpreted" else vars(_loop_module))
        if jit_all:  # one kernel: the scalar laws compiled once each and called (LLVM inlines them)
            g = {k: _called(v) for k, v in g.items()}
        g.update(
            law_globals(
                law,
                update,
                update_after,
                torque,
                (lambda f: _inlined(f, tag + suffix, called=True)) if jit_all else prepare,
                _no_state if mode != "interpreted" else (lambda f: f),
            )
        )
        g["POTENTIAL"] = _inlined(potential, tag + suffix, called=True) if jit_all else prepare(potential)
        g["DISTRIBUTE"] = _inlined(distribution, tag + suffix, called=True) if jit_all else prepare(distribution)
        g["PLANT_MEASURES"] = bool(plant.measures)
        measured = _loop_module.checked_model_terms if plant.measures else _unmeasured()
        if jit_all:
            measured = _called(measured)
        g["MEASURED_TERMS"] = prepare(measured) if mode == "interpreted" else measured
        # the terms at a held RK4 stage skip J_m' and C; under continuous control the law needs them
        stage = _terms_module.checked_model_terms if continuous else _terms_module.held_checked_terms
        if jit_all:
            stage = _called(stage)
        g["STAGE_TERMS"] = prepare(stage) if mode == "interpreted" else stage
        g["CONTINUOUS"] = continuous  # the stages' branch of the other hold is dropped before typing
        made = {}
        for fn in _loop_module.LOOP_FUNCTIONS:
            name = f"{fn.__name__}__{tag}{suffix}"
            copy = _with_globals(fn, g, name)
            outer = fn.__name__ in ("closed_loop", "loop_body")  # compiled alone (closed_loop only on use)
            jit = jit_all or (jit_helpers and not outer)
            # compiled as one kernel, every callee of loop_body is inlined at numba's IR level (a call
            # passes each array as a 7-word struct), and loop_body, which allocates nothing, runs without
            # reference counting (_nrt=False): the atomic reference-count updates were most of a step
            opts = {"cache": True, "error_model": "numpy", "inline": "always" if jit_all and not outer else "never"}
            if fn.__name__ == "loop_body":
                opts["no_cfunc_wrapper"] = True  # called from Python, never as a first-class function value
                if not nrt:
                    opts["_nrt"] = False
                    if jit_all:
                        optimise_once(name)  # every callee inlined, no reference counts: LLVM's module passes alone
            made[fn.__name__] = njit(**opts)(copy) if jit else copy  # type: ignore[call-overload]
        g.update(made)
        if jit_all:
            # the plant's RK4 stages command the motors only under continuous control: there the command is
            # called, not inlined, so the kernel holds one copy of the law, not two (cold compilation
            # 0.4-0.5 s faster; a continuous-control step 6-8 % slower, a sampled one unchanged)
            stage = _with_globals(_loop_module.command, g, f"command_stage__{tag}{suffix}")
            opts = {"cache": True, "error_model": "numpy", "inline": "never", "_nrt": nrt, **_CALLED_ONLY}
            g["COMMAND"] = njit(**opts)(stage)  # type: ignore[call-overload]
        else:
            g["COMMAND"] = made["command"]
        for hname, h in hooks.items():
            name = f"{h.__name__}__{tag}{suffix}"
            copy = _with_globals(h, g, name)
            g[f"PLANT_{hname.upper()}"] = (
                njit(cache=True, error_model="numpy", inline="always")(copy) if jit_all else copy
            )
        return _Entry(made["loop_body"]), g

    run, g = make(False, "")
    if jit_all:
        py = getattr(law, "py_func", law)
        run = _WithFallback(run, lambda: make(True, "_nrt")[0], f"controller law {py.__module__}.{py.__qualname__}")
    run = _HoldChecked(run, continuous)
    users = user_functions(law, potential, *stateful)
    if users:  # numba's refusal of a user's law, or its error as plain Python, in one line (par4's own: as raised)
        run = _NamedCompileErrors(run, users)
    _loops[key] = run
    _globals[key] = g
    return run


#: How par4 calls a law (``par4.control.Controller``), for the words of a compile error.
LAW_CALL = (
    "par4 calls law(t, X, V, Xr, Vr, Ar, M, C, g, F) with float64 arrays: X, V, Xr, Vr, Ar and F (written) of "
    "shape (3,), M and C (3, 3), g the packed gains (one row per gain field, 3 columns), and potential(e, ed, g) "
    "-> (P, dP/dt); every function a law calls must be numba-compiled too (@njit)"
)


def user_functions(*fns) -> list:
    """The functions among ``fns`` that are not par4's own (a user's law or potential)."""
    out = []
    for f in fns:
        py = getattr(f, "py_func", f)
        if py is not None and not _is_par4(getattr(py, "__globals__", {})):
            out.append(py)
    return out


def compile_error_words(exc: Exception, fns) -> str:
    """numba's compile error as one line: the functions it is about, numba's reason and where, how par4 calls them."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    skip = ("During:", "File ", ">>>", "^", "Failed in ", "- Resolution failure")
    reason = next((ln for ln in lines if not ln.startswith(skip)), lines[0] if lines else type(exc).__name__)
    where = next((ln.rstrip(":") for ln in lines if ln.startswith("File ")), "")
    names = " and ".join(f"{f.__module__}.{f.__qualname__}" for f in fns)
    msg = f"{names}: numba cannot compile it: {reason}"
    if where:
        msg += f" ({where})"
    return f"{msg}; {LAW_CALL}; --engine reference runs it as plain Python, where a debugger can step through it"


_checked_laws: set = set()
_par4_laws: set = set()  # controller classes whose law and potential are par4's


def check_law(ctrl, X0, V0, ref_row, robot=None) -> None:
    """A user's law (and potential) called once in plain Python at the run's first sample, before it runs compiled.

    Compiled code does not check indices: a law that reads a gain row its
    controller does not have (``g[5, i]`` with two gain fields) reads
    whatever memory follows, and the run goes wrong without a word.  Plain
    Python raises ``IndexError`` there, which is refused here with the
    controller's name, the shape of ``g`` and how par4 calls a law.  The law
    sees the run's start ``X0``, ``V0`` and the reference's first row
    ``ref_row`` (X_d, X_d', X_d'': 9 numbers), with M the identity and C
    zero (their values index nothing).  Any other exception is left to the
    compiled run, which may differ from Python where numba does (an
    ``@overload``, say) and says so itself.  The law runs as ``--engine
    reference`` runs it (:func:`interpreted`: the numba functions it calls
    interpreted too, none compiled for this).  par4's own laws are not
    called; a class is checked once per gains shape.

    It also refuses a law that writes into its inputs (they are read-only
    here: compiled, such a write would corrupt the run's state).  F is
    zeroed before each compiled call, so a law that adds to F, or leaves a
    component unwritten, is deterministic (the component is 0).

    Raises
    ------
    ConfigError
        If the law or the potential raises IndexError, or the law writes its inputs.
    """
    cls = type(ctrl)
    if cls in _par4_laws:  # par4's own (the common case, once per run of a study's samples): nothing to call
        return
    law, pot = cls.laws()
    upd = cls.state_update()
    fns = user_functions(law, pot, *(() if upd is None else (upd,)))
    if not fns:
        _par4_laws.add(cls)
        return
    g = ctrl.packed_gains()
    state_size = int(ctrl.state_size(robot)) if upd is not None else 0
    key = (cls, g.shape, state_size)
    if key in _checked_laws:
        return
    X, V = np.array(X0, dtype=float), np.array(V0, dtype=float)
    r = np.asarray(ref_row, dtype=float)

    def inputs(*arrays):  # read-only: a law that writes one of them raises here instead of corrupting the run
        out = []
        for a in arrays:
            a = np.array(a, dtype=float)
            a.flags.writeable = False
            out.append(a)
        return out

    where = f"controller {cls.key()}"
    with np.errstate(all="ignore"):
        for f in fns:
            name = f"{f.__module__}.{f.__qualname__}"
            try:
                run = interpreted(f)
                if f is getattr(law, "py_func", law):
                    # its inputs read-only: a law that writes X (say) would corrupt the compiled run's state
                    ins = inputs(X, V, r[0:3], r[3:6], r[6:9], np.eye(3), np.zeros((3, 3)), g)
                    if upd is None:
                        run(0.0, *ins, np.zeros(3))
                    else:  # a law reads its state; only the update writes it
                        run(0.0, *ins, np.zeros(3), *inputs(np.zeros(state_size)))
                elif upd is not None and f is getattr(upd, "py_func", upd):
                    m = robot.n if robot is not None else 4
                    ins = inputs(X, V, r[0:3], r[3:6], r[6:9], np.eye(3), np.zeros((3, 3)))
                    J = inputs(np.zeros((m, 3)))[0]
                    run(0.0, 1e-4, *ins, J, *inputs(g, np.zeros(3), np.zeros(m), np.zeros(m)), np.zeros(state_size))
                else:
                    run(r[0:3] - X, r[3:6] - V, g.copy())  # a potential may use e and ed as scratch
            except IndexError as exc:
                rows = ", ".join(fl.name for fl in fields(ctrl.gains))
                raise ConfigError(
                    f"{where}: {name} failed when par4 called it in Python "
                    f"at the run's start ({type(exc).__name__}: {exc}); g has {g.shape[0]} rows (the gain fields "
                    f"{rows}, then any derived rows) and 3 columns (x, y, z); par4 calls "
                    "law(t, X, V, Xr, Vr, Ar, M, C, g, F) and potential(e, ed, g)"
                ) from None
            except ValueError as exc:
                if "read-only" not in str(exc):
                    continue  # only what compiled code would hide is refused here
                raise ConfigError(
                    f"{where}: {name} writes into one of its inputs (X, V, the reference, M, C or g, or a law its "
                    "state), which are the run's own state and terms; a law writes only F, the force, in place "
                    "(and an update only the state s)"
                ) from None
            except Exception:  # noqa: BLE001 - only what compiled code would hide is refused here
                continue
    _checked_laws.add(key)


class _Delegating:
    """A wrapper of a kernel that passes every other attribute (numba's stats, signatures, ...) to the one it wraps.

    ``_inner`` names the attribute that holds the wrapped kernel.
    """

    _inner = "run"

    def __getattr__(self, name):
        d = self.__dict__
        if self._inner not in d:  # not built yet (copy, pickle): no attribute to pass on
            raise AttributeError(name)
        return getattr(d[self._inner], name)


class _NamedCompileErrors(_Delegating):
    """A single-run kernel whose compile error, where a user's law or potential is in it, names them (``ConfigError``).

    The ensemble kernels raise numba's errors as they are: a group whose
    kernel does not compile runs its samples one by one
    (:func:`par4.simulation.ensemble.run_ensemble`), which ends here.
    numba's own message (tens of lines about the loop's variables) goes in
    one line: what numba could not type and where in the user's source.  An
    error in a kernel of par4's own laws is par4's bug and is raised as it is.
    """

    def __init__(self, run, users):
        self.run, self.users = run, users

    def __call__(self, *args):
        try:
            return self.run(*args)
        except COMPILE_ERRORS as exc:
            raise ConfigError(compile_error_words(exc, self.users)) from None
        except (ConfigError, KeyboardInterrupt, MemoryError):
            raise
        except Exception as exc:
            if _raised_in(exc, self.users):
                # a user's law run as plain Python (--engine reference) raised: one line that names it (the
                # original, with its traceback, is the cause: a debugger or a script still has it)
                names = " and ".join(f"{f.__module__}.{f.__qualname__}" for f in self.users)
                raise LawError(f"{names} raised {type(exc).__name__} during the run: {exc}") from exc
            if isinstance(exc, NotImplementedError):  # numba's inliner (a *args law, say)
                raise ConfigError(compile_error_words(exc, self.users)) from None
            raise


def _raised_in(exc: BaseException, fns) -> bool:
    """Whether the traceback of ``exc`` passes through the code of one of ``fns`` (a user's law, run as Python)."""
    files = {f.__code__.co_filename for f in fns}
    tb = exc.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_filename in files:
            return True
        tb = tb.tb_next
    return False


class _HoldChecked(_Delegating):
    """A single-run kernel built for held or continuous control (``loop_for``'s ``continuous``): refuses the other.

    The model plant's RK4 stages compute the terms the kernel was built for
    (``STAGE_TERMS``); a held kernel run with hold 0 would give the law no C.
    """

    def __init__(self, run, continuous: bool):
        self.run, self.continuous = run, continuous

    def __call__(self, plant, geo, consts, g, sat, dt, n, hold, *rest):
        if (int(hold) == 0) != self.continuous:
            kind = "continuous control (hold 0)" if self.continuous else "a held command (hold >= 1)"
            raise ValueError(f"hold = {hold}: this kernel was built for {kind}; build it with loop_for(continuous=...)")
        return self.run(plant, geo, consts, g, sat, dt, n, hold, *rest)


class _Entry(_Delegating):
    """:func:`~par4.simulation.loop.closed_loop` of a single run: its work buffers allocated by NumPy.

    A law with a state passes its state vector and its series buffer
    (N or 0, size) after ``info``; they become the last work buffers.

    ``loop_body`` is then the whole kernel of a run; ``closed_loop``, which
    allocates the same buffers (:func:`~par4.simulation.loop.work_buffers`)
    inside numba, is compiled only where the per-sample ensemble kernel
    calls it: a shorter cold compilation.  The buffers are the
    same arrays either way (C-contiguous float64), so are the results.
    """

    _inner = "body"

    def __init__(self, body):
        self.body = body

    def __call__(self, plant, geo, consts, g, sat, dt, n, hold, delay, ref, *rest):
        work = _loop_module.work_buffers(geo.shape[0], delay)
        if len(rest) == 14:  # a law with a state: its vector (written) and its recorded series, after info
            work = work[:-2] + tuple(rest[12:])
            rest = rest[:12]
        return self.body(plant, work, geo, consts, g, sat, dt, n, hold, delay, ref, *rest)


class _WithFallback:
    """The loop without reference counting, or, for a law or hook that allocates arrays, with it.

    ``loop_body`` compiles with ``_nrt=False``; a law that calls ``np.zeros``
    (say) fails to type there, one that builds a dict fails to lower, and
    the loop is then compiled again with numba's reference counting, as
    fast as before that optimisation.
    """

    def __init__(self, fast, make_slow, what: str = "the law"):
        self.fast, self.make_slow, self.what = fast, make_slow, what
        self.slow: Any = None

    def __call__(self, *args):
        if self.slow is None:
            try:
                return self.fast(*args)
            except COMPILE_ERRORS:  # a law that allocates fails to type (np.zeros) or to lower (a dict) without it
                import warnings

                self.slow = self.make_slow()
                out = self.slow(*args)  # a law that compiles in neither loop is refused here, with no warning
                warnings.warn(
                    f"{self.what} allocates (np.zeros, a list, a dict ...): its loop runs with numba's reference "
                    "counting, several times slower per step; write into the arrays the law is given (F, its "
                    "state) for the fast loop",
                    PerformanceWarning,
                    stacklevel=2,
                )
                return out
        return self.slow(*args)

    def __getattr__(self, name):
        # the numba dispatcher's attributes (stats, signatures, ...) of the variant in use
        d = self.__dict__
        if "fast" not in d:
            raise AttributeError(name)
        return getattr(d["slow"] if d.get("slow") is not None else d["fast"], name)

    @property
    def uses_nrt(self) -> bool:
        """Whether the loop fell back to reference counting."""
        return self.slow is not None


_ensembles: dict[tuple, object] = {}


def ensemble_for(law, potential, plant, distribution=None, continuous: bool = False):
    """The ensemble kernel (:func:`par4.simulation.loop.ensemble_loop`) for a law, a potential and a plant.

    The same specialisation as :func:`loop_for` in mode ``compiled`` (the same
    bound globals, so the same compiled law and loop), plus the plant's
    compiled constructor ``PLANT_NEW``, compiled with ``parallel=True``.
    """
    if plant.new is None or not plant.compiled:
        raise ConfigError(f"plant {plant.name!r} has no compiled constructor: it cannot run in the ensemble kernel")
    if distribution is None:
        distribution = DISTRIBUTIONS["pinv"]
    continuous = bool(continuous)
    loop_for(law, potential, plant, "compiled", distribution, continuous)
    if potential is None:
        potential = _nan_potential()
    key = (id(law), id(potential), id(distribution), plant.name, "compiled", continuous)
    if key in _ensembles:
        return _ensembles[key]
    g = _globals[key]
    g["PLANT_NEW"] = plant.new
    tag = _fingerprint(law, potential, distribution, *plant.hooks.values(), plant.new) + ("c" if continuous else "")
    fn = _loop_module.ensemble_loop
    copy = _with_globals(fn, g, f"{fn.__name__}__{tag}")
    _ensembles[key] = njit(cache=True, error_model="numpy", parallel=True)(copy)
    return _ensembles[key]


_locksteps: dict[tuple, object] = {}


def lockstep_for(law, distribution=None, update=None, update_after: bool = True):
    """The lockstep ensemble kernel (:func:`par4.simulation.lockstep.lockstep_chunk`) for a law.

    The law-dependent lockstep functions are copied with ``LAW`` and
    ``DISTRIBUTE`` bound (inlined, as in :func:`loop_for`); they run without
    reference counting, ``lockstep_body`` without the GIL (chunks run on
    threads) and compiled under :func:`par4.compiling.unrolling`
    (:class:`_Unrolled`); ``lockstep_chunk``, which packs a chunk into the
    lanes' layout, runs as NumPy.  The model's and the metrics' lane
    functions are shared by every law.  ``update``: the update of a law with
    a state, as :func:`loop_for`'s.
    """
    if distribution is None:
        distribution = DISTRIBUTIONS["pinv"]
    key: tuple = (id(law), id(distribution))
    stateful = () if update is None else (update,)
    if update is not None:  # a stateless law's key is unchanged
        key += (id(update), bool(update_after))
    if key in _locksteps:
        return _locksteps[key]
    tag = _fingerprint(law, distribution, *stateful, _lockstep_module.lockstep_chunk)
    if update is not None:
        tag += "sa" if update_after else "sb"
    g = dict(vars(_lockstep_module))
    if update is None:
        g["LAW"] = _inlined(law, tag + "_ls")
        g["STATE_LAW"], g["UPDATE"] = _no_state(_loop_module.no_state_law), _no_state(_loop_module.no_state_update)
    else:
        g["STATEFUL"], g["UPDATE_AFTER"] = True, bool(update_after)
        g["STATE_LAW"], g["UPDATE"] = _inlined(law, tag + "_ls"), _inlined(update, tag + "_ls")
        g["LAW"] = _no_state(_loop_module.stateless_placeholder)  # the stages of hold 0, refused for a state
    g["DISTRIBUTE"] = _inlined(distribution, tag + "_ls")
    g["PINV"] = distribution is DISTRIBUTIONS["pinv"]  # eq (18) runs over the samples (lockstep.lane_pinv)
    lanes = _lockstep_module.LANE_OPTIONS
    for fn in _lockstep_module.LOCKSTEP_FUNCTIONS:
        copy = _with_globals(fn, g, f"{fn.__name__}__{tag}")
        if fn.__name__ == "lockstep_chunk":  # NumPy packing around the compiled body, which runs without the GIL
            g[fn.__name__] = copy
            continue
        opts = {**lanes, "nogil": True} if fn.__name__ == "lockstep_body" else lanes
        g[fn.__name__] = njit(**opts)(copy)  # type: ignore[call-overload]
    g["lockstep_body"] = _Unrolled(g["lockstep_body"])
    _locksteps[key] = g["lockstep_chunk"]
    return _locksteps[key]


class _Unrolled:
    """The lockstep body, its vectorised lane functions compiled first for each arm count, loops unrolled.

    ``lane_terms`` and ``lane_stage`` vectorise only with their arm loops
    unrolled: they are compiled (or loaded) under
    :func:`par4.compiling.unrolling` for the arm count of the first call
    (the ``arms`` tuple, the last argument but one,
    :func:`par4.simulation.lockstep.compile_lanes`); the body itself
    compiles with LLVM's usual limits.
    """

    def __init__(self, body):
        self.body, self.ready = body, set()

    def __call__(self, *args):
        m = len(args[-2])
        if m not in self.ready:
            # the lane functions and the body compile (or load) with numba's noalias option mapped
            with target_option(*_lockstep_module.NOALIAS):
                with unrolling():
                    _lockstep_module.compile_lanes(m)
                self.body.compile(tuple(self.body.typeof_pyval(a) for a in args))
            self.ready.add(m)
        return self.body(*args)

    def __getattr__(self, name):
        d = self.__dict__
        if "body" not in d:
            raise AttributeError(name)
        return getattr(d["body"], name)
