"""The package's layers: each module imports only the layers under it (the brief's folder listing)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "nfcodec"

#: What each part of the package may import from the package: the layers under it.
ALLOWED: dict[str, set[str]] = {
    "version": set(),
    "errors": set(),
    "coding": {"errors"},
    "format": {"coding", "errors", "version"},
    "field": {"format", "errors"},
    "media": {"errors"},
    "encoder": {"field", "format", "coding", "media", "errors", "version"},
    "decoder": {"field", "format", "media", "errors"},
    "bench": {"encoder", "decoder", "field", "format", "media", "errors", "version"},
    "testing": {"", "format", "coding", "errors"},
    "torch": {"decoder", "errors"},
    "cv": {"decoder", "errors"},
    "imageio": {"decoder", "encoder", "format", "errors"},
    "web": {"decoder", "errors"},
    "cli": {"bench", "encoder", "decoder", "field", "format", "media", "web", "errors", "version"},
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


#: The libraries outside the standard library that each part may import, anywhere in its modules:
#: the stream format speaks numpy and msgpack, the field torch, media I/O PyAV and OpenCV.
THIRD_PARTY: dict[str, set[str]] = {
    "version": set(),
    "errors": set(),
    "format": {"numpy", "msgpack", "constriction"},
    "coding": {"numpy", "constriction"},
    "field": {"numpy", "torch"},
    "media": {"numpy", "av", "cv2"},
    "encoder": {"numpy", "torch", "cv2", "ray"},
    "decoder": {"numpy", "torch", "av"},
    "bench": {"numpy", "torch", "av", "click", "matplotlib"},
    "testing": {"numpy", "msgpack", "constriction"},
    "torch": {"torch"},
    "cv": {"numpy", "cv2"},
    "imageio": {"numpy", "imageio"},
    "web": set(),
    "cli": {"click"},
    "__main__": set(),
    "": set(),
}


def _third_party(path: Path) -> set[str]:
    """The top-level names of the libraries outside the standard library that ``path`` imports."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            found.add(node.module.split(".")[0])
    return found - set(sys.stdlib_module_names) - {"nfcodec", "__future__"}


def test_each_layer_imports_only_its_own_libraries():
    extra = []
    for path in sorted(PACKAGE.rglob("*.py")):
        part = "" if path == PACKAGE / "__init__.py" else _part(path)
        for library in sorted(_third_party(path) - THIRD_PARTY[part]):
            extra.append(f"{path.relative_to(PACKAGE.parent)} imports {library}")
    assert not extra, extra


def test_the_format_layer_loads_without_torch_or_pyav():
    """The package face loads its layers lazily, so the format's independence from torch is usable."""
    code = ("import sys, nfcodec.format, nfcodec.errors; "
            "loaded = sorted({'torch', 'av', 'cv2'} & set(sys.modules)); assert not loaded, loaded")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=PACKAGE.parent)


def test_the_package_face_still_shows_every_name():
    code = ("import nfcodec; missing = [n for n in nfcodec.__all__ if not hasattr(nfcodec, n)]; "
            "assert not missing, missing")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=PACKAGE.parent)
