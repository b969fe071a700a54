"""Helpers shared by the benchmarks: best-of timing, call loops, the optional GTSAM import, a
measurement run in a child process of its own, and the environment of the ROS processes a node
benchmark starts.

Benchmarks run as scripts (``python bench/bench_<topic>.py``), so this directory is on
``sys.path`` and they import this module as ``_common``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType


def best_of(fn: Callable[[], object], repeats: int = 5) -> float:
    """Best wall time of ``repeats`` runs of ``fn`` in seconds (the machine is shared; the
    best run is the least disturbed one)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def call_loop(op: Callable[[], object], calls: int) -> Callable[[], None]:
    """A function that calls ``op`` ``calls`` times in a plain Python loop."""

    def run() -> None:
        for _ in range(calls):
            op()

    return run


def optional_gtsam() -> ModuleType | None:
    """The ``gtsam`` module, or None when it is not installed (a benchmark-only dependency,
    installed by ``scripts/bench-setup``)."""
    try:
        import gtsam
    except ImportError:
        return None
    return gtsam


def run_child(script: str, args: list[str]) -> dict:
    """Run ``python script args --out FILE`` in a fresh process (its own peak memory and
    allocator state) and return the JSON it wrote to FILE."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.json"
        subprocess.run([sys.executable, script, *args, "--out", str(out)], check=True)
        return json.loads(out.read_text())


def node_env(domain: int) -> dict[str, str]:
    """The environment of a ROS process a benchmark starts: this one's, on ROS domain
    ``domain``, loopback discovery only, this interpreter's prefix as the ament prefix (when
    none is set) and unbuffered output."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    env["PYTHONUNBUFFERED"] = "1"
    return env
