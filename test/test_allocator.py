"""retain_freed_memory: glibc's thresholds raised once, a user's choice left alone."""

from __future__ import annotations

import subprocess
import sys

import pytest

SCRIPT = (
    "import numpy as np\n"
    "from orasis_uncertainty.allocator import retain_freed_memory\n"
    "print(retain_freed_memory())\n"
    "x = [np.zeros((456, 456)) for _ in range(3)]\n"
    "print(float(sum(a.sum() for a in x)))\n"
)


def _run(env_extra: dict[str, str]) -> list[str]:
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env.update(env_extra)
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.split()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_thresholds_are_set_on_glibc_and_allocations_still_work():
    import platform

    applied, total = _run({})
    if platform.libc_ver()[0] == "glibc":
        assert applied == "True"
    assert float(total) == 0.0


def test_a_user_threshold_wins():
    applied, total = _run({"MALLOC_TRIM_THRESHOLD_": "131072"})
    assert applied == "False" and float(total) == 0.0
