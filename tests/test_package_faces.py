"""Package layout: ``pointdit`` uses ``datakit`` only through its top level, and no module import cycle exists.

Both are read from the source with ``ast`` (every import statement: module level, inside functions, under
``TYPE_CHECKING``, relative ones), so an import that only runs on some code path counts as much as one at the top.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("datakit", "pointdit")


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package ``__init__``) for every module of ``PACKAGES``."""
    out: dict[str, tuple[Path, bool]] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def _imports(name: str, path: Path, is_pkg: bool) -> list[tuple[int, str, list[str]]]:
    """(line, absolute module, imported names) of every import statement in the file."""
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = base[: len(base) - (node.level - 1)]
                module = ".".join(anchor + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found.append((node.lineno, module, [a.name for a in node.names]))
    return found


def import_graph() -> tuple[dict[str, set[str]], list[str]]:
    """(module -> the modules of ``PACKAGES`` it imports, imports of ``PACKAGES`` that name no module).

    ``from pkg import sub`` names the submodule ``sub``, ``from pkg import name`` the package; an import inside a
    function counts like any other. A missing module is listed rather than guessed at, so that a broken import
    can neither hide a cycle nor fake one."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    missing: list[str] = []
    for name, (path, is_pkg) in mods.items():
        edges: set[str] = set()
        for line, module, names in _imports(name, path, is_pkg):
            if module.split(".")[0] not in PACKAGES:
                continue
            if module not in mods:
                missing.append(f"{path.relative_to(ROOT)}:{line}: {module}")
                continue
            edges |= {f"{module}.{n}" if f"{module}.{n}" in mods else module for n in names} or {module}
        edges.discard(name)
        graph[name] = edges
    return graph, missing


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle (a list of modules, first == last) if the graph has any, else None (iterative DFS)."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def test_no_import_cycle_in_datakit_or_pointdit() -> None:
    graph, missing = import_graph()
    assert {"datakit", "datakit.format.shards", "pointdit.model.network", "pointdit.model.configs"} <= set(
        graph
    )
    assert not missing, "imports of modules that do not exist:\n" + "\n".join(missing)
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_cycle_finder_sees_function_level_and_relative_imports(tmp_path: Path) -> None:
    """The guard itself: a cycle closed only by an import inside a function, or by a relative import, is found."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "x.py").write_text("def f():\n    from pkg.y import g\n")
    (pkg / "y.py").write_text("from . import x\nfrom .x import f\n")
    got = {
        (m, tuple(n))
        for _, m, n in _imports("pkg.x", pkg / "x.py", False) + _imports("pkg.y", pkg / "y.py", False)
    }
    assert got == {("pkg.y", ("g",)), ("pkg", ("x",)), ("pkg.x", ("f",))}


def test_pointdit_imports_datakit_only_from_its_top_level() -> None:
    import datakit

    offenders = []
    for name, (path, is_pkg) in _modules().items():
        if not name.startswith("pointdit"):
            continue
        for line, module, names in _imports(name, path, is_pkg):
            where = f"{path.relative_to(ROOT)}:{line}"
            if module.startswith("datakit."):
                offenders.append(f"{where}: {module}")
            elif module == "datakit":  # `import datakit` (no names) is the face itself
                offenders += [
                    f"{where}: datakit.{n} is not an export" for n in names if n not in datakit.__all__
                ]
    assert not offenders, "pointdit must import datakit's exports (from datakit import X):\n" + "\n".join(
        offenders
    )


def _type_checking_names(tree: ast.Module) -> dict[str, tuple[str, str]]:
    out = {}
    for node in tree.body:
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for imp in node.body:
                assert isinstance(imp, ast.ImportFrom), ast.dump(imp)
                out |= {(a.asname or a.name): (imp.module, a.name) for a in imp.names}
    return out


def test_datakit_exports_resolve_to_the_objects_their_modules_define() -> None:
    import importlib

    import datakit

    tree = ast.parse((ROOT / "datakit" / "__init__.py").read_text(encoding="utf-8"))
    assert _type_checking_names(tree) == datakit._EXPORTS  # what type checkers see is what runs
    assert datakit.__all__ == sorted(datakit._EXPORTS) + ["__version__"]
    for name, (module, attr) in datakit._EXPORTS.items():
        assert getattr(datakit, name) is getattr(importlib.import_module(module), attr), name
    assert set(dir(datakit)) >= set(datakit.__all__)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        datakit.nope  # noqa: B018
    from datakit.format import manifest  # a submodule still imports as one

    assert manifest.__name__ == "datakit.format.manifest"


def test_import_datakit_stays_light() -> None:
    """``import datakit`` loads none of the heavy libraries (start-up time, DataLoader workers forked early)."""
    code = (
        "import sys, datakit\n"
        "heavy = sorted(m for m in ('torch', 'numpy', 'zarr', 'pyarrow', 'cv2') if m in sys.modules)\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "", f"import datakit imported {out.stdout.strip()}"


# Which layers each layer may import (docs/architecture.md, "The layers"); "shared" is datakit's top modules
# other than the face and the commands. Imports run down, never up.
SHARED = {"datakit.schema", "datakit.geometry", "datakit.fields", "datakit.seeding", "datakit.processes"}
SHARED |= {"datakit.pictures", "datakit.exports"}
LAYER_MAY_IMPORT = {
    "datakit.raw": {"datakit.exports"},
    "datakit.store": SHARED,
    "datakit.format": SHARED | {"datakit.store"},
    "datakit.synth": SHARED | {"datakit.raw"},
    "datakit.sources": SHARED | {"datakit.raw", "datakit.synth"},
    "datakit.convert": SHARED | {"datakit.sources", "datakit.format", "datakit.store"},
    "datakit.load": SHARED | {"datakit.format", "datakit.store"},
    "pointdit.model": {"datakit"},
    "pointdit.train": {"datakit", "pointdit.model", "pointdit.visualize"},
    "pointdit.evaluate": {
        "datakit",
        "pointdit.model",
        "pointdit.train",
        "pointdit.loading",
        "pointdit.visualize",
    },
}


def _layer_of(module: str) -> str:
    parts = module.split(".")
    if len(parts) > 1 and (ROOT / parts[0] / parts[1] / "__init__.py").exists():
        return ".".join(parts[:2])
    return module


def test_layers_import_only_the_layers_below_them() -> None:
    graph, _ = import_graph()
    assert set(LAYER_MAY_IMPORT) <= {_layer_of(m) for m in graph}
    upward = sorted(
        f"{mod} -> {dep}"
        for mod, deps in graph.items()
        if _layer_of(mod) in LAYER_MAY_IMPORT
        for dep in deps
        if _layer_of(dep) != _layer_of(mod) and _layer_of(dep) not in LAYER_MAY_IMPORT[_layer_of(mod)]
    )
    assert not upward, "imports that run up (or sideways) between layers:\n" + "\n".join(upward)
