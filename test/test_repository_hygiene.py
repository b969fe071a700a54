"""The repository speaks of the product only: every tracked text file is free of absolute
paths of one machine, clock times, development-log wording and references to files outside
the repository."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
THIS_FILE = Path(__file__).resolve().relative_to(REPO_ROOT).as_posix()

#: (what it is, pattern). Words are assembled so this file does not match itself.
RULES = [
    ("an absolute path of one machine", r"(?<![\w.~-])/(?:work|root|home|Users)/"),
    ("a clock time", r"\b\d{1,2}:\d{2}(?::\d{2})? ?UTC\b"),
    ("a development session", r"\bsession \d+\b|\b(?:this|previous|next|last) session\b"),
    ("a person's finding", r"\bfound in review\b|\bthe \w+ engineer\b"),
    ("a file outside the repository", r"\bTEAM\.md\b|shared/(?:seed|design)\b"),
    ("'the seed' for the paper", r"\b[Tt]he " + "seed(?:'s)?\\b(?! of)(?!ed)|\\bseed's\\b"),
]
TEXT_SUFFIXES = {".py", ".md", ".txt", ".yaml", ".yml", ".sh", ".cfg", ".xml", ".toml", ".rst"}


def tracked_text_files() -> list[str]:
    try:
        out = subprocess.run(
            ["git", "ls-files"], cwd=REPO_ROOT, capture_output=True, text=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    files = []
    for name in out.splitlines():
        path = REPO_ROOT / name
        if name == THIS_FILE or not path.is_file():
            continue
        if path.suffix in TEXT_SUFFIXES or path.parent.name in ("scripts", ".ci"):
            files.append(name)
    return files


def offences(text: str) -> list[tuple[int, str, str]]:
    """(line number, rule, line) of every match in ``text``."""
    found = []
    for number, line in enumerate(text.splitlines(), start=1):
        for what, pattern in RULES:
            if re.search(pattern, line):
                found.append((number, what, line.strip()[:120]))
    return found


def test_tracked_files_hold_no_machine_paths_clock_times_or_diary_text():
    bad = []
    for name in tracked_text_files():
        text = (REPO_ROOT / name).read_text(encoding="utf-8", errors="replace")
        bad += [f"{name}:{n}: {what}: {line}" for n, what, line in offences(text)]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    "line",
    [
        "data in /work/shared/data",
        "see /home/alice/ds",
        "run at 01:50 UTC",
        "chosen in session 3",
        "found in review",
        "the window engineer then found",
        "rules in TEAM.md",
        "../shared/seed/paper.txt",
        "the seed's example 1",
        "as the seed proves",
    ],
)
def test_each_rule_catches_its_case(line):
    assert offences(line), line


@pytest.mark.parametrize(
    "line",
    [
        "ids locked under /tmp/orasis-ros-domains/",
        "the seeded Monte Carlo",
        "--seed 3 (the seed of the scene)",
        "data in ../shared/data or $ORASIS_DATA",
        "r = 1:2 ratio",
        "the paper's example 1",
    ],
)
def test_product_text_is_not_caught(line):
    assert not offences(line), line
