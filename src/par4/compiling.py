"""Faster compilation of par4's kernels: eight fixes to numba where numba's source is the one known, and a ninth.

par4's closed loop is one numba kernel with every law, model term and plant
hook inlined at numba's IR level (``inline="always"``: a call passes each
array as a 7-word struct, a quarter of a step).  numba spends much of a
cold compilation on things that do not depend on the code compiled:

* **Copying the callee's IR block by block.**  ``InlineWorker.inline_ir``
  deep-copies each block on its own, and each block refers to the function's
  scope, which holds every variable of the function, so the scope is copied
  once per block: blocks x variables, a million ``ir.Var`` copies for the
  loop.  :func:`install` copies the blocks in one ``deepcopy`` (one memo), so
  the scope is copied once and shared by the blocks, as in the original IR.
  It then copies the callee once more, "an unmutated copy to return",
  which both of numba's callers of the inliner discard; :func:`install`
  leaves that copy out where their source shows they discard it
  (``"no_second_copy"``).
* **Running the callee's untyped pipeline at every call site.**
  ``InlineWorker.inline_function`` compiles the callee's bytecode to IR
  again for each site (the model terms are inlined at three sites, the law
  at up to five).  :func:`install` keeps the IR of each (function, compiler
  flags) pair for the next site, until the outermost compilation under
  way ends (numba's ``numba:compile`` events): a later compilation builds
  the IR afresh and reads the globals afresh, as numba does, and nothing
  is held between compilations.  ``inline_ir`` copies the IR before it
  changes anything, as it always did; the cache is installed only where
  numba's source shows that copy.

* **Hashing and comparing the compiler's flags.**  Typing looks up each
  call's implementation in a cache keyed by the flags; each lookup builds a
  dict of all their options through the options' properties, three times
  (about 2 million property calls for a cold single-run kernel).
  :func:`install` builds the same dict from the options' storage, keeps
  the hash (numba's own value) per class, and compares two flags of one
  class by the options either stores, each against its default elsewhere.

* **Liveness on sets of names.**  numba's ``compute_live_map`` (which
  variables must be alive at the entry of each block, run at every
  analysis of a function's IR) unions Python sets of variable names to a
  fix point; for the single-run kernel, 2,200 variables reach each of its
  166-191 blocks, at each of six analyses.  :func:`install` computes the
  same fix points on bit sets (one integer per block) and returns the same
  sets (``"bit_set_liveness"``, a fraction of the time).
  The statements' lists of their variables, which every such
  analysis reads, are found without a recursive call for each plain field
  of a statement (``"direct_list_vars"``).

* **Importing scipy.linalg to learn that it could be.**  When numba first
  loads its registries (the first compilation, or the first kernel loaded
  from the cache, in any process), ``numba.np.arraymath`` checks for BLAS
  by importing ``scipy.linalg.cython_blas``: all of ``scipy.linalg``,
  of which par4 uses nothing.  :func:`install` answers that
  one check by looking for the module's file, with numba's own check of
  its integer width (``"light_blas_check"``); numba's linear algebra still
  runs numba's check, which imports it.

* **Optimising the single-run kernel twice.**  LLVM's function passes run
  on each function as numba adds its IR, then the module pipelines on the
  whole once the callees are linked in.  For the single-run kernel, one
  large function with every callee inlined and no reference counts, the
  first round is redundant; :func:`optimise_once` marks it, and the module
  pipelines alone optimise it (``"optimise_once"``: the same numbers, the
  same speed, less of a cold ``par4 simulate``).

* **Collecting garbage at Python's default rate.**  A compilation
  allocates millions of small objects, and the cyclic collector walked its
  young generation thousands of times; :func:`install` raises that
  generation's threshold for the duration of each outermost compilation
  (numba's ``numba:compile`` events) and puts the process's own back after
  it (``"fewer_collections"``; it does not depend on numba's source).

The compiled code is the same, but for the single-run kernel's under
``"optimise_once"``, whose numbers are (the tests hold every kernel bit for
bit to the interpreted engine and to each other, and that kernel to itself
compiled with the function passes); only the compiler's own work shrinks:
a cold ``par4 simulate`` is faster (the figures, and the script that
measures them, are in ``docs/performance.md``).
Each of the first eight is applied only if numba's function has exactly the
source par4 knows (that of numba 0.68); with a numba whose source differs,
par4 compiles the same kernels as slowly as before, less the collector's share.
They are opt-in: nothing in par4 installs them but the ``par4`` command
(and the test suite), which call :func:`install` before anything compiles.

:func:`unrolling` is the third thing here: a block in which LLVM's limits on
unrolling and on run-time overlap checks are raised, so that the lockstep
ensemble kernel's loops over the samples vectorise (its arm loops, of a
compile-time length, unroll first).

:func:`scalar_law` marks the laws of numbers (floats in, a float or a tuple
of floats out) that the kernels compose: the closure of an arm, its row of
J_m, a term of eq (15), fal, a metric's update.  They are inlined at numba's
IR level wherever they are called, which the lockstep kernel needs (its
loops over the samples vectorise only when LLVM sees them whole), and the
single-run kernels call a twin of each of par4's own compiled on its own
instead (:func:`par4.simulation.kernels.loop_for`), which LLVM inlines: the
same instructions, and numba types and lowers each law once instead of at
every call site.
"""

from __future__ import annotations

