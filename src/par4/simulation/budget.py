"""The memory a run will allocate, estimated before it starts, and the budget it must fit.

A run allocates its recorded series (N samples of 33 float64 columns, plus
a constraint-violation column on the MuJoCo plant), the tabulated reference
((2N + 3) x 9 floats, compiled engine) and, on the MuJoCo plant, its delay
queue (``delay`` torque vectors).  The reference (NumPy) engine and the
MuJoCo plant build their series as lists of per-sample tuples, several times
the packed size; the estimate counts that overhead.

The series is recorded at full resolution by the engines and decimated
afterwards (``Settings.record_every``, applied in
:class:`~par4.simulation.results.SimulationResult`), so the estimate counts
every sample whatever ``record_every`` is: it bounds the peak of the run.

The budget is ``Settings.memory_budget`` bytes when set, otherwise
:data:`DEFAULT_FRACTION` of the memory available now (``MemAvailable`` of
``/proc/meminfo``, or ``os.sysconf`` where there is none).
"""

from __future__ import annotations

import os
import time

from par4.errors import ConfigError

__all__ = [
    "estimate_bytes",
    "available_memory",
    "default_budget",
    "check_budget",
    "check_explicit_budget",
    "format_bytes",
    "total_memory",
    "keep_freed_memory",
    "freed_memory_kept",
    "DEFAULT_FRACTION",
    "SERIES_COLUMNS",
    "MMAP_THRESHOLD",
    "TRIM_THRESHOLD",
]

#: Fraction of the available memory one run may use by default.
DEFAULT_FRACTION = 0.5
#: float64 columns of a recorded sample: t, X, V, A, X_ref, V_ref, A_ref (3 each), tau_cmd, tau, q, qd (4 each),
#: V and V' of the Lyapunov function.
SERIES_COLUMNS = 1 + 6 * 3 + 4 * 4 + 2
#: Bytes per sample of a series built as a list of per-sample tuples of small arrays (reference engine, MuJoCo).
_LIST_BYTES_PER_SAMPLE = 1500

_cache: tuple[float, int] | None = None

#: glibc malloc's thresholds that :func:`keep_freed_memory` sets: allocations below MMAP_THRESHOLD come from
#: the heap (32 MiB, the largest glibc accepts on 64-bit), whose freed top is given back to the system only
#: above TRIM_THRESHOLD.
MMAP_THRESHOLD = 32 * 2**20
TRIM_THRESHOLD = 256 * 2**20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
_tuned: bool | None = None


def keep_freed_memory() -> bool:
    """Let glibc's malloc keep a run's freed series for the next run (once per process); whether it applies.

    A run's recorded series (37 float64 columns a sample: 3 MB for a 1 s run
    at 10 kHz) are new NumPy arrays each time.  glibc serves an array above
    its mmap threshold (128 KiB at first) with fresh pages, and gives the
    heap's freed top back to the system above its trim threshold, so each run
    of a process that does little else faults all of its output pages in
    again: several hundred page faults for the paper's scenario, a sizeable
    share of a step (docs/performance.md).  With the thresholds at
    :data:`MMAP_THRESHOLD` and :data:`TRIM_THRESHOLD` the pages stay mapped
    and the next run reuses them.  The process then keeps up to
    TRIM_THRESHOLD bytes of freed memory, which its later allocations reuse.
    Only where the C library is glibc; ``PAR4_MALLOC_TUNING=0`` in the
    environment leaves the allocator as it is.

    Opt-in, as it changes the allocator of the whole process: the ``par4``
    command calls it once before it runs anything; a library user who runs
    many simulations in one process may call it too.  Nothing else in par4
    does.
    """
    global _tuned
    if _tuned is None:
        _tuned = False
        try:
            glibc = (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith("glibc")
        except (AttributeError, ValueError, OSError):  # not glibc (macOS, musl, Windows)
            glibc = False
        if glibc and os.environ.get("PAR4_MALLOC_TUNING", "1") != "0":
            import ctypes

            try:
                mallopt = ctypes.CDLL(None).mallopt
                _tuned = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
                    mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
                )
            except (OSError, AttributeError):
                _tuned = False
    return _tuned


