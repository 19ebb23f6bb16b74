"""The import graph of ``schemas``, ``pipeline`` and ``clad``, read with ``ast`` (nothing imported).

What counts:
- Cycles: module-level imports, those under ``if TYPE_CHECKING:`` included (they never run, but a
  type checker follows them, and a cycle there is one a refactor turns into a real one). An
  import inside a function runs at call time, when every module is loaded, so it makes no cycle
  (it is still checked by the layering rules below). Importing ``a.b.c``
  runs ``a/__init__`` and ``a/b/__init__`` too; those implicit parent imports are not edges
  (every package ``__init__`` that imports its own submodules would otherwise be a cycle).
- Layering: every import, wherever it is (module level, in a function, under TYPE_CHECKING).
  ``schemas`` (the contract) imports neither ``pipeline`` nor ``clad``; ``pipeline`` never
  imports ``clad``; ``clad`` reads the store only through ``schemas``: it imports no store
  library (zarr, fsspec, pyarrow.parquet/dataset) and from ``pipeline`` only what
  ``CLAD_USES_PIPELINE`` lets a module use: ``clad.inference`` the encoders (to encode a new
  observation or step text as the store's features were), ``clad.demo`` every stage (it chains
  clad-data's stages to build its store, as a user would).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "pipeline", "clad")
STORE_LIBRARIES = ("zarr", "fsspec", "pyarrow.parquet", "pyarrow.dataset")
# clad module -> the pipeline modules (and their submodules) it may import
CLAD_USES_PIPELINE = {
    "clad.inference": ("pipeline.encoders",),
    "clad.demo": ("pipeline",),
}


@dataclass(frozen=True)
class Import:
    """One imported name, resolved to the module it loads; ``where`` is for the messages."""

    target: str
    module_level: bool  # False: inside a function (runs at call time)
    where: str  # "clad/inference.py:113"


def modules(root: Path, packages: tuple[str, ...] = PACKAGES) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` of ``packages`` under ``root``."""
    found = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imports_of(
    name: str, path: Path, known: set[str], root: Path, packages: tuple[str, ...] = PACKAGES
) -> Iterator[Import]:
    """Every import of one module; ``from a import b`` is ``a.b`` where that is a module."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node, module_level in _import_nodes(ast.parse(path.read_text(), str(path))):
        where = f"{path.relative_to(root)}:{node.lineno}"
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(alias.name, module_level, where)
            continue
        base = node.module or ""
        if node.level:  # relative: from . import x / from ..a import b
            anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
            base = ".".join([*anchor, *([base] if base else [])])
        for alias in node.names:
            sub = f"{base}.{alias.name}"
            external_sub = base.split(".")[0] not in packages  # pyarrow.parquet et al.
            target = sub if sub in known or (external_sub and alias.name != "*") else base
            yield Import(target, module_level, where)


def _import_nodes(tree: ast.Module) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Import statements with whether they run when the module is imported."""

    def walk(
        node: ast.AST, module_level: bool
    ) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool]]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                yield child, module_level
            elif isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                yield from walk(child, False)
            else:
                yield from walk(child, module_level)

    return walk(tree, True)


def graph(root: Path, packages: tuple[str, ...] = PACKAGES) -> dict[str, list[Import]]:
    """Module -> its imports, for every module of ``packages``."""
    found = modules(root, packages)
    known = set(found)
    return {n: list(imports_of(n, p, known, root, packages)) for n, p in found.items()}


def find_cycle(edges: dict[str, list[Import]]) -> list[str]:
    """One cycle of module-level (or type-time) imports among the project's modules ([] if none)."""
    state: dict[str, str] = {}  # "open" while on the DFS path, "done" after
    path: list[str] = []

    def visit(name: str) -> list[str]:
        state[name] = "open"
        path.append(name)
        for imp in edges[name]:
            if not imp.module_level or imp.target not in edges:
                continue
            if state.get(imp.target) == "open":
                return [*path[path.index(imp.target) :], imp.target]
            if imp.target not in state and (cycle := visit(imp.target)):
                return cycle
        path.pop()
        state[name] = "done"
        return []

    for name in sorted(edges):
        if name not in state and (cycle := visit(name)):
            return cycle
    return []