import inspect
import os
import sys
import textwrap
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = [
    "install",
    "uninstall",
    "fixes",
    "installed",
    "SUPPORTED_NUMBA",
    "target_option",
    "unrolling",
    "lane_width",
    "scalar_law",
    "is_scalar_law",
    "local_vector",
    "local_matrix",
    "optimise_once",
]

_BLOCKWISE_COPY = """\
        for block_label, block in the_ir.blocks.items():
            new_block = copy.deepcopy(the_ir.blocks[block_label])
            kernel_copy.blocks[block_label] = new_block
"""
_ONE_COPY = "        kernel_copy.blocks = copy.deepcopy(the_ir.blocks)\n"
#: The second copy ``inline_ir`` makes, "an unmutated copy of the callee_ir to return", which numba's two callers
#: of the inliner (:data:`_INLINER_CALLERS`) discard.
_UNUSED_COPY = "    callee_ir_original = copy_ir(callee_ir)\n"
_NO_UNUSED_COPY = "    callee_ir_original = None  # par4: numba's callers discard this copy (compiling.py)\n"
#: numba's modules that call the inliner, and the one way each calls it (whitespace aside): the copy is discarded.
_INLINER_CALLERS = {
    "numba.core.untyped_passes": "_, _, _, new_blocks = inline_worker.inline_function(",
    "numba.core.typed_passes": "_, _, _, new_blocks = inline_worker.inline_ir(",
}

_INLINE_FUNCTION_BODY = """\
callee_ir = self.run_untyped_passes(function)
freevars = function.__code__.co_freevars
return self.inline_ir(caller_ir, block, i, callee_ir, freevars,
arg_typs=arg_typs)
"""

#: The statement of ``inline_ir`` the IR cache relies on: the callee's IR is copied before it is changed.
_COPIES_ITS_INPUT = "callee_ir = copy_ir(callee_ir)"

_installed: list[str] = []


_SCALAR_LAWS: dict[int, object] = {}  # id -> the dispatcher, kept alive so that its id stays its own


def scalar_law(fn):
    """numba-compile a law of numbers, inlined at numba's IR level where it is called (see the module's notes).

    Returns ``njit(cache=True, inline="always", error_model="numpy")(fn)``,
    remembered as a scalar law (:func:`is_scalar_law`).  A scalar law takes
    and returns numbers (or tuples of numbers), never arrays, so a compiled
    call to it costs no more than its arguments in registers.
    """
    from numba import njit

    d = njit(cache=True, inline="always", error_model="numpy")(fn)
    _SCALAR_LAWS[id(d)] = d
    return d


def is_scalar_law(d) -> bool:
    """Whether a numba function was made by :func:`scalar_law`."""
    return id(d) in _SCALAR_LAWS


