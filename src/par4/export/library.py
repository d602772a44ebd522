"""Exporting a scenario's controller into a directory, loading the host library, replaying a run through it."""

from __future__ import annotations

import ctypes
import json
import math
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from par4 import __version__
from par4.errors import ConfigError
from par4.export import build, csource
from par4.export import kernel as K
from par4.io import atomic_directory

__all__ = [
    "export_controller",
    "Library",
    "reference_step",
    "replay",
    "replay_rows",
    "replay_native",
    "benchmark",
    "run_in_loop",
    "LIB_NAME",
]

LIB_NAME = "par4_controller"


def _prepared(scenario):
    """The scenario checked and packed as the simulation packs it (:func:`par4.simulation.engine.prepare`)."""
    from par4.simulation.engine import prepare

    if scenario.settings.hold_steps == 0:
        raise ConfigError("simulation.control_dt = 0: an exported controller is sampled; give control_dt >= dt")
    return prepare(scenario)


def export_constants(scenario, prepared=None) -> dict:
    """The globals the kernel reads, fixed by the scenario: robot, gains, period, saturation, reference, start.

    They are the simulation's own (:func:`par4.simulation.engine.prepare`):
    its constants (with the robot's gravity and friction, where it has
    them), its reference table at the controller's samples (with the motor
    angles and rates for a law on them), its start and a law's initial state.
    """
    p = _prepared(scenario) if prepared is None else prepared
    s, robot = scenario.settings, scenario.robot
    hold = s.hold_steps
    rows = np.ascontiguousarray(p.ref[0 : 2 * s.n_steps + 1 : 2 * hold])  # the controller's samples t = j hold dt
    stateful = p.update is not None
    law_len = int(p.state0.size)
    c = dict(K.bindings(robot.n, law_len, int(rows.shape[1]), stateful))
    c.update(
        GEO=np.ascontiguousarray(p.geo),
        CONSTS=np.ascontiguousarray(p.consts),
        GAINS=np.ascontiguousarray(p.gains),
        SAT=int(p.sat),
        REF=rows,
        N_REF=int(rows.shape[0]),
        PERIOD=float(hold * s.dt),
        V_START=np.asarray(p.V0, dtype=float),
        X_START=np.asarray(p.X0, dtype=float),
        STATE0=np.ascontiguousarray(p.state0, dtype=float) if stateful else np.zeros(0),
    )
    return c


def _law_options(prepared) -> dict:
    """How the loop runs the law: its update (None: no state), update_after, torque (on the motor angles)."""
    return {"update": prepared.update, "update_after": prepared.update_after, "torque": prepared.torque}


def _compiled(scenario):
    p = _prepared(scenario)
    law, dist = p.law, p.distribution
    consts = export_constants(scenario, p)
    extra = () if p.update is None else (p.update,)
    fp = build.source_fingerprint(law, dist, *extra)
    tag = "x" + fp[:10]
    return build.compile_ir(consts, law, dist, tag, **_law_options(p)), consts, fp, law