def _within(target: str, prefixes: tuple[str, ...]) -> bool:
    return any(target == p or target.startswith(p + ".") for p in prefixes)


def _violations(edges: dict[str, list[Import]]) -> list[str]:
    """Every import that breaks the layering rules of the module docstring."""
    bad = []
    for name, imports in sorted(edges.items()):
        package = name.split(".")[0]
        for imp in imports:
            if package == "schemas" and _within(imp.target, ("pipeline", "clad")):
                bad.append(f"{imp.where}: schemas imports {imp.target}")
            elif package == "pipeline" and _within(imp.target, ("clad",)):
                bad.append(f"{imp.where}: pipeline imports {imp.target}")
            elif package == "clad" and _within(imp.target, ("pipeline",)):
                if not _within(imp.target, CLAD_USES_PIPELINE.get(name, ())):
                    bad.append(f"{imp.where}: {name} imports {imp.target}")
            elif package == "clad" and _within(imp.target, STORE_LIBRARIES):
                bad.append(f"{imp.where}: {name} reads the store itself ({imp.target})")
    return bad


def test_no_import_cycles():
    cycle = find_cycle(graph(ROOT))
    assert not cycle, " -> ".join(cycle)


def test_schemas_pipeline_and_clad_import_in_layers():
    assert _violations(graph(ROOT)) == []


# -- the checker itself, on synthetic packages -------------------------------------------------


def _package(root: Path, files: dict[str, str]) -> dict[str, list[Import]]:
    for relative, text in files.items():
        (root / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / relative).write_text(text)
    return graph(root, ("pkg",))


def test_a_module_level_cycle_is_found_even_through_a_relative_import(tmp_path):
    edges = _package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "import pkg.b\n",
            "pkg/b.py": "from pkg.sub import c\n",
            "pkg/sub/__init__.py": "",
            "pkg/sub/c.py": "from .. import a\n",
        },
    )
    assert find_cycle(edges) == ["pkg.a", "pkg.b", "pkg.sub.c", "pkg.a"]


def test_function_local_imports_make_no_cycle(tmp_path):
    edges = _package(
        tmp_path,
        {
            "pkg/__init__.py": "from pkg import a\n",  # a package importing its own module
            "pkg/a.py": "import pkg.b\n",
            "pkg/b.py": "def f():\n    import pkg.a\n",
        },
    )
    assert find_cycle(edges) == []


def test_a_type_time_cycle_is_a_cycle(tmp_path):
    edges = _package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "import pkg.b\n",
            "pkg/b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import a\n",
        },
    )
    assert find_cycle(edges) == ["pkg.a", "pkg.b", "pkg.a"]


def test_the_layering_rules_catch_each_kind_of_import(tmp_path):
    edges = {
        "pipeline.x": [Import("clad.training.loop", False, "pipeline/x.py:9")],
        "clad.data.windows": [
            Import("zarr", True, "clad/data/windows.py:3"),
            Import("schemas", True, ""),
        ],
        "clad.inference": [
            Import("pipeline.encoders.text", False, ""),
            Import("pipeline.store", True, "p"),
        ],
        "clad.demo": [Import("pipeline.store", False, "")],
        "schemas.reader": [Import("pipeline.store", True, "schemas/reader.py:1")],
    }
    assert _violations(edges) == [
        "clad/data/windows.py:3: clad.data.windows reads the store itself (zarr)",
        "p: clad.inference imports pipeline.store",
        "pipeline/x.py:9: pipeline imports clad.training.loop",
        "schemas/reader.py:1: schemas imports pipeline.store",
    ]
    root = tmp_path / "r"
    found = _package(root, {"pkg/__init__.py": "", "pkg/m.py": "from pyarrow import parquet\n"})
    assert [imp.target for imp in found["pkg.m"]] == ["pyarrow.parquet"]
