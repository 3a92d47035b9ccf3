"""docs/architecture.md names the layer that owns each step: every path it names exists, every layer package and
top-level module is named there, and every module of a layer is named by its package's docstring, so a new
module is placed on the map when it is added."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "architecture.md"
# folders the page names as a whole (one module per dataset, the renderer's package), not module by module
NAMED_AS_FOLDERS = ("datakit/sources/", "datakit/synth/")


def named_paths() -> set[str]:
    return set(
        re.findall(r"`((?:datakit|pointdit|pipelines|tests|docs|manifests)/[\w/.<>*-]*)`", DOC.read_text())
    )


def test_every_path_named_exists() -> None:
    paths = named_paths()
    assert len(paths) > 30
    missing = [p for p in sorted(paths) if "<" not in p and "*" not in p and not (ROOT / p).exists()]
    assert not missing, f"docs/architecture.md names paths that do not exist: {missing}"


def _layers() -> list[Path]:
    """The layer packages: the sub-packages of datakit and pointdit other than the ones named as folders."""
    return sorted(
        d
        for pkg in ("datakit", "pointdit")
        for d in (ROOT / pkg).iterdir()
        if (d / "__init__.py").exists()
        and not f"{d.relative_to(ROOT).as_posix()}/".startswith(NAMED_AS_FOLDERS)
    )


def test_every_layer_and_top_module_is_on_the_map() -> None:
    """The page names every layer package and every module at the top of a package (the layers' own
    modules are placed by their package's docstring, below)."""
    text = DOC.read_text()
    layers = [f"{d.relative_to(ROOT).as_posix()}/" for d in _layers()]
    assert len(layers) >= 8
    tops = [
        p.relative_to(ROOT).as_posix()
        for pkg in ("datakit", "pointdit")
        for p in sorted((ROOT / pkg).glob("*.py"))
        if p.name != "__init__.py"
    ]
    unplaced = [m for m in layers + tops if f"`{m}`" not in text]
    assert not unplaced, f"add these to docs/architecture.md (which step they own): {unplaced}"


def test_every_module_of_a_layer_is_named_by_its_package() -> None:
    """A layer's ``__init__`` docstring names each of its modules (``name``): a new module is placed on the
    map when it is added."""
    unplaced = []
    for layer in _layers():
        doc = ast.get_docstring(ast.parse((layer / "__init__.py").read_text())) or ""
        unplaced += [
            p.relative_to(ROOT).as_posix()
            for p in sorted(layer.glob("*.py"))
            if p.name != "__init__.py" and f"``{p.stem}``" not in doc
        ]
    assert not unplaced, f"name these modules in their package's __init__ docstring: {unplaced}"
