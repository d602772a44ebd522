"""``par4 reproduce``: the paper's scenario, Tables 3-4, Figures 4 and 8-12, V(t), report.md.

The scenario is par4's default (``Scenario()`` with each controller's
defaults): the sinusoid of eq (51) for 1 s, RK4 at 1e-4 s with the controller
sampled at the same rate (zero-order hold), start on the reference at rest,
per-motor clipping at 90 N m.  ``docs/reproduction.md`` explains each choice;
:func:`assumption_study` measures how the numbers move when each changes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from par4 import __version__
from par4.control import fal, make_controller
from par4.errors import ConfigError
from par4.io import dumps
from par4.simulation import simulate
from par4.simulation.results import improvement
from par4.simulation.scenario import Scenario

__all__ = ["PAPER", "reproduce", "assumption_study", "ASSUMPTIONS", "ensemble_study", "ensemble_specs"]

#: The paper's reported RMSE [m] (Tables 3 and 4) and improvements [%].
PAPER = {"apd": 0.0068, "anpd": 0.0013, "nanpd": 0.0052, "table3_improvement": 78.27, "table4_improvement": 75.0}


def _fmt(x: float) -> str:
    return f"{x:.10g}"


def _runs(engine: str) -> dict:
    base = Scenario().replace(engine=engine)
    out = {}
    for name in ("apd", "anpd", "nanpd"):
        out[name] = simulate(base.replace(controller=make_controller(name)))
    return out


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _fig_fal(path: Path):
    plt = _plt()
    x = np.linspace(-1, 1, 801)
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for a in (0.1, 0.5, 1.0, 1.5):
        ax.plot(x, fal(x, a, 0.1), label=f"alpha = {a:g}")
    ax.axvspan(-0.1, 0.1, color="0.9", label="linear region |x| <= delta = 0.1")
    ax.set(xlabel="x", ylabel="fal(x, alpha, delta)", title="Fig. 4: Han's fal function (eq 20)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fig_reference(res, path: Path):
    plt = _plt()
    fig, axs = plt.subplots(3, 1, figsize=(6, 6), sharex=True)
    for i, lab in enumerate("xyz"):
        axs[i].plot(res.t, res.X_ref[:, i])
        axs[i].set_ylabel(f"{lab}_d [m]")
        axs[i].grid(alpha=0.3)
    axs[0].set_title("Fig. 8: reference trajectory (eq 51)")
    axs[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


_DASHES = ("-", "--", ":", "-.")
_MARKERS = ("o", "s", "^", "D")


def _fig_series(runs, names, series, title, path: Path):
    """Stacked panels, one per column of a series: ``error`` (x y z) or ``tau`` (N m, one per motor).

    Runs differ in colour, dash style and marker, so a line lying exactly on
    another still shows.  Errors get a second column with |e| on a log axis:
    nanometre errors are invisible on the millimetre axis.
    """
    plt = _plt()
    errors = series == "error"
    n = 3 if errors else max(getattr(runs[k], series).shape[1] for k in names)
    labels = [f"e_{a} [mm]" for a in "xyz"] if errors else [f"tau_{m} [N m]" for m in range(1, n + 1)]
    scale = 1e3 if errors else 1.0
    cols = 2 if errors else 1
    fig, axs = plt.subplots(n, cols, figsize=(7 * cols, 2.0 * n + 1), sharex=True, squeeze=False)
    for j, name in enumerate(names):
        r = runs[name]
        data = getattr(r, series)
        style = dict(
            label=name.upper(),
            lw=1.1,
            ls=_DASHES[j % 4],
            marker=_MARKERS[j % 4],
            ms=3.5,
            markevery=(j * max(1, len(r.t) // 24), max(1, len(r.t) // 12)),
            color=f"C{j}",
        )
        for i in range(n):
            axs[i, 0].plot(r.t, data[:, i] * scale, **style)
            if errors:
                e = np.abs(data[:, i]).astype(float)
                e[~(e > 0)] = np.nan
                if np.any(np.isfinite(e)):
                    axs[i, 1].semilogy(r.t, e, **style)
    for i, lab in enumerate(labels):
        if errors and not axs[i, 1].lines:
            axs[i, 1].text(
                0.5,
                0.5,
                f"e_{'xyz'[i]} = 0 exactly in every run",
                ha="center",
                va="center",
                transform=axs[i, 1].transAxes,
            )
            axs[i, 1].set_yticks([])
        axs[i, 0].set_ylabel(lab)
        for c in range(cols):
            axs[i, c].grid(alpha=0.3, which="both")
        if errors:
            axs[i, 1].set_ylabel(f"|e_{'xyz'[i]}| [m], log")
    axs[0, 0].legend()
    axs[0, 0].set_title(title)
    if errors:
        axs[0, 1].set_title("the same, magnitude on a log axis (gaps: exactly 0)")
    for c in range(cols):
        axs[-1, c].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fig_lyapunov(runs, path: Path):
    """V(t) on a log axis scaled to the runs after their first 1 % (V(0) ~ 1e-29 on the reference)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    tail = []
    for j, (name, r) in enumerate(runs.items()):
        V = np.asarray(r.lyapunov, dtype=float).copy()
        V[~(V > 0)] = np.nan
        ax.semilogy(r.t, V, label=name.upper(), lw=1.1, ls=_DASHES[j % 4], color=f"C{j}")
        if len(r.t) > 1:
            tail.append(V[r.t >= r.t[0] + 0.01 * (r.t[-1] - r.t[0])])
    tail = np.concatenate(tail) if tail else np.array([])
    tail = tail[np.isfinite(tail)]
    if tail.size:
        ax.set_ylim(np.percentile(tail, 0.5) / 3, tail.max() * 3)
    ax.set(
        xlabel="t [s]",
        ylabel="V(t) [J]",
        title="Lyapunov function of eq (39) along each run\n(axis scaled past the start-up value at t = 0)",
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _table(rows, header):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def reproduce(
    out: str | Path = "reproduction",
    *,
    engine: str = "compiled",
    study: bool = False,
    samples: int = 100,
    verbose: bool = True,
    report: str | Path | None = None,
    fork_workers: bool = False,
) -> Path:
    """Run the reproduction and write its files to ``out``; returns the directory.

    Files: ``table3.md``, ``table4.md``, ``results.json`` (every metric and
    configuration), ``fig04_fal.png``, ``fig08_reference.png``,
    ``fig09_errors_apd_anpd.png``, ``fig10_torques_apd_anpd.png``,
    ``fig11_errors_nanpd_anpd.png``, ``fig12_torques_nanpd_anpd.png``,
    ``lyapunov.png``, ``offset_errors.png``, ``report.md`` and, with ``study=True``, ``assumptions.md``
    (one realisation per variant) and, with ``samples`` > 0, ``ensembles/ensembles.md``: every variant
    as an ensemble of ``samples`` nudged starts (:func:`ensemble_study`), the intervals and paired win
    rates that decide the claims.
    With ``report`` (a path ending in .html), also the self-contained HTML
    report of the runs (:func:`par4.report.write_report`).  ``fork_workers``:
    as for :func:`ensemble_study`.
    """
    html_report = report
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = _runs(engine)
    m = {k: r.metrics() for k, r in runs.items()}
    for k, r in runs.items():
        if verbose:
            print(
                f"  {k:<6} {r.status:<10} RMSE {m[k].rmse:.4e} m, RMSE_xz {m[k].rmse_xz:.4e} m, "
                f"peak {m[k].peak_torque:.1f} N m"
            )
    imp3 = improvement(m["apd"].rmse, m["anpd"].rmse)
    imp4 = improvement(m["nanpd"].rmse_xz, m["anpd"].rmse_xz)
    t3 = _table(
        [
            ["APD", PAPER["apd"], _fmt(m["apd"].rmse)],
            ["ANPD", PAPER["anpd"], _fmt(m["anpd"].rmse)],
            ["improvement [%]", f"{PAPER['table3_improvement']} (80.9 recomputed)", f"{imp3:.2f}"],
        ],
        ["Table 3: RMSE, all axes [m]", "paper", "par4"],
    )
    t4 = _table(
        [
            ["NANPD", PAPER["nanpd"], _fmt(m["nanpd"].rmse_xz)],
            ["ANPD", PAPER["anpd"], _fmt(m["anpd"].rmse_xz)],
            ["improvement [%]", PAPER["table4_improvement"], f"{imp4:.2f}"],
        ],
        ["Table 4: RMSE, x and z [m]", "paper", "par4"],
    )
    (out / "table3.md").write_text(t3 + "\n")
    (out / "table4.md").write_text(t4 + "\n")
    results = {
        "par4_version": __version__,
        "runs": {k: {"summary": r.summary(), "config": r.config} for k, r in runs.items()},
        "table3": {"apd": m["apd"].rmse, "anpd": m["anpd"].rmse, "improvement": imp3},
        "table4": {"nanpd": m["nanpd"].rmse_xz, "anpd": m["anpd"].rmse_xz, "improvement": imp4},
    }
    (out / "results.json").write_text(dumps(results, indent=2))
    _fig_fal(out / "fig04_fal.png")
    _fig_reference(runs["apd"], out / "fig08_reference.png")
    _fig_series(
        runs, ["apd", "anpd"], "error", "Fig. 9: tracking errors, APD vs ANPD", out / "fig09_errors_apd_anpd.png"
    )
    _fig_series(runs, ["apd", "anpd"], "tau", "Fig. 10: motor torques, APD vs ANPD", out / "fig10_torques_apd_anpd.png")
    _fig_series(
        runs, ["nanpd", "anpd"], "error", "Fig. 11: tracking errors, NANPD vs ANPD", out / "fig11_errors_nanpd_anpd.png"
    )
    _fig_series(
        runs, ["nanpd", "anpd"], "tau", "Fig. 12: motor torques, NANPD vs ANPD", out / "fig12_torques_nanpd_anpd.png"
    )
    _fig_lyapunov(runs, out / "lyapunov.png")
    offset = {
        k: simulate(Scenario(controller=make_controller(k)).replace(engine=engine, start=(-0.145, 0.0, -0.53)))
        for k in ("apd", "anpd", "nanpd")
    }
    _fig_series(
        offset,
        ["apd", "anpd", "nanpd"],
        "error",
        "Started at rest 5 mm off the reference (saturation on)",
        out / "offset_errors.png",
    )
    study_md = ""
    if study:
        study_md = assumption_study(engine=engine, verbose=verbose)
        (out / "assumptions.md").write_text(study_md)
        if samples > 0:
            if verbose:
                print(f"  every variant as an ensemble of {samples} nudged starts -> ensembles/ensembles.md")
            ensemble_study(out / "ensembles", samples=samples, quiet=not verbose, fork_workers=fork_workers)
    s = Scenario().settings
    rows = [
        [
            k.upper(),
            r.status,
            _fmt(m[k].rmse),
            _fmt(m[k].rmse_xz),
            f"{m[k].max_abs_error[0]:.3e}",
            f"{m[k].max_abs_error[2]:.3e}",
            f"{m[k].peak_torque:.2f}",
            f"{100 * m[k].saturated_fraction:.1f}",
        ]
        for k, r in runs.items()
    ]
    report = f"""# par4 reproduction of the paper's simulations

par4 {__version__}, engine `{engine}`.  Scenario: the sinusoid of eq (51) for
{s.duration:g} s; RK4 at dt = {s.dt:g} s with the controller sampled every step
(zero-order hold); start on the reference at rest, X0 = (-0.15, 0, -0.53) m;
per-motor torque clipping at 90 N m; Table 1 robot; Table 2 gains with
delta_y = delta_x for the nonlinear controllers (see `docs/reproduction.md`).

## Results

{_table(rows, ["controller", "status", "RMSE [m]", "RMSE_xz [m]", "max abs e_x [m]", "max abs e_z [m]", "peak torque [N m]", "saturated [%]"])}

{t3}

{t4}

The paper's 78.27 % is not what its own RMSEs give: (0.0068 - 0.0013) / 0.0068 = 80.9 %.

## What this shows

par4's simplified model is the plant the controllers were designed on, and
the paper's augmented controllers cancel it exactly: started on the reference,
APD and ANPD track to within the zero-order-hold error of the sampled
controller (micrometres for APD, nanometres for ANPD's far stiffer linear
region), three orders of magnitude below the paper's millimetres.  The
paper's numbers need some other assumption (a start off the reference, a
slower controller, ...); `docs/reproduction.md` and, with `--study`,
`assumptions.md` measure which.

## Figures

- Fig. 4, fal: ![](fig04_fal.png)
- Fig. 8, reference: ![](fig08_reference.png)
- Fig. 9, errors APD vs ANPD: ![](fig09_errors_apd_anpd.png)
- Fig. 10, torques APD vs ANPD: ![](fig10_torques_apd_anpd.png)
- Fig. 11, errors NANPD vs ANPD: ![](fig11_errors_nanpd_anpd.png)
- Fig. 12, torques NANPD vs ANPD: ![](fig12_torques_nanpd_anpd.png)
- V(t) of eq (39): ![](lyapunov.png)
- the same controllers started at rest 5 mm off the reference, where the 90 N m
  limit binds: ![](offset_errors.png)

Every metric and the full configuration of each run are in `results.json`.
"""
    if study_md:
        report += "\n## Assumption study\n\n" + study_md
    (out / "report.md").write_text(report)
    if html_report:
        from par4.report import write_report

        both = {**runs, **{f"{k} (5 mm off)": r for k, r in offset.items()}}
        write_report(
            both, html_report, title="par4 reproduction of the paper's simulations", notes=[("report.md", report)]
        )
    return out


# ---- the assumption study --------------------------------------------------


def _variants():
    """(label, scenario changes, gain preset) for the study."""
    return [
        ("par4 default (on reference, 10 kHz ZOH, clip)", {}, None),
        ("start at rest at the centre (0, 0, -0.53)", {"start": (0.0, 0.0, -0.53)}, None),
        ("start at rest 5 mm off (-0.145, 0, -0.53)", {"start": (-0.145, 0.0, -0.53)}, None),
        ("control 1 kHz (ZOH)", {"control_dt": 1e-3}, None),
        ("control 5 kHz (ZOH)", {"control_dt": 2e-4}, None),
        ("continuous control", {"control_dt": 0.0}, None),
        ("no saturation", {"saturation": "none"}, None),
        ("direction-preserving saturation", {"saturation": "scale"}, None),
        ("delta_y literal (= 0)", {}, "paper-literal"),
        ("delta_y literal, y start 1e-9 m off", {"start": (-0.15, 1e-9, -0.53)}, "paper-literal"),
        ("5 mm off + direction-preserving saturation", {"start": (-0.145, 0.0, -0.53), "saturation": "scale"}, None),
        ("5 mm off + continuous control", {"start": (-0.145, 0.0, -0.53), "control_dt": 0.0}, None),
        ("5 mm off + no saturation", {"start": (-0.145, 0.0, -0.53), "saturation": "none"}, None),
        ("centre start + no saturation", {"start": (0.0, 0.0, -0.53), "saturation": "none"}, None),
        ("centre start + 1 kHz", {"start": (0.0, 0.0, -0.53), "control_dt": 1e-3}, None),
    ]


ASSUMPTIONS = [v[0] for v in _variants()]


def _verdict(baseline: float, candidate: float) -> str:
    """Is candidate better than baseline?  'tie' within 1 %, 'both ~0' below 0.1 um."""
    if max(baseline, candidate) < 1e-7:
        return "both ~0"
    if abs(candidate - baseline) <= 0.01 * max(baseline, candidate):
        return "tie"
    return "yes" if candidate < baseline else "no"


def assumption_study(
    *, engine: str = "compiled", controllers=("apd", "anpd", "nanpd", "napd", "ctc"), verbose: bool = False
) -> str:
    """RMSE of each controller as each unstated assumption changes; returns markdown."""
    rows = []
    claims = []
    for label, changes, preset in _variants():
        row = [label]
        rm = {}
        for name in controllers:
            ctrl = make_controller(name, {"preset": preset} if preset and name in ("anpd", "nanpd") else None)
            res = simulate(Scenario(controller=ctrl).replace(engine=engine, **changes))
            mm = res.metrics()
            rm[name] = mm
            flag = "" if res.status == "completed" else f" ({res.status} at {res.t[-1]:.3g} s)"
            row.append(f"{mm.rmse:.3e} / {mm.rmse_xz:.3e}{flag}")
        rows.append(row)
        a, b, c = rm["apd"].rmse, rm["anpd"].rmse, rm["nanpd"].rmse_xz
        claims.append(
            [
                label,
                _verdict(a, b),
                _verdict(c, rm["anpd"].rmse_xz),
                f"{improvement(a, b):.1f}",
                f"{improvement(c, rm['anpd'].rmse_xz):.1f}",
            ]
        )
        if verbose:
            print("  " + " | ".join(row))
    t1 = _table(rows, ["assumption"] + [f"{n.upper()} RMSE / RMSE_xz [m]" for n in controllers])
    t2 = _table(
        claims,
        [
            "assumption",
            "ANPD < APD (all axes)",
            "ANPD < NANPD (x, z)",
            "Table 3 improvement [%] (paper 80.9)",
            "Table 4 improvement [%] (paper 75)",
        ],
    )
    return (
        f"Each cell: RMSE over all axes (eq 52) / over x and z only, 1 s, engine `{engine}`.\n\n"
        f"{t1}\n\nWhich of the paper's claims hold under each assumption:\n\n{t2}\n"
    )


# ---- the assumption study as ensembles ---------------------------------------


def _slug(label: str) -> str:
    import re

    return re.sub(r"[^a-z0-9]+", "-", label.lower()).strip("-")[:60]


def ensemble_specs(
    samples: int = 100,
    *,
    nudge: float = 1e-9,
    seed: int = 20240611,
    duration: float = 1.0,
    controllers=("apd", "anpd", "nanpd", "napd", "ctc"),
) -> list[tuple[str, dict]]:
    """Every variant of :func:`assumption_study` as an ensemble study spec: (label, spec dict).

    Each variant's start (the reference's start at rest, (-0.15, 0, -0.53),
    where it starts on the reference) is nudged by a uniform draw in
    [-nudge, nudge] m in x and in y, the same ``samples`` draws for every
    controller (paired).
    """
    out = []
    for label, changes, preset in _variants():
        sim = {"duration": duration}
        start = changes.get("start", (-0.15, 0.0, -0.53))
        sim.update({k: v for k, v in changes.items() if k != "start"})
        sim["start"] = list(start)
        ctables = {}
        if preset:
            ctables = {n: {"preset": preset} for n in controllers if n in ("anpd", "nanpd")}
        out.append(
            (
                label,
                {
                    "study": {
                        "kind": "ensemble",
                        "name": label,
                        "seed": seed,
                        "samples": samples,
                        "controllers": list(controllers),
                        "metrics": ["rmse", "rmse_xz", "peak_torque"],
                        "bootstrap": 2000,
                    },
                    "scenario": {"simulation": sim, "controllers": ctables},
                    "distributions": {
                        f"simulation.start[{i}]": {"dist": "uniform", "low": -nudge, "high": nudge, "mode": "offset"}
                        for i in (0, 1)
                    },
                },
            )
        )
    return out


def _ci(s: dict, key: str, scale: float = 1.0, fmt: str = ".3g") -> str:
    lo, hi = s[f"{key}_ci"]
    return f"{s[key] * scale:{fmt}} [{lo * scale:{fmt}}, {hi * scale:{fmt}}]"


def ensemble_study(
    out: str | Path = "reproduction/ensembles",
    *,
    samples: int = 100,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = True,
    quiet: bool = True,
    variants: list[str] | None = None,
    fork_workers: bool = False,
) -> str:
    """Run the assumption study's variants as ensembles of nudged starts and write ``ensembles.md``.

    Each variant is a study (``par4.studies``) under ``out/<variant>/``:
    resumable, on Dask.  The markdown gives, per variant and controller, the
    median RMSE with its bootstrap interval and the spread over the nudged
    starts (coefficient of variation), and for the paper's two claims the
    paired win rate with its interval, the median paired improvement with its
    interval and the verdict.  Returns the markdown.

    Parameters
    ----------
    out : str or Path
        Directory of the studies and of ``ensembles.md``.
    samples : int
        Nudged starts per variant.
    workers, scheduler
        As for :func:`par4.studies.study.run_study`.
    resume : bool
        Keep the runs of variants already (partly) done in ``out``.
    quiet : bool
        No progress output.
    variants : list of str, optional
        Labels of the variants to run (default: all of :data:`ASSUMPTIONS`).
    fork_workers : bool
        Fork the local cluster's workers (see :func:`par4.studies.study.run_study`).  One
        cluster runs every variant.

    Raises
    ------
    ConfigError
        Before anything is written or any progress shown: for ``samples`` or ``workers``
        below 1; for an ``out`` that is a file, or a non-empty directory that is not this
        function's own (one that holds a variant's study in the variant's sub-directory:
        run again, it resumes, or grows with more ``samples``); for a local cluster that
        does not start or a ``scheduler`` that cannot be used (the executor starts before
        the first variant when one has runs left).  A refused call leaves no directory behind.
    """
    from par4.studies.runner import LazyExecutor, StudyInterrupted, make_executor
    from par4.studies.spec import parse_study
    from par4.studies.storage import StudyStore
    from par4.studies.study import run_study

    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ConfigError(f"samples = {samples!r}: expected an integer >= 1")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"workers = {workers!r}: expected an integer >= 1")
    out = Path(out)
    _check_ensembles_dir(out)
    rows, claims = [], []
    names = None
    specs = [
        (label, parse_study(spec)) for label, spec in ensemble_specs(samples) if variants is None or label in variants
    ]
    made = _missing_dirs(out)  # removed again if the call is refused with them still empty
    try:
        # one cluster for every variant: a local cluster's start (spawned workers import par4 and load its
        # kernels: 1-2 s each time on 2 cores) was most of a small reproduction's time.  Started before the
        # first variant when one has runs left, so that a refused --workers or --scheduler says only its
        # error, before any progress line or directory; never when every variant is stored
        opts = {"workers": workers, "scheduler": scheduler, "fork": fork_workers}
        left = _runs_left(out, specs)
        ex = make_executor("dask", **opts) if left else LazyExecutor("dask", **opts)
        try:
            for label, spec in specs:
                d = out / _slug(label)
                try:
                    run_study(spec, d, resume=resume and StudyStore(d).exists(), quiet=quiet, executor=ex)
                except StudyInterrupted as exc:  # this command resumes by itself: say so rather than "--resume"
                    raise KeyboardInterrupt(
                        f"{exc.done} of {exc.total} runs of {label!r} stored in {exc.directory}; "
                        "run the same command again to continue"
                    ) from None
                names, cells, claim_row = _variant_rows(label, d)
                rows.append(cells)
                claims.append(claim_row)
        finally:
            ex.close()
    except BaseException:
        _remove_empty(made)
        raise
    head = ["assumption"] + [f"{n.upper()} RMSE [mm]: median [95 % CI], CV" for n in (names or [])]
    t1 = _table(rows, head)
    t2 = _table(
        claims,
        [
            "assumption",
            "ANPD < APD (all axes): win rate [CI]",
            "ANPD < NANPD (x, z): win rate [CI]",
            "Table 3 improvement [%]: median [CI] (paper 80.9)",
            "Table 4 improvement [%]: median [CI] (paper 75)",
        ],
    )
    md = (
        f"Each variant of the assumption study, run from {samples} starts nudged by up to 1e-9 m in x and in y "
        "(uniform; the same starts for every controller).  RMSE over all axes: median over the starts with its "
        "bootstrap 95 % interval, and the coefficient of variation (std / mean) over the starts.\n\n"
        f"{t1}\n\nThe paper's claims, as paired comparisons on the same starts: the fraction of starts where "
        "ANPD's RMSE is the lower, with its Wilson 95 % interval, and the verdict (holds / fails when both the "
        "win rate's and the median paired difference's intervals exclude no difference, else not "
        "distinguishable); the improvement 100 (baseline - ANPD) / baseline, median over the paired starts "
        f"with its bootstrap interval.\n\n{t2}\n"
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "ensembles.md").write_text(md)
    return md