def export_controller(scenario, out, target: str = "host", *, overwrite: bool = False) -> dict:
    """Compile the scenario's controller into a C library in directory ``out``; returns the manifest.

    ``out`` must not exist; it is written atomically (built beside it and
    renamed), so a refusal or a failed build leaves nothing.  ``target`` is
    one of :data:`par4.export.build.TARGETS`.
    """
    t = build.target(target)
    out = Path(out)
    if out.exists() and not overwrite:
        raise ConfigError(f"--out {str(out)!r}: exists; choose a new directory (nothing was written)")
    gcc = build.toolchain(t, "gcc")  # refuse a missing toolchain before compiling anything
    for tool in ("ar", "nm", "size") + (("ld",) if t.bare_metal else ()):
        build.toolchain(t, tool)
    comp, consts, fp, law = _compiled(scenario)
    needs = build.check_declarations(comp.ir)
    n = scenario.robot.n
    stateful = consts["STATEFUL"]
    law_len = consts["LAW_LEN"]
    work = K.work_length(n, law_len, consts["REF_COLS"], stateful)
    state_doubles = consts["STATE_LEN"]
    from par4.model.kinematics import inverse_kinematics
    from par4.simulation.engine import initial_state

    X0, _ = initial_state(scenario)
    q_start = inverse_kinematics(scenario.robot, X0)
    with atomic_directory(out, overwrite=overwrite) as d:
        d = Path(d)
        (d / "par4_controller.h").write_text(
            csource.header(
                n,
                consts["PERIOD"],
                state_doubles,
                work,
                consts["N_REF"],
                scenario.robot.tau_max,
                q_start,
                law_len=law_len if stateful else 0,
                carry=K.carry_length(n) if stateful else 0,
            )
        )
        (d / "par4_controller.c").write_text(csource.shim(work))
        (d / "example_loop.c").write_text(csource.example_loop())
        (d / "par4_replay.c").write_text(csource.replay_tool())
        (d / "par4_kernel.ll").write_text(comp.ir)
        from par4.simulation.configfile import config_toml

        toml = config_toml(scenario.to_dict())  # None for a trajectory that is not a registered one
        if toml is not None:
            (d / "scenario.toml").write_text(toml)
        obj = build.emit_object(comp.ir, t)
        (d / "par4_kernel.o").write_bytes(obj)
        flags = list(t.cflags) + ["-std=c99", "-Wall", "-Wextra", "-Werror", f"-I{d}"]
        build.run_tool([gcc, *flags, "-c", d / "par4_controller.c", "-o", d / "par4_shim.o"], "compiling the shim")
        files = {}
        if t.bare_metal:
            build.run_tool(
                [build.toolchain(t, "ld"), "-r", d / "par4_shim.o", d / "par4_kernel.o", "-o", d / f"{LIB_NAME}.o"],
                "linking the object",
            )
            files["object"] = f"{LIB_NAME}.o"
            # a bare-metal image that calls the controller, linked against newlib's libm alone
            (d / "image_main.c").write_text(_IMAGE_MAIN)
            build.run_tool(
                [
                    gcc,
                    *t.cflags,
                    f"-I{d}",
                    d / "image_main.c",
                    d / f"{LIB_NAME}.o",
                    "-lm",
                    "--specs=nosys.specs",
                    "-o",
                    d / "par4_image.elf",
                ],
                "linking the bare-metal test image",
            )
            files["test_image"] = "par4_image.elf"
            sizes = _sizes(t, d / f"{LIB_NAME}.o")
        else:
            build.run_tool(
                [gcc, "-shared", "-o", d / f"lib{LIB_NAME}.so", d / "par4_shim.o", d / "par4_kernel.o", "-lm"],
                "linking the shared library",
            )
            build.run_tool(
                [build.toolchain(t, "ar"), "rcs", d / f"lib{LIB_NAME}.a", d / "par4_shim.o", d / "par4_kernel.o"],
                "archiving the static library",
            )
            flags2 = ["-O2", "-std=c99", f"-I{d}"]
            build.run_tool(
                [gcc, *flags2, d / "example_loop.c", d / f"lib{LIB_NAME}.a", "-lm", "-o", d / "example_loop"],
                "building the example loop",
            )
            build.run_tool(
                [gcc, *flags2, d / "par4_replay.c", d / f"lib{LIB_NAME}.a", "-lm", "-o", d / "par4_replay"],
                "building the replay tool",
            )
            files.update(
                shared=f"lib{LIB_NAME}.so", static=f"lib{LIB_NAME}.a", example="example_loop", replay="par4_replay"
            )
            sizes = _sizes(t, d / f"lib{LIB_NAME}.a")
        (d / "par4_shim.o").unlink()
        lib_file = d / (files.get("object") or files["static"])
        undefined = build.undefined_symbols(lib_file, t)
        extra = sorted(u for u in set(undefined) - build.ALLOWED_SYMBOLS if not build.compiler_runtime(u, t))
        if extra:
            raise build.BuildError(
                f"the library for {t.name} needs {', '.join(extra)}: outside libm; nothing was written"
            )
        manifest = {
            "par4_version": __version__,
            "target": t.name,
            "triple": t.triple,
            "cpu": t.cpu,
            "scenario": scenario.to_dict(),
            "controller": type(scenario.controller).key(),
            "source_fingerprint": fp,
            "kernel_ir_sha256": build.sha256(comp.ir.encode()),
            "symbols": [
                "par4_controller_size",
                "par4_controller_init",
                "par4_controller_step",
                "par4_controller_fault",
            ],
            "needs": undefined,
            "ir_declares": needs,
            "files": files,
            "sizes": sizes,
            "n_motors": n,
            "control_dt": consts["PERIOD"],
            "reference_samples": consts["N_REF"],
            "state_doubles": state_doubles,
            "state_bytes": 8 * state_doubles,
            "law_state": _law_state_manifest(scenario, consts),
            "stack_doubles": work,
            "time_tolerance": K.TIME_TOL,
            "faults": {str(k): {"name": a, "words": b} for k, (a, b) in K.FAULTS.items()},
            "optimised_for_target": True,
        }
        build.write_json(d / "manifest.json", manifest)
    return manifest


