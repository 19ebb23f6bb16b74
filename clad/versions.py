"""What code made an artifact: clad's version, the git commit of the checkout it runs from (with
whether it had uncommitted changes), and the installed versions of the main dependencies, so a
run records what would repeat it (``run.json``)."""

from __future__ import annotations

import importlib.metadata
import subprocess
from pathlib import Path
from typing import Any

from clad import __version__

DEPENDENCIES = ("torch", "numpy", "zarr", "pyarrow", "click", "matplotlib", "dask")
_ROOT = Path(__file__).resolve().parents[1]  # the checkout, when clad runs from one


def code_version() -> dict[str, Any]:
    """``{"clad": version, "git": {"commit", "dirty"} or None, "dependencies": {name: version}}``."""
    return {"clad": __version__, "git": git_state(_ROOT), "dependencies": dependency_versions()}


def dependency_versions() -> dict[str, str | None]:
    """The installed version of each of ``DEPENDENCIES`` (None when it is not installed)."""
    found: dict[str, str | None] = {}
    for name in DEPENDENCIES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = None
    return found


def git_state(root: Path) -> dict[str, Any] | None:
    """The commit of the checkout at ``root`` and whether its tracked files changed since;
    None outside a checkout (an installed wheel) or without git."""
    if not (root / ".git").exists():
        return None
    try:
        commit = _git(root, "rev-parse", "HEAD")
        dirty = bool(_git(root, "status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def _git(root: Path, *args: str) -> str:
    done = subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10, check=True
    )
    return done.stdout.strip()
