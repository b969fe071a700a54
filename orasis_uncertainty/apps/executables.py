"""Finding the package's own executables (``estimator``, ``simulator``) of this installation.

pip puts console scripts in ``<prefix>/bin``; colcon (``setup.cfg``) in
``<prefix>/lib/orasis_uncertainty``, where ``ros2 run`` looks. The tools that start the nodes
as subprocesses look, in this order, next to the running tool itself (the same installation),
in the prefix of the imported package (``<prefix>/lib/pythonX.Y/site-packages``), in the ament
index's prefix of ``orasis_uncertainty``, next to the Python interpreter, and last on PATH.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

__all__ = ["PACKAGE", "candidate_dirs", "find_executable"]

PACKAGE = "orasis_uncertainty"


def _package_prefix() -> Path | None:
    """<prefix> when this package is installed as <prefix>/lib/pythonX.Y/site-packages/..."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        if parent.name in ("site-packages", "dist-packages") and parent.parent.parent.name in (
            "lib",
            "local",
        ):
            return parent.parent.parent.parent
    return None


def _ament_prefix() -> Path | None:
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    except ImportError:
        return None
    try:
        return Path(get_package_prefix(PACKAGE))
    except (PackageNotFoundError, ValueError):
        return None


def candidate_dirs() -> list[Path]:
    """The folders searched, in order (duplicates removed)."""
    dirs: list[Path] = []
    tool = Path(sys.argv[0]) if sys.argv and sys.argv[0] not in ("", "-c", "-m") else None
    if tool is not None and tool.is_file():
        dirs.append(tool.resolve().parent)
    for prefix in (_package_prefix(), _ament_prefix()):
        if prefix is not None:
            dirs += [prefix / "lib" / PACKAGE, prefix / "bin"]
    dirs.append(Path(sys.executable).parent)
    return list(dict.fromkeys(dirs))  # first occurrence of each, in order


def find_executable(name: str) -> str:
    """The path of the executable ``name`` of this installation (see the module docstring);
    raises FileNotFoundError naming the folders searched when there is none."""
    for folder in candidate_dirs():
        path = folder / name
        if path.is_file() and os.access(path, os.X_OK):
            return str(path)
    found = shutil.which(name)
    if found:
        return found
    searched = ", ".join(str(d) for d in candidate_dirs())
    raise FileNotFoundError(
        f"cannot find the '{name}' executable of {PACKAGE} (searched {searched} and PATH); "
        "install the package (pip install -e . or colcon build) first"
    )
