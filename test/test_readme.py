"""The README's and the docs' Python snippets run as pasted (each in a fresh interpreter)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = ("README.md", "docs/conventions.md", "docs/store.md", "docs/chains.md")


def python_blocks(document: str) -> list[str]:
    """The ```python fenced blocks of a Markdown file of the repository."""
    text = (REPO_ROOT / document).read_text(encoding="utf-8")
    return re.findall(r"^```python\n(.*?)^```", text, re.M | re.S)


def _offline_blocks() -> list[tuple[str, int, str]]:
    out = []
    for doc in DOCUMENTS:
        for k, block in enumerate(python_blocks(doc)):
            if "rclpy" not in block:  # the client's snippet needs a running estimator
                out.append((doc, k, block))
    return out


def test_readme_has_the_snippets_it_promises():
    blocks = python_blocks("README.md")
    assert len(blocks) >= 4
    assert all(re.search(r"^(import|from) ", b, re.M) for b in blocks), "a snippet lacks imports"


@pytest.mark.parametrize(
    ("document", "index", "block"),
    _offline_blocks(),
    ids=[f"{d}#{k}" for d, k, _ in _offline_blocks()],
)
def test_snippet_runs_as_pasted(document, index, block, tmp_path):
    done = subprocess.run(
        [sys.executable, "-c", block],
        cwd=tmp_path,  # a snippet that writes files writes them here
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, f"{document} block {index}:\n{block}\n{done.stderr}"


def test_readme_example_prints_what_its_comments_say(tmp_path):
    (block,) = [b for b in python_blocks("README.md") if "D_OB2" in b]
    out = subprocess.run(
        [sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=60
    ).stdout
    assert "SE2(x=3.58077, y=0.965612, theta=0.5)" in out
    assert "0.1734" in out and "0.2345" in out and "0.1225" in out
