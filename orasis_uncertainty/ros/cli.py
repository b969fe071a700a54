"""Command-line behaviour shared by the ``estimator`` and ``simulator`` executables.

- ``--help`` / ``-h`` (before any ``--ros-args``) prints the usage and the parameter table
  (name, type, default, unit, meaning); exit code 0, nothing of ROS is started.
- A params file that is missing or not YAML gives one line on stderr and exit code 2,
  before rclpy parses it (rcl's own message is a multi-line traceback-like error).
- :func:`override_warnings` names the parameters a params file or ``-p`` gives that the node
  does not declare, the top-level keys of a params file that match no node of this name, and
  a ``--params-file`` given outside ``--ros-args`` (ignored by ROS): one warning line; the
  node keeps running.

Parsing follows ROS 2's command-line rules for the parts used here: ROS arguments are those
after ``--ros-args`` up to ``--`` (there may be several such groups); ``-p`` / ``--param``
take ``name:=value``; ``--params-file`` a path. A params file maps node names (``/**``,
``/*``, ``name``, ``/ns/name``, wildcards) to ``ros__parameters`` (nested keys join with
``.``).
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable, Sequence
from typing import Any

__all__ = [
    "early_exit",
    "help_requested",
    "override_warnings",
    "parameter_table",
    "params_file_error",
    "print_help",
    "ros_argument_groups",
]


def _split(argv: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """(non-ROS arguments after the program name, the ROS argument groups)."""
    plain: list[str] = []
    groups: list[list[str]] = []
    current: list[str] | None = None
    for arg in list(argv)[1:]:
        if arg == "--ros-args":
            current = []
            groups.append(current)
        elif arg == "--" and current is not None:
            current = None
        elif current is not None:
            current.append(arg)
        else:
            plain.append(arg)
    return plain, groups


def ros_argument_groups(argv: Sequence[str]) -> list[list[str]]:
    """The argument groups that follow each ``--ros-args``."""
    return _split(argv)[1]


def help_requested(argv: Sequence[str]) -> bool:
    """``-h`` or ``--help`` among the non-ROS arguments."""
    plain, _ = _split(argv)
    return "-h" in plain or "--help" in plain


def _params_files(argv: Sequence[str]) -> list[str]:
    files = []
    for group in ros_argument_groups(argv):
        for i, arg in enumerate(group):
            if arg == "--params-file" and i + 1 < len(group):
                files.append(group[i + 1])
    return files


def _load_yaml(path: str) -> Any:
    import yaml

    with open(path, encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def params_file_error(argv: Sequence[str]) -> str | None:
    """One line naming the first ``--params-file`` that cannot be read as YAML, or None."""
    import yaml

    for path in _params_files(argv):
        try:
            doc = _load_yaml(path)
        except OSError as exc:
            return f"cannot read params file {path}: {exc.strerror or exc}"
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" (line {mark.line + 1})" if mark is not None else ""
            return f"params file {path} is not valid YAML{where}"
        if doc is not None and not isinstance(doc, dict):
            return f"params file {path}: expected node names at the top level"
    return None


def _node_pattern(key: str) -> re.Pattern[str]:
    """A params-file node key as a pattern over fully qualified node names."""
    key = key if key.startswith("/") else "/" + key
    out = []
    for part in re.split(r"(\*\*|\*)", key):
        out.append({"**": ".*", "*": "[^/]*"}.get(part, re.escape(part)))
    return re.compile("".join(out))


def _flatten(params: Any, prefix: str = "") -> list[str]:
    if not isinstance(params, dict):
        return [prefix] if prefix else []
    names = []
    for key, value in params.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        names += _flatten(value, name) if isinstance(value, dict) else [name]
    return names


def override_warnings(
    argv: Sequence[str], node_fqn: str, declared: Callable[[str], bool]
) -> list[str]:
    """Problems with the parameters given to the node ``node_fqn`` (e.g. ``/estimator``):
    names it does not declare (``declared(name)`` False), params-file node keys matching no
    node of this name, ``--params-file`` outside ``--ros-args``. Empty when all is well."""
    problems: list[str] = []
    plain, groups = _split(argv)
    if "--params-file" in plain:
        problems.append(
            "--params-file outside --ros-args is ignored (use --ros-args --params-file FILE)"
        )
    unknown: dict[str, str] = {}
    for group in groups:
        for i, arg in enumerate(group):
            if arg in ("-p", "--param") and i + 1 < len(group):
                name = group[i + 1].split(":=", 1)[0]
                if name and not declared(name):
                    unknown.setdefault(name, "-p")
    for path in _params_files(argv):
        try:
            doc = _load_yaml(path)
        except Exception:  # reported by params_file_error
            continue
        if not isinstance(doc, dict):
            continue
        matched = False
        for key, section in doc.items():
            if not _node_pattern(str(key)).fullmatch(node_fqn):
                continue  # another node's entry (a shared file)
            matched = True
            params = section.get("ros__parameters") if isinstance(section, dict) else None
            for name in _flatten(params):
                if not declared(name):
                    unknown.setdefault(name, path)
        if not matched and doc:
            keys = ", ".join(repr(str(k)) for k in doc)
            problems.append(f"params file {path} has no entry for {node_fqn} (entries: {keys})")
    if unknown:
        named = ", ".join(f"{name} ({source})" for name, source in unknown.items())
        problems.insert(0, f"unknown parameters ignored: {named}")
    return problems


def parameter_table(rows: Sequence[tuple[str, str, str, str, str]]) -> str:
    """Plain text for ``--help``: per (name, type, default, unit, meaning) row, a line
    ``name  type  default D  [unit]`` and the meaning wrapped and indented below it."""
    import textwrap

    lines = []
    for name, type_name, default, unit, meaning in rows:
        head = f"  {name}  ({type_name}, default {default}" + (f", {unit})" if unit else ")")
        lines.append(head)
        lines += textwrap.wrap(meaning, 88, initial_indent=" " * 6, subsequent_indent=" " * 6)
    return "\n".join(lines)


def print_help(usage: str, rows: Sequence[tuple[str, str, str, str, str]]) -> None:
    """Write ``usage`` and the parameter table to stdout."""
    sys.stdout.write(usage.rstrip() + "\n\nParameters:\n" + parameter_table(rows) + "\n")


def early_exit(
    prog: str,
    argv: Sequence[str],
    usage: str,
    rows: Callable[[], Sequence[tuple[str, str, str, str, str]]],
) -> int | None:
    """What an executable does before it starts ROS: 0 after printing its help (``usage`` and
    the parameter table ``rows()``) when asked, 2 after naming a params file it cannot use
    (one line on stderr, prefixed ``prog``), else None (go on)."""
    if help_requested(argv):
        print_help(usage, rows())
        return 0
    if (err := params_file_error(argv)) is not None:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    return None
