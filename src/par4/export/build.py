"""Building the exported controller: the law's source -> numba -> LLVM IR -> object code per target -> a C library.

The route (one compilation, three targets):

1. :mod:`par4.export.kernel`'s ``init`` and ``step`` are copied with the
   export's constants bound as globals (robot, gains, control period,
   saturation, the reference table), the law, the loop's ``command`` and the
   distribution inlined, and compiled by numba in the loop body's mode
   (``_nrt=False, no_cpython_wrapper=True, no_cfunc_wrapper=True``): no
   Python wrapper, no reference counts, so no atomics and no runtime.
2. The two functions' LLVM IR (numba's, optimised for this host) is linked
   into one module, the functions renamed ``par4_kernel_init`` /
   ``par4_kernel_step`` and hidden; the module's declarations are checked:
   only LLVM intrinsics and libm (plus the ``memset``/``memcpy`` any C
   compiler's output may call) are accepted.
3. For each target an llvmlite target machine (x86-64, AArch64, ARM
   Cortex-M7) re-runs LLVM's O2 pipeline with that target's cost model on
   the (target-neutral) IR, then emits an object; a C shim
   (``par4_controller.c``: the public symbols, the fault strings, the
   state size) is compiled by the target's gcc and linked with it.

Why optimise again per target: numba's passes ran with the host's cost
model (vector widths, unrolling); for the Cortex-M7, which has no double
SIMD, and AArch64 (2-wide), the target's own pipeline picks its own
unrolling and vectorisation.  None of numba's IR carries fast-math flags,
so re-optimising changes no number (LLVM reassociates and contracts
floating point only under those flags); the replay tests check it.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from par4.errors import ConfigError, LawError

__all__ = [
    "TARGETS",
    "Target",
    "BuildError",
    "compile_ir",
    "emit_object",
    "check_declarations",
    "toolchain",
    "ALLOWED_SYMBOLS",
]


class BuildError(ConfigError):
    """A controller that cannot be exported (its law, or the target's toolchain)."""


@dataclass(frozen=True)
class Target:
    """A target: its LLVM triple, CPU and features, the gcc and binutils prefix, the build's form."""

    name: str
    triple: str
    cpu: str
    features: str
    prefix: str  # gcc, ar, nm... of the target: prefix + "gcc"
    cflags: tuple
    bare_metal: bool
    reloc: str


def _host() -> Target:
    import llvmlite.binding as llvm

    return Target(
        "host",
        llvm.get_process_triple(),
        llvm.get_host_cpu_name(),
        llvm.get_host_cpu_features().flatten(),
        "",
        ("-O2", "-fPIC"),
        False,
        "pic",
    )


#: The targets, by ``--target`` name (host: this machine's CPU, as ``-march=native``).
TARGETS = {
    "host": None,  # built lazily (the host's CPU name and features)
    "aarch64-linux-gnu": Target(
        "aarch64-linux-gnu",
        "aarch64-unknown-linux-gnu",
        "generic",
        "",
        "aarch64-linux-gnu-",
        ("-O2", "-fPIC"),
        False,
        "pic",
    ),
    "thumbv7em-none-eabihf": Target(
        "thumbv7em-none-eabihf",
        "thumbv7em-none-unknown-eabihf",
        "cortex-m7",
        "+fp-armv8d16",
        "arm-none-eabi-",
        ("-O2", "-mcpu=cortex-m7", "-mthumb", "-mfpu=fpv5-d16", "-mfloat-abi=hard", "-ffreestanding"),
        True,
        "static",
    ),
}


def target(name: str) -> Target:
    if name not in TARGETS:
        raise ConfigError(f"--target {name!r}: choose one of {', '.join(TARGETS)}")
    t = TARGETS[name]
    return _host() if t is None else t


#: Functions the library may need from outside: libm, and what any C compiler's output may call.
ALLOWED_SYMBOLS = frozenset(
    "sin cos tan asin acos atan atan2 sinh cosh tanh exp exp2 expm1 log log2 log10 log1p pow sqrt cbrt hypot "
    "sincos fabs floor ceil trunc round rint nearbyint fmod fmin fmax copysign fma ldexp frexp "
    "memset memcpy memmove memcmp".split()
)


def compiler_runtime(name: str, t: Target) -> bool:
    """Whether ``name`` is a helper of the compiler's own runtime (libgcc's ARM EABI functions on bare metal)."""
    return t.bare_metal and name.startswith("__aeabi_")


def toolchain(t: Target, what: str = "gcc") -> str:
    """The path of the target's ``gcc`` (or ``ar``, ``nm``, ``size``, ``ld``); BuildError naming the package."""
    exe = t.prefix + what
    path = shutil.which(exe)
    if path is None:
        pkg = {
            "aarch64-linux-gnu-": "gcc-aarch64-linux-gnu",
            "arm-none-eabi-": "gcc-arm-none-eabi and libnewlib-arm-none-eabi",
            "": "gcc (build-essential)",
        }[t.prefix]
        raise BuildError(
            f"--target {t.name}: {exe} is not installed; install Debian's {pkg}, or choose another target "
            f"({', '.join(TARGETS)})"
        )
    return path


def with_globals(f, g: dict, name: str):
    """A copy of function f reading its globals from g, named ``name``."""
    code = f.__code__.replace(co_name=name, co_qualname=name)
    new = types.FunctionType(code, g, name, f.__defaults__, f.__closure__)
    new.__module__ = f.__module__
    new.__qualname__ = name
    return new


@dataclass
class Compiled:
    """The kernels' LLVM IR (one module), and the Python functions they were compiled from."""

    ir: str
    functions: dict  # the bound Python copies (init_arrays, step_arrays, ...), for the interpreted reference
    globals: dict


def compile_ir(
    constants: dict, law, distribution, tag: str, update=None, update_after: bool = True, torque: bool = False
) -> Compiled:
    """numba-compile init and step for the export's constants; their IR linked into one module.

    ``update``, ``update_after``, ``torque``: a law with a state (its update,
    run after the command or before it, on the motor angles), bound as the
    loop binds it (:func:`par4.simulation.kernels.law_globals`); the step then
    calls the loop's ``stateful_command``.

    Raises BuildError (a LawError's words) for a law numba cannot compile in
    the loop body's mode, or whose code calls anything outside libm.
    """
    from numba import njit
    from numba import types as nt
    from numba.core.errors import NumbaError, UnsupportedBytecodeError

    from par4.export import kernel as K
    from par4.simulation import loop
    from par4.simulation.kernels import law_globals

    opts: dict[str, Any] = {"error_model": "numpy", "inline": "always"}

    def inlined(f, name, g=None):
        py = getattr(f, "py_func", f)
        return njit(**opts)(with_globals(py, py.__globals__ if g is None else g, f"{name}__{tag}"))

    cg = dict(vars(loop))
    roles = iter(("law", "update"))  # law_globals wraps the law, then the update
    cg.update(law_globals(law, update, update_after, torque, lambda f: inlined(f, next(roles))))
    cg["DISTRIBUTE"] = inlined(distribution, "distribute")
    g = dict(vars(K))
    g.update(constants)
    if update is None:
        g["COMMAND"] = njit(**opts)(with_globals(loop.command, cg, f"command__{tag}"))  # type: ignore[call-overload]
    else:
        # the loop's own helper it calls, compiled as the loop compiles it (par4.simulation.loop.LOOP_FUNCTIONS)
        cg["first_nonfinite"] = njit(**opts)(with_globals(loop.first_nonfinite, cg, f"first_nonfinite__{tag}"))  # type: ignore[call-overload]
        copy = with_globals(loop.stateful_command, cg, f"stateful_command__{tag}")
        g["STATE_COMMAND"] = njit(**opts)(copy)  # type: ignore[call-overload]
    pyfuncs = {}
    for f in K.KERNEL_FUNCTIONS:
        pyfuncs[f.__name__] = with_globals(f, g, f"{f.__name__}__{tag}")
    for name in ("forward_kinematics_into", "init_arrays", "sample", "step_arrays"):
        g[name] = njit(**opts)(pyfuncs[name])  # type: ignore[call-overload]
    P = nt.CPointer(nt.float64)
    entry = {"error_model": "numpy", "_nrt": False, "no_cpython_wrapper": True, "no_cfunc_wrapper": True}
    sigs = {"init_kernel": nt.int64(P, P, P), "step_kernel": nt.int64(P, nt.float64, P, P, P)}
    irs = {}
    try:
        for name, sig in sigs.items():
            d = njit(sig, **entry)(with_globals(getattr(K, name), g, f"{name}__{tag}"))  # type: ignore[call-overload]
            ov = next(iter(d.overloads.values()))
            irs[name] = (ov.library.get_llvm_str(), ov.fndesc.mangled_name)
    except (NumbaError, UnsupportedBytecodeError, LawError) as exc:
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
        raise BuildError(
            f"the law cannot be compiled without allocation or the Python runtime (numba in nopython mode, "
            f"no reference counting): {first}; an exported law may use only numbers and the arrays it is "
            "given, and call only @njit functions of the same kind"
        ) from None
    return Compiled(_link(irs), pyfuncs, g)


_INTRINSIC = re.compile(r"^llvm\.(\w+?)(\.[fpiv]\w*)*$")


def _link(irs: dict) -> str:
    """One module holding par4_kernel_init and par4_kernel_step (renamed, hidden) and what they use."""
    import llvmlite.binding as llvm

    mods = []
    for name, (ir, mangled) in irs.items():
        m = llvm.parse_assembly(ir)
        fn = m.get_function(mangled)
        fn.name = "par4_kernel_" + name.split("_")[0]
        for other in m.functions:  # anything else numba left defined: private to the module
            if not other.is_declaration and other.name != fn.name:
                other.linkage = "internal"
        mods.append(m)
    out = mods[0]
    for m in mods[1:]:
        out.link_in(m)
    for name in ("par4_kernel_init", "par4_kernel_step"):
        f = out.get_function(name)
        f.visibility = "hidden"
    text = str(out)
    # numba's host attributes, if any: the target machine supplies its own
    text = re.sub(r'\s*"target-(cpu|features)"="[^"]*"', "", text)
    return text


def check_declarations(ir: str) -> list[str]:
    """The external functions the IR calls, after mapping LLVM's math intrinsics to libm; BuildError for others."""
    names = re.findall(r"^declare [^@]*@([\w.$\"]+)\(", ir, re.M)
    out, bad = [], []
    for n in names:
        n = n.strip('"')
        m = _INTRINSIC.match(n)
        base = m.group(1) if m else n
        if m and base in ("memset", "memcpy", "memmove"):
            out.append(base)
        elif m and base in ("fabs", "sqrt", "copysign", "fma", "fmuladd", "floor", "ceil", "trunc", "rint"):
            out.append(base)  # usually an instruction; else libm
        elif m and base in ALLOWED_SYMBOLS:
            out.append(base)
        elif m and base in ("lifetime", "assume", "expect", "smax", "smin", "umax", "umin", "abs", "minnum", "maxnum"):
            continue
        elif not m and n in ALLOWED_SYMBOLS:
            out.append(n)
        else:
            bad.append(n)
    if bad:
        raise BuildError(
            f"the compiled law calls {', '.join(sorted(set(bad)))}: outside libm (an allocation, numba's runtime "
            "or the Python API); an exported law may use only numbers and the arrays it is given"
        )
    return sorted(set(out))


def emit_object(ir: str, t: Target, optimise: bool = True) -> bytes:
    """Object code for target t from the module's IR (re-optimised with the target's O2 pipeline)."""
    import llvmlite.binding as llvm

    llvm.initialize_all_targets()
    llvm.initialize_all_asmprinters()
    tm = llvm.Target.from_triple(t.triple).create_target_machine(
        cpu=t.cpu, features=t.features, opt=2, reloc=t.reloc, codemodel="default"
    )
    mod = llvm.parse_assembly(ir)
    mod.triple = t.triple
    mod.data_layout = str(tm.target_data)
    mod.verify()
    if optimise:
        pto = llvm.create_pipeline_tuning_options(speed_level=2)
        pb = llvm.create_pass_builder(tm, pto)
        pm = pb.getModulePassManager()
        pm.run(mod, pb)
    return tm.emit_object(mod)


def run_tool(args: list, what: str) -> str:
    """Run a toolchain command; BuildError with its output when it fails."""
    p = subprocess.run([str(a) for a in args], capture_output=True, text=True)
    if p.returncode != 0:
        raise BuildError(f"{what} failed ({' '.join(map(str, args[:3]))} ...): {(p.stderr or p.stdout).strip()[:2000]}")
    return p.stdout


def undefined_symbols(path: Path, t: Target) -> list[str]:
    """The symbols an object or library needs from outside (undefined in every member, ``nm``)."""
    out = run_tool([toolchain(t, "nm"), path], "nm")
    undefined: set[str] = set()
    defined: set[str] = set()
    for ln in out.splitlines():
        parts = ln.split()
        if len(parts) >= 2 and not ln.endswith(":"):
            name = parts[-1].split("@")[0]
            (undefined if parts[-2] == "U" else defined).add(name)
    return sorted(undefined - defined)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def source_fingerprint(law, distribution, *more) -> str:
    """sha256 of par4's sources the library is compiled from and the law's (distribution's, update's) sources."""
    import inspect

    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]
    for sub in ("model", "control", "simulation", "export"):
        for f in sorted((root / sub).glob("*.py")):
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    for fn in (law, distribution, *more):
        py = getattr(fn, "py_func", fn)
        try:
            h.update(Path(inspect.getfile(py)).read_bytes())
        except (OSError, TypeError):
            h.update(py.__code__.co_code)
    return h.hexdigest()


def write_json(path: Path, data: dict) -> None:
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        raise TypeError(type(o).__name__)

    path.write_text(json.dumps(data, indent=2, default=default) + "\n")
