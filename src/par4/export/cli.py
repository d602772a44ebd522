"""``par4 export``: the command's words around :func:`par4.export.export_controller` and the benchmark."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from par4.errors import ConfigError

__all__ = ["add_options", "run_export", "exported_directory", "EXPORTED_PREFIX"]

#: ``--controller exported:DIR`` names an exported controller directory.
EXPORTED_PREFIX = "exported:"


def exported_directory(spec) -> str | None:
    """The directory of ``exported:DIR``, or None for any other controller spec."""
    if isinstance(spec, str) and spec.startswith(EXPORTED_PREFIX):
        d = spec[len(EXPORTED_PREFIX) :]
        if not d:
            raise ConfigError(f"--controller {spec!r}: expected exported:DIR, DIR written by par4 export --out")
        return d
    return None


def add_options(sp) -> None:
    """The options of ``par4 export`` beyond the scenario's."""
    sp.add_argument(
        "--target",
        default="host",
        help="host | aarch64-linux-gnu | thumbv7em-none-eabihf (host: this machine's CPU)",
    )
    sp.add_argument(
        "--benchmark",
        action="store_true",
        help="time the step over a replayed MuJoCo run with encoders (host; AArch64 under qemu, emulated)",
    )


def run_export(args, scenario) -> int:
    """Export (and optionally benchmark); prints what was written."""
    from par4.export.library import export_controller

    if not args.out:
        raise ConfigError("par4 export: --out DIR is required (a new directory for the library)")
    if getattr(args, "report", None):
        raise ConfigError(f"--report {args.report!r}: par4 export writes no report; run par4 simulate for one")
    m = export_controller(scenario, args.out, args.target, overwrite=bool(getattr(args, "overwrite", False)))
    lines = [
        f"exported {m['controller']} for {m['target']} ({m['triple']}, {m['cpu']}) to {args.out}/",
        f"  files: {', '.join(['par4_controller.h', 'manifest.json', 'example_loop.c', *m['files'].values()])}",
        f"  code {m['sizes']['text']} B, data {m['sizes']['data']} B; state {m['state_bytes']} B; "
        f"stack {8 * m['stack_doubles']} B per call; needs {', '.join(m['needs']) or 'nothing'}",
        f"  control period {m['control_dt']:g} s, {m['reference_samples']} reference samples",
    ]
    out: dict = {"manifest": m}
    if args.benchmark:
        out["benchmark"] = bench = benchmark_export(args.out, scenario, m)
        for b in bench:
            label = " (emulated: qemu-user)" if b["emulated"] else ""
            lines.append(
                f"  step on {b['target']}{label}: median {b['median_us']:.3f} us, p99 {b['p99_us']:.3f} us, "
                f"worst {b['worst_us']:.3f} us over {b['steps']} steps"
            )
    if getattr(args, "json", False):
        print(json.dumps(out, indent=2))
    else:
        print("\n".join(lines))
    return 0


def benchmark_export(directory, scenario, manifest) -> list[dict]:
    """Step times over a replayed run of the scenario on the MuJoCo plant with encoders (4096 counts/rev if none)."""
    from dataclasses import replace

    from par4.export.library import benchmark, export_controller, qemu_aarch64, replay_rows
    from par4.simulation import simulate

    sc = scenario.replace(plant="mujoco")
    if not sc.mujoco.measured:
        sc = sc.replace(mujoco=replace(sc.mujoco, encoder_counts=4096))
    run = simulate(sc)
    t, q, _ = replay_rows(run)
    results = []
    if manifest["target"] == "host":
        results.append({"target": "host", **benchmark(directory, t, q)})
    elif manifest["target"] == "aarch64-linux-gnu":
        emu = qemu_aarch64()
        if emu is None:
            raise ConfigError("--benchmark on aarch64-linux-gnu needs qemu-user (Debian's qemu-user)")
        results.append({"target": "aarch64-linux-gnu", **benchmark(directory, t, q, emulator=emu)})
    else:
        with tempfile.TemporaryDirectory() as tmp:  # no way to run a Cortex-M build here: time the host's
            host = Path(tmp) / "host"
            export_controller(scenario, host, "host")
            results.append({"target": "host (the Cortex-M build cannot run here)", **benchmark(host, t, q)})
    return results
