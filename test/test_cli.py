"""The command-line tools explain themselves, bound the BLAS pool, and write nothing into the
repository unless told to."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ros_harness import REPO_ROOT, find_executable, ros_environment

MAINS = {
    "replay": "orasis_uncertainty.apps.replay",
    "orasis-demo": "orasis_uncertainty.apps.demo",
    "orasis-report": "orasis_uncertainty.analysis.chain_report",
}


def _help(module: str, capsys) -> str:
    import importlib

    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("tool", sorted(MAINS))
def test_every_option_of_the_tool_has_help_text(tool, capsys):
    text = _help(MAINS[tool], capsys)
    assert text.startswith(f"usage: {tool}")
    assert "``" not in text, "reStructuredText markup in the help"
    options = re.findall(r"^  (--[a-z-]+)", text, re.M)
    assert options
    for name in options:
        if name == "--help":
            continue
        # the help follows on the same line or on the next one: an option without help text
        # would leave its line bare and the next line another option
        block = text.split(f"  {name}", 1)[1].split("\n  --", 1)[0]
        assert len(block.split()) > 2, f"{tool} {name}: no help text"


@pytest.mark.parametrize(
    ("tool", "option", "default"),
    [
        ("replay", "--rate", "20.0"),
        ("replay", "--window", "200"),
        ("orasis-demo", "--duration", "60.0"),
        ("orasis-demo", "--output", "orasis_demo"),
        ("orasis-report", "--output", "orasis_report"),
        ("orasis-report", "--seed", "20260101"),
    ],
)
def test_the_help_shows_the_defaults(tool, option, default, capsys):
    text = " ".join(_help(MAINS[tool], capsys).split())
    after = text.split(f" {option} ", 1)[1].split(" --", 1)[0]
    assert f"(default: {default})" in after


def test_replay_usage_shows_the_robot_as_required(capsys):
    usage = " ".join(_help(MAINS["replay"], capsys).split("\n\n")[0].split())
    assert "(--robot N | --robots N,M,... | --calibrate [ROBOT ...])" in usage
    from orasis_uncertainty.apps.replay import main

    with pytest.raises(SystemExit) as done:
        main([str(REPO_ROOT)])
    assert done.value.code == 2
    err = capsys.readouterr().err
    assert "one of the arguments --robot --robots --calibrate is required" in err


def test_report_writes_outside_the_source_tree_by_default():
    from orasis_uncertainty.analysis import chain_report

    assert not chain_report.DEFAULT_OUTPUT.is_absolute()
    assert chain_report.DEFAULT_OUTPUT.parts[0] not in ("docs", "orasis_uncertainty")


def _blas_probe(env_extra: dict[str, str]) -> str:
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env.update(env_extra)
    code = (
        "from orasis_uncertainty.blas import blas_threads, bound_blas_threads, "
        "small_matrix_blas\n"
        "before = blas_threads()\n"
        "with small_matrix_blas():\n"
        "    inside = blas_threads()\n"
        "after = blas_threads()\n"
        "applied = bound_blas_threads()\n"
        "print(before, inside, after, applied, blas_threads())\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.split()


def test_blas_pool_is_bounded_to_one_thread_at_run_time():
    pytest.importorskip("threadpoolctl")
    before, inside, after, applied, bounded = _blas_probe({"OPENBLAS_NUM_THREADS": ""})
    assert inside == "1" and bounded == "1" and applied == "True"
    assert after == before  # the context manager restores the pool


def test_blas_limit_set_by_the_user_is_left_alone():
    pytest.importorskip("threadpoolctl")
    *_, applied, bounded = _blas_probe({"OPENBLAS_NUM_THREADS": "2"})
    assert applied == "False"
    assert bounded == "2" or os.cpu_count() == 1


def test_tools_find_the_executables_of_their_own_installation():
    from orasis_uncertainty.apps.executables import find_executable as find

    for name in ("estimator", "simulator"):
        path = Path(find(name))
        assert path.is_file() and os.access(path, os.X_OK)
        assert path.parent in {Path(sys.executable).parent, Path(sys.prefix) / "bin"}
    with pytest.raises(FileNotFoundError, match="no-such-tool"):
        find("no-such-tool")


def _git_status() -> str:
    return subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout


@pytest.fixture
def clean_checkout():
    """The repository's state before and after (fails when it is not a git checkout)."""
    if shutil.which("git") is None or not (REPO_ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    outputs = [REPO_ROOT / "orasis_demo", REPO_ROOT / "orasis_report"]
    existed = {p: p.exists() for p in outputs}
    before = _git_status()
    yield before
    for path, was in existed.items():
        if not was and path.exists():
            shutil.rmtree(path)


@pytest.mark.slow
def test_report_with_its_defaults_leaves_the_checkout_clean(clean_checkout):
    pytest.importorskip("matplotlib")
    done = subprocess.run(
        [str(find_executable("orasis-report")), "--quick"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert (REPO_ROOT / "orasis_report" / "report.md").is_file()
    assert _git_status() == clean_checkout


MRCLAM6 = Path(os.environ.get("ORASIS_DATA", REPO_ROOT.parent / "shared" / "data")) / (
    "mrclam/MRCLAM_Dataset6"
)


@pytest.mark.slow
@pytest.mark.skipif(not MRCLAM6.is_dir(), reason="MRCLAM dataset 6 not available")
def test_replay_with_its_defaults_leaves_the_checkout_clean(clean_checkout):
    args = ["--robot", "1", "--offline", "--duration", "20", "--quiet"]
    done = subprocess.run(
        [str(find_executable("replay")), str(MRCLAM6), *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert _git_status() == clean_checkout


@pytest.mark.slow
@pytest.mark.ros
def test_demo_with_its_defaults_leaves_the_checkout_clean(clean_checkout, ros_domain):
    args = [
        "--duration",
        "8",
        "--beacons",
        "3",
        "--quiet",
        "--domain-id",
        str(ros_domain.domain_id),
    ]
    done = subprocess.run(
        [str(find_executable("orasis-demo")), *args],
        cwd=REPO_ROOT,
        env=ros_environment(ros_domain.domain_id),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert (REPO_ROOT / "orasis_demo" / "demo.json").is_file()
    assert _git_status() == clean_checkout
