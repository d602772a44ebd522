"""Write docs/tutorial.md from the percent-script examples/tutorial/tutorial.py (one source, no drift).

Usage: python tools/tutorial_md.py [--check]

Markdown cells (``# %% [markdown]``) become text, code cells (``# %%``) Python blocks.
``--check`` exits 1 if docs/tutorial.md differs from what the script gives (the tests run it,
and run the script itself).
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "tutorial" / "tutorial.py"
DOC = ROOT / "docs" / "tutorial.md"


def cells(text: str) -> list[tuple[str, str]]:
    """(kind, body) of each cell of a percent-script: kind ``markdown`` or ``code``."""
    out: list[tuple[str, list[str]]] = []
    for line in text.splitlines():
        if line.startswith("# %%"):
            out.append(("markdown" if "[markdown]" in line else "code", []))
        elif out:
            out[-1][1].append(line)
    return [(k, "\n".join(body).strip("\n")) for k, body in out]


def markdown(text: str) -> str:
    parts = []
    for kind, body in cells(text):
        if kind == "markdown":
            parts.append("\n".join(ln[2:] if ln.startswith("# ") else ln.lstrip("#") for ln in body.splitlines()))
        elif body:
            parts.append(f"```python\n{body}\n```")
    return "\n\n".join(parts) + "\n"


def main() -> int:
    text = markdown(SCRIPT.read_text())
    if "--check" in sys.argv[1:]:
        if not DOC.exists() or DOC.read_text() != text:
            print(f"{DOC} is out of date: run python tools/tutorial_md.py", file=sys.stderr)
            return 1
        return 0
    DOC.write_text(text)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