def _holds_variant_study(d: Path) -> bool:
    """Whether directory ``d`` holds a study of one of the variants, in its own sub-directory."""
    from par4.studies.storage import StudyStore

    slugs = {_slug(label) for label in ASSUMPTIONS}
    try:
        return any(c.name in slugs and c.is_dir() and StudyStore(c).exists() for c in d.iterdir())
    except OSError:
        return False


def _check_ensembles_dir(out: str | Path) -> None:
    """Refuse an output directory for :func:`ensemble_study` that is not new, empty or its own.

    Its own: a directory that holds a study of one of the variants in the
    variant's sub-directory (``par4 study reproduce`` wrote it; run again, it
    resumes, or grows with more samples).  Anything else is refused, as
    ``par4 study run`` refuses a non-empty directory that holds no study: a
    file, a study of ``par4 study run``, a folder of other files.

    Raises
    ------
    ConfigError
        Naming ``--out``, the path and what is accepted.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r}: exists and is not a directory; choose a directory")
    if not out.is_dir():
        return
    try:
        empty = not any(out.iterdir())
    except OSError as exc:
        raise ConfigError(f"--out {str(out)!r}: cannot read it ({exc.strerror or exc})") from None
    if empty or _holds_variant_study(out):
        return
    accepted = "choose a new or empty directory, or one that par4 study reproduce wrote"
    if (out / "study.json").exists():
        raise ConfigError(
            f"--out {str(out)!r}: the directory holds one study (as par4 study run writes), not the "
            f"reproduction's ensembles (one study per variant in its own sub-directory); {accepted}"
        )
    hint = ""
    if _holds_variant_study(out / "ensembles"):  # par4 reproduce --study's output: its ensembles are in ensembles/
        hint = f" (its ensembles/ is one: --out {str(out / 'ensembles')!r})"
    raise ConfigError(
        f"--out {str(out)!r}: the directory is not empty and holds none of the reproduction's ensembles "
        f"(one study per variant in its own sub-directory); {accepted}{hint}"
    )


def _missing_dirs(out: Path) -> list[Path]:
    """``out`` and those of its parents that do not exist, deepest first."""
    missing = []
    p = out
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    return missing


def _remove_empty(dirs: list[Path]) -> None:
    """Remove the directories (deepest first) while they are empty: what a refused call made, and only that."""
    for d in dirs:
        try:
            d.rmdir()
        except OSError:  # not empty (runs stored: kept, resumable) or gone
            return


def _runs_left(out: Path, specs) -> bool:
    """Whether any variant's study in ``out`` has runs to do (new, grown, another spec, or interrupted).

    Raises ConfigError for a ``samples`` below that of a variant stored there (a study grows but does
    not shrink), before any executor starts: in this command's words (no ``--resume`` to name).
    """
    from par4.studies.runner import done_pairs, plan_chunks
    from par4.studies.storage import StudyStore

    for label, spec in specs:
        store = StudyStore(out / _slug(label))
        if store.exists():
            stored = store.read_spec()
            n = stored["spec"]["study"]["samples"]
            if stored.get("growth_digest") == spec.growth_digest() and spec.samples < n:
                raise ConfigError(
                    f"--samples {spec.samples}: {str(out)!r} holds the variants' ensembles of {n} samples; "
                    f"they grow but do not shrink: give --samples {n} or more, or another --out"
                )
    for label, spec in specs:
        store = StudyStore(out / _slug(label))
        if not store.exists() or store.read_spec().get("digest") != spec.digest():
            return True
        if plan_chunks(spec, done_pairs(store, spec)):
            return True
    return False


def _improvement_text(df, baseline: str, better: str, metric: str) -> str:
    from par4.studies.stats import bootstrap_ci

    df = df[df["status"] == "completed"]
    a = df[df["controller"] == baseline].set_index("sample_id")[metric]
    b = df[df["controller"] == better].set_index("sample_id")[metric]
    ids = a.index.intersection(b.index)
    if not len(ids):
        return "n/a"
    imp = np.array([improvement(a[i], b[i]) for i in ids])
    imp = imp[np.isfinite(imp)]
    if not len(imp):
        return "n/a"
    if len(imp) < 2:  # one pair: no interval
        return f"{np.median(imp):.1f} [n/a]"
    lo, hi = bootstrap_ci(imp, "median", seed=1)
    return f"{np.median(imp):.1f} [{lo:.1f}, {hi:.1f}]"


def _variant_rows(label: str, d: Path) -> tuple[list, list, list]:
    """(controller names, the RMSE row, the claims row) of one variant's stored ensemble in ``d``."""
    from par4.studies.stats import study_statistics
    from par4.studies.storage import StudyStore, load

    st = study_statistics(load(d), StudyStore(d).read_spec()["spec"])
    g = st["groups"][0]
    names = list(g["controllers"])
    cells = [label]
    for n in names:
        c = g["controllers"][n]
        m = c["metrics"]["rmse"]
        bad = {k: v for k, v in c["status"].items() if k != "completed"}
        stopped = f" ({', '.join(f'{v} {k}' for k, v in bad.items())})" if bad else ""
        if m["n"] == 0:  # no run completed: nothing to summarise
            cells.append("n/a" + stopped)
        elif m["n"] == 1:  # one value: no interval, no spread
            cells.append(f"{m['median'] * 1e3:.4g} [n/a], n/a" + stopped)
        else:
            cv = m["std"] / m["mean"] if m["mean"] > 0 else 0.0
            cells.append(
                f"{m['median'] * 1e3:.4g} [{m['median_ci'][0] * 1e3:.4g}, {m['median_ci'][1] * 1e3:.4g}]"
                f", {100 * cv:.0f} %" + stopped
            )
    pairs = {(p["a"], p["b"]): p for p in g["pairs"]}
    t3 = pairs[("apd", "anpd")]["metrics"]["rmse"]
    t4 = pairs[("anpd", "nanpd")]["metrics"]["rmse_xz"]

    def claim(r, winner_is_a):
        wr = r["win_rate"] if winner_is_a else 1 - r["win_rate"]
        lo, hi = r["win_rate_ci"] if winner_is_a else (1 - r["win_rate_ci"][1], 1 - r["win_rate_ci"][0])
        v = r["verdict"]
        yes = "A better" if winner_is_a else "B better"
        no = "B better" if winner_is_a else "A better"
        word = "holds" if v == yes else "fails" if v == no else "not distinguishable"
        return f"{100 * wr:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]: {word}"

    claim_row = [
        label,
        claim(t3, False),
        claim(t4, True),
        _improvement_text(load(d), "apd", "anpd", "rmse"),
        _improvement_text(load(d), "nanpd", "anpd", "rmse_xz"),
    ]
    return names, cells, claim_row