def _law_state_manifest(scenario, consts) -> dict:
    """The manifest's words on the law's state: its size, layout in the state buffer, labels, initial values."""
    ctrl, n = scenario.controller, scenario.robot.n
    if not consts["STATEFUL"]:
        return {"stateful": False, "doubles": 0}
    return {
        "stateful": True,
        "doubles": int(consts["LAW_LEN"]),
        "offset": int(consts["S_LAW"]),
        "labels": list(ctrl.state_labels(scenario.robot)),
        "initial": [float(v) for v in consts["STATE0"]],
        "update_order": ctrl.update_order,
        "output": ctrl.output,
        "carry_offset": int(consts["S_CARRY"]),
        "carry": {name: size(n) for name, size in K.CARRY_FIELDS},
    }


_IMAGE_MAIN = r"""#include "par4_controller.h"
/* a bare-metal image: init and one step, so the linker keeps and resolves everything step needs */
static double state[PAR4_STATE_DOUBLES];
volatile double tau_out[PAR4_N_MOTORS];
int main(void) {
    static const double q[PAR4_N_MOTORS] = PAR4_Q_START;
    double tau[PAR4_N_MOTORS];
    int code = par4_controller_init(state, q);
    code |= par4_controller_step(state, 0.0, q, tau);
    for (int i = 0; i < PAR4_N_MOTORS; i++) tau_out[i] = tau[i];
    return code;
}
"""


def _sizes(t, path: Path) -> dict:
    """text, data, bss bytes (``size``) of an object or library, summed over its members."""
    out = build.run_tool([build.toolchain(t, "size"), "-t", path], "size")
    last = out.strip().splitlines()[-1].split()
    return {"text": int(last[0]), "data": int(last[1]), "bss": int(last[2]), "file_bytes": path.stat().st_size}


def read_manifest(directory) -> dict:
    p = Path(directory) / "manifest.json"
    if not p.is_file():
        raise ConfigError(f"exported:{directory}: no manifest.json there; export a controller with par4 export --out")
    return json.loads(p.read_text())