def freed_memory_kept() -> bool:
    """Whether :func:`keep_freed_memory` has tuned this process's allocator."""
    return bool(_tuned)


def available_memory() -> int:
    """Bytes of memory available to a new allocation now (cached for a second)."""
    global _cache
    now = time.monotonic()
    if _cache is not None and now - _cache[0] < 1.0:
        return _cache[1]
    avail = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = 8 * 2**30  # no way to know: assume a small machine
    _cache = (now, int(avail))
    return int(avail)


def default_budget() -> int:
    """:data:`DEFAULT_FRACTION` of :func:`available_memory`, in bytes."""
    return int(DEFAULT_FRACTION * available_memory())


def estimate_bytes(settings, mujoco=None) -> dict[str, float]:
    """What a run with these settings allocates, by part, in bytes (floats: may exceed any int size).

    Parameters
    ----------
    settings : Settings
    mujoco : MujocoOptions, optional
        The MuJoCo options, counted when ``settings.plant == "mujoco"``.

    Returns
    -------
    dict
        ``series``, ``reference``, ``delay`` and ``total`` [bytes].
    """
    N = settings.duration / settings.dt + 1.0  # a float: 1e300 steps must not overflow
    compiled = settings.plant == "model" and settings.method == "rk4" and settings.engine == "compiled"
    if compiled:
        series = N * SERIES_COLUMNS * 8.0
        reference = (2.0 * N + 3.0) * 9 * 8.0
    else:
        series = N * (_LIST_BYTES_PER_SAMPLE + SERIES_COLUMNS * 8.0 + (8.0 if settings.plant == "mujoco" else 0.0))
        reference = 0.0
    delay = 0.0
    if settings.plant == "mujoco" and mujoco is not None:
        delay = float(mujoco.delay) * (4 * 8.0 + 120.0)  # a deque of small arrays
    return {"series": series, "reference": reference, "delay": delay, "total": series + reference + delay}


def format_bytes(b: float) -> str:
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if b >= scale:
            return f"{b / scale:.3g} {unit}"
    return f"{b:.0f} B"


def total_memory() -> int | None:
    """Bytes of physical memory of this machine (``os.sysconf``), or None where it cannot say."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_explicit_budget(budget: float | None, where: str = "simulation.memory_budget") -> None:
    """Refuse an explicit budget larger than the machine's memory: it would let a run grow past what there is."""
    total = total_memory()
    if budget is not None and total is not None and budget > total:
        raise ConfigError(
            f"{where} = {budget!r}: more than this machine's memory ({format_bytes(total)}); a budget bounds what a "
            f"run may allocate: give at most {total:.4g} bytes, or leave it out (the default: {DEFAULT_FRACTION:g} "
            "of the memory available)"
        )


def check_budget(settings, mujoco=None) -> None:
    """Refuse (ConfigError) a run whose estimate exceeds the budget, with the estimate and what to change."""
    check_explicit_budget(settings.memory_budget)
    est = estimate_bytes(settings, mujoco)
    budget = settings.memory_budget if settings.memory_budget is not None else default_budget()
    if est["total"] <= budget:
        return
    parts = ", ".join(f"{k} {format_bytes(v)}" for k, v in est.items() if k != "total" and v > 0)
    where = (
        ("simulation.memory_budget = " + repr(settings.memory_budget))
        if settings.memory_budget is not None
        else f"the default budget, {DEFAULT_FRACTION:g} of the {format_bytes(available_memory())} available"
    )
    steps = settings.duration / settings.dt
    raise ConfigError(
        f"simulation.duration = {settings.duration!r}, simulation.dt = {settings.dt!r}: the run would allocate "
        f"about {format_bytes(est['total'])} ({steps:.4g} steps; {parts}), more than {where} "
        f"({format_bytes(budget)}); shorten the duration, lengthen dt"
        + (", reduce mujoco.delay" if est["delay"] > budget / 2 else "")
        + " or raise simulation.memory_budget [bytes]"
    )
