"""The layout: no import cycles anywhere in the package, no module reaching into another's private names."""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "par4"


def _modules():
    for p in sorted(SRC.rglob("*.py")):
        rel = p.relative_to(SRC.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), p


def test_no_import_cycles():
    grimp = pytest.importorskip("grimp")
    graph = grimp.build_graph("par4", exclude_type_checking_imports=True)  # par4/__init__ types its lazy names
    for mod in graph.modules:
        for dep in graph.find_modules_directly_imported_by(mod):
            if dep == mod or mod.startswith(dep + ".") or dep.startswith(mod + "."):
                continue  # a package and its own submodules
            chain = graph.find_shortest_chain(importer=dep, imported=mod)
            assert chain is None, f"import cycle: {mod} -> {' -> '.join(chain)}"


def test_no_module_imports_another_modules_private_names():
    for name, path in _modules():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("par4"):
                for alias in node.names:
                    assert not alias.name.startswith("_") or alias.name == "__version__", (
                        f"{name} imports {node.module}.{alias.name}")
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                base = node.value
                if isinstance(base, ast.Name) and base.id in {"terms", "kinematics", "dynamics", "engine", "loop",
                                                               "laws", "controllers", "kernels", "plants"}:
                    raise AssertionError(f"{name} reaches into {base.id}.{node.attr}")
