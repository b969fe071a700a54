"""The ``estimator`` and ``simulator`` executables on the command line: ``--help``, params-file
errors (one line, exit code 2, no traceback) and warnings about parameters the node does not
know (one line naming them; the node keeps running)."""

from __future__ import annotations

import signal
import subprocess

import pytest

from orasis_uncertainty.ros import cli
from ros_harness import find_executable, ros_environment

EXECUTABLES = ["estimator", "simulator"]


def run(executable: str, *args: str, tmp_path, timeout: float = 30.0):
    env = ros_environment(0)
    env["ROS_LOG_DIR"] = str(tmp_path / "log")
    return subprocess.run(
        [str(find_executable(executable)), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=tmp_path,
    )


@pytest.mark.parametrize("executable", EXECUTABLES)
@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_help_prints_usage_and_the_parameter_table(executable, flag, tmp_path):
    got = run(executable, flag, tmp_path=tmp_path)
    assert got.returncode == 0, got.stderr
    out = got.stdout
    assert out.startswith(f"usage: {executable}")
    assert "Parameters:" in out
    if executable == "estimator":
        from orasis_uncertainty.ros.estimator_parameters import PARAMETERS

        for spec in PARAMETERS:
            assert f"  {spec.name}  ({spec.ros_type}, default " in out, spec.name
        assert "(double, default 10.0, Hz)" in out  # publish_rate: type, default, unit
    else:
        assert "  duration  (double, default " in out
        assert "  area  (double, default 8.0, m)" in out


@pytest.mark.parametrize("executable", EXECUTABLES)
def test_a_missing_params_file_is_one_line_and_exit_code_2(executable, tmp_path):
    got = run(
        executable, "--ros-args", "--params-file", str(tmp_path / "nope.yaml"), tmp_path=tmp_path
    )
    assert got.returncode == 2
    lines = got.stderr.strip().splitlines()
    assert len(lines) == 1, got.stderr
    assert "nope.yaml" in lines[0] and "Traceback" not in got.stderr


@pytest.mark.parametrize("executable", EXECUTABLES)
@pytest.mark.parametrize("text", ["a: [1,\n", "- just\n- a list\n", "\tbad: tab\n"])
def test_a_bad_params_file_is_one_line_and_exit_code_2(executable, text, tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    got = run(executable, "--ros-args", "--params-file", str(path), tmp_path=tmp_path)
    assert got.returncode == 2, got.stderr
    lines = got.stderr.strip().splitlines()
    assert len(lines) == 1, got.stderr
    assert "bad.yaml" in lines[0]


def test_a_wrongly_typed_simulator_parameter_is_exit_code_2_without_traceback(tmp_path):
    got = run("simulator", "--ros-args", "-p", "duration:=1", tmp_path=tmp_path)
    assert got.returncode == 2
    assert "duration" in got.stderr and "Traceback" not in got.stderr


@pytest.mark.ros
@pytest.mark.parametrize("executable", EXECUTABLES)
def test_unknown_parameters_are_named_in_one_warning_and_the_node_runs(
    executable, ros_process, tmp_path
):
    wrong_node = tmp_path / "wrong.yaml"
    wrong_node.write_text(f"{executable}x:\n  ros__parameters:\n    seed: 3\n")
    typo = tmp_path / "typo.yaml"
    typo.write_text("/**:\n  ros__parameters:\n    publsh_rate: 5.0\n    nested:\n      knob: 1\n")
    proc = ros_process(
        executable,
        "--params-file",
        str(typo),  # outside --ros-args: ignored by ROS
        ros_args=["--params-file", str(wrong_node), "--params-file", str(typo), "-p", "bogus:=1"],
        params=None,
    )
    proc.wait_for_output("spinning" if executable == "estimator" else "real time", timeout=30.0)
    lines = [ln for ln in proc.stderr.splitlines() if "unknown parameters" in ln]
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert "WARN" in line
    for named in ("bogus (-p)", "publsh_rate", "nested.knob", "--params-file outside --ros-args"):
        assert named in line, line
    assert f"{executable}x" in line and "no entry" in line
    assert proc.running(), proc.output
    assert proc.stop(signal.SIGINT) == 0, proc.output


@pytest.mark.ros
@pytest.mark.parametrize(
    ("old", "value", "runs_with"),
    [
        ("store_resolve_iterations", 0, "window_resolve_iterations=0"),
        ("store_window", 7, ", window=7,"),
        ("dimension", 3, ", dim=3,"),
    ],
)
def test_a_deprecated_parameter_name_still_applies_with_a_warning(
    ros, estimator_process, old, value, runs_with
):
    proc = estimator_process(params={old: value})
    proc.wait_for_output("spinning", timeout=30.0)
    assert f"{old} is deprecated" in proc.stderr
    assert runs_with in proc.stderr  # the value the node runs with
    assert "unknown parameters" not in proc.stderr
    assert proc.stop(signal.SIGINT) == 0, proc.output


def test_override_warnings_read_node_keys_with_namespaces_and_wildcards(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(
        "/robot/estimator:\n  ros__parameters:\n    a: 1\n"
        "/*/estimator:\n  ros__parameters:\n    b: 1\n"
        "other:\n  ros__parameters:\n    c: 1\n"
    )
    argv = ["estimator", "--ros-args", "--params-file", str(path)]
    assert cli.override_warnings(argv, "/robot/estimator", lambda n: n in "ab") == []
    got = cli.override_warnings(argv, "/robot/estimator", lambda n: n == "a")
    assert got == [f"unknown parameters ignored: b ({path})"]
    got = cli.override_warnings(argv, "/estimator", lambda n: True)
    assert len(got) == 1 and "no entry for /estimator" in got[0]
