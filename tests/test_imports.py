"""No import cycle anywhere in the package, between its layers or inside a subpackage.

The graph is built from the files with ast, like test_layers.py: an edge for
every import a module makes outside its functions and classes (those under
``if TYPE_CHECKING:`` too: a cycle a type checker needs is still a cycle of the
design). ``from package import name`` is an edge to the module ``package.name``
when there is one, else to the package's ``__init__``.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "nfcodec"


def _module_name(path: Path, root: Path) -> str:
    """The dotted name of the module file ``path`` under the folder ``root`` holds."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _top_level_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """The import statements of a module body, inside ifs and trys, not in functions or classes."""
    found: list[ast.Import | ast.ImportFrom] = []
    pending: list[ast.stmt] = list(tree.body)
    while pending:
        node = pending.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append(node)
        elif not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            pending.extend(child for child in ast.iter_child_nodes(node) if isinstance(child, ast.stmt))
    return found


def import_graph(package: Path) -> dict[str, set[str]]:
    """Each module of ``package`` (a folder) and the modules of the package it imports."""
    root = package.parent
    paths = {_module_name(path, root): path for path in package.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        targets: set[str] = set()
        for node in _top_level_imports(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
                continue
            base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else [])) \
                if node.level else (node.module or "")
            for alias in node.names:
                targets.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in paths else base)
        graph[name] = {target for target in targets if target in paths and target != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of ``graph`` with more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for target in sorted(graph[node]):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_no_import_cycle_in_the_package():
    assert cycles(import_graph(PACKAGE)) == []


def test_the_graph_sees_imports_inside_subpackages():
    graph = import_graph(PACKAGE)
    assert {"nfcodec.encoder.presets", "nfcodec.encoder.settings"} <= graph["nfcodec.encoder.plan"]
    assert "nfcodec.encoder.frames" in graph["nfcodec.encoder.stream"]
    assert "nfcodec.field" in graph["nfcodec.encoder.frames"]  # a package's face, named by `from ..field import`


def test_a_cycle_is_found_even_behind_type_checking(tmp_path):
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "sub" / "__init__.py").write_text("from .a import A\n")
    (package / "sub" / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .b import B\nA = 1\n")
    (package / "sub" / "b.py").write_text("from . import a\n\n\ndef later():\n    from ..sub import c\nB = 2\n")
    (package / "sub" / "c.py").write_text("import pkg.sub.b\n")
    assert cycles(import_graph(package)) == [["pkg.sub.a", "pkg.sub.b"]]
    (package / "sub" / "a.py").write_text("A = 1\n")
    assert cycles(import_graph(package)) == []
