"""Compare every number of two output directories (``par4 reproduce --study``, ``par4 validate``).

Usage: python benchmarks/compare_outputs.py BEFORE_DIR AFTER_DIR [--rtol 1e-12]

Walks the JSON files (every number, by key path) and the Markdown tables
(every number, in order) of both directories and prints the largest relative
difference, and every number that differs by more than ``rtol``.  This is
how the numbers of a refactoring are checked against those of the release
before it.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

_NUM = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def _walk(x, path=""):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _walk(v, f"{path}/{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _walk(v, f"{path}[{i}]")
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield path, float(x)


def _skip(path: str) -> bool:
    return "par4_version" in path or path.endswith("/message")


def _rel(a: float, b: float) -> float:
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def compare(before: Path, after: Path, rtol: float) -> int:
    worst, bad, count = 0.0, [], 0
    for fa in sorted(before.rglob("*.json")):
        fb = after / fa.relative_to(before)
        if not fb.exists():
            bad.append(f"{fb}: missing")
            continue
        a = dict((p, v) for p, v in _walk(json.loads(fa.read_text())) if not _skip(p))
        b = dict((p, v) for p, v in _walk(json.loads(fb.read_text())) if not _skip(p))
        for p, va in a.items():
            if p not in b:
                bad.append(f"{fa.name}{p}: missing after")
                continue
            count += 1
            r = _rel(va, b[p])
            worst = max(worst, r)
            if r > rtol:
                bad.append(f"{fa.name}{p}: {va!r} -> {b[p]!r} (rel {r:.2e})")
    for fa in sorted(before.rglob("*.md")):
        fb = after / fa.relative_to(before)
        if not fb.exists():
            bad.append(f"{fb}: missing")
            continue
        na = [float(x) for x in _NUM.findall(fa.read_text())]
        nb = [float(x) for x in _NUM.findall(fb.read_text())]
        if len(na) != len(nb):
            bad.append(f"{fa.name}: {len(na)} numbers before, {len(nb)} after")
            continue
        for i, (va, vb) in enumerate(zip(na, nb)):
            count += 1
            r = _rel(va, vb)
            worst = max(worst, r)
            if r > rtol:
                bad.append(f"{fa.name} number {i}: {va!r} -> {vb!r} (rel {r:.2e})")
    print(f"{count} numbers compared; largest relative difference {worst:.3e}; {len(bad)} above {rtol:g}")
    for line in bad[:200]:
        print("  " + line)
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--rtol", type=float, default=1e-12)
    a = ap.parse_args()
    return compare(a.before, a.after, a.rtol)


if __name__ == "__main__":
    raise SystemExit(main())
