"""The docs, docstrings and help texts are reference text: no work diary in them (history goes to CHANGELOG.md)."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "par4"
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
PERFORMANCE_MAX_LINES = 250

#: What marks a development diary: a work session, a date of work, an issue number.
DIARY = [
    ("a work session", re.compile(r"\bsessions?\b", re.IGNORECASE)),
    ("a date", re.compile(r"\b20\d\d-\d\d-\d\d\b")),
    ("an issue number", re.compile(r"\bissues?\s+#?\d+|\bissue\s*#\d+|#\d+\b", re.IGNORECASE)),
]


def diary_marks(text: str) -> list[str]:
    """'kind: the line' for every line of ``text`` that carries a mark of :data:`DIARY`."""
    found = []
    for line in text.splitlines():
        for kind, pattern in DIARY:
            if pattern.search(line):
                found.append(f"{kind}: {line.strip()}")
    return found


def reference_texts(path: Path) -> list[tuple[int, str]]:
    """(line, text) of a module's docstrings, its ``#:`` attribute comments and its CLI help strings.

    Help strings are the ``help``, ``description`` and ``epilog`` keywords of any call (argparse's
    ``add_argument``, ``add_parser``, ``ArgumentParser``), whatever they are built from.
    """
    source = path.read_text(encoding="utf-8")
    tree = ast.parse(source)
    texts = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                texts.append((node.body[0].lineno, doc))
        elif isinstance(node, ast.Call):
            for kw in node.keywords:
                if kw.arg in ("help", "description", "epilog"):
                    parts = [
                        n.value for n in ast.walk(kw.value) if isinstance(n, ast.Constant) and isinstance(n.value, str)
                    ]
                    texts.append((kw.value.lineno, "".join(parts)))
    for i, line in enumerate(source.splitlines(), 1):
        if line.lstrip().startswith("#:"):
            texts.append((i, line))
    return texts


def test_the_diary_check_finds_what_it_looks_for():
    assert diary_marks("in the fifth Session of the work") and diary_marks("measured on 2026-12-14")
    assert diary_marks("see issue 10") and diary_marks("fixed in #29") and diary_marks("issues 8 and 9")
    assert not diary_marks("a 1,000-run study on 2 cores, eq (14), 95 % interval, 0.5 us a step")


def test_reference_texts_reads_docstrings_comments_and_help(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text(
        '"""Doc of 2026-01-02."""\nimport argparse\n\np = argparse.ArgumentParser()\n'
        'p.add_argument("--x", help="as in " "issue 3")\n#: the session\nY = 1\n\n\n'
        'def f():\n    """The plain text of f."""\n',
        encoding="utf-8",
    )
    found = [m for _, text in reference_texts(probe) for m in diary_marks(text)]
    assert len(found) == 3, found
    assert {m.split(":")[0] for m in found} == {"a date", "an issue number", "a work session"}


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_docs_carry_no_diary(path):
    marks = diary_marks(path.read_text(encoding="utf-8"))
    assert not marks, f"{path.relative_to(ROOT)} (history belongs in CHANGELOG.md):\n" + "\n".join(marks)


def test_docstrings_and_help_carry_no_diary():
    marks = []
    for path in sorted(SRC.rglob("*.py")):
        for line, text in reference_texts(path):
            marks += [f"{path.relative_to(ROOT)}:{line}: {m}" for m in diary_marks(text)]
    assert not marks, "history belongs in CHANGELOG.md:\n" + "\n".join(marks)


def test_performance_is_a_short_reference():
    lines = (ROOT / "docs" / "performance.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= PERFORMANCE_MAX_LINES, f"docs/performance.md has {len(lines)} lines"


def test_every_benchmark_the_docs_name_exists():
    named = set()
    for path in DOCS:
        named |= set(re.findall(r"\b(bench_\w+\.py|arithmetic_change\.py|compare_outputs\.py)", path.read_text()))
    assert named, "the docs name no benchmark script"
    missing = sorted(n for n in named if not (ROOT / "benchmarks" / n).is_file())
    assert not missing, f"named in the docs, not in benchmarks/: {missing}"


def test_the_changelog_has_unreleased_and_the_package_version():
    import tomllib

    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    heads = [line for line in (ROOT / "CHANGELOG.md").read_text().splitlines() if line.startswith("## ")]
    assert heads[0] == "## Unreleased" and f"## {version}" in heads, heads
