"""Packaging: package.xml / setup.py / setup.cfg / config agree, the math core imports without
rclpy, the console scripts are installed, and a colcon build gives the `ros2 run` layout."""

from __future__ import annotations

import itertools
import os
import re
import runpy
import shutil
import signal
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest
import setuptools
import yaml
from project_rules import ROS_MODULES

from ros_harness import REPO_ROOT, NodeProcess, find_executable, ros_environment

PACKAGE = "orasis_uncertainty"

# The entry points: fixed names the other modules rely on.
ENTRY_POINTS = {
    "estimator": "orasis_uncertainty.ros.executables:estimator",
    "simulator": "orasis_uncertainty.ros.executables:simulator",
    "fleet_node": "orasis_uncertainty.ros.executables:fleet_node",
    "replay": "orasis_uncertainty.apps.replay:main",
    "orasis-report": "orasis_uncertainty.analysis.chain_report:main",
    "orasis-demo": "orasis_uncertainty.apps.demo:main",
}

# The exec_depend / test_depend of package.xml.
EXEC_DEPENDS = {
    "rclpy",
    "geometry_msgs",
    "nav_msgs",
    "std_msgs",
    "std_srvs",
    "visualization_msgs",
    "diagnostic_msgs",
    "python3-numpy",
    "python3-matplotlib",
    "python3-scipy",  # the sparse back end (qdldl comes from pip: no rosdep key)
}


@pytest.fixture(scope="module")
def setup_kwargs() -> dict[str, Any]:
    """The keyword arguments setup.py passes to setuptools.setup (setup.py is not run)."""
    captured: dict[str, Any] = {}
    original = setuptools.setup
    cwd = Path.cwd()
    setuptools.setup = lambda **kw: captured.update(kw)  # type: ignore[assignment]
    try:
        os.chdir(REPO_ROOT)  # data_files globs are relative, as under pip and colcon
        runpy.run_path(str(REPO_ROOT / "setup.py"), run_name="__main__")
    finally:
        setuptools.setup = original
        os.chdir(cwd)
    return captured


@pytest.fixture(scope="module")
def package_xml() -> ET.Element:
    return ET.parse(REPO_ROOT / "package.xml").getroot()


def test_package_xml_is_format_3_ament_python_with_issue_dependencies(package_xml):
    assert package_xml.get("format") == "3"
    assert package_xml.findtext("name") == PACKAGE
    assert {e.text for e in package_xml.findall("exec_depend")} == EXEC_DEPENDS
    assert {e.text for e in package_xml.findall("test_depend")} == {"python3-pytest"}
    assert package_xml.findtext("export/build_type") == "ament_python"
    assert package_xml.findtext("license")
    assert package_xml.find("maintainer").get("email")


def test_setup_py_agrees_with_package_xml(setup_kwargs, package_xml):
    assert setup_kwargs["name"] == package_xml.findtext("name")
    assert setup_kwargs["version"] == package_xml.findtext("version")
    assert setup_kwargs["license"] == package_xml.findtext("license")
    assert PACKAGE in setup_kwargs["packages"]
    assert f"{PACKAGE}.ros" in setup_kwargs["packages"]
    assert not [p for p in setup_kwargs["packages"] if p.startswith(("test", "bench"))]
    assert "tests_require" not in setup_kwargs


def test_changelog_newest_release_is_the_package_version(package_xml):
    # CHANGELOG.rst in the ROS style: "X.Y.Z (YYYY-MM-DD)" headings underlined with dashes,
    # newest first; the newest is the version package.xml (and setup.py) carry.
    lines = (REPO_ROOT / "CHANGELOG.rst").read_text(encoding="utf-8").splitlines()
    headings = [
        a
        for a, b in itertools.pairwise(lines)
        if re.fullmatch(r"\d+\.\d+\.\d+ \(\d{4}-\d{2}-\d{2}\)", a) and b == "-" * len(a)
    ]
    assert headings, "CHANGELOG.rst has no 'X.Y.Z (YYYY-MM-DD)' release heading"
    assert headings[0].split()[0] == package_xml.findtext("version")
    versions = [tuple(int(p) for p in h.split()[0].split(".")) for h in headings]
    assert versions == sorted(versions, reverse=True), "releases must be listed newest first"


def test_console_scripts_are_the_team_entry_points(setup_kwargs):
    scripts = setup_kwargs["entry_points"]["console_scripts"]
    parsed = dict(tuple(part.strip() for part in s.split("=", 1)) for s in scripts)
    assert parsed == ENTRY_POINTS


def test_data_files_install_marker_package_xml_and_config(setup_kwargs):
    data = {dest: set(files) for dest, files in setup_kwargs["data_files"]}
    assert data["share/ament_index/resource_index/packages"] == {f"resource/{PACKAGE}"}
    assert data[f"share/{PACKAGE}"] == {"package.xml"}
    configs = {f"config/{p.name}" for p in (REPO_ROOT / "config").glob("*.yaml")}
    assert "config/estimator.yaml" in configs
    assert data[f"share/{PACKAGE}/config"] == configs
    assert (REPO_ROOT / "resource" / PACKAGE).is_file()


