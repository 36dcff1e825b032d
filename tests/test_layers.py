"""The package's layers: each module imports only the layers under it (the brief's folder listing)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "nfcodec"

#: What each part of the package may import from the package: the layers under it.
ALLOWED: dict[str, set[str]] = {
    "version": set(),
    "errors": set(),
    "coding": {"errors"},
    "format": {"coding", "errors", "version"},
    "field": {"format", "coding", "errors"},  # coding only until field/rate.py moves to encoder/
    "media": {"errors"},
    "encoder": {"field", "format", "coding", "media", "errors", "version"},
    "decoder": {"field", "format", "media", "errors"},
    "bench": {"encoder", "decoder", "field", "format", "media", "errors"},
    "testing": {"", "format", "coding", "errors"},
    "torch": {"decoder", "errors"},
    "cv": {"decoder", "errors"},
    "imageio": {"decoder", "encoder", "format", "errors"},
    "cli": {"bench", "encoder", "decoder", "field", "format", "media", "errors", "version"},
    "__main__": {"cli"},
}


def _part(path: Path) -> str:
    """The layer a module file belongs to: its subpackage, or its own name."""
    return path.relative_to(PACKAGE).parts[0].removesuffix(".py")


def _imported_parts(path: Path) -> set[str]:
    """The package parts that ``path`` imports ('' for the package itself)."""
    package = list(path.relative_to(PACKAGE.parent).parent.parts)
    parts = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
                names = [target] if node.module else [f"{target}.{alias.name}" for alias in node.names]
            elif node.module:
                names = [node.module]
        for name in names:
            pieces = name.split(".")
            if pieces[0] == "nfcodec":
                parts.add(pieces[1] if len(pieces) > 1 else "")
    return parts


def test_no_module_imports_a_layer_above_it():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path == PACKAGE / "__init__.py":
            continue  # the package's face imports whatever it shows
        part = _part(path)
        assert part in ALLOWED, f"{path}: a new layer? add it to ALLOWED with what it may import"
        for imported in _imported_parts(path) - {part}:
            if imported not in ALLOWED[part]:
                upward.append(f"{path.relative_to(PACKAGE.parent)} imports nfcodec.{imported}")
    assert not upward, upward


def test_the_check_sees_relative_imports():
    assert _imported_parts(PACKAGE / "encoder" / "stream.py") >= {"format", "field", "media", "errors"}
    assert "format" in _imported_parts(PACKAGE / "decoder.py")