class Library:
    """The host build of an exported controller, through ctypes.  One instance, many states (reentrant)."""

    def __init__(self, directory):
        self.directory = Path(directory)
        self.manifest = read_manifest(directory)
        if self.manifest["target"] != "host":
            raise ConfigError(
                f"exported:{directory}: built for {self.manifest['target']}; only a host build runs in this process"
            )
        self.n = int(self.manifest["n_motors"])
        self.period = float(self.manifest["control_dt"])
        lib = ctypes.CDLL(str(self.directory / f"lib{LIB_NAME}.so"))
        d = ctypes.POINTER(ctypes.c_double)
        lib.par4_controller_size.restype = ctypes.c_size_t
        lib.par4_controller_init.argtypes = [ctypes.c_void_p, d]
        lib.par4_controller_step.argtypes = [ctypes.c_void_p, ctypes.c_double, d, d]
        lib.par4_controller_fault.restype = ctypes.c_char_p
        lib.par4_controller_fault.argtypes = [ctypes.c_int]
        self.lib = lib

    def new_state(self) -> np.ndarray:
        return np.zeros(self.lib.par4_controller_size() // 8)

    @staticmethod
    def _p(a: np.ndarray):
        return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def init(self, state: np.ndarray, q0) -> int:
        q0 = np.ascontiguousarray(q0, dtype=float)
        return int(self.lib.par4_controller_init(state.ctypes.data, self._p(q0)))

    def step(self, state: np.ndarray, t: float, q, tau: np.ndarray) -> int:
        q = np.ascontiguousarray(q, dtype=float)
        return int(self.lib.par4_controller_step(state.ctypes.data, float(t), self._p(q), self._p(tau)))

    def fault(self, code: int) -> str:
        return self.lib.par4_controller_fault(int(code)).decode()


class ReferenceStep:
    """The Python reference of the library: the kernel's own source, run by the interpreter, same constants."""

    def __init__(self, scenario):
        from numba.core.dispatcher import Dispatcher

        from par4.control.distribution import DISTRIBUTIONS
        from par4.export import kernel as Kmod
        from par4.simulation import loop
        from par4.simulation.kernels import interpreted

        def plain(d: dict) -> dict:
            return {k: interpreted(v) if isinstance(v, Dispatcher) else v for k, v in d.items()}

        from par4.simulation.kernels import law_globals

        p = _prepared(scenario)
        consts = export_constants(scenario, p)
        cg = plain(vars(loop))
        cg.update(law_globals(p.law, wrap=interpreted, **_law_options(p)))
        cg["DISTRIBUTE"] = interpreted(DISTRIBUTIONS[scenario.settings.distribution])
        g = plain(vars(Kmod))
        g.update(consts)
        g["COMMAND"] = build.with_globals(loop.command, cg, "command")
        g["STATE_COMMAND"] = build.with_globals(loop.stateful_command, cg, "stateful_command")
        self.funcs = {f.__name__: build.with_globals(f, g, f.__name__) for f in Kmod.KERNEL_FUNCTIONS}
        g.update(self.funcs)
        self.n = scenario.robot.n
        self.state_len = consts["STATE_LEN"]
        self.law_len, self.ref_cols, self.stateful = consts["LAW_LEN"], consts["REF_COLS"], consts["STATEFUL"]

    def new_state(self) -> np.ndarray:
        return np.zeros(self.state_len)

    def init(self, state, q0) -> int:
        n = self.n
        return int(self.funcs["init_arrays"](state, np.asarray(q0, dtype=float), np.empty(3), np.empty((n, 3))))

    def step(self, state, t, q, tau) -> int:
        n = self.n
        e = np.empty
        return int(
            self.funcs["step_arrays"](
                state,
                float(t),
                np.asarray(q, dtype=float),
                tau,
                e((2, n)),
                e(n),
                e(n),
                e((n, 3)),
                e((n, 3)),
                e((3, 3)),
                e((3, 3)),
                e((3, 3)),
                e(3),
                e(3),
                e(n),
                e(2),
                e(n),
                e((1, self.ref_cols)),
                e(3),
                e(3),
                e((n, 3)),
                e(n if self.stateful else 0),
                e(self.law_len),
            )
        )


def reference_step(scenario) -> ReferenceStep:
    """The interpreted Python reference of the exported step for a scenario (same source, same constants)."""
    return ReferenceStep(scenario)


def replay_rows(result) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, q_meas, tau) at the controller's samples of a recorded run (q_meas recorded: encoders or noise)."""
    if result.q_meas is None:
        raise ConfigError(
            "the run has no q_meas (the controller saw the exact state): record one with "
            "par4 simulate --plant mujoco --mujoco encoder_counts=N --out RUN"
        )
    cfg = result.config.get("simulation", {})
    dt = float(cfg["dt"])
    hold = int(round(float(cfg["control_dt"]) / dt))
    if (cfg.get("record_every", 1) or 1) != 1:
        raise ConfigError("the run's series are thinned (record_every != 1): replay needs every controller sample")
    k = np.arange(0, len(result.t), hold)
    return result.t[k], result.q_meas[k], result.tau[k]


def replay(stepper, t, q) -> tuple[np.ndarray, np.ndarray]:
    """Torques and fault codes of a stepper (:class:`Library` or :class:`ReferenceStep`) fed (t_k, q_k)."""
    state = stepper.new_state()
    code = stepper.init(state, q[0])
    if code:
        raise ConfigError(f"init at the run's first angles faulted with code {code}")
    tau = np.zeros((len(t), q.shape[1]))
    codes = np.zeros(len(t), dtype=int)
    for k in range(len(t)):
        codes[k] = stepper.step(state, t[k], q[k], tau[k])
    return tau, codes