def test_extras_are_read_from_the_pinned_requirements(setup_kwargs):
    extras = setup_kwargs["extras_require"]
    assert extras["bench"] == ["gtsam==4.3.0"]
    assert len(extras["plot"]) == 1
    assert extras["plot"][0].startswith("matplotlib==")
    assert "pytest" in extras["test"]


def test_setup_cfg_puts_executables_in_lib_package():
    import configparser

    cfg = configparser.ConfigParser(interpolation=None)
    cfg.read(REPO_ROOT / "setup.cfg")
    assert cfg["develop"]["script_dir"] == f"$base/lib/{PACKAGE}"
    assert cfg["install"]["install_scripts"] == f"$base/lib/{PACKAGE}"


def _pins(name: str) -> dict[str, str]:
    pins = {}
    for line in (REPO_ROOT / "requirements" / name).read_text().splitlines():
        line = line.split("#")[0].strip()
        if line and not line.startswith("-r"):
            pkg, _, version = line.partition("==")
            assert version, f"{name}: {line!r} is not an exact pin"
            pins[pkg] = version
    return pins


def test_requirements_pin_the_issue_versions():
    assert _pins("ros-jazzy.txt") == {
        "ros-jazzy-rclpy[fastrtps]": "7.1.6",
        "ros-jazzy-common-interfaces": "5.3.6",
    }
    assert _pins("ros-kilted.txt") == {
        "ros-kilted-rclpy[fastrtps]": "9.1.2",
        "ros-kilted-common-interfaces": "5.5.1",
    }
    dev = _pins("dev.txt")
    assert {"numpy", "pytest", "ruff"} <= set(dev)
    for distro in ("jazzy", "kilted"):
        text = (REPO_ROOT / "requirements" / f"ros-{distro}.txt").read_text()
        assert re.search(r"^-r dev\.txt$", text, re.M)


def test_config_yaml_holds_exactly_the_declared_parameters():
    from orasis_uncertainty.ros.estimator_node import PARAMETERS

    doc = yaml.safe_load((REPO_ROOT / "config" / "estimator.yaml").read_text())
    params = doc["estimator"]["ros__parameters"]
    assert set(params) == {spec.name for spec in PARAMETERS}
    for spec in PARAMETERS:
        value = params[spec.name]
        if spec.ros_type == "string_array":
            assert isinstance(value, list), spec.name
        else:
            # A YAML 10 where the node declares 10.0 is refused by ROS: types must match.
            assert type(value) is type(spec.default), (spec.name, value)


def test_parameter_table_rows_have_description_unit_and_range():
    from orasis_uncertainty.ros.estimator_node import PARAMETERS

    names = [spec.name for spec in PARAMETERS]
    assert len(names) == len(set(names))
    for spec in PARAMETERS:
        assert spec.description.strip(), spec.name
        desc = spec.descriptor()
        if isinstance(spec.default, float):
            assert spec.unit, f"{spec.name}: numeric parameters state their unit"
            assert spec.value_range is not None, f"{spec.name}: numeric parameters need a range"
            lo, hi = spec.value_range
            assert lo <= spec.default <= hi
            assert desc.floating_point_range[0].from_value == lo
        assert desc.description.startswith(spec.description)


def test_parameters_markdown_lists_every_parameter_once():
    from orasis_uncertainty.ros.estimator_node import PARAMETERS, parameters_markdown

    lines = parameters_markdown().splitlines()
    assert len(lines) == 2 + len(PARAMETERS)
    for spec, line in zip(PARAMETERS, lines[2:], strict=True):
        assert line.startswith(f"| `{spec.name}` | {spec.ros_type} |")
        assert spec.description in line


def _core_modules() -> list[str]:
    # every module below the ROS layer and the apps
    pkg = REPO_ROOT / PACKAGE
    names = []
    for path in sorted(pkg.rglob("*.py")):
        parts = path.relative_to(pkg).with_suffix("").parts
        if parts[0] in ("ros", "apps"):
            continue
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts:
            names.append(".".join(parts))
    return [PACKAGE, *(f"{PACKAGE}.{n}" for n in names)]


BLOCKED_IMPORT_SCRIPT = """
import importlib, importlib.abc, json, sys
BLOCKED = set(sys.argv[1].split(","))
class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is blocked: the math core must not need ROS")
sys.meta_path.insert(0, Blocker())
report = {}
for mod in sys.argv[2:]:
    try:
        importlib.import_module(mod)
        report[mod] = "ok"
    except BaseException as exc:
        report[mod] = f"{type(exc).__name__}: {exc}"
import orasis_uncertainty as pkg
for name in pkg.__all__:
    try:
        getattr(pkg, name)
    except BaseException as exc:
        report[f"orasis_uncertainty.{name}"] = f"{type(exc).__name__}: {exc}"
report["loaded ROS modules"] = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print(json.dumps(report))
"""


