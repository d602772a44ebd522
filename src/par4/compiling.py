"""Faster compilation of par4's kernels: two fixes to numba's inliner, applied where numba's source is the one known.

par4's closed loop is one numba kernel with every law, model term and plant
hook inlined at numba's IR level (``inline="always"``: a call passes each
array as a 7-word struct, a quarter of a step).  numba's inliner spends most
of a cold compilation on two things that do not depend on the code inlined:

* **Copying the callee's IR block by block.**  ``InlineWorker.inline_ir``
  deep-copies each block on its own, and each block refers to the function's
  scope, which holds every variable of the function, so the scope is copied
  once per block: blocks x variables, a million ``ir.Var`` copies for the
  loop.  :func:`install` copies the blocks in one ``deepcopy`` (one memo), so
  the scope is copied once and shared by the blocks, as in the original IR.
* **Running the callee's untyped pipeline at every call site.**
  ``InlineWorker.inline_function`` compiles the callee's bytecode to IR
  again for each site (the model terms are inlined at three sites, the law
  at up to five).  :func:`install` keeps the IR of each (function, compiler
  flags) pair for the next site; ``inline_ir`` copies it before it changes
  anything, as it always did.

The compiled code is the same (the tests hold every kernel bit for bit to
the interpreted engine and to each other); only the compiler's own work
shrinks: a cold ``par4 simulate`` 13.1 s -> 9.8 s on this machine
(``docs/performance.md``).  Each fix is applied only if numba's function has
exactly the source par4 knows (that of numba 0.68); with a numba whose source
differs, par4 compiles the same kernels as slowly as before.
:mod:`par4.model.terms` installs them when it is imported, before anything
compiles.
"""

from __future__ import annotations

import copy
import inspect
import os
import textwrap
from collections import OrderedDict

__all__ = ["install", "installed"]

_BLOCKWISE_COPY = """\
        for block_label, block in the_ir.blocks.items():
            new_block = copy.deepcopy(the_ir.blocks[block_label])
            kernel_copy.blocks[block_label] = new_block
"""
_ONE_COPY = "        kernel_copy.blocks = copy.deepcopy(the_ir.blocks)\n"

_INLINE_FUNCTION_BODY = """\
callee_ir = self.run_untyped_passes(function)
freevars = function.__code__.co_freevars
return self.inline_ir(caller_ir, block, i, callee_ir, freevars,
arg_typs=arg_typs)
"""

#: Untyped IR kept per (function, flags, target): enough for the callees of the kernels compiled at a time.
_IR_CACHE_SIZE = 256

_installed: list[str] = []


def installed() -> tuple[str, ...]:
    """The fixes in place: ``"one_copy"``, ``"ir_cache"`` (none with a numba whose source differs)."""
    return tuple(_installed)


def install() -> tuple[str, ...]:
    """Apply the fixes that match this numba (idempotent); returns :func:`installed`.

    ``PAR4_NUMBA_FIXES=0`` in the environment leaves numba as it is.
    """
    if _installed or os.environ.get("PAR4_NUMBA_FIXES") == "0":
        return installed()
    try:
        from numba.core import inline_closurecall as icc
    except ImportError:  # pragma: no cover - numba without the module: nothing to fix
        return installed()
    worker = icc.InlineWorker
    try:
        src = textwrap.dedent(inspect.getsource(worker.inline_ir))
    except (OSError, TypeError):  # pragma: no cover - no source (frozen numba)
        src = ""
    if _BLOCKWISE_COPY in src:
        namespace: dict = {}
        code = compile(src.replace(_BLOCKWISE_COPY, _ONE_COPY), icc.__file__, "exec")
        exec(code, vars(icc), namespace)  # noqa: S102 - numba's own function, one statement changed
        worker.inline_ir = namespace["inline_ir"]  # type: ignore[method-assign]
        _installed.append("one_copy")
    if _body(worker.inline_function) == _INLINE_FUNCTION_BODY:
        worker.inline_function = _caching_inline_function  # type: ignore[method-assign]
        _installed.append("ir_cache")
    return installed()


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


_ir_cache: OrderedDict = OrderedDict()


def _caching_inline_function(self, caller_ir, block, i, function, arg_typs=None):
    """numba's ``InlineWorker.inline_function``, the callee's untyped IR computed once per function and flags."""
    key = (function, self.flags.get_mangle_string(), id(self.targetctx), self._compiler_pipeline)
    callee_ir = _ir_cache.get(key)
    if callee_ir is None:
        callee_ir = self.run_untyped_passes(function)
        _ir_cache[key] = callee_ir
        if len(_ir_cache) > _IR_CACHE_SIZE:
            _ir_cache.popitem(last=False)
    else:
        _ir_cache.move_to_end(key)
    # inline_ir copies the callee's IR before it changes anything
    freevars = function.__code__.co_freevars
    return self.inline_ir(caller_ir, block, i, copy.copy(callee_ir), freevars, arg_typs=arg_typs)
