"""Statistics that decide comparisons: summaries with bootstrap intervals, paired win rates, verdicts.

For a metric of one controller over an ensemble: the mean, median and
standard deviation, and percentile-bootstrap 95 % intervals of the mean and
the median.  For two controllers run on the same samples (paired), lower
being better:

- the win rate of A over B, the fraction of samples where A's metric is below
  B's (a tie counts one half; a completed run beats one that stopped early,
  two stopped runs tie), with its Wilson score interval;
- the median paired improvement, median(B - A) over the samples where both
  completed, in the metric's unit and in percent of B (100 (B - A) / B, the
  papers' improvement), each with a bootstrap interval;
- a verdict: "A better" when the win rate's interval lies above 1/2 and the
  improvement's interval above 0, "B better" when both lie on the other side,
  and "not distinguishable" otherwise: when an interval contains no difference.
  Where fewer than two samples completed on both sides (no interval of the
  improvement), the win rate's interval decides alone; that of a single
  sample always contains 1/2, so one pair is "not distinguishable".

The standard deviation and the bootstrap intervals need two values: of one
(one completed run, one sample where both completed) they are undefined,
NaN here (null in JSON, ``n/a`` in the text), and so is the improvement in
percent where B's metric is 0 on every sample.

Every bootstrap is seeded, so a report is a pure function of its rows.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

from par4.errors import ConfigError
from par4.units import label as unit_label

__all__ = [
    "bootstrap_ci",
    "summarize",
    "wilson_interval",
    "paired_comparison",
    "study_statistics",
    "format_statistics",
    "VERDICTS",
]

#: Verdicts of a paired comparison.
VERDICTS = ("A better", "B better", "not distinguishable")

_BLOCK = 4_000_000  # resampled values per block of the bootstrap


def bootstrap_ci(
    x, stat: str = "mean", *, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap interval of a sample's mean (resampled) or median (exact, see below).

    Parameters
    ----------
    x : array_like
        The sample (NaNs are dropped).
    stat : str
        ``mean`` or ``median``.
    n_boot : int
        Resamples (the mean's; the median's interval is that of the exact
        bootstrap distribution of the median, the limit of infinitely many).
    confidence : float
        Coverage of the interval (0.95).
    seed : int
        Seed of the resampling.

    Returns
    -------
    (low, high); (nan, nan) for an empty sample, (x, x) for one value (the
    bootstrap distribution of one value: :func:`summarize` and
    :func:`paired_comparison` give no interval for fewer than two).
    """
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return (math.nan, math.nan)
    if n == 1 or np.all(x == x[0]):
        return (float(x[0]), float(x[0]))
    if stat == "median":
        return _median_interval(np.sort(x), confidence)
    if stat != "mean":
        raise ConfigError(f"stat = {stat!r}: choose mean or median")
    fn = np.mean
    rng = np.random.default_rng(seed)
    per = max(1, _BLOCK // n)
    vals = []
    left = n_boot
    while left > 0:
        b = min(per, left)
        idx = rng.integers(0, n, size=(b, n))
        vals.append(fn(x[idx], axis=1))
        left -= b
    v = np.concatenate(vals)
    a = (1.0 - confidence) / 2
    lo, hi = np.quantile(v, [a, 1 - a])
    return (float(lo), float(hi))


def _median_interval(xs: np.ndarray, confidence: float) -> tuple[float, float]:
    """Percentile interval of the exact bootstrap distribution of the median of sorted ``xs``.

    A resample's order statistic of rank r is at most xs[j] exactly when at
    least r + 1 of its n draws fall on xs[0..j], a Binomial(n, (j + 1) / n)
    count, so its distribution is known without resampling (Efron 1982): the
    interval is the limit of infinitely many resamples.  For an even n the
    ends are the means of those of the two middle ranks.
    """
    # the binomial tail from scipy.special (scipy.stats.binom.sf, the same function, costs 0.4-0.6 s to import:
    # most of a `par4 study report`); the interval ends agree for every n up to 3,000 and spot checks to 50,000
    from scipy.special import bdtrc

    n = len(xs)
    a = (1.0 - confidence) / 2
    p = np.arange(1, n + 1) / n
    ends = []
    for r in sorted({(n - 1) // 2, n // 2}):
        cdf = bdtrc(r, n, p)  # P(Binomial(n, p) > r) = P(rank-r statistic <= xs[j]), increasing in j
        lo = int(np.searchsorted(cdf, a, side="left"))
        hi = int(np.searchsorted(cdf, 1 - a, side="left"))
        ends.append((xs[min(lo, n - 1)], xs[min(hi, n - 1)]))
    return (float(np.mean([e[0] for e in ends])), float(np.mean([e[1] for e in ends])))


def summarize(x, *, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0) -> dict:
    """n, mean, median, std (ddof = 1), and bootstrap intervals of the mean and the median.

    Of one value the std and the intervals are NaN (undefined: one value has
    no spread, and resampling it gives the value again, not an interval); of
    none, everything but ``n``.
    """
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    nan = math.nan
    if n == 0:
        return {"n": 0, "mean": nan, "median": nan, "std": nan, "mean_ci": [nan, nan], "median_ci": [nan, nan]}
    if n == 1:
        v = float(x[0])
        return {"n": 1, "mean": v, "median": v, "std": nan, "mean_ci": [nan, nan], "median_ci": [nan, nan]}
    return {
        "n": int(n),
        "mean": float(np.mean(x)),
        "median": float(np.median(x)),
        "std": float(np.std(x, ddof=1)),
        "mean_ci": list(bootstrap_ci(x, "mean", n_boot=n_boot, confidence=confidence, seed=seed)),
        "median_ci": list(bootstrap_ci(x, "median", n_boot=n_boot, confidence=confidence, seed=seed + 1)),
    }


def wilson_interval(wins: float, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion wins / n (wins may count ties as halves)."""
    if n <= 0:
        return (math.nan, math.nan)
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = wins / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_comparison(
    a, b, ok_a=None, ok_b=None, *, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> dict:
    """Compare A and B on the same samples, lower being better (see the module's notes).

    Parameters
    ----------
    a, b : array_like
        The metric of A and of B, sample by sample.
    ok_a, ok_b : array_like of bool, optional
        Whether each run completed (default: all did).

    Returns
    -------
    dict
        ``n``, ``n_both_completed``, ``win_rate``, ``win_rate_ci``,
        ``median_improvement``, ``median_improvement_ci`` (B - A),
        ``median_improvement_pct``, ``median_improvement_pct_ci``, ``verdict``.
        An interval of fewer than two values is ``[nan, nan]`` (undefined), and
        so is a median of none (the percent where B's metric is 0 on every pair).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ConfigError(f"paired samples of different sizes: {a.shape} and {b.shape}")
    ok_a = np.isfinite(a) if ok_a is None else np.asarray(ok_a, dtype=bool) & np.isfinite(a)
    ok_b = np.isfinite(b) if ok_b is None else np.asarray(ok_b, dtype=bool) & np.isfinite(b)
    n = len(a)
    both = ok_a & ok_b
    wins = np.where(both, np.where(a < b, 1.0, np.where(a == b, 0.5, 0.0)), 0.0)
    wins = wins + np.where(ok_a & ~ok_b, 1.0, 0.0) + np.where(~ok_a & ~ok_b, 0.5, 0.0)
    w = float(wins.sum())
    rate = w / n if n else math.nan
    rate_ci = wilson_interval(w, n, confidence)
    d = (b - a)[both]
    with np.errstate(divide="ignore", invalid="ignore"):
        pct = (100.0 * (b - a) / b)[both]
    pct = pct[np.isfinite(pct)]
    med = float(np.median(d)) if len(d) else math.nan
    undefined = (math.nan, math.nan)  # the interval of fewer than two values
    med_ci = bootstrap_ci(d, "median", n_boot=n_boot, confidence=confidence, seed=seed) if len(d) > 1 else undefined
    medp = float(np.median(pct)) if len(pct) else math.nan
    medp_ci = (
        bootstrap_ci(pct, "median", n_boot=n_boot, confidence=confidence, seed=seed + 1) if len(pct) > 1 else undefined
    )
    decide = med_ci
    if len(d) < 2:  # no interval of the improvement (fewer than two samples where both completed): the win rate decides
        decide = (math.inf, math.inf) if rate_ci[0] > 0.5 else (-math.inf, -math.inf) if rate_ci[1] < 0.5 else med_ci
    if rate_ci[0] > 0.5 and decide[0] > 0:
        verdict = "A better"
    elif rate_ci[1] < 0.5 and decide[1] < 0:
        verdict = "B better"
    else:
        verdict = "not distinguishable"
    return {
        "n": int(n),
        "n_both_completed": int(both.sum()),
        "win_rate": rate,
        "win_rate_ci": list(rate_ci),
        "median_improvement": med,
        "median_improvement_ci": list(med_ci),
        "median_improvement_pct": medp,
        "median_improvement_pct_ci": list(medp_ci),
        "verdict": verdict,
    }


# ---- a study's statistics --------------------------------------------------


def _group_stats(df, controllers, metrics, n_boot, seed) -> dict:
    out: dict = {"controllers": {}, "pairs": []}
    for label in controllers:
        sub = df[df["controller"] == label]
        done = sub[sub["status"] == "completed"]
        out["controllers"][label] = {
            "runs": int(len(sub)),
            "status": {str(k): int(v) for k, v in sub["status"].value_counts().sort_index().items()},
            "metrics": {m: summarize(done[m].to_numpy(float), n_boot=n_boot, seed=seed) for m in metrics},
        }
    present = [c for c in controllers if (df["controller"] == c).any()]
    for i, ca in enumerate(present):
        for cb in present[i + 1 :]:
            A = df[df["controller"] == ca].set_index("sample_id")
            B = df[df["controller"] == cb].set_index("sample_id")
            ids = A.index.intersection(B.index).sort_values()
            A, B = A.loc[ids], B.loc[ids]
            pair = {"a": ca, "b": cb, "metrics": {}}
            for m in metrics:
                pair["metrics"][m] = paired_comparison(
                    A[m].to_numpy(float),
                    B[m].to_numpy(float),
                    (A["status"] == "completed").to_numpy(),
                    (B["status"] == "completed").to_numpy(),
                    n_boot=n_boot,
                    seed=seed,
                )
            out["pairs"].append(pair)
    return out


def study_statistics(df, spec: dict, *, phase: str | None = None) -> dict:
    """The statistics of a study's rows (from :func:`par4.studies.load`), as JSON-ready data.

    Parameters
    ----------
    df : pandas.DataFrame
        The study's rows.
    spec : dict
        The stored spec (``study.json``'s ``spec``).
    phase : str, optional
        Only these rows (default: ``ensemble``/``grid``, or ``evaluate`` for a tuning study).

    Returns
    -------
    dict
        ``name``, ``kind``, ``runs``, ``metrics`` and ``groups``: one per grid
        cell (one for an ensemble), each with its ``inputs``, per-controller
        ``status`` counts and metric summaries, and the paired comparisons.
    """
    st = spec["study"]
    kind = st["kind"]
    if phase is None:
        phase = {"grid": "grid", "ensemble": "ensemble", "tune": "evaluate"}[kind]
    rows = df[df["phase"] == phase] if len(df) else df
    controllers = [c for c in st["controllers"]]
    metrics = list(st["metrics"])
    n_boot = int(st.get("bootstrap", 2000))
    _check_resamples(n_boot)
    seed = int(st.get("seed", 0))
    out = {
        "name": st.get("name"),
        "kind": kind,
        "phase": phase,
        "runs": int(len(rows)),
        "metrics": metrics,
        "groups": [],
    }
    if not len(rows):
        return out
    grid_keys = list(spec.get("grid", {}))
    for ci, g in rows.groupby("cell", sort=True):
        inputs = {k: _plain(g[k].iloc[0]) for k in grid_keys if k in g}
        out["groups"].append({"cell": int(ci), "inputs": inputs, **_group_stats(g, controllers, metrics, n_boot, seed)})
    return out


def _plain(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _undefined(x) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def _g(x) -> str:
    """A figure, or ``n/a`` where it is undefined (NaN in the statistics, null in JSON)."""
    return "n/a" if _undefined(x) else f"{x:.4g}"


def _ci(ci, scale: float = 1.0, fmt=_g, undefined: str = "n/a") -> str:
    """An interval ``[low, high]``, or ``undefined`` where it is (of fewer than two values)."""
    if _undefined(ci[0]) or _undefined(ci[1]):
        return undefined
    return f"[{fmt(scale * ci[0])}, {fmt(scale * ci[1])}]"


def _pct1(x) -> str:
    return f"{x:.1f}"


def format_statistics(stats: dict) -> str:
    """The statistics as text, one table per metric and one line per pair."""
    lines = [f"study {stats['name']!r} ({stats['kind']}, {stats['phase']} rows): {stats['runs']} runs"]
    for grp in stats["groups"]:
        if grp["inputs"]:
            lines.append("")
            lines.append("cell " + str(grp["cell"]) + ": " + ", ".join(f"{k} = {v}" for k, v in grp["inputs"].items()))
        lines.append("")
        lines.append(
            "status: "
            + "; ".join(
                f"{c} " + ", ".join(f"{k} {v}" for k, v in d["status"].items()) for c, d in grp["controllers"].items()
            )
        )
        w = max([14, *map(len, grp["controllers"])])  # the column fits the longest label (mod:Class)
        for m in stats["metrics"]:
            lines.append("")
            lines.append(f"{unit_label(m)} (completed runs)")
            lines.append(
                f"  {'controller':<{w}} {'n':>5} {'mean':>11} {'median':>11} {'std':>11} "
                f"{'95% CI of mean':>25} {'95% CI of median':>25}"
            )
            for c, d in grp["controllers"].items():
                s = d["metrics"][m]
                ci, cm = _ci(s["mean_ci"]), _ci(s["median_ci"])
                lines.append(
                    f"  {c:<{w}} {s['n']:>5} {_g(s['mean']):>11} {_g(s['median']):>11} {_g(s['std']):>11} "
                    f"{ci:>25} {cm:>25}"
                )
        if grp["pairs"]:
            lines.append("")
            lines.append("paired comparisons (A vs B on the same samples; lower is better)")
            for p in grp["pairs"]:
                for m, r in p["metrics"].items():
                    v = r["verdict"].replace("A better", f"{p['a']} better").replace("B better", f"{p['b']} better")
                    na = "[n/a]"  # an undefined interval (of fewer than two values)
                    win = "n/a" if _undefined(r["win_rate"]) else f"{100 * r['win_rate']:.1f} %"
                    win_ci = _ci(r["win_rate_ci"], 100.0, _pct1, na)
                    imp_ci = _ci(r["median_improvement_ci"], undefined=na)
                    pct, pct_ci = r["median_improvement_pct"], _ci(r["median_improvement_pct_ci"], undefined=na)
                    pct_text = "n/a" if _undefined(pct) else f"{_g(pct)} % {pct_ci}"  # n/a: B's metric 0 on every pair
                    lines.append(
                        f"  {p['a']} vs {p['b']}, {m}: {p['a']} lower in {win} {win_ci} of {r['n']}; "
                        f"median improvement {_g(r['median_improvement'])} {imp_ci}, {pct_text} -> {v}"
                    )
    return "\n".join(lines)


def _check_resamples(n_boot: int) -> None:
    """Refuse a number of bootstrap resamples whose statistics would not fit in the default memory budget."""
    from par4.simulation.budget import default_budget, format_bytes

    need, budget = 8.0 * n_boot, float(default_budget())
    if need > budget:
        raise ConfigError(
            f"study.bootstrap = {n_boot}: the report's resamples would take about {format_bytes(need)}, more than "
            f"the default budget ({format_bytes(budget)}, half the memory available); 2000 (the default) to "
            "100000 resamples give stable intervals"
        )
