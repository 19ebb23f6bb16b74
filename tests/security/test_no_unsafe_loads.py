"""No load in the package may unpickle freely: a scan of every source file's calls.

Rules: no ``allow_pickle`` other than a literal ``False`` on any call except a save (writing
the simulated PDPP-format files is not loading); no ``pickle.load``/``loads``/``Unpickler``,
``dill`` or ``joblib`` loads (``features.safe_pickle`` subclasses the pure-Python unpickler, it
does not call one); every ``torch.load`` passes ``weights_only=True``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("pipeline", "clad", "schemas")
FORBIDDEN = {
    "pickle.load", "pickle.loads", "pickle.Unpickler", "pickle._Unpickler", "cPickle.load",
    "dill.load", "dill.loads", "joblib.load", "pd.read_pickle", "pandas.read_pickle",
}  # fmt: skip


def _name(node: ast.expr) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_name(node.value)}.{node.attr}"
    return "?"


def _literal(call: ast.Call, keyword: str) -> object:
    for kw in call.keywords:
        if kw.arg == keyword:
            return kw.value.value if isinstance(kw.value, ast.Constant) else "<expression>"
    return "<absent>"


def violations(source: str, where: str) -> tuple[list[str], int]:
    """(problems, number of torch.load calls) of one module's source."""
    problems, torch_loads = [], 0
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        name, line = _name(node.func), f"{where}:{node.lineno}"
        if name in FORBIDDEN:
            problems.append(f"{line}: {name}")
        allow = _literal(node, "allow_pickle")
        if allow not in ("<absent>", False) and "save" not in name.rsplit(".", 1)[-1]:
            problems.append(f"{line}: {name}(allow_pickle={allow})")
        if name == "torch.load":
            torch_loads += 1
            if _literal(node, "weights_only") is not True:
                problems.append(f"{line}: torch.load without weights_only=True")
    return problems, torch_loads


@pytest.mark.parametrize(
    "source",
    [
        "np.load(p, allow_pickle=True)",
        "numpy.lib.format.read_array(f, allow_pickle=flag)",
        "torch.load(p)",
        "torch.load(p, weights_only=False)",
        "pickle.loads(data)",
        "joblib.load(p)",
    ],
)
def test_the_scan_catches_each_unsafe_form(source):
    assert violations(source, "x.py")[0]


def test_saves_and_plain_loads_pass_the_scan():
    ok = "np.save(p, a, allow_pickle=True)\nnp.load(p, allow_pickle=False)\nnp.load(p)\n"
    assert violations(ok + "torch.load(p, map_location='cpu', weights_only=True)", "x.py") == (
        [],
        1,
    )


def test_no_unsafe_load_in_the_package():
    files = sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))
    problems, torch_loads = [], 0
    for path in files:
        found, loads = violations(path.read_text(), str(path.relative_to(ROOT)))
        problems += found
        torch_loads += loads
    assert not problems, problems
    assert len(files) > 50 and torch_loads >= 3  # the scan saw the package and its loads