def test_package_import_is_lazy_and_resolves_every_public_name():
    # Importing the package (first step of every executable) loads no numpy; each public name
    # is then the object its defining module holds.
    script = (
        "import sys, orasis_uncertainty as pkg\n"
        "assert 'numpy' not in sys.modules, 'numpy loaded by the package import'\n"
        "import importlib\n"
        "for name in pkg.__all__:\n"
        "    owner = importlib.import_module(pkg._PUBLIC[name])\n"
        "    assert getattr(pkg, name) is getattr(owner, name), name\n"
        "assert sorted(pkg.__all__) == sorted(pkg._PUBLIC)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_math_core_imports_without_rclpy():
    import json

    modules = _core_modules()
    out = subprocess.run(
        [sys.executable, "-c", BLOCKED_IMPORT_SCRIPT, ",".join(ROS_MODULES), *modules],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
        check=True,
    )
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report.pop("loaded ROS modules") == []
    assert report[PACKAGE] == "ok"
    # Only ROS-related failures are this test's business; a module that fails to import for
    # another reason (e.g. a sibling not written yet) fails its own tests.
    needs_ros = {mod: why for mod, why in report.items() if "is blocked" in why}
    assert not needs_ros, f"these need ROS at import time: {needs_ros}"


def test_installed_console_scripts_are_found():
    exe = find_executable("estimator")
    assert os.access(exe, os.X_OK)
    head = exe.read_text().splitlines()[0]
    assert head.startswith("#!")
    assert "python" in head


# --------------------------------------------------------------------------------------------
# colcon: the `ros2 run orasis_uncertainty estimator` layout of a real Jazzy workspace
# --------------------------------------------------------------------------------------------

PACKAGE_FILES = ("package.xml", "setup.py", "setup.cfg", "resource", "config", "requirements")


def _copy_package(dest: Path) -> None:
    dest.mkdir(parents=True)
    for name in PACKAGE_FILES:
        src = REPO_ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name)
        else:
            shutil.copy2(src, dest / name)
    shutil.copytree(
        REPO_ROOT / PACKAGE,
        dest / PACKAGE,
        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"),
    )


def _sourced_env(setup_bash: Path, base: dict[str, str]) -> dict[str, str]:
    """The environment after `source install/setup.bash` (set +u, as colcon's scripts need)."""
    out = subprocess.run(
        ["bash", "-c", f'set +u; source "{setup_bash}"; env -0'],
        capture_output=True,
        env=base,
        timeout=60,
        check=True,
    ).stdout.decode()
    return dict(item.split("=", 1) for item in out.split("\0") if "=" in item)


@pytest.mark.ros
@pytest.mark.slow
def test_colcon_build_installs_estimator_for_ros2_run(tmp_path, ros_domain):
    colcon = Path(sys.executable).parent / "colcon"
    assert colcon.is_file(), "colcon missing: requirements/dev.txt pins colcon-core/ros/bash"
    ws = tmp_path / "ws"
    _copy_package(ws / "src" / PACKAGE)
    env = ros_environment(ros_domain.domain_id)
    env["AMENT_PREFIX_PATH"] = sys.prefix
    env["COLCON_HOME"] = str(ws / ".colcon")  # no user configuration
    env["COLCON_LOG_PATH"] = str(ws / "log")
    env.pop("PYTHONPATH", None)
    cmd = [str(colcon), "build", "--base-paths", "src"]
    cmd += ["--build-base", "build", "--install-base", "install"]
    build = subprocess.run(
        cmd,
        cwd=ws,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert build.returncode == 0, build.stdout + build.stderr
    prefix = ws / "install" / PACKAGE
    exe = prefix / "lib" / PACKAGE / "estimator"
    assert exe.is_file(), build.stdout
    assert os.access(exe, os.X_OK)
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    assert (prefix / "share" / PACKAGE / "package.xml").is_file()
    installed_yaml = prefix / "share" / PACKAGE / "config" / "estimator.yaml"
    assert installed_yaml.is_file()

    # What `ros2 run orasis_uncertainty estimator` does: the ament index gives the prefix,
    # the executable is <prefix>/lib/<package>/<name>.
    sourced = _sourced_env(ws / "install" / "setup.bash", env)
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "from ament_index_python.packages import get_package_prefix as g; "
            "import orasis_uncertainty.ros.estimator_node as m; "
            "from orasis_uncertainty.apps.executables import find_executable as f; "
            f"print(g('{PACKAGE}')); print(m.__file__); print(f('estimator'))",
        ],
        env=sourced,
        cwd=tmp_path,  # not the repo: `python -c` puts the cwd first on sys.path
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    found_prefix, module_file, found_exe = probe.stdout.split()
    assert Path(found_prefix) == prefix
    assert Path(module_file).is_relative_to(prefix), "the colcon install, not the venv copy"
    # orasis-demo and replay start the estimator of their own installation: under colcon
    # the one in lib/orasis_uncertainty, not the venv's
    assert Path(found_exe) == exe
    assert (prefix / "lib" / PACKAGE / "orasis-demo").is_file()

    proc = NodeProcess(
        [str(exe), "--ros-args", "--params-file", str(installed_yaml)], sourced, cwd=tmp_path
    )
    try:
        proc.wait_for_output("estimator ready", timeout=30.0)
    finally:
        code = proc.stop(signal.SIGINT, timeout=5.0)
    assert code == 0, proc.output
