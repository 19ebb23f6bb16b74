"""The package stays importable on Python 3.11, the oldest ``requires-python`` declares.

3.11 is the floor because zarr v3, the store format, requires it (zarr 3.x refuses 3.10). CI may
run a newer Python, so this parses every module as 3.11 would (``feature_version``: PEP 695
generics and 3.12 f-strings are refused) and looks for standard-library names added in 3.12 or
later, which parse anywhere but fail at import or call time on 3.11.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("clad", "schemas", "pipeline")
FILES = sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))

# standard-library names added in 3.12+ (module -> names); "*": the module itself
NEWER = {
    "typing": {"override", "TypeAliasType", "get_protocol_members", "is_protocol", "ReadOnly",
               "TypeIs", "NoDefault"},
    "itertools": {"batched"},
    "pathlib": {"UnsupportedOperation"},
    "calendar": {"Month", "Day"},
    "warnings": {"deprecated"},
    "copy": {"replace"},
}  # fmt: skip
BUILTINS: set[str] = {"PythonFinalizationError"}


def _version_guarded(tree: ast.Module) -> set[int]:
    """Line numbers inside ``if sys.version_info >= (3, 11):`` (or higher) blocks."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "sys.version_info" in ast.unparse(node.test):
            for child in node.body:
                lines.update(range(child.lineno, (child.end_lineno or child.lineno) + 1))
    return lines


def newer_names(source: str) -> list[str]:
    """``line: name`` for every use of a 3.12+ standard-library name outside a version guard."""
    tree = ast.parse(source)
    guarded, found = _version_guarded(tree), []
    aliases = {}  # local name -> module, from ``import x`` / ``import x as y``
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                aliases[alias.asname or alias.name] = alias.name
                if "*" in NEWER.get(alias.name, ()):
                    found.append((node.lineno, f"import {alias.name}"))
        elif isinstance(node, ast.ImportFrom) and node.module in NEWER:
            names = NEWER[node.module]
            found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names
                      if "*" in names or a.name in names]  # fmt: skip
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            module = aliases.get(node.value.id)
            if module in NEWER and node.attr in NEWER[module]:
                found.append((node.lineno, f"{module}.{node.attr}"))
        elif isinstance(node, ast.Name) and node.id in BUILTINS:
            found.append((node.lineno, node.id))
    return [f"{line}: {name}" for line, name in sorted(found) if line not in guarded]


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_module_parses_and_imports_as_python_311(path):
    source = path.read_text()
    ast.parse(source, filename=str(path), feature_version=(3, 11))
    assert newer_names(source) == []


def test_the_checks_catch_what_311_lacks():
    with pytest.raises(SyntaxError):
        ast.parse("type Plan = list[int]\n", feature_version=(3, 11))
    assert newer_names(
        "import itertools\nfrom typing import override\nitertools.batched([], 2)\n"
    ) == [
        "2: typing.override",
        "3: itertools.batched",
    ]
    guarded = "import sys\nif sys.version_info >= (3, 12):\n    from typing import override\n"
    assert newer_names(guarded) == []
    assert len(FILES) > 50  # the packages were found


def test_the_floor_is_what_pyproject_declares():
    text = (ROOT / "pyproject.toml").read_text()
    assert 'requires-python = ">=3.11"' in text
    assert 'target-version = "py311"' in text