def replay_native(directory, t, q, *, emulator: list[str] | None = None, passes: int = 1):
    """The directory's ``par4_replay`` tool fed (t, q): (torques, codes, step times [ns] of the last pass)."""
    n = q.shape[1]
    exe = Path(directory) / "par4_replay"
    with tempfile.TemporaryDirectory() as tmp:
        fin, fout = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
        np.ascontiguousarray(np.column_stack([t, q]), dtype="<f8").tofile(fin)
        cmd = [*(emulator or []), str(exe), str(fin), str(fout), str(passes)]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            raise ConfigError(f"{' '.join(cmd[:3])}: failed ({p.stderr.strip()[:500]})")
        out = np.fromfile(fout, dtype="<f8").reshape(-1, n + 2)
    return out[:, 1 : 1 + n], out[:, 0].astype(int), out[:, -1]


def benchmark(directory, t, q, *, emulator: list[str] | None = None, passes: int = 20) -> dict:
    """Median and worst step time [us] over a replayed run (the last of ``passes`` passes; the others warm up)."""
    _, codes, ns = replay_native(directory, t, q, emulator=emulator, passes=passes)
    us = ns / 1e3
    return {
        "steps": int(len(us)),
        "passes": passes,
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "worst_us": float(np.max(us)),
        "faults": int(np.count_nonzero(codes)),
        "emulated": bool(emulator),
    }


