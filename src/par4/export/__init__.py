"""A tuned controller as a C library for a real-time target, checked against the simulation.

:func:`export_controller` compiles a scenario's controller (the law's own
source, with forward kinematics from the encoders, the velocity estimate,
the model terms, the distribution and the saturation of the loop) through
numba and llvmlite into object code for the host, AArch64 Linux or an ARM
Cortex-M7, wraps it in a small C interface (``par4_controller.h``) and
writes it with a manifest and an example loop.  :class:`Library` loads a
host build through ctypes; :func:`replay` feeds it a recorded run's
measured angles; :func:`run_in_loop` runs it as the controller of the
MuJoCo plant.  See ``docs/deploy.md``.
"""

from par4.export.build import TARGETS, BuildError
from par4.export.library import (
    Library,
    benchmark,
    export_controller,
    qemu_aarch64,
    read_manifest,
    reference_step,
    relative_error,
    replay,
    replay_native,
    replay_rows,
    run_in_loop,
)

__all__ = [
    "TARGETS",
    "BuildError",
    "Library",
    "benchmark",
    "export_controller",
    "qemu_aarch64",
    "read_manifest",
    "reference_step",
    "relative_error",
    "replay",
    "replay_native",
    "replay_rows",
    "run_in_loop",
]
