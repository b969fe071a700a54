"""Project rules that ruff cannot check (ruff itself runs in scripts/test):

- no ROS import anywhere in orasis_uncertainty/ outside orasis_uncertainty/ros/ (the layout,
  docs/development.md);
- no rclpy API that breaks between Jazzy (rclpy 7.1) and Kilted (9.1) (docs/conventions.md);
- every declare_parameter call passes a default and a ParameterDescriptor.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from project_rules import ROS_MODULES

from ros_harness import REPO_ROOT

PACKAGE_DIR = REPO_ROOT / "orasis_uncertainty"

# rclpy API that exists on one of the two versions only, or differs (docs/conventions.md).
TRAP_NAMES = {
    "MessageInfo": "MessageInfo's import differs between rclpy 7.1 and 9.1",
    "TimerInfo": "TimerInfo does not exist on rclpy 7.1",
    "ContentFilterOptions": "content filters are not portable (and Fast DDS-only)",
}


def _portability_traps(tree: ast.AST) -> list[tuple[int, str]]:
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            found += [(node.lineno, TRAP_NAMES[a.name]) for a in node.names if a.name in TRAP_NAMES]
        elif isinstance(node, ast.Attribute) and node.attr in TRAP_NAMES:
            found.append((node.lineno, TRAP_NAMES[node.attr]))
        elif isinstance(node, ast.keyword) and node.arg == "content_filter_options":
            found.append((node.value.lineno, "content_filter_options is not portable"))
        elif isinstance(node, ast.With | ast.AsyncWith):
            for item in node.items:
                call = item.context_expr
                if not isinstance(call, ast.Call):
                    continue
                func = call.func
                name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
                owner = getattr(getattr(func, "value", None), "id", "")
                if (owner == "rclpy" and name == "init") or name.endswith("Node"):
                    found.append((node.lineno, f"`with {name}(...)` is not available on 7.1"))
    return found


def _python_files(*roots: Path) -> list[Path]:
    files: list[Path] = []
    for root in roots:
        if root.is_dir():
            files += sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)
    return files


def _imported_modules(tree: ast.AST) -> list[tuple[int, str]]:
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


def test_no_ros_import_below_the_ros_and_apps_layers():
    offenders = []
    for path in _python_files(PACKAGE_DIR):
        if (PACKAGE_DIR / "ros") in path.parents or (PACKAGE_DIR / "apps") in path.parents:
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        for lineno, module in _imported_modules(tree):
            if module.split(".")[0] in ROS_MODULES:
                offenders.append(f"{path.relative_to(REPO_ROOT)}:{lineno} imports {module}")
    assert not offenders, "move ROS code into ros/ or apps/: " + "; ".join(offenders)


@pytest.mark.slow
def test_ros_code_avoids_rclpy_portability_traps():
    offenders = []
    for path in _python_files(PACKAGE_DIR, REPO_ROOT / "test", REPO_ROOT / "bench"):
        tree = ast.parse(path.read_text(), filename=str(path))
        offenders += [
            f"{path.relative_to(REPO_ROOT)}:{lineno}: {why}"
            for lineno, why in _portability_traps(tree)
        ]
    assert not offenders, offenders


def test_portability_check_catches_the_traps():
    bad = (
        "from rclpy.type_support import MessageInfo\n"
        "with rclpy.init():\n    pass\n"
        "with Node('x') as n:\n    pass\n"
        "node.create_subscription(T, 't', cb, 10, content_filter_options=o)\n"
    )
    assert len(_portability_traps(ast.parse(bad))) == 4
    good = "rclpy.init(context=ctx)\nwith open('f') as f:\n    pass\n"
    assert _portability_traps(ast.parse(good)) == []


def test_declare_parameter_always_gets_a_default_and_a_descriptor():
    offenders = []
    for path in _python_files(PACKAGE_DIR / "ros"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if not (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "declare_parameter"
            ):
                continue
            keywords = {k.arg for k in node.keywords}
            has_default = len(node.args) >= 2 or "value" in keywords
            has_descriptor = len(node.args) >= 3 or "descriptor" in keywords
            if not (has_default and has_descriptor):
                offenders.append(f"{path.relative_to(REPO_ROOT)}:{node.lineno}")
    assert not offenders, f"declare_parameter without default/descriptor: {offenders}"