def _local_array(shape: tuple[int, ...]):
    """The code of a C-contiguous float64 array of a fixed shape on the compiled function's stack."""
    from numba.core import cgutils, types
    from numba.np.arrayobj import make_array, populate_array

    arrty = types.Array(types.float64, len(shape), "C")
    size = 1
    for d in shape:
        size *= d
    strides = [8 * size // shape[0]] if len(shape) == 2 else []
    strides.append(8)

    def codegen(context, builder, signature, args):
        ary = make_array(arrty)(context, builder)
        data = cgutils.alloca_once(builder, context.get_data_type(types.float64), size=size)  # in the entry block
        intp = lambda v: context.get_constant(types.intp, v)  # noqa: E731
        populate_array(
            ary,
            data=data,
            shape=[intp(d) for d in shape],
            strides=[intp(s) for s in strides],
            itemsize=intp(8),
            meminfo=None,
        )
        return ary._getvalue()

    return arrty, codegen


#: The most elements a local array may have (32 KiB of the stack): they are for a law's few values.
LOCAL_ARRAY_MAX = 4096


def _literal_ints(*args) -> tuple[int, ...] | None:
    from numba.core import types

    if all(isinstance(a, types.IntegerLiteral) and a.literal_value > 0 for a in args):
        shape = tuple(a.literal_value for a in args)
        size = 1
        for d in shape:
            size *= d
        return shape if size <= LOCAL_ARRAY_MAX else None
    return None


def _define_local_arrays():
    from numba.extending import intrinsic

    @intrinsic
    def local_vector(typingctx, n):
        """local_vector(n): a float64 array of n elements (a literal) on the compiled function's stack.

        For the values a loop over the samples hands to a law that is
        inlined into it (:func:`par4.simulation.lockstep.lane_command`): the
        array lives as long as the compiled function, its storage is reused
        by each iteration, and once the law's loops are unrolled LLVM keeps
        its elements in registers, so the loop vectorises as if the law had
        been written on scalars.  No allocation and no reference counting;
        its contents start undefined, and it must not outlive the function
        (a law only reads and writes its arguments: returning one to Python
        would hand back freed stack memory).  At most
        :data:`LOCAL_ARRAY_MAX` elements.  Compiled code only.
        """
        shape = _literal_ints(n)
        if shape is None:
            return None
        arrty, codegen = _local_array(shape)
        return arrty(n), codegen

    @intrinsic
    def local_matrix(typingctx, n, k):
        """local_matrix(n, k): a C-contiguous (n, k) float64 array on the stack, as :func:`local_vector`."""
        shape = _literal_ints(n, k)
        if shape is None:
            return None
        arrty, codegen = _local_array(shape)
        return arrty(n, k), codegen

    return local_vector, local_matrix


local_vector, local_matrix = _define_local_arrays()


#: numba's own functions that a fix replaced, by name (for the tests that hold the two to the same results).
_numbas_own: dict[str, Any] = {}

#: How to put back what :func:`install` changed, newest last (:func:`uninstall` runs them in reverse).
_undo: list[Any] = []

#: The numba releases whose source the fixes were written against (``major.minor``); with any other,
#: :func:`install` changes nothing.
SUPPORTED_NUMBA = ((0, 68),)


def _replace(owner: Any, name: str, new: Any) -> None:
    """``setattr(owner, name, new)``, remembered so that :func:`uninstall` restores what was there."""
    own = vars(owner)
    had, old = name in own, own.get(name)
    setattr(owner, name, new)

    def undo() -> None:
        if had:
            setattr(owner, name, old)
        elif name in vars(owner):
            delattr(owner, name)

    _undo.append(undo)


def _numba_supported() -> bool:
    try:
        from numba import __version__ as v
    except ImportError:  # pragma: no cover
        return False
    try:
        major, minor = (int(x) for x in v.split(".")[:2])
    except ValueError:  # pragma: no cover - a development version string
        return False
    return (major, minor) in SUPPORTED_NUMBA


def installed() -> tuple[str, ...]:
    """The fixes in place: ``"one_copy"``, ``"no_second_copy"``, ``"ir_cache"``, ``"flag_values"``,
    ``"bit_set_liveness"``, ``"direct_list_vars"``, ``"light_blas_check"``, ``"optimise_once"`` (none where
    numba's source differs), ``"fewer_collections"``.

    ``"light_blas_check"`` is listed while it is in place or waiting for
    ``numba.np.linalg`` to be imported (it is patched then), not where that
    module was imported without it.
    """
    return tuple(f for f in _installed if f != "light_blas_check" or _light_blas_check_holds())


def install() -> tuple[str, ...]:
    """Apply the fixes that match this numba (idempotent); returns :func:`installed`.

    Opt-in: importing par4 or running a simulation applies none of them.  The
    ``par4`` command calls this before it compiles anything, and so does the
    test suite; a program that compiles par4's kernels often may too.  The
    fixes change process-wide numba internals (every numba compilation in
    the process goes through them, not only par4's) until :func:`uninstall`
    puts numba's own back.  Only with the numba releases of
    :data:`SUPPORTED_NUMBA`, and each only where numba's function has exactly
    the source par4 knows.  ``PAR4_NUMBA_FIXES=0`` in the environment leaves
    numba as it is.
    """
    if _installed or os.environ.get("PAR4_NUMBA_FIXES") == "0" or not _numba_supported():
        return installed()
    try:
        from numba.core import inline_closurecall as icc
    except ImportError:  # pragma: no cover - numba without the module: nothing to fix
        return installed()
    worker = icc.InlineWorker
    try:
        lines, first = inspect.getsourcelines(worker.inline_ir)
        src = textwrap.dedent("".join(lines))
    except (OSError, TypeError):  # pragma: no cover - no source (frozen numba)
        src, first = "", 1
    copies_input = _COPIES_ITS_INPUT in src
    if _BLOCKWISE_COPY in src:
        namespace: dict = {}
        # the same number of lines, placed at numba's own line numbers (tracebacks and getsource read right)
        fixed = "\n" * (first - 1) + src.replace(_BLOCKWISE_COPY, _ONE_COPY + "\n\n")
        no_second_copy = _UNUSED_COPY in fixed and _copy_is_discarded()
        if no_second_copy:
            fixed = fixed.replace(_UNUSED_COPY, _NO_UNUSED_COPY)
        code = compile(fixed, icc.__file__, "exec")
        exec(code, vars(icc), namespace)  # noqa: S102 - numba's own function, one statement changed
        _replace(worker, "inline_ir", namespace["inline_ir"])
        _installed.append("one_copy")
        if no_second_copy:
            _installed.append("no_second_copy")
    if copies_input and _body(worker.inline_function) == _INLINE_FUNCTION_BODY and _clear_after_compiling():
        _replace(worker, "inline_function", _caching_inline_function)
        _installed.append("ir_cache")
    for name, fix in (
        ("flag_values", _install_flag_values),
        ("bit_set_liveness", _install_bit_set_liveness),
        ("direct_list_vars", _install_direct_list_vars),
        ("light_blas_check", _install_light_blas_check),
        ("optimise_once", _install_optimise_once),
        ("fewer_collections", _collect_less_while_compiling),
    ):
        if fix():
            _installed.append(name)
    return installed()


def uninstall() -> None:
    """Put back everything :func:`install` replaced or registered (idempotent).

    numba's functions, methods and compile-event listeners are numba's own
    again, the finder that waited for ``numba.np.linalg`` is gone, and
    :func:`installed` is empty.  Code compiled meanwhile stays compiled (it
    is the same code).
    """
    while _undo:
        _undo.pop()()
    _installed.clear()
    _numbas_own.clear()
    _ir_cache.clear()


@contextmanager
def fixes():
    """The fixes of :func:`install` inside the block only; what was in place before is kept after."""
    had = bool(_installed)
    install()
    try:
        yield installed()
    finally:
        if not had:
            uninstall()


_VALUES_BODY = "return {k: getattr(self, k) for k in self.options}\n"
_HASH_BODY = "return hash(tuple(sorted(self.values())))\n"
_GETTER_BODY = "return self._values.get(name, option.default)\n"
_EQ_BODY = "if isinstance(other, TargetConfig):\nreturn self.values() == other.values()\nelse:\nreturn NotImplemented\n"


_OPTIMIZE_FUNCTIONS_BODY = """\
# Enforce data layout to enable layout-specific optimizations
ll_module.data_layout = self._codegen._data_layout
for func in ll_module.functions:
# Run function-level optimizations to reduce memory usage and improve
# module-level optimization.
fpm, pb = self._codegen._function_pass_manager()
k = f"Function passes on {func.name!r}"
with self._recorded_timings.record(k, pb):
fpm.run(func, pb)
"""

#: The qualified names of the functions whose LLVM IR numba optimises once (:func:`optimise_once`).
_OPTIMISED_ONCE: set[str] = set()


def optimise_once(qualname: str) -> None:
    """Have numba optimise the LLVM IR of the function named ``qualname`` once, in its final module.

    numba runs LLVM's function passes on each function as its IR is added to
    a library, then, once the callees are linked in, the cheap and the full
    module pipelines on the whole (``CPUCodeLibrary._optimize_functions`` and
    ``_optimize_final_module``).  For a kernel whose callees are all inlined
    and that counts no references (the single-run ``loop_body``,
    :func:`par4.simulation.kernels.loop_for`), the first round works on the
    one large function the module pipelines then optimise again: a large
    share of LLVM's time in a cold ``par4 simulate``, for the same numbers and the same
    speed (measured in ``docs/performance.md``; ``tests/test_compiling.py``
    holds a kernel compiled both ways to the same results).  Applies where
    the ``"optimise_once"`` fix is installed.
    """
    _OPTIMISED_ONCE.add(qualname)


def _install_optimise_once() -> bool:
    """numba's function passes skipped for the libraries of :data:`_OPTIMISED_ONCE` (their module passes run)."""
    try:
        from numba.core import codegen
    except ImportError:  # pragma: no cover
        return False
    cls = codegen.CPUCodeLibrary
    if _body(cls._optimize_functions) != _OPTIMIZE_FUNCTIONS_BODY:
        return False
    numbas = cls._optimize_functions

    def _optimize_functions(self, ll_module):
        """numba's function passes, except for a library to be optimised once (par4.compiling.optimise_once)."""
        if self.name in _OPTIMISED_ONCE:
            ll_module.data_layout = self._codegen._data_layout  # what numba's sets before its passes
            return None
        return numbas(self, ll_module)

    _replace(cls, "_optimize_functions", _optimize_functions)
    return True


def _copy_is_discarded() -> bool:
    """Whether each of numba's calls to the inliner discards the copy of the callee's IR it returns first.

    ``InlineWorker.inline_ir`` returns (an unmutated copy of the callee's IR,
    its blocks, the variables, the new blocks); numba's two callers
    (:data:`_INLINER_CALLERS`) keep only the new blocks, so the copy, a
    second ``deepcopy`` of the callee at every inlined call site, is made
    for nothing.  True where every
    call in those modules is written as par4 knows it.
    """
    import importlib
    import re

    for modname, call in _INLINER_CALLERS.items():
        try:
            src = inspect.getsource(importlib.import_module(modname))
        except (ImportError, OSError, TypeError):  # pragma: no cover
            return False
        flat = " ".join(src.replace("\\\n", " ").split())
        calls = len(re.findall(r"\.inline_(?:function|ir)\(", flat))
        if calls == 0 or flat.count(" ".join(call.split())) != calls:
            return False
    return True


def _install_flag_values() -> bool:
    """numba's compiler flags, hashed and compared without reading each option through its property.

    Typing looks up each call's implementation in a cache keyed by the
    compiler flags (``templates._get_impl``); every lookup hashes the flags
    and compares them with a stored key, and each of those builds a dict of
    all 50-odd options through their properties: about 2 million property
    calls for one cold single-run kernel.  The values are the same dict
    built from the options' storage directly, and the hash is the one numba
    computes (of the sorted option names: ``sorted`` of a dict sorts its
    keys), kept per class; two flags of one class that store the same
    options are equal without building either.  Installed only where
    numba's ``values``, ``__hash__`` and ``__eq__`` have the source par4
    knows and every option's property is numba's own.
    """
    try:
        from numba.core import targetconfig as tc
    except ImportError:  # pragma: no cover
        return False
    cls = tc.TargetConfig
    if _body(cls.values) != _VALUES_BODY or _body(cls.__hash__) != _HASH_BODY or _body(cls.__eq__) != _EQ_BODY:
        return False
    subclasses: list[Any] = [cls, *cls.__subclasses__()]
    for sub in subclasses:
        if sub is not cls and any(k in vars(sub) for k in ("values", "__hash__", "__eq__")):
            return False
        for name in sub.options:
            prop = getattr(sub, name, None)
            if not isinstance(prop, property) or prop.fget is None or _body(prop.fget) != _GETTER_BODY:
                return False
    hashes: dict = {}

    def values(self):
        """Returns a dict of all the values (par4: read from the options' storage, as their properties do)."""
        stored = self._values
        return {k: stored.get(k, o.default) for k, o in self.options.items()}

    def __hash__(self):
        h = hashes.get(type(self))
        if h is None:
            h = hashes[type(self)] = hash(tuple(sorted(self.options)))
        return h

    def __eq__(self, other):
        if isinstance(other, tc.TargetConfig):
            if type(self) is type(other):
                a, b = self._values, other._values
                if a == b:
                    return True  # the same options stored: the same values
                options = self.options  # type: ignore[attr-defined]  # numba sets it on each subclass
                for k in a.keys() | b.keys():  # an option stored in neither has its default in both
                    o = options.get(k)
                    if o is None:  # not an option of the class: numba's comparison
                        return self.values() == other.values()
                    x, y = a.get(k, o.default), b.get(k, o.default)
                    if not (x is y or x == y):  # dict equality's test
                        return False
                return True
            return self.values() == other.values()
        return NotImplemented

    _replace(cls, "values", values)
    _replace(cls, "__hash__", __hash__)
    _replace(cls, "__eq__", __eq__)
    return True


#: sha256 of the source of numba's ``analysis.compute_live_map`` (numba 0.68) that :func:`_live_map` computes.
_LIVE_MAP_SOURCE = "713c4c094977e93b7ade48a478eb9b94168786ad9b440906b8e95b7fc0487a2a"


def _live_map(cfg, blocks, var_use_map, var_def_map):
    """numba's ``compute_live_map`` on bit sets: the variables that must be alive at the entry of each block.

    The same two fix points as numba's (the variables defined or used on
    some path into a block; then each block's uses, pushed back to its
    predecessors where they reach them and are not defined there), over the
    same topological order and edges, each set of variable names held as
    the bits of one integer.  Both iterations grow their sets until a pass
    changes nothing, from the same start, so both end at the same least
    fix point; the result is the same dict (keys in the blocks' order) of
    the same sets.  numba's sets of all the variables that reach a block
    (2,200 of them in each of the single-run kernel's 166-191 blocks,
    at every analysis of its IR) made this one of the larger costs of a cold ``par4
    simulate``; on bits it is a small one.
    """
    index: dict[str, int] = {}

    def bits(names) -> int:
        m = 0
        for v in names:
            i = index.get(v)
            if i is None:
                i = index[v] = len(index)
            m |= 1 << i
        return m

    use = {k: bits(v) for k, v in var_use_map.items()}
    defs = {k: bits(v) for k, v in var_def_map.items()}
    topo = cfg.topo_order()
    succs = {k: [s for s, _ in cfg.successors(k)] for k in topo}
    preds = {k: [p for p, _ in cfg.predecessors(k)] for k in topo}
    reach: dict = {}  # block -> the variables defined or used on some path into it (numba's def_reach_map)
    changed = True
    while changed:
        changed = False
        for k in topo:
            old = reach.get(k, 0)
            r = old | defs[k] | use[k]
            if r != old:
                reach[k], changed = r, True
            for s in succs[k]:
                old = reach.get(s, 0)
                if old | r != old:
                    reach[s], changed = old | r, True
    live = {k: use[k] for k in blocks}
    changed = True
    while changed:
        changed = False
        for k in reversed(topo):
            for p in preds[k]:
                old = live[p]
                new = old | (live[k] & reach.get(p, 0) & ~defs[p])
                if new != old:
                    live[p], changed = new, True
    names = list(index)  # bit i is names[i]
    out = {}
    for k, m in live.items():
        found = set()
        if m:
            r = bin(m)[:1:-1]  # bit i at r[i]
            i = r.find("1")
            while i >= 0:
                found.add(names[i])
                i = r.find("1", i + 1)
        out[k] = found
    return out


def _install_bit_set_liveness() -> bool:
    """:func:`_live_map` in place of numba's ``compute_live_map``, where numba's has the source par4 knows.

    Replaced in ``numba.core.analysis`` and in every numba module loaded that
    imported it by name (later imports read the replacement).
    """
    import hashlib

    try:
        from numba.core import analysis
    except ImportError:  # pragma: no cover
        return False
    numbas = analysis.compute_live_map
    try:
        src = inspect.getsource(numbas)
    except (OSError, TypeError):  # pragma: no cover
        return False
    if hashlib.sha256(src.encode()).hexdigest() != _LIVE_MAP_SOURCE:
        return False
    for name, mod in list(sys.modules.items()):
        if name.startswith("numba.") and getattr(mod, "compute_live_map", None) is numbas:
            mod.compute_live_map = _live_map  # type: ignore[attr-defined]

    def undo() -> None:  # in every numba module that holds it, those imported since included
        for name, mod in list(sys.modules.items()):
            if name.startswith("numba.") and getattr(mod, "compute_live_map", None) is _live_map:
                mod.compute_live_map = numbas  # type: ignore[attr-defined]

    _undo.append(undo)
    return True


_REC_LIST_VARS_BODY = (
    "if isinstance(val, Var):\nreturn [val]\nelif isinstance(val, Inst):\nreturn val.list_vars()\n"
    "elif isinstance(val, (list, tuple)):\nlst = []\nfor v in val:\nlst.extend(self._rec_list_vars(v))\n"
    "return lst\nelif isinstance(val, dict):\nlst = []\nfor v in val.values():\n"
    "lst.extend(self._rec_list_vars(v))\nreturn lst\nelse:\nreturn []\n"
)


def _install_direct_list_vars() -> bool:
    """numba's ``Inst._rec_list_vars`` (the variables an IR statement reads or writes) without a call per field.

    numba's walks every field of a statement (its location, its constants,
    the functions it calls) through a recursive call with four
    ``isinstance`` tests, to find the ``ir.Var`` among them: 576,000 calls
    in a cold ``par4 simulate``, for the liveness and use-def analyses of
    every pass.  The replacement looks at each item of a list, tuple or
    dict itself: a variable is kept and a value of a type that holds no
    variable (exactly ``ir.Loc``, ``ir.Const``, a number, a string, a
    builtin function...) skipped, with no call; anything else goes through
    the recursion as before.  The same variables in the same order.
    Installed where numba's method has the source par4 knows.
    """
    import types

    try:
        from numba.core import ir
    except ImportError:  # pragma: no cover
        return False
    if _body(ir.Inst._rec_list_vars) != _REC_LIST_VARS_BODY:
        return False
    Var, Inst, Expr = ir.Var, ir.Inst, ir.Expr
    # exact types whose values numba's walk returns [] for: neither Var, Inst, list, tuple nor dict
    leaves = frozenset(
        {ir.Loc, ir.Const, ir.Arg, ir.Global, ir.FreeVar, ir.UndefinedType, str, int, float, bool, complex}
        | {bytes, type(None), types.BuiltinFunctionType, types.FunctionType}
    )

    def _rec_list_vars(self, val):
        """A recursive helper used to implement list_vars() in subclasses (par4: no call per plain field)."""
        if isinstance(val, Var):
            return [val]
        elif isinstance(val, Inst):
            return val.list_vars()
        elif isinstance(val, (list, tuple)):
            items = val
        elif isinstance(val, dict):
            items = list(val.values())
        else:
            return []
        lst = []
        for v in items:
            t = type(v)
            if t is Var:
                lst.append(v)
            elif t in leaves:
                continue
            elif t is Expr:
                lst.extend(v.list_vars())
            else:
                lst.extend(self._rec_list_vars(v))
        return lst

    _numbas_own["Inst._rec_list_vars"] = ir.Inst._rec_list_vars
    _replace(ir.Inst, "_rec_list_vars", _rec_list_vars)
    return True


_ENSURE_BLAS_BODY = (
    'try:\nimport scipy.linalg.cython_blas\nexcept ImportError:\nraise ImportError("scipy 0.16+ is required for '
    'linear algebra")\n_check_lapack_int_width()\n'
)
_CHECK_BLAS_SOURCE = """\
def _check_blas():
    # Checks if a BLAS is available so e.g. dot will work
    try:
        ensure_blas()
    except ImportError:
        return False
    return True


_HAVE_BLAS = _check_blas()
"""


def _blas_module_present() -> bool:
    """Whether scipy's ``scipy.linalg.cython_blas`` is there to import (its file), without importing scipy.linalg."""
    import importlib.machinery
    import importlib.util

    try:
        spec = importlib.util.find_spec("scipy")
    except (ImportError, ValueError):
        return False
    if spec is None or not spec.submodule_search_locations:
        return False
    suffixes = importlib.machinery.EXTENSION_SUFFIXES + importlib.machinery.SOURCE_SUFFIXES
    dirs = spec.submodule_search_locations
    return any((Path(d) / "linalg" / f"cython_blas{sfx}").is_file() for d in dirs for sfx in suffixes)


def _light_blas_check(linalg) -> None:
    """numba's ``ensure_blas`` answering the import-time check of ``numba.np.arraymath`` without importing scipy.linalg.

    ``numba.np.arraymath`` sets ``_HAVE_BLAS = _check_blas()`` when numba
    first loads its registries (the first compilation, or the first kernel
    loaded from the cache, in any process): ``ensure_blas()`` imports
    ``scipy.linalg.cython_blas``, and with it all of ``scipy.linalg`` (nothing
    of which par4 uses), only to learn whether it could.
    That one call is answered by whether the module's file is there, with
    numba's own check of its integer width; every other call (typing
    ``np.dot`` and numba's linear algebra) is numba's, which imports it.
    Where the file is there but cannot be imported (a broken scipy), numba
    would have set ``_HAVE_BLAS`` False and used its own inner product in
    ``np.correlate`` and ``np.convolve``; here those fail to compile with
    numba's "scipy 0.16+ is required for linear algebra" instead.
    """
    numbas = linalg.ensure_blas

    def ensure_blas():
        """numba's ``ensure_blas`` (par4: arraymath's check at import looks for the module without importing it)."""
        caller = sys._getframe(1)
        if caller.f_code.co_name == "_check_blas" and caller.f_globals.get("__name__") == "numba.np.arraymath":
            if not _blas_module_present():
                raise ImportError("scipy 0.16+ is required for linear algebra")
            linalg._check_lapack_int_width()
            return
        numbas()

    _numbas_own["linalg.ensure_blas"] = numbas
    _replace(linalg, "ensure_blas", ensure_blas)


class _PatchAfterImport:
    """A finder that lets module ``name`` be imported as usual, then calls ``then(module)``.

    It stays first on ``sys.meta_path`` until the module has been executed
    (a ``find_spec`` that imports nothing leaves it there), then leaves.
    """

    def __init__(self, name: str, then):
        self.name, self.then, self._finding = name, then, False

    def find_spec(self, name, path=None, target=None):
        if name != self.name or self._finding:
            return None
        import importlib.util

        self._finding = True  # the search below asks the finders again: this one declines
        try:
            spec = importlib.util.find_spec(name)
        finally:
            self._finding = False
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return None  # imported as usual, unpatched (installed() then does not list the fix)
        loader, finder = spec.loader, self

        class _Loader:
            """The module's own loader, which calls ``then`` once the module has been executed."""

            def create_module(self, spec):
                return loader.create_module(spec)

            def exec_module(self, module):
                loader.exec_module(module)
                if finder in sys.meta_path:
                    sys.meta_path.remove(finder)
                finder.then(module)

            def __getattr__(self, attr):  # get_source, get_code, is_package...: the loader's own
                return getattr(loader, attr)

        spec.loader = _Loader()  # type: ignore[assignment]
        return spec


def _light_blas_check_holds() -> bool:
    """Whether numba's BLAS check is par4's (patched), or will be (numba.np.linalg not imported, the finder waiting)."""
    if "linalg.ensure_blas" in _numbas_own:
        return True
    waiting = any(isinstance(f, _PatchAfterImport) and f.name == "numba.np.linalg" for f in sys.meta_path)
    return waiting and "numba.np.linalg" not in sys.modules


def _install_light_blas_check() -> bool:
    """:func:`_light_blas_check` in ``numba.np.linalg``, now or once it is imported, where numba's source is known."""
    import importlib.util

    if "numba.np.arraymath" in sys.modules:  # its check has run
        return False
    try:
        spec = importlib.util.find_spec("numba.np.arraymath")
        src = Path(spec.origin).read_text() if spec is not None and spec.origin else ""
    except (ImportError, OSError, ValueError):  # pragma: no cover
        return False
    # the check as par4 knows it, and arraymath's only use of ensure_blas (its import and the check)
    if _CHECK_BLAS_SOURCE not in src or src.count("ensure_blas") != 2:
        return False

    def patch(linalg) -> None:
        if _body(linalg.ensure_blas) == _ENSURE_BLAS_BODY and hasattr(linalg, "_check_lapack_int_width"):
            _light_blas_check(linalg)

    linalg = sys.modules.get("numba.np.linalg")
    if linalg is not None:
        patch(linalg)
        return "linalg.ensure_blas" in _numbas_own
    finder = _PatchAfterImport("numba.np.linalg", patch)
    sys.meta_path.insert(0, finder)  # type: ignore[arg-type]
    _undo.append(lambda: sys.meta_path.remove(finder) if finder in sys.meta_path else None)  # type: ignore[arg-type]
    return True


def _body(f) -> str:
    try:
        lines = inspect.getsource(f).splitlines()
    except (OSError, TypeError):  # pragma: no cover
        return ""
    body, in_doc, started = [], False, False
    for line in lines[1:]:
        s = line.strip()
        if not started and (s.startswith('"""') or in_doc):
            quotes = s.count('"""')
            in_doc = not in_doc if quotes == 1 else in_doc
            continue
        started = True
        if s:
            body.append(s)
    return "\n".join(body) + "\n"


#: (function, flags, pipeline) -> the callee's untyped IR, for the compilation under way.
_ir_cache: dict = {}


def _caching_inline_function(self, caller_ir, block, i, function, arg_typs=None):
    """numba's ``InlineWorker.inline_function``, the callee's untyped IR computed once per function in a compilation."""
    self.flags.enable_ssa = False  # what run_untyped_passes sets anyway (so the first site's key is the others')
    key = (function, self.flags.get_mangle_string(), self._compiler_pipeline)
    callee_ir = _ir_cache.get(key)
    if callee_ir is None:
        callee_ir = _ir_cache[key] = self.run_untyped_passes(function)
    # inline_ir copies the callee's IR before it changes anything (checked by install)
    freevars = function.__code__.co_freevars
    return self.inline_ir(caller_ir, block, i, callee_ir, freevars, arg_typs=arg_typs)


def _register_listener(event, listener) -> None:
    """A listener of numba's compile events, unregistered by :func:`uninstall`."""
    event.register("numba:compile", listener)
    _undo.append(lambda: event.unregister("numba:compile", listener))


def _clear_after_compiling() -> bool:
    """Empty the IR cache when the outermost compilation under way ends; False where numba has no such events."""
    try:
        from numba.core import event
    except ImportError:  # pragma: no cover
        return False

    class _ClearWhenDone(event.Listener):
        depth = 0

        def on_start(self, ev):
            self.depth += 1

        def on_end(self, ev):
            self.depth = max(0, self.depth - 1)
            if self.depth == 0:
                _ir_cache.clear()

    _register_listener(event, _ClearWhenDone())
    return True


#: Python's young-generation threshold while numba compiles, or while a study schedules its runs
#: (:func:`fewer_collections`).
COMPILE_GC_THRESHOLD = 200_000

_collect_depth = 0  # blocks of fewer collections open (the outermost saves and restores the thresholds)
_collect_saved: tuple[int, ...] = ()


def _collect_less() -> None:
    global _collect_depth, _collect_saved
    import gc

    if _collect_depth == 0:
        _collect_saved = gc.get_threshold()
        gc.set_threshold(max(_collect_saved[0], COMPILE_GC_THRESHOLD), *_collect_saved[1:])
    _collect_depth += 1


def _collect_as_before() -> None:
    global _collect_depth
    import gc

    _collect_depth = max(0, _collect_depth - 1)
    if _collect_depth == 0 and _collect_saved:
        gc.set_threshold(*_collect_saved)


@contextmanager
def fewer_collections():
    """Python's cyclic collector run less often inside the block (blocks may nest; the outermost restores).

    For work that allocates millions of short-lived objects and no lasting
    cycles: a numba compilation (IR, types, LLVM wrappers), a study's
    scheduling (Dask's messages, the rows).  With Python's default
    young-generation threshold (700 allocations) the collector walked them
    thousands of times, a visible share of a cold ``par4 simulate`` and of a
    study on Dask (docs/performance.md).  Inside the block the
    threshold is :data:`COMPILE_GC_THRESHOLD`; when the outermost block
    ends the process's own thresholds are put back.  Reference counting
    frees what is not in a cycle as before, and the collector still runs.
    """
    _collect_less()
    try:
        yield
    finally:
        _collect_as_before()


def _collect_less_while_compiling() -> bool:
    """The block of :func:`fewer_collections` around each numba compilation (nested ones share the outermost's).

    False where numba has no compile events.
    """
    try:
        from numba.core import event
    except ImportError:  # pragma: no cover
        return False

    class _FewerCollections(event.Listener):
        def on_start(self, ev):
            _collect_less()

        def on_end(self, ev):
            _collect_as_before()

    _register_listener(event, _FewerCollections())
    return True


#: The LLVM options :func:`unrolling` raises, with LLVM's own defaults, which it puts back.  Each is read by
#: value wherever LLVM uses it (``-unroll-threshold`` is not: once given, it overrides the target's and the
#: optimisation level's choice for the rest of the process), so putting the default back is the same as
#: never having set it.  The full-unroll threshold at -O3 (``aggressive``) and below (``default``), the
#: loop vectoriser's limit on run-time overlap checks, and its vector width (0: the target's choice).
_LLVM_DEFAULTS = {
    "unroll-threshold-aggressive": 300,
    "unroll-threshold-default": 150,
    "vectorize-memory-check-threshold": 128,
    "force-vector-width": 0,
}


@contextmanager
def target_option(name: str, flag: str):
    """A decorator option ``name`` that sets numba's compiler flag ``flag``, known to numba inside the block only.

    numba maps its decorator options (``@njit(nogil=True)``) to compiler flags
    through the class ``numba.core.cpu.CPUTargetOptions``; some flags have no
    option (``noalias``: the array arguments do not overlap).  Inside the
    block, under numba's compiler lock, the class has a mapping for ``name``;
    after it the class is as it was.  Options are read when a function is
    compiled, not when one is loaded from numba's cache, so a function
    decorated with ``name`` compiles inside such a block and loads anywhere.
    Yields False (and maps nothing) where numba has no such flag.
    """
    try:
        from numba.core.compiler import Flags
        from numba.core.compiler_lock import global_compiler_lock
        from numba.core.cpu import CPUTargetOptions
        from numba.core.options import TargetOptions
    except ImportError:  # pragma: no cover
        yield False
        return
    if not hasattr(Flags, flag):  # pragma: no cover - another numba
        yield False
        return
    with global_compiler_lock:
        added = name not in vars(CPUTargetOptions)
        if added:
            setattr(CPUTargetOptions, name, TargetOptions.Mapping(flag))
        try:
            yield True
        finally:
            if added:
                delattr(CPUTargetOptions, name)


def lane_width() -> int:
    """The lockstep loops' vector width: 8 doubles (512 bits) where numba's target has AVX-512, else 0.

    LLVM prefers 256-bit vectors on CPUs with AVX-512 (``prefer-256-bit``)
    and has no option to say otherwise for one function; forcing the loop
    vectoriser's width gives the lane loops 512-bit vectors (and 32 vector
    registers: the held stage spilled a third of its values at 256 bits),
    faster on one core (docs/performance.md).  0 elsewhere: LLVM's choice.
    The arithmetic of each sample is the same at any width (no value is
    combined across samples).
    """
    from numba.core import config

    features = getattr(config, "CPU_FEATURES", None)  # numba sets its config names at run time
    if features is None:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features().flatten()
    return 8 if "+avx512f" in str(features).split(",") else 0


@contextmanager
def unrolling(threshold: int = 20000, memory_checks: int = 100000):
    """LLVM's loop unrolling and vectorisation limits raised for the code numba generates inside the block.

    The lockstep kernel's loops over the samples vectorise only if their
    loop over the arms (a constant trip count: one entry per arm of a tuple)
    is unrolled first, and its body, the model terms of an arm, is ten
    times larger than what LLVM fully unrolls by default (``threshold``).
    The loop that stores J_m, M and C then writes 30 rows of three arrays
    whose distance LLVM cannot prove, so it checks at run time, once per
    loop, that they do not overlap: more checks than the vectoriser allows
    by default (``memory_checks``).  Where the target has AVX-512 the loops
    get 512-bit vectors (:func:`lane_width`).  These limits are process-wide LLVM
    options: they are raised for the block while it holds numba's compiler
    lock (reentrant: no other thread compiles meanwhile, and a compilation
    inside the block may start another), then LLVM's defaults are put back
    (:data:`_LLVM_DEFAULTS`), so code compiled afterwards is optimised as it
    would have been.  The values computed do not change (neither unrolling
    nor vectorising reorders an operation here: no reduction runs across
    the samples).
    """
    import llvmlite.binding as llvm
    from numba.core.compiler_lock import global_compiler_lock

    raised = {
        "unroll-threshold-aggressive": int(threshold),
        "unroll-threshold-default": int(threshold),
        "vectorize-memory-check-threshold": int(memory_checks),
        "force-vector-width": lane_width(),
    }
    with global_compiler_lock:
        for name, value in raised.items():
            llvm.set_option("par4", f"-{name}={value}")
        try:
            yield
        finally:
            for name, value in _LLVM_DEFAULTS.items():
                llvm.set_option("par4", f"-{name}={value}")