def qemu_aarch64() -> list[str] | None:
    """The qemu-user command that runs AArch64 Linux binaries here, or None where it is not installed."""
    import shutil

    exe = shutil.which("qemu-aarch64") or shutil.which("qemu-aarch64-static")
    if exe is None or not os.path.isdir("/usr/aarch64-linux-gnu"):
        return None
    return [exe, "-L", "/usr/aarch64-linux-gnu"]


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| over the run, relative to the run's largest |b| (per motor): the replay's agreement."""
    scale = np.maximum(np.max(np.abs(b), axis=0), math.ulp(1.0))
    return float(np.max(np.abs(a - b) / scale)) if len(a) else 0.0


def run_in_loop(directory, scenario):
    """A MuJoCo run of the scenario with the exported host library as its controller (through ctypes).

    Each controller sample: the plant's own measurement (encoders, noise:
    :func:`par4.plants.mujoco.mujoco_measure`), the library's step on the
    measured angles at t_k, the plant's delay line, then MuJoCo's RK4 steps
    under the held torque, with the plant's loop-closure and warning stops.
    The metrics accumulate as the simulation loop's do
    (:func:`par4.simulation.loop.accumulate_metrics`).  The series record the
    library's (saturated) torque as both ``tau_cmd`` and the command; V(t) is
    not defined (NaN).  A fault stops the run with status ``controller_fault``.
    """
    from par4.plants import mujoco as mj
    from par4.simulation.engine import initial_state, kernel_metrics, reference_table
    from par4.simulation.loop import N_METRICS, accumulate_metrics
    from par4.simulation.results import SimulationResult

    lib = Library(directory)
    s = scenario.settings
    if s.plant != "mujoco":
        raise ConfigError(
            f"simulation.plant = {s.plant!r}: an exported controller runs in the loop of the MuJoCo plant"
        )
    if not scenario.mujoco.measured:
        raise ConfigError(
            "mujoco.encoder_counts = 0 and mujoco.noise_std = 0: the exported controller needs measured angles; "
            "give --mujoco encoder_counts=N"
        )
    _check_same_scenario(lib.manifest["scenario"], scenario, directory)
    hold = s.hold_steps
    if hold == 0 or abs(hold * s.dt - lib.period) > 1e-12 * lib.period:
        raise ConfigError(
            f"simulation.control_dt = {s.control_dt!r}: the library was exported for a period of {lib.period!r} s"
        )
    n, m = s.n_steps, scenario.robot.n
    X0, V0 = initial_state(scenario)
    run = mj.MujocoRun(scenario, X0, V0)
    ref = reference_table(scenario.trajectory, s.dt, n)
    consts = np.array([0, 0, 0, 0, 0, 0, scenario.robot.tau_max])
    N = n + 1
    o = {k: np.full((N, 3), np.nan) for k in ("X", "V", "A")}
    o_t, o_tc, o_tau = np.zeros(N), np.zeros((N, m)), np.zeros((N, m))
    o_q, o_qd = np.zeros((N, m)), np.zeros((N, m))
    metrics, prev = np.zeros(N_METRICS + 2 * m), np.zeros(6)
    X, V, Xm, Vm, acc = (np.zeros(3) for _ in range(5))
    state = lib.new_state()
    tau_new, tau = np.zeros(m), np.zeros(m)
    queue = np.zeros((run.options.delay + 1, m))
    status, message, samples, code = "completed", mj.MUJOCO.completed(scenario), 0, 0
    k = 0
    while True:
        t = k * s.dt
        mj.mujoco_observe(run, X, V)
        if k % hold == 0:
            code = mj.mujoco_measure(run, k, t, X, V, Xm, Vm)
            if code > 0:
                status, message = run.code_status, run.message
                break
            if samples == 0:
                c0 = lib.init(state, run.q_seen)
                if c0:
                    status, message = "controller_fault", f"init at t = {t:.6g} s: {lib.fault(c0)}"
                    break
            c = lib.step(state, t, run.q_seen, tau_new)
            if c:
                status, message = "controller_fault", f"step at t = {t:.6g} s: fault {c}: {lib.fault(c)}"
                break
            w = samples % (run.options.delay + 1)
            queue[w] = tau_new
            tau[:] = queue[(samples + 1) % (run.options.delay + 1)]
            samples += 1
        acc[:] = run.plant.acceleration(tau)
        o_t[k] = t
        o["X"][k], o["V"][k], o["A"][k] = X, V, acc
        o_tc[k], o_tau[k] = tau_new, tau
        accumulate_metrics(k, s.dt, consts[6], X, tau_new, tau, ref, 2 * k, metrics, prev)
        mj.mujoco_joints(run, k, None, None, o_q, o_qd)
        code = mj.mujoco_check(run, k, t)
        if code:
            k += 1
            status, message = run.code_status, run.message
            break
        if k == n:
            k += 1
            break
        code = mj.mujoco_step(run, k, t, s.dt, hold, None, None, None, None, None, X, V, acc, tau_new, tau, None)
        if code:
            k += 1
            status, message = run.code_status, run.message
            break
        k += 1
    kept = k
    res = SimulationResult(
        t=o_t[:kept],
        X=o["X"][:kept],
        V=o["V"][:kept],
        A=o["A"][:kept],
        X_ref=ref[0 : 2 * kept : 2, 0:3].copy(),
        V_ref=ref[0 : 2 * kept : 2, 3:6].copy(),
        A_ref=ref[0 : 2 * kept : 2, 6:9].copy(),
        tau_cmd=o_tc[:kept],
        tau=o_tau[:kept],
        q=o_q[:kept],
        qd=o_qd[:kept],
        lyapunov=np.full(kept, np.nan),
        lyapunov_rate=np.full(kept, np.nan),
        status=status,
        message=message,
        config={
            **scenario.to_dict(),
            "exported": {
                "directory": str(directory),
                **{k2: lib.manifest[k2] for k2 in ("par4_version", "source_fingerprint", "target", "controller")},
            },
        },
        full_metrics=kernel_metrics(metrics, kept),
        q_meas=np.array(run.q_meas[:kept]).reshape(-1, m),
        constraint_violation=np.array(run.violation[:kept]),
    )
    return res


#: What an export fixes, by the scenario file's tables (``simulation``: the settings compiled in).
FIXED = {
    "robot": None,
    "trajectory": None,
    "controller": None,
    "simulation": ("saturation", "distribution", "preload", "max_speed", "start"),
}


def _check_same_scenario(exported: dict, scenario, directory) -> None:
    """Refuse a run whose robot, trajectory, controller or fixed settings differ from the exported scenario's."""
    here = json.loads(json.dumps(scenario.to_dict(), default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    for table, keys in FIXED.items():
        a, b = exported.get(table) or {}, here.get(table) or {}
        for k in keys or sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                raise ConfigError(
                    f"{table}.{k} = {b.get(k)!r}: the controller in exported:{directory} was built with "
                    f"{a.get(k)!r}; run it on its own scenario (--config {directory}/scenario.toml), or export again"
                )
