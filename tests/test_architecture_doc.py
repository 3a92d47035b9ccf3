"""docs/architecture.md names the module that owns each step: every module it names exists, and every module of
the two packages is named there, so a new module is placed on the map when it is added."""

from __future__ import annotations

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


def test_every_module_is_on_the_map() -> None:
    text = DOC.read_text()
    modules = sorted(
        p.relative_to(ROOT).as_posix()
        for pkg in ("datakit", "pointdit")
        for p in (ROOT / pkg).rglob("*.py")
        if p.name != "__init__.py" and not p.relative_to(ROOT).as_posix().startswith(NAMED_AS_FOLDERS)
    )
    assert modules
    unplaced = [m for m in modules if f"`{m}`" not in text]
    assert not unplaced, f"add these modules to docs/architecture.md (which step they own): {unplaced}"
