"""The report of a study: its statistics (see :mod:`par4.studies.stats`) and, for tuning, the best gains."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["report"]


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
