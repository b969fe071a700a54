"""Shared pytest fixtures: the launchless ROS harness (see test/ros_harness.py).

- ``ros_domain``: a locked ROS domain id of this test's own (DomainLease, ``.domain_id``).
- ``ros``: RosTestContext in that domain (own rclpy Context, executor thread, probe node).
- ``ros_process``: ProcessFactory, ``ros_process("simulator", params={...})`` -> NodeProcess.
- ``estimator_process``: ``estimator_process(params={...}, params_file=...)`` starts the
  installed ``estimator`` with config/estimator.yaml (then ``params`` on top) -> NodeProcess.

Tests that need none of these never import rclpy, so the core suite runs without ROS.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

# One BLAS thread per process, set before anything loads numpy: the suite's matrices are small
# and it runs on ORASIS_TEST_WORKERS processes (plus the nodes they start) on a few cores, where
# OpenBLAS's own threads mostly wait for each other (several times slower on a loaded 2-core
# machine). The nodes and tools a test starts inherit it, so a test that compares a child's
# numbers with its own compares one thread count with itself; a value set outside wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ros_harness import (
    DEFAULT_PARAMS_FILE,
    DomainLease,
    NodeProcess,
    ProcessFactory,
    RosTestContext,
    allocate_domain_id,
)

# Every ROS participant this test run creates stays on this machine (docs/conventions.md).
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_LOCALHOST_ONLY", None)
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
os.environ.setdefault("ROS_LOG_DIR", str(Path(tempfile.gettempdir()) / "orasis-ros-log"))


#: Fixtures that start ROS participants or hand out a ROS domain: a test using one is a
#: ``ros`` test and must say so (``scripts/test --fast`` leaves those out by their mark).
ROS_FIXTURES = frozenset({"ros", "ros_domain", "ros_process", "estimator_process"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Refuse the session when a test uses a ROS fixture without the ``ros`` mark."""
    unmarked = [
        item.nodeid
        for item in items
        if ROS_FIXTURES & set(getattr(item, "fixturenames", ()))
        and item.get_closest_marker("ros") is None
    ]
    if unmarked:
        raise pytest.UsageError(
            "these tests start ROS participants but are not marked 'ros' "
            "(add @pytest.mark.ros or pytestmark): " + ", ".join(unmarked)
        )


@pytest.fixture
def ros_domain() -> Iterator[DomainLease]:
    """A ROS domain id locked for this test alone (released at teardown)."""
    lease = allocate_domain_id()
    try:
        yield lease
    finally:
        lease.release()


@pytest.fixture
def ros(ros_domain: DomainLease) -> Iterator[RosTestContext]:
    """In-process ROS for this test: Context, executor thread and probe node ``ros.node``."""
    ctx = RosTestContext(ros_domain)
    try:
        yield ctx
    finally:
        ctx.close()


@pytest.fixture
def ros_process(ros_domain: DomainLease, tmp_path: Path) -> Iterator[ProcessFactory]:
    """Start installed package executables in this test's domain; leftovers get SIGINT."""
    factory = ProcessFactory(ros_domain.domain_id, tmp_path)
    try:
        yield factory
    finally:
        factory.close()


@pytest.fixture
def estimator_process(ros_process: ProcessFactory) -> Callable[..., NodeProcess]:
    """Factory: ``estimator_process(params=None, params_file=config/estimator.yaml, **kw)``."""

    def start(
        params: dict[str, Any] | None = None,
        params_file: Path | str | None = DEFAULT_PARAMS_FILE,
        **kwargs: Any,
    ) -> NodeProcess:
        return ros_process("estimator", params=params, params_file=params_file, **kwargs)

    return start
