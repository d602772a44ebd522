"""How far a change to the engine's arithmetic moves each run of the assumption study, beside its own sensitivity.

Usage:
    python benchmarks/arithmetic_change.py dump OUT.json      # with one version of par4
    python benchmarks/arithmetic_change.py compare BEFORE.json AFTER.json [--rtol 1e-12]
    python benchmarks/arithmetic_change.py ensembles BEFORE/ensembles AFTER/ensembles

``dump`` runs every variant of the assumption study (``par4 reproduce
--study``) with every controller and records its metrics at full precision,
then runs each again from its start nudged by 1e-12 m and by 1e-9 m in x.
``compare`` classifies each run by how it answers the nudges:

* **linear**: the metrics move in proportion to the nudge (1000x the nudge
  moves them 300x to 3000x, or neither nudge moves them): perturbations
  neither grow nor saturate, so a last-bit change of the arithmetic must
  move every metric by at most ``rtol`` (1e-12) relative (a per-axis metric,
  such as the IAE of x, y and z, relative to its largest axis);
* **nonlinear**: the response is not proportional: the run is chaotic (a
  1e-12 m nudge moves it by up to tens of percent) or its metrics sit at the
  level of rounding (continuous control's 1e-13 m errors); such runs are
  compared statistically, over ensembles of nudged starts (``par4
  reproduce --study``, the ``ensembles`` command).

The unnudged run of a variant that starts on the reference starts there
(X' = the reference's, -5e-16 m/s at t = 0); its nudged runs start at rest.

It prints every run's change beside its sensitivity and exits non-zero when a
linear run moved by more than ``rtol``.  ``ensembles`` compares the
ensembles of nudged starts that ``par4 reproduce --study`` wrote with each
version (``reproduction/ensembles/``): for every variant and controller, a
two-sample Kolmogorov-Smirnov test of the RMSE over the starts, which is how
the chaotic runs are compared.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

KEYS = ("rmse", "rmse_xz", "peak_torque", "saturated_fraction", "iae", "max_abs_error")


def _metrics(res) -> dict:
    m = res.metrics()
    out = {"status": res.status, "samples": len(res.t)}
    for k in KEYS:
        v = getattr(m, k)
        out[k] = list(map(float, v)) if isinstance(v, tuple) else float(v)
    return out


def dump(path: str) -> None:
    import par4
    from par4.control import make_controller
    from par4.simulation import simulate
    from par4.simulation.scenario import Scenario
    from par4.paper.reproduce import _variants

    rows = []
    for label, changes, preset in _variants():
        for name in ("apd", "anpd", "nanpd", "napd", "ctc"):
            ctrl = make_controller(name, {"preset": preset} if preset and name in ("anpd", "nanpd") else None)
            sc = Scenario(controller=ctrl).replace(**changes)
            start = changes.get("start", (-0.15, 0.0, -0.53))  # the reference's start, at rest
            row = {"variant": label, "controller": name, "run": _metrics(simulate(sc))}
            for tag, d in (("nudge_1e-12", 1e-12), ("nudge_1e-9", 1e-9)):
                row[tag] = _metrics(simulate(sc.replace(start=(start[0] + d, start[1], start[2]))))
            rows.append(row)
    with open(path, "w") as f:
        json.dump({"par4_version": par4.__version__, "rows": rows}, f, indent=1)
    print(f"wrote {len(rows)} runs to {path}")


def _rel(a, b) -> float:
    """Relative difference of two numbers, or of two vectors (per-axis metrics) in the max norm."""
    a, b = (list(a), list(b)) if isinstance(a, list) else ([a], [b])
    if any(math.isnan(x) != math.isnan(y) for x, y in zip(a, b)):
        return math.inf
    pairs = [(x, y) for x, y in zip(a, b) if not math.isnan(x)]  # NaN in both: equal
    if all(x == y for x, y in pairs):
        return 0.0
    scale = max(max(abs(x) for x, _ in pairs), max(abs(y) for _, y in pairs), 1e-300)
    return max(abs(x - y) for x, y in pairs) / scale


def _worst(a: dict, b: dict) -> float:
    if a["status"] != b["status"] or a["samples"] != b["samples"]:
        return math.inf
    return max(_rel(a[k], b[k]) for k in KEYS)


def classify(row: dict) -> tuple[str, float, float]:
    """("linear" or "nonlinear", the relative change under the 1e-12 m nudge, under the 1e-9 m nudge)."""
    s12 = _worst(row["run"], row["nudge_1e-12"])
    s9 = _worst(row["run"], row["nudge_1e-9"])
    proportional = (s12 == 0.0 and s9 == 0.0) or (0.0 < s12 < math.inf and 300 <= s9 / s12 <= 3000)
    return ("linear" if proportional else "nonlinear"), s12, s9


def compare(before: str, after: str, rtol: float) -> int:
    A = {(r["variant"], r["controller"]): r for r in json.load(open(before))["rows"]}
    B = {(r["variant"], r["controller"]): r for r in json.load(open(after))["rows"]}
    bad = n_lin = 0
    lin_worst = 0.0
    print(f"{'variant':<46} {'ctrl':<6} {'class':<9} {'change':>9} {'nudge 1e-12':>11} {'nudge 1e-9':>10}")
    for key, a in A.items():
        b = B[key]
        change = _worst(a["run"], b["run"])
        cls, s12, s9 = classify(b)
        flag = ""
        if cls == "linear":
            n_lin += 1
            lin_worst = max(lin_worst, change)
            if change > rtol:
                bad += 1
                flag = "  <- moved more than rtol"
        print(f"{key[0][:46]:<46} {key[1]:<6} {cls:<9} {change:>9.2e} {s12:>11.2e} {s9:>10.2e}{flag}")
    print(f"\n{n_lin} linear runs of {len(A)}: largest change {lin_worst:.2e} (rtol {rtol:g}); {bad} above it")
    return 1 if bad else 0


def ensembles(before: str, after: str, alpha: float = 0.01) -> int:
    """KS test of each variant's and controller's RMSE over the nudged starts, before against after."""
    from pathlib import Path

    from scipy.stats import ks_2samp

    from par4.studies import load

    tests = []
    for d in sorted(p for p in Path(before).iterdir() if p.is_dir()):
        a, b = load(d), load(Path(after) / d.name)
        for c in sorted(set(a.controller)):
            x, y = a[a.controller == c].rmse.dropna(), b[b.controller == c].rmse.dropna()
            if len(x) < 2 or len(y) < 2 or (x.nunique() == 1 and y.nunique() == 1 and x.iloc[0] == y.iloc[0]):
                continue  # identical constants: nothing to test
            tests.append((ks_2samp(x, y).pvalue, d.name, c, x.median(), y.median()))
    print(f"{'variant':<46} {'ctrl':<6} {'KS p':>8} {'median before':>14} {'after':>10}")
    for pv, v, c, mx, my in sorted(tests):
        print(f"{v[:46]:<46} {c:<6} {pv:>8.3f} {mx:>14.4g} {my:>10.4g}")
    low = [t for t in tests if t[0] < alpha / max(len(tests), 1)]
    print(f"\n{len(tests)} distributions tested; {len(low)} differ at {alpha:g} (Bonferroni over the tests)")
    return 1 if low else 0


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump")
    d.add_argument("out")
    c = sub.add_parser("compare")
    c.add_argument("before")
    c.add_argument("after")
    c.add_argument("--rtol", type=float, default=1e-12)
    e = sub.add_parser("ensembles")
    e.add_argument("before")
    e.add_argument("after")
    a = ap.parse_args()
    if a.cmd == "dump":
        dump(a.out)
    elif a.cmd == "compare":
        sys.exit(compare(a.before, a.after, a.rtol))
    else:
        sys.exit(ensembles(a.before, a.after))


if __name__ == "__main__":
    main()
