"""The report of a study: its statistics (see :mod:`par4.studies.stats`) and, for tuning, the best gains."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["report", "study_source"]


def report(directory: str | Path) -> tuple[dict, str]:
    """(JSON-ready statistics, text) of the study stored in ``directory``."""
    from par4.studies.stats import format_statistics, study_statistics
    from par4.studies.storage import StudyStore, load
    from par4.units import units_of

    store = StudyStore(directory)
    df = load(directory)
    stored = store.read_spec()
    spec = stored["spec"]
    stats = study_statistics(df, spec)
    total = _planned_runs(spec)
    stats["complete"] = bool(total is None or len(df) >= total)
    stats["stored_runs"] = int(len(df))
    stats["planned_runs"] = total
    stats["units"] = units_of(stats["metrics"])  # par4.units: each metric's unit
    text = format_statistics(stats)
    if not stats["complete"]:
        text = f"INCOMPLETE: {len(df)} of {total} runs stored (par4 study run ... --resume continues)\n\n" + text
    if spec["study"]["kind"] == "tune":
        best_path = Path(directory) / "best" / "best.json"
        best = json.loads(best_path.read_text()) if best_path.exists() else {}
        stats["best"] = best
        lines = [
            "",
            f"tuning: {spec['tune']['sampler']}, {spec['tune']['trials']} trials per controller, "
            f"each on {spec['tune']['ensemble']} samples; objective {_objective_words(spec['tune']['objective'])}",
        ]
        for label, b in best.items():
            ps = ", ".join(f"{k} = {v:.6g}" for k, v in b["params"].items())
            obj = "not finite" if b["objective"] is None else f"{b['objective']:.6g}"  # best.json: strict JSON
            lines.append(
                f"  {label:<8} best trial {b['trial']:>4}: objective {obj} "
                f"({'feasible' if b['feasible'] else 'infeasible'}); {ps}  -> best/{label}.toml"
            )
        text = text + "\n" + "\n".join(lines)
    return stats, text


def study_source(directory: str | Path):
    """The runs of the study in ``directory`` for ``par4 report`` and ``par4 plot``: a
    :class:`par4.report.html.RowsSource` (the compared rows, a tuning study's convergence).

    The rows are those ``par4 study report`` compares (a tuning study's: its evaluation of the tuned
    controllers, or its trials where it has none), each with the columns that pair runs (``cell``,
    ``sample_id`` and the grid's axes) before ``status``.
    """
    from par4.report.html import RowsSource
    from par4.studies.batch import METRIC_COLUMNS
    from par4.studies.storage import StudyStore, load

    store = StudyStore(directory)
    stored = store.read_spec()
    spec = stored["spec"]
    df = load(directory)
    kind = spec["study"]["kind"]
    phase = {"grid": "grid", "ensemble": "ensemble"}.get(kind, "evaluate")
    if kind == "tune" and not (df["phase"] == "evaluate").any():
        phase = "tune"
    part = df[df["phase"] == phase] if "phase" in df else df
    keys = ["cell", "sample_id", *(k for k in spec.get("grid", {}) if k in df)]
    if phase == "tune":
        keys.append("trial")
    metrics = [m for m in METRIC_COLUMNS if m in df]
    rows = [
        {
            **{k: _plain(r[k]) for k in keys},
            "controller": r["controller"],
            "status": r["status"],
            **{m: _plain(r[m]) for m in metrics},
        }
        for r in part.to_dict("records")
    ]
    convergence: dict | None = None
    if kind == "tune":
        from par4.studies.tune import trial_score

        tune_rows = df[df["phase"] == "tune"]
        convergence = {}
        for (label, trial), g in tune_rows.groupby(["controller", "trial"], sort=True):
            value, _ = trial_score(g.sort_values("sample_id").to_dict("records"), spec["tune"])
            convergence.setdefault(str(label), []).append((int(trial), float(value)))
    total = _planned_runs(spec)
    return RowsSource(
        rows,
        spec,
        "study",
        name=spec["study"].get("name"),
        complete=bool(total is None or len(df) >= total),
        planned=total,
        convergence=convergence,
        resume=f"par4 study run SPEC --out {directory} --resume",
    )


def _plain(v):
    """A NumPy scalar as a Python number (JSON and the page's table); NaN as None."""
    import math

    if hasattr(v, "item"):
        v = v.item()
    return None if isinstance(v, float) and math.isnan(v) else v


def _planned_runs(spec: dict):
    st = spec["study"]
    n_ctrl = len(st["controllers"])
    if st["kind"] == "tune":
        t = spec["tune"]
        return n_ctrl * (t["trials"] * t["ensemble"] + t["evaluate"])
    cells = 1
    for v in spec.get("grid", {}).values():
        cells *= len(v)
    return n_ctrl * cells * st["samples"]


def _objective_words(obj) -> str:
    """A tuning objective as words: "mean of rmse", "quantile 0.9 of 1 rmse + 0.01 peak_torque"."""
    if not isinstance(obj, dict):
        return str(obj)
    weights = obj.get("weights", {})
    terms = " + ".join(k if w == 1 else f"{w:g} {k}" for k, w in weights.items()) or "?"
    agg = obj.get("aggregate", "mean")
    head = f"quantile {obj.get('quantile', 0.9):g}" if agg == "quantile" else str(agg)
    return f"{head} of {terms} over the samples"
