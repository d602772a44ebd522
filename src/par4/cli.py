"""The ``par4`` command line."""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from par4.io import needs_command, out_dir

if TYPE_CHECKING:
    import numpy as np

__all__ = ["main"]


class CLIError(Exception):
    """A bad command-line input; printed as one line on stderr."""


def parse_vector(text: str, name: str, n: int = 3) -> np.ndarray:
    """Parse "a,b,c" into n finite floats, naming the option on failure."""
    import numpy as np

    parts = [p.strip() for p in text.split(",")]
    if len(parts) != n:
        raise CLIError(f"{name} {text!r}: expected {n} comma-separated numbers, got {len(parts)}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise CLIError(f"{name} {text!r}: expected {n} comma-separated numbers") from None
    if not all(math.isfinite(v) for v in vals):
        raise CLIError(f"{name} {text!r}: expected finite numbers")
    return np.array(vals)


def _load_robot(spec):
    from par4.model.robot import load_robot

    return load_robot(spec)


# ---- inspect ---------------------------------------------------------------


def _inspect(args) -> int:
    import numpy as np

    from par4.model import dynamics, kinematics

    X = parse_vector(args.pose, "--pose")
    Xd = parse_vector(args.velocity, "--velocity") if args.velocity else np.zeros(3)
    robot = _load_robot(args.robot)
    q = kinematics.inverse_kinematics(robot, X)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cond = kinematics.check_singularity(robot, X, q)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    J = kinematics.jacobian(robot, X, q)
    out = {
        "q": q.tolist(),
        "jacobian": J.tolist(),
        "jacobian_dot": kinematics.jacobian_dot(robot, X, Xd, q).tolist(),
        "mass_matrix": dynamics.mass_matrix(robot, X, q).tolist(),
        "coriolis_matrix": dynamics.coriolis_matrix(robot, X, Xd, q).tolist(),
        "condition_number": cond,
        "in_nominal_workspace": bool(kinematics.NominalWorkspace().contains(X)),
    }
    if args.json:
        from par4.io import dumps

        print(dumps(out))  # strict JSON: a non-finite number is null
        return 0
    np.set_printoptions(precision=6, suppress=False, linewidth=100)
    print(f"pose X = {X.tolist()} m, velocity X' = {Xd.tolist()} m/s")
    print(f"q [rad]            {np.array(out['q'])}")
    for key, label in [
        ("jacobian", "J_m [rad/m]"),
        ("jacobian_dot", "J_m' [rad/(m s)]"),
        ("mass_matrix", "M [kg]"),
        ("coriolis_matrix", "C [kg/s]"),
    ]:
        print(label)
        print(np.array(out[key]))
    print(f"cond(J_m)          {cond:.6g}")
    print(f"nominal workspace  {'inside' if out['in_nominal_workspace'] else 'outside'}")
    return 0


# ---- simulate / compare ----------------------------------------------------


def _scenario(args, controller_name=None):
    """The scenario a command describes: config file first, then the options."""
    from par4.control import make_controller
    from par4.simulation.scenario import Scenario, Settings, load_scenario_file
    from par4.trajectories import make_trajectory

    cfg = load_scenario_file(args.config) if args.config else None
    robot = _load_robot(args.robot) if args.robot or not cfg else cfg["robot"]
    traj = cfg["trajectory"] if cfg else make_trajectory("sinusoid")
    if args.trajectory:
        traj = make_trajectory(args.trajectory)
    sim = dict(cfg["settings"]) if cfg else {}
    for key in (
        "duration",
        "dt",
        "control_dt",
        "saturation",
        "engine",
        "plant",
        "method",
        "distribution",
        "preload",
        "record_every",
        "memory_budget",
        "record_state",
    ):
        if getattr(args, key, None) is not None:
            sim[key] = getattr(args, key)
    if args.start:
        sim["start"] = tuple(parse_vector(args.start, "--start"))
    _refuse_no_ops(args, sim, cfg, robot)
    settings = Settings(**sim)
    controller_name = controller_name or (cfg and cfg.get("controller")) or "anpd"
    # the file's [controllers.NAME] gains apply whenever NAME runs, the default controller included
    gains = (cfg["gains"] if cfg else {}).get(controller_name, {})
    if getattr(args, "gains", None):
        gains = {**gains, "preset": args.gains}
        _check_preset(args.gains, controller_name)
    ctrl = make_controller(controller_name, gains)
    from par4.plants.mujoco import MujocoOptions, options_from_pairs

    mj = cfg["mujoco"] if cfg else MujocoOptions()
    if getattr(args, "mujoco", None):
        # each option given on the command line replaces the file's, its default value included (gravity=0)
        given = options_from_pairs(args.mujoco).to_dict()
        named = {p.partition("=")[0].strip() for p in args.mujoco}
        mj = replace(mj, **{k: v for k, v in given.items() if k in named})
    return Scenario(robot=robot, trajectory=traj, controller=ctrl, settings=settings, mujoco=mj), cfg


def _check_preset(preset: str, controller_name) -> None:
    """Refuse ``--gains PRESET`` for a controller it does not apply to, naming the option and the controller."""
    from par4.control import make_controller
    from par4.errors import ConfigError

    try:
        make_controller(controller_name, {"preset": preset})
    except ConfigError as exc:
        if ".preset" not in str(exc):
            raise
        raise CLIError(
            f"--gains {preset!r}: not a preset of {controller_name}; the only preset is 'paper-literal', "
            "for the nonlinear controllers (anpd, nanpd)"
        ) from None


def _refuse_no_ops(args, sim, cfg, robot=None):
    """Options that would have no effect in this configuration are refused, with the reason."""
    dist = str(sim.get("distribution", "pinv")).lower().replace("-", "_")
    if robot is not None and getattr(robot, "n", 4) == 3 and dist != "pinv":
        given = "--distribution" if getattr(args, "distribution", None) is not None else "simulation.distribution"
        raise CLIError(
            f"{given} {sim['distribution']!r}: has no effect on a 3-motor robot (no null space: the torques "
            "that give the plate force are unique); leave it out or use pinv"
        )
    method = sim.get("method", "rk4")
    if method != "rk4":
        for opt, key in (("--control-dt", "control_dt"), ("--engine", "engine")):
            if getattr(args, key, None) is not None and not (key == "control_dt" and args.control_dt == 0):
                raise CLIError(
                    f"{opt} {getattr(args, key)!r}: has no effect with --method {method} (an adaptive "
                    "method always uses continuous control on the NumPy engine); remove it or use rk4"
                )
    # the plants a grid runs: an axis over the plant that includes "mujoco" makes MuJoCo options matter
    plants = [v for k, vals in (cfg or {}).get("grid", {}).items() if k in ("plant", "simulation.plant") for v in vals]
    for g in getattr(args, "grid", None) or []:
        key, _, vals = g.partition("=")
        if key.strip() in ("plant", "simulation.plant"):
            plants += [v.strip() for v in vals.split(",")]
    if sim.get("plant", "model") != "mujoco" and "mujoco" not in plants:
        if getattr(args, "mujoco", None):
            raise CLIError(f"--mujoco {args.mujoco[0]!r}: has no effect without --plant mujoco")
        if cfg and cfg["mujoco"] != type(cfg["mujoco"])():
            raise CLIError(
                '[mujoco] options in the scenario file have no effect without plant = "mujoco" '
                "(--plant mujoco or simulation.plant)"
            )


def _summary_line(name, summ, width=7):
    from par4.io import format_number as num  # n/a where a metric is undefined (fewer than two samples)

    m, e = summ["metrics"], summ["metrics"]["max_abs_error"]
    return (
        f"{name:<{width}} {summ['status']:<15} {num(m['rmse'], '.4e'):>11} {num(m['rmse_xz'], '.4e'):>11} "
        f"{num(e[0], '.3e'):>12} {num(e[2], '.3e'):>12} "
        f"{num(m['peak_torque'], '.2f'):>14} {num(m['saturated_fraction'], '.1f', 100):>7}"
    )


_HEADER = (
    f"{'ctrl':<7} {'status':<15} {'RMSE [m]':>11} {'RMSE_xz [m]':>11} {'max|e_x| [m]':>12} "
    f"{'max|e_z| [m]':>12} {'peak tau [N m]':>14} {'sat [%]':>7}"
)


def _simulate(args) -> int:
    import contextlib

    from par4.export.cli import exported_directory
    from par4.io import output_lock
    from par4.simulation import simulate

    exported = exported_directory(args.controller)  # exported:DIR, the C library in the MuJoCo loop
    if exported is not None:
        from par4.export import read_manifest, run_in_loop

        args.controller = read_manifest(exported)["controller"]
    sc, _ = _scenario(args, args.controller)
    _check_outputs(args)
    # --out is claimed for the whole command: a second par4 writing it is refused now, not after this run
    with output_lock(args.out) if args.out else contextlib.nullcontext():
        if args.out:
            _check_outputs(args)  # what another process may have written before the claim
        res = simulate(sc) if exported is None else run_in_loop(exported, sc)
        summ = res.summary()
        if args.out:
            res.save(args.out, overwrite=args.overwrite)
            summ["out"] = str(args.out)
    if args.json:
        from par4.io import dumps

        summ["config"] = res.config
        print(dumps(summ))
    else:
        print(_HEADER)
        print(_summary_line(sc.controller.name, summ))
        if res.status != "completed":
            print(f"stopped: {res.message}")
        if args.out:
            print(f"saved to {args.out}/ (timeseries.csv, timeseries.npz, metrics.json, config.json, scenario.toml)")
    _write_report(args, res, quiet=args.json)
    return 0 if res.status == "completed" else 1


def _export(args) -> int:
    from par4.export.cli import run_export

    return run_export(args, _scenario(args, args.controller)[0])


def _compare(args) -> int:
    from par4.control import DEFAULT_CONTROLLERS, resolve_controller
    from par4.simulation import simulate
    from par4.simulation.scenario import load_scenario_file

    cfg = load_scenario_file(args.config) if args.config else None  # each controller's scenario is built below
    where = "--controllers"
    if args.controllers is not None:
        names = [n.strip() for n in args.controllers.split(",") if n.strip()]
        if not names:
            raise CLIError(f"--controllers {args.controllers!r}: expected controller names, comma-separated")
    elif cfg and cfg["controllers"] is not None:
        names, where = cfg["controllers"], "compare.controllers"
    else:
        names = list(DEFAULT_CONTROLLERS)
    _check_report(args)
    keys = [resolve_controller(n, where=where).key() for n in names]
    twice = sorted({n for n, k in zip(names, keys) if keys.count(k) > 1})
    if twice:
        raise CLIError(
            f"{where} {','.join(map(str, names))!r}: {', '.join(twice)} named more than once; name each once"
        )
    import contextlib

    from par4.io import atomic_directory, dumps

    scenarios = {name: _scenario(args, name)[0] for name in names}  # every one refused or accepted before any run
    out, runs, short = {}, {}, {}
    with atomic_directory(args.out, overwrite=args.overwrite) if args.out else contextlib.nullcontext() as tmp:
        for name in names:
            sc = scenarios[name]
            short[name] = sc.controller.name or name
            res = runs[name] = simulate(sc)
            out[name] = res.summary()
            if tmp is not None:
                res.write_files(_mkdir(tmp / sc.controller.name))
    if args.json:
        print(dumps(out))
    else:
        # the table names each controller as --json and batch do: as it was asked for (mylaws:SMC, apd)
        width = max([7, *map(len, out)])
        print(_HEADER.replace(f"{'ctrl':<7}", f"{'ctrl':<{width}}", 1))
        for name, summ in out.items():
            print(_summary_line(name, summ, width))
        if args.out:
            subs = ", ".join(f"{short[n]}/" for n in names)
            print(f"saved to {args.out}/: one run directory per controller ({subs}); par4 report {args.out}")
    _write_report(args, runs, quiet=args.json)
    return 0 if all(s["status"] == "completed" for s in out.values()) else 1


def _mkdir(path):
    path.mkdir()
    return path


def _parse_grid_value(text: str):
    def one(v):
        v = v.strip()
        try:
            return float(v)
        except ValueError:
            return v

    if ";" in text:  # vectors: a,b,c;d,e,f
        try:
            return [tuple(float(x) for x in part.split(",")) for part in text.split(";")]
        except ValueError:
            raise CLIError(
                f"--grid value {text!r}: vectors are numbers, comma-separated, one vector per ';' (x,y,z;x,y,z)"
            ) from None
    return [one(v) for v in text.split(",")]


def _batch(args) -> int:
    from par4.studies.batch import grid, run_batch

    base, cfg = _scenario(args, None)
    axes = dict(cfg["grid"]) if cfg else {}
    for g in args.grid or []:
        key, sep, vals = g.partition("=")
        if not sep or not vals:
            raise CLIError(f"--grid {g!r}: expected KEY=V1,V2,... (vectors: KEY=x,y,z;x,y,z)")
        axes[key.strip()] = _parse_grid_value(vals)
    if not axes:
        raise CLIError("par4 batch needs at least one --grid KEY=V1,V2,... (or a [grid] table in --config)")
    if "controller" not in axes and args.controller_name:
        base = base.replace(controller=_scenario(args, args.controller_name)[0].controller)
    # a controller axis builds each controller with the file's [controllers.NAME] gains, as a single run would,
    # and with --gains PRESET (a controller it does not apply to is a refused row, as any invalid combination)
    gains = dict(cfg["gains"]) if cfg else {}
    if args.gains:
        for v in axes.get("controller", []):
            if isinstance(v, str):
                gains[v] = {**gains.get(v, {}), "preset": args.gains}
    items = grid(base, axes, gains=gains or None)
    _check_report(args)
    if args.resume and not args.out:
        raise CLIError("--resume: needs --out DIR, the directory of the interrupted batch")
    if args.workers is not None and args.workers < 1:
        raise CLIError(f"--workers {args.workers}: expected an integer >= 1")
    res = run_batch(
        items,
        workers=args.workers,
        keep_series=args.series,
        base=base,
        out=args.out,
        overwrite=args.overwrite,
        resume=args.resume,
        axes=axes,
    )
    counts = res.statuses()
    summary = "runs: " + ", ".join(f"{n} {st}" for st, n in sorted(counts.items(), key=lambda kv: -kv[1]))
    if args.json:
        from par4.io import dumps
        from par4.units import units_of

        print(dumps({"rows": res.rows, "statuses": counts, "units": units_of(res.columns)}))
    else:
        from par4.units import label

        keys = list(axes)
        heads = {k: label(k) for k in keys}  # an axis with a unit: "simulation.duration" has none, "rmse" [m]
        widths = {k: max([16, len(heads[k])] + [len(str(r.get(k))) for r in res.rows]) for k in keys}  # whole values
        print(
            " ".join(f"{heads[k]:>{widths[k]}}" for k in keys)
            + f" {'status':>15} {'RMSE [m]':>11} {'peak tau [N m]':>14}"
        )
        why: dict = {}
        for i, r in enumerate(res.rows):
            cells = " ".join(f"{str(r.get(k)):>{widths[k]}}" for k in keys)
            rmse = r.get("rmse") if r.get("rmse") is not None else float("nan")
            peak = r.get("peak_torque") if r.get("peak_torque") is not None else float("nan")
            print(f"{cells} {r['status']:>15} {rmse:>11.4e} {peak:>14.2f}")
            if r["status"] in ("refused", "error"):
                why.setdefault((r["status"], str(r.get("message", ""))), []).append(i + 1)
        for (status, message), rows in why.items():  # each reason once, with the rows it stopped
            print(f"{status} (row {', '.join(map(str, rows))}): {message}")
        if args.out:
            print(f"saved to {args.out}/batch.csv")
    _write_report(args, res, quiet=args.json)
    print(summary, file=sys.stderr if args.json else sys.stdout)
    if counts.get("refused") or counts.get("error"):
        return 2
    return 0 if set(counts) <= {"completed"} else 1


def _warmup(args) -> int:
    from par4.simulation.warmup import warm_up, warmup_steps

    split = lambda text: [v.strip() for v in text.split(",") if v.strip()]  # noqa: E731
    steps = warmup_steps(None if args.controllers is None else split(args.controllers), split(args.kernels))

    def progress(i, n, step, seconds):
        if not args.quiet:
            print(f"[{i}/{n}] {step.label:<22} {seconds:6.1f} s", flush=True)

    done = warm_up(steps, progress)
    if not args.quiet:
        print(f"{len(done)} kernels ready in {sum(s for _, s in done):.1f} s (numba's cache: later runs load them)")
    return 0


def _config_show(args) -> int:
    from par4.simulation.configfile import scenario_toml

    sc, cfg = _scenario(args, args.controller.lower() if args.controller else None)
    text = scenario_toml(sc, grid=cfg["grid"] if cfg else None, controllers=cfg["controllers"] if cfg else None)
    if text is None:
        raise CLIError("the scenario's trajectory is not a registered one; it has no file form")
    print(text, end="")
    return 0


def _validate(args) -> int:
    from par4.io import atomic_directory
    from par4.paper.validation import validate

    if args.states < 1:
        raise CLIError(f"--states {args.states}: expected an integer >= 1 (random states for the acceleration check)")
    with atomic_directory(args.out, overwrite=args.overwrite) as tmp:
        validate(tmp, n_states=args.states, realism=args.realism, verbose=True)
    print(
        f"wrote {args.out}/validation.json and {args.out}/agreement.png"
        + (f" and {args.out}/realism.md" if args.realism else "")
    )
    return 0


def _render(args) -> int:
    """``par4 render``: a still (and frames) into --out, a video into --video; each only when asked for.

    With --video alone only the video is written; --out, --pose or --frames
    add the still (and the frames) to it.
    """
    from par4.io import atomic_directory
    from par4.viz.render import render_frames, render_still

    if args.video and not args.video.lower().endswith((".mp4", ".gif")):
        raise CLIError(f"--video {args.video!r}: expected a file name ending in .mp4 or .gif")
    for flag, value in (("--size", args.size), ("--run", args.run), ("--fps", args.fps), ("--speed", args.speed)):
        if value is not None and not args.video:
            raise CLIError(f"{flag} {value!r}: it sets the video; give --video FILE.mp4 (or .gif) with it")
    if args.frames < 0:
        raise CLIError(f"--frames {args.frames}: expected a number of frames >= 0")
    films = bool(args.frames) or (args.video and not args.run)  # a run is simulated for them
    for flag, value in (("--controller", args.controller), ("--duration", args.duration)):
        if value is not None and not films:
            why = "the saved run of --run has its own" if args.run else "it sets the run of --frames or --video"
            raise CLIError(f"{flag} {value!r}: {why}; leave it out")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise CLIError(f"--duration {args.duration}: expected a run length > 0 [s]")
    still = not args.video or args.out is not None or args.pose is not None or bool(args.frames)
    out = args.out or "render"
    robot = _load_robot(args.robot)
    X = parse_vector(args.pose or "-0.15,0,-0.53", "--pose")
    video = _video_source(args)  # before anything is written: a bad --size or --run leaves no output
    controller, duration = args.controller or "apd", args.duration or 0.34
    n = 0
    if still:
        with atomic_directory(out, overwrite=args.overwrite) as tmp:
            render_still(f"{tmp}/still.png", robot, X)
            if args.frames:
                from par4.control import make_controller
                from par4.simulation import simulate
                from par4.simulation.scenario import Scenario

                res = simulate(Scenario(robot=robot, controller=make_controller(controller)), duration=duration)
                n = len(render_frames(res, f"{tmp}/frames", n_frames=args.frames))
        print(f"wrote {Path(out) / 'still.png'}")
    if n:
        print(f"wrote {n} frames to {Path(out) / 'frames'}/ (or use --video FILE.mp4)")
    _render_video(args, robot, video, controller, duration)
    return 0


def _reproduce(args) -> int:
    from par4.errors import ConfigError
    from par4.io import atomic_directory
    from par4.paper.reproduce import reproduce

    if args.samples < 0:
        raise ConfigError(f"--samples = {args.samples}: expected an integer >= 0 (0: no ensembles)")
    if args.study and args.samples > 0:  # the ensembles run on Dask: say so now, not after the single runs
        from par4.studies.extras import require

        require("par4 reproduce --study (its ensembles; --samples 0 runs without them)")
    _check_report(args)
    from par4.studies.cli import entry_process

    try:
        with atomic_directory(args.out, overwrite=args.overwrite) as tmp:
            reproduce(
                tmp,
                engine=args.engine,
                study=args.study,
                samples=args.samples,
                verbose=not args.quiet,
                report=_within(args.report, args.out, tmp),
                fork_workers=entry_process(),
            )
    except KeyboardInterrupt:
        raise KeyboardInterrupt(
            f"{args.out} left as it was (par4 reproduce writes its directory whole); "
            "`par4 study reproduce --out DIR` runs the ensembles resumably"
        ) from None
    print(f"wrote {args.out}/report.md" + (f" and {args.report}" if args.report else ""))
    return 0


def _within(path, out, tmp):
    """``path``, or where it lies in ``tmp`` when it is inside ``out``: ``out`` is built in ``tmp`` and then
    renamed into place whole, which would remove a file written into ``out`` meanwhile."""
    from pathlib import Path

    if path is None:
        return None
    p, o = Path(path).resolve(), Path(out).resolve()
    return Path(tmp) / p.relative_to(o) if p.is_relative_to(o) else path


def _add_run_options(sp, *, many=False):
    if many is None:  # batch: the base controller
        sp.add_argument("--controller", dest="controller_name", default=None, help="base controller (anpd)")
    elif many:
        sp.add_argument(
            "--controllers",
            default=None,
            help="comma-separated names or MODULE:CLASS (default: apd, anpd, nanpd, napd, ctc)",
        )
    else:
        sp.add_argument(
            "--controller",
            default=None,
            help="apd | anpd | nanpd | napd | ctc | pid | adrc | joint_pd | joint_pid, or MODULE:CLASS of your own "
            "(docs/architecture.md); "
            "default: [controller] name of --config, else anpd",
        )
    sp.add_argument("--config", default=None, help="scenario TOML file")
    sp.add_argument("--robot", default=None, help="robot TOML file or name: par4 (default), delta3")
    sp.add_argument(
        "--trajectory",
        default=None,
        help="sinusoid | circle | p2p | pick_and_place | file:PATH (CSV or Parquet of t,x,y,z)",
    )
    sp.add_argument("--duration", type=float, default=None, help="horizon [s] (1)")
    sp.add_argument("--dt", type=float, default=None, help="RK4 step [s] (1e-4)")
    sp.add_argument(
        "--control-dt", dest="control_dt", type=float, default=None, help="controller period [s] (dt); 0 = continuous"
    )
    sp.add_argument("--start", default=None, help="start at rest at X,Y,Z [m] (default: on the reference)")
    sp.add_argument("--saturation", default=None, help="clip | scale | none (clip)")
    sp.add_argument("--gains", default=None, help="gain preset: paper-literal (Table 2 with delta_y = 0)")
    sp.add_argument(
        "--distribution",
        default=None,
        help="pinv | minmax | preload | saturation_aware: how the motors share the force (pinv)",
    )
    sp.add_argument("--preload", type=float, default=None, help="internal torque of --distribution preload [N m]")
    sp.add_argument("--engine", default=None, help="compiled | reference (compiled)")
    sp.add_argument("--plant", default=None, help="model | mujoco (model)")
    sp.add_argument("--method", default=None, help="rk4 | DOP853 | Radau (rk4)")
    sp.add_argument(
        "--record-every",
        dest="record_every",
        type=int,
        default=None,
        help="keep every k-th sample of the series (1); 0 keeps only the metrics, "
        "which are computed on every step either way (the run holds the full series while it runs: "
        "--memory-budget counts it)",
    )
    sp.add_argument(
        "--record-state",
        dest="record_state",
        action="store_true",
        default=None,
        help="keep the series of a controller's state (pid, adrc or your own law with a state): "
        "the state columns of timeseries.csv/.npz",
    )
    sp.add_argument(
        "--memory-budget",
        dest="memory_budget",
        type=float,
        default=None,
        help="bytes a run may allocate (default: half the available memory)",
    )
    sp.add_argument(
        "--mujoco",
        action="append",
        metavar="KEY=VALUE",
        help="MuJoCo plant option, e.g. gravity=9.81, payload=0.5, viscous=0.05, coulomb=0.5, "
        "encoder_counts=65536, noise_std=1e-5, seed=1, delay=2, forearm_inertia=true",
    )
    sp.add_argument(
        "--out",
        type=out_dir,
        default=None,
        help="directory to save the time series, metrics and config "
        "(written whole or not at all; refused if not empty)",
    )
    sp.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    sp.add_argument("--report", default=None, metavar="FILE.html", help="also write a self-contained HTML report")
    sp.add_argument("--json", action="store_true", help="print one JSON object")


# ---- parser ----------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from par4 import __version__

    p = _Parser(prog="par4", description="Delta/Par4-like robot toolkit")
    p.add_argument("--version", action="version", version=f"par4 {__version__}")
    sub = p.add_subparsers(dest="command", required=True)  # its parsers are _Parsers too, and theirs

    sp = sub.add_parser("inspect", help="kinematics and dynamics at one plate state")
    sp.add_argument("--pose", default="-0.15,0,-0.53", help="plate position X,Y,Z [m]")
    sp.add_argument("--velocity", default=None, help="plate velocity VX,VY,VZ [m/s]")
    sp.add_argument("--robot", default=None, help="robot TOML file or name: par4 (Table 1, default), delta3")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.set_defaults(func=_inspect)

    sp = sub.add_parser("simulate", help="run one controller on a scenario")
    _add_run_options(sp)
    sp.set_defaults(func=_simulate)

    sp = sub.add_parser("export", help="compile a controller into a C library for a real-time target")
    _add_run_options(sp)
    from par4.export.cli import add_options as _export_options

    _export_options(sp)
    sp.set_defaults(func=_export)

    sp = sub.add_parser("compare", help="run several controllers on the same scenario")
    _add_run_options(sp, many=True)
    sp.set_defaults(func=_compare)

    sp = sub.add_parser(
        "batch",
        help="run a grid of scenario variants on all cores",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="grid values:\n"
        "  --grid controller=apd,anpd                 scalars: comma-separated\n"
        "  --grid controller.kp=1e4,2e4               a gain, the same on every axis\n"
        "  --grid 'simulation.start=-0.15,0,-0.53;-0.1,0,-0.53'\n"
        "                                             vectors: x,y,z separated by ';' (quote it)\n"
        "\nexit status: 0 every run completed; 1 some run stopped early (diverged,\n"
        "left_workspace, ...); 2 some run was refused or failed, or the command was;\n"
        "3 a defect in par4; 130 interrupted (143 by SIGTERM; the finished rows are\n"
        "kept in --out; rerun with --resume).",
    )
    _add_run_options(sp, many=None)
    sp.add_argument(
        "--grid",
        action="append",
        metavar="KEY=V1,V2",
        help="an axis of the grid: controller, controller.<gain>, robot.<field>, "
        "trajectory.<field>, simulation.<setting> (repeatable); vectors: "
        "KEY=x,y,z;x,y,z",
    )
    sp.add_argument(
        "--resume", action="store_true", help="finish the interrupted batch in --out: run only the rows it lacks"
    )
    sp.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    sp.add_argument("--series", action="store_true", help="also save every run's time series")
    sp.set_defaults(func=_batch)

    sp = sub.add_parser(
        "warmup",
        help="compile the kernels once after an install (later runs load them from numba's cache)",
    )
    sp.add_argument("--controllers", default=None, help="comma-separated controllers (default: every built-in one)")
    sp.add_argument(
        "--kernels",
        default="single,lockstep,mujoco",
        help="comma-separated kinds: single (one run), lockstep (ensembles), mujoco (the MuJoCo plant's loop)",
    )
    sp.add_argument("--quiet", action="store_true", help="print nothing but errors")
    sp.set_defaults(func=_warmup)

    sp = sub.add_parser("config", help="print the effective scenario, every default filled in (TOML)")
    csub = sp.add_subparsers(dest="config_command", metavar="COMMAND")
    sp.set_defaults(func=needs_command(sp, ("show",)))
    cp = csub.add_parser("show", help="print the scenario --config and the options describe")
    cp.add_argument("--config", default=None, help="scenario TOML file")
    cp.add_argument("--robot", default=None, help="robot TOML file or name: par4 (default), delta3")
    cp.add_argument("--controller", default=None, help="the controller (default: the file's, else anpd)")
    cp.add_argument(
        "--trajectory",
        default=None,
        help="sinusoid | circle | p2p | pick_and_place | file:PATH (CSV or Parquet of t,x,y,z)",
    )
    cp.add_argument("--start", default=None, help="start at rest at X,Y,Z [m]")
    cp.set_defaults(func=_config_show, command="config show")

    sp = sub.add_parser("validate", help="check the simplified model against the MuJoCo plant")
    sp.add_argument("--out", type=out_dir, default="validation", help="output directory (validation/)")
    sp.add_argument("--states", type=int, default=200, help="random states for the acceleration check")
    sp.add_argument("--realism", action="store_true", help="also run the realism study (about a minute)")
    sp.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    sp.set_defaults(func=_validate)

    sp = sub.add_parser("render", help="offscreen pictures of the robot (MuJoCo)")
    sp.add_argument(
        "--out",
        type=out_dir,
        default=None,
        help="directory of the still and frames (render/; with --video only: none written)",
    )
    sp.add_argument("--pose", default=None, help="plate position of the still X,Y,Z [m] (-0.15,0,-0.53)")
    sp.add_argument("--robot", default=None, help="robot TOML file or name: par4, delta3")
    sp.add_argument("--frames", type=int, default=0, help="also write N frames of a run")
    sp.add_argument("--controller", default=None, help="controller of the run the frames or video show (apd)")
    sp.add_argument("--duration", type=float, default=None, help="duration of that run [s] (0.34)")
    _add_video_options(sp)
    sp.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    sp.set_defaults(func=_render)

    sp = sub.add_parser("reproduce", help="reproduce the paper's tables and figures")
    sp.add_argument("--out", type=out_dir, default="reproduction", help="output directory (reproduction/)")
    sp.add_argument("--engine", default="compiled", help="compiled | reference")
    sp.add_argument(
        "--study",
        action="store_true",
        help="also run the assumption study of docs/reproduction.md: one run per variant, then every variant as an "
        "ensemble of --samples nudged starts (intervals, paired win rates)",
    )
    sp.add_argument(
        "--samples", type=int, default=100, help="nudged starts per variant with --study (100; 0: no ensembles)"
    )
    sp.add_argument("--quiet", action="store_true", help="no progress output")
    sp.add_argument("--report", default=None, metavar="FILE.html", help="also write a self-contained HTML report")
    sp.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    sp.set_defaults(func=_reproduce)

    from par4.analysis.cli import add_commands  # workspace, capability, cycle

    add_commands(sub)
    from par4.identification.cli import add_commands as _add_identification_commands

    _add_identification_commands(sub)  # par4 excite | identify
    _add_report_commands(sub)
    from par4.paper.commands import study_reproduce
    from par4.studies.cli import add_commands as _add_study_commands

    _add_study_commands(sub, reproduce=study_reproduce)  # par4 study run | report | reproduce
    return p


class _Parser(argparse.ArgumentParser):
    """An argument parser that leaves itself in the arguments it parses (``_parser``: the deepest one wins).

    ``main`` reports an unknown option with the usage of the (sub)command
    that was given it, ``par4 study run`` rather than ``par4``.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.set_defaults(_parser=self)


# ---- report, plot, render --video ------------------------------------------


def _check_outputs(args) -> None:
    """Refuse an --out or --report that could not be written, before the run rather than after it."""
    from par4.io import check_output_dir

    if getattr(args, "out", None):
        check_output_dir(args.out, overwrite=args.overwrite)
    _check_report(args)


def _check_report(args) -> None:
    """Refuse a --report that cannot be written, before anything runs."""
    if getattr(args, "report", None):
        import os

        from par4.report.html import check_report_path

        p = check_report_path(args.report)
        parent = p.parent if str(p.parent) else Path(".")
        out = getattr(args, "out", None)
        made = out is not None and parent.resolve().is_relative_to(Path(out).resolve())  # the command writes --out
        if not parent.is_dir() and not made:
            raise CLIError(f"--report {args.report!r}: its directory {str(parent)!r} does not exist; create it first")
        if parent.is_dir() and not os.access(parent, os.W_OK | os.X_OK):
            raise CLIError(f"--report {args.report!r}: cannot write in {str(parent)!r}; choose another place")


def _write_report(args, source, quiet=False):
    if getattr(args, "report", None):
        from par4.report import write_report

        try:
            p = write_report(source, args.report)
        except OSError as exc:  # after the run: its --out, if any, is saved already
            raise CLIError(f"--report {args.report!r}: cannot write it ({exc.strerror or exc})") from None
        print(f"wrote {p}", file=sys.stderr if quiet else sys.stdout)


def _report(args) -> int:
    from pathlib import Path

    from par4.report import write_report

    src = Path(args.path)
    out = args.output or (src / "report.html" if src.is_dir() else src.with_suffix(".html"))
    print(f"wrote {write_report(_plot_source(src, 'par4 report'), out, title=args.title)}")
    return 0


def _plot_source(src: Path, what: str):
    """What ``par4 report`` or ``par4 plot`` shows of ``src``: a study directory's rows, else the path."""
    if src.is_dir() and (src / "study.json").is_file():
        from par4.studies.extras import READ_MODULES, require

        require(f"{what} of a study directory", READ_MODULES)
        from par4.studies.report import study_source

        return study_source(src)
    return src


def _plot(args) -> int:
    from par4.report.quick import plot_source

    src = Path(args.run_dir)
    given = _plot_source(src, "par4 plot")
    paths = plot_source(src, args.out, fmt=args.format, source=None if given is src else given)
    print(f"wrote {len(paths)} plots to {paths[0].parent}/ ({', '.join(p.name for p in paths)})")
    return 0


def _video_source(args):
    """(the saved run of ``--run`` or None, (width, height)) of the video, checked; None without ``--video``."""
    if not args.video:
        return None
    if args.fps is not None and args.fps < 1:
        raise CLIError(f"--fps {args.fps}: expected a whole number of frames per second >= 1")
    if args.speed is not None and not (math.isfinite(args.speed) and args.speed > 0):
        raise CLIError(f"--speed {args.speed}: expected simulated seconds per video second > 0")
    w, h = parse_vector(args.size, "--size", 2).astype(int) if args.size else (640, 480)
    if not (16 <= w <= MAX_FRAME and 16 <= h <= MAX_FRAME):
        raise CLIError(
            f"--size {args.size!r}: expected a width and a height from 16 to {MAX_FRAME} pixels, e.g. 640,480"
        )
    res = None
    if args.run:
        from pathlib import Path

        from par4.simulation.results import SimulationResult

        if not (Path(args.run) / "timeseries.npz").is_file():
            raise CLIError(f"--run {args.run!r}: not a saved run (no timeseries.npz); give a par4 simulate --out DIR")
        res = SimulationResult.load(args.run)
    return res, (int(w), int(h))


#: The largest video frame side par4 renders [pixels] (an offscreen buffer of 8192 x 8192 is 256 MB).
MAX_FRAME = 8192


def _render_video(args, robot, source, controller: str, duration: float) -> None:
    """The video of ``--video`` from :func:`_video_source`'s checked (run, size); nothing without one."""
    if source is None:
        return
    from par4.viz.video import write_video

    res, (w, h) = source
    if res is None:
        from par4.control import make_controller
        from par4.simulation import simulate
        from par4.simulation.scenario import Scenario

        res = simulate(Scenario(robot=robot, controller=make_controller(controller)), duration=duration)
    fps = 30 if args.fps is None else args.fps
    speed = 0.25 if args.speed is None else args.speed
    print(f"wrote {write_video(res, args.video, fps=fps, speed=speed, width=w, height=h)}")


def _add_video_options(sp) -> None:
    sp.add_argument("--video", default=None, metavar="FILE", help="also write a video of a run: .mp4 or .gif")
    sp.add_argument("--run", default=None, metavar="DIR", help="film this saved run (par4 simulate --out DIR)")
    sp.add_argument("--fps", type=int, default=None, help="video frames per second (30)")
    sp.add_argument("--speed", type=float, default=None, help="simulated seconds per video second (0.25)")
    sp.add_argument("--size", default=None, metavar="W,H", help="video frame size in pixels (640,480)")


def _add_report_commands(sub) -> None:
    sp = sub.add_parser("report", help="a self-contained HTML report of saved runs, a batch or a study")
    sp.add_argument("path", help="a run directory, a directory of runs (compare --out), a batch or a study directory")
    sp.add_argument("-o", "--output", default=None, help="HTML file (default: PATH/report.html)")
    sp.add_argument("--title", default=None, help="page title")
    sp.set_defaults(func=_report)
    sp = sub.add_parser("plot", help="figures (PNG, SVG, PDF) of a saved run, a comparison, a batch or a study")
    sp.add_argument(
        "run_dir",
        metavar="PATH",
        help="a run (simulate --out): its plots; a comparison (compare --out): the runs overlaid; "
        "a batch or a study directory: distributions with intervals, paired differences, tuning convergence",
    )
    sp.add_argument("--out", type=out_dir, default=None, help="output directory (PATH/plots)")
    sp.add_argument("--format", default="png", choices=("png", "svg", "pdf"), help="figure format (png)")
    sp.set_defaults(func=_plot)


_VECTOR_OPTIONS = ("--pose", "--velocity", "--start", "--direction")


def _join_negative_values(argv: list[str]) -> list[str]:
    """Let ``--pose -0.15,0,-0.53`` through: argparse would read the value as an option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in _VECTOR_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


#: The ``par4`` command's exit statuses.
EXIT_OK = 0  #: every run completed
EXIT_STOPPED = 1  #: some runs stopped early (diverged, singular, left the workspace)
EXIT_BAD_INPUT = 2  #: refused: a bad option, file or value, or a file par4 cannot read or write
EXIT_DEFECT = 3  #: a defect in par4: an exception it did not expect (its traceback goes to a file)
EXIT_SIGINT = 130  #: interrupted by Ctrl-C (SIGINT); what finished is kept
EXIT_SIGTERM = 143  #: terminated by SIGTERM, handled as Ctrl-C


def main(argv: Sequence[str] | None = None, *, exiting: bool = False) -> int:
    """Run one command; its exit status (:data:`EXIT_OK` ... :data:`EXIT_SIGTERM`).

    0: every run completed; 1: some run stopped early; 2: refused (par4's own
    exceptions, :class:`par4.errors.Par4Error`, a file that cannot be read or
    written, memory); 3: a defect in par4 (any other exception: one line
    saying so, its traceback written to a file whose path is printed);
    130 (SIGINT) or 143 (SIGTERM): interrupted, what finished kept.

    ``exiting``: the caller ends the process next (the ``par4`` command,
    :func:`run`): once the command has returned, Ctrl-C is ignored, so that
    one typed during the exit (an interrupted study's second, say) cannot
    add a traceback to what the command said.  A caller in its own process
    keeps its handlers.
    """
    from par4.errors import Par4Error
    from par4.io import interrupt_status, sigterm_as_sigint

    args = None
    guard = _ReaderGone.install()
    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        # a warning in the command's words, as its errors are, not Python's file:line and source line
        cmd = getattr(args, "command", None) or "par4"
        print(f"par4 {cmd}: warning: {message}", file=sys.stderr if file is None else file)

    def command() -> str:
        return getattr(args, "command", None) or "par4"

    warnings.showwarning = show
    try:
        with sigterm_as_sigint():
            parser = build_parser()
            args, extra = parser.parse_known_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
            if extra:  # the subcommand's usage, not the top level's, says what it accepts
                getattr(args, "_parser", parser).error(f"unrecognized arguments: {' '.join(extra)}")
            if isinstance(getattr(args, "out", None), str) and args.out:
                import os

                args.out = os.path.normpath(args.out)  # "run/" is run: the messages name run/still.png, not run//
            _own_process(args)
            code = int(args.func(args) or 0)
            if exiting:  # the par4 command: its work is done, what is left is the exit (a Ctrl-C now changes nothing)
                _ignore_interrupts()
            return code
    except KeyboardInterrupt as exc:
        _ignore_interrupts()  # a second Ctrl-C or SIGTERM must not turn into a traceback
        print(f"interrupted: {exc}" if str(exc) else "interrupted", file=sys.stderr)
        sys.stderr.flush()
        return interrupt_status()
    except (CLIError, Par4Error) as exc:
        print(f"par4 {command()}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:  # a file the command reads or writes: the path and the reason
        print(f"par4 {command()}: error: {_os_error_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MemoryError:
        msg = (
            "out of memory; shorten the run, lengthen dt or lower --memory-budget"
            if cmd_takes_runs(args)
            else "out of memory; ask for less (fewer points, directions or samples)"
        )
        print(f"par4 {command()}: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as exc:  # noqa: BLE001 - anything else is a defect of par4: said so, with its traceback
        where = _write_traceback(exc)
        saved = f"traceback written to {where}" if where else "its traceback could not be written to a file"
        print(
            f"par4 {command()}: internal error (a defect in par4): {type(exc).__name__}: {_one_line(exc)}; {saved}",
            file=sys.stderr,
        )
        return EXIT_DEFECT
    finally:
        warnings.showwarning = shown
        guard.remove()


#: Commands that compile or run no kernel: the par4 command leaves numba and the allocator alone for them.
_NO_KERNEL_COMMANDS = frozenset({"config", "report", "plot"})


def _own_process(args) -> None:
    """What the ``par4`` command opts into, its process being par4's own (a library user's process gets neither).

    numba's compile-time fixes (:func:`par4.compiling.install`: a faster cold
    compilation) and glibc's allocator keeping a run's
    freed series for the next (:func:`par4.simulation.budget.keep_freed_memory`).
    """
    if getattr(args, "command", None) in _NO_KERNEL_COMMANDS:
        return
    from par4.compiling import install
    from par4.simulation.budget import keep_freed_memory

    install()
    keep_freed_memory()


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _os_error_line(exc: OSError) -> str:
    """An OSError as one line: the path it concerns (both, for a rename) and the reason."""
    reason = exc.strerror or _one_line(exc)
    paths = [p for p in (exc.filename, exc.filename2) if p is not None]
    if not paths or exc.strerror is None:  # par4's own words, or no path to name
        return _one_line(exc)
    return f"{' -> '.join(repr(str(p)) for p in paths)}: {reason}"


def _ignore_interrupts() -> None:
    import signal

    for sig in (signal.SIGINT, getattr(signal, "SIGTERM", None)):
        if sig is not None:
            try:
                signal.signal(sig, signal.SIG_IGN)
            except ValueError:  # not the main thread (main() called from a thread)
                pass


def _write_traceback(exc: BaseException) -> str | None:
    """Write ``exc``'s traceback (with the command line and par4's version) to a new file; its path, or None."""
    import os
    import tempfile
    import traceback

    from par4 import __version__

    text = f"par4 {__version__}, Python {sys.version.split()[0]}\ncommand: {' '.join(sys.argv)}\n\n" + "".join(
        traceback.format_exception(type(exc), exc, exc.__traceback__)
    )
    try:
        fd, path = tempfile.mkstemp(prefix="par4-traceback-", suffix=".txt")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
    except OSError:
        return None
    return path


def cmd_takes_runs(args) -> bool:
    """Whether the command has the run options (``--duration``, ``--dt``, ``--memory-budget``)."""
    return args is not None and hasattr(args, "memory_budget")


class _ReaderGone:
    """``sys.stdout`` that stops writing, quietly, once its reader has gone (``par4 inspect | head -3``).

    The command goes on, so what it writes to files is written and its exit
    status is its own; what it would still print goes nowhere (the standard
    output's descriptor then points at the null device, so that the final
    flush finds a reader too).  Any other error of the stream is raised.
    """

    def __init__(self, stream):
        self._stream, self.gone, self._saved = stream, False, None

    @classmethod
    def install(cls) -> _ReaderGone:
        guard = cls(sys.stdout)
        if sys.stdout is not None and not isinstance(sys.stdout, cls):
            sys.stdout = guard  # type: ignore[assignment]
        return guard

    def remove(self) -> None:
        """Put ``sys.stdout`` back, and its descriptor where it pointed (a caller of :func:`main` in-process)."""
        import os

        if sys.stdout is self:
            sys.stdout = self._stream
        if self._saved is not None:
            try:
                self._stream.flush()  # what was buffered goes to the null device, not to the restored reader
            except (OSError, ValueError):
                pass
            try:
                os.dup2(self._saved, self._stream.fileno())
                os.close(self._saved)
            except (OSError, ValueError, AttributeError):
                pass
            self._saved = None

    def _lost(self) -> None:
        import os

        self.gone = True
        try:
            fileno = self._stream.fileno()
            self._saved = os.dup(fileno)
            fd = os.open(os.devnull, os.O_WRONLY)
            os.dup2(fd, fileno)
            os.close(fd)
        except (OSError, ValueError, AttributeError):  # no descriptor (a captured stream): nothing to redirect
            pass

    def write(self, text: str) -> int:
        if not self.gone:
            try:
                return self._stream.write(text)
            except BrokenPipeError:
                self._lost()
        return len(text)

    def flush(self) -> None:
        if not self.gone:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._lost()

    def __getattr__(self, name):
        return getattr(self._stream, name)


def run() -> None:
    """The ``par4`` command: :func:`main` inside :func:`par4.compiling.fewer_collections`, then an ordinary exit.

    The standard output is flushed before the interpreter's exit: one that
    cannot be written (a full disk) is said in one line, with exit status
    120, as Python's own exit gives, without Python's report of the failed flush.
    """
    try:
        from par4.compiling import fewer_collections

        with fewer_collections():  # the command's process: the collector every 200,000 allocations, not 700
            code = main(exiting=True)
    except KeyboardInterrupt:  # a signal before main's own answer to it is in place: the same answer
        from par4.io import interrupt_status

        _ignore_interrupts()
        print("interrupted", file=sys.stderr)
        code = interrupt_status()
    stream = sys.stdout
    if stream is not None:
        try:
            stream.flush()
        except BrokenPipeError:  # par4 ... | head: the reader has gone, nothing is lost
            _drop_stdout()
        except ValueError:  # closed from Python: nothing left to write, as Python's own exit treats it
            pass
        except OSError as exc:  # a full disk, an I/O error: fail as Python's own exit would (status 120)
            try:
                print(f"par4: error: could not write the output ({exc})", file=sys.__stderr__, flush=True)
            except (OSError, ValueError, AttributeError):
                pass
            _drop_stdout()
            code = 120
    sys.exit(code)


def _drop_stdout() -> None:
    """Point the standard output's descriptor at the null device: what its buffer holds (unwritable) goes there."""
    import os

    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, sys.stdout.fileno())
        os.close(fd)
    except (OSError, ValueError, AttributeError):
        pass


if __name__ == "__main__":  # pragma: no cover
    run()
