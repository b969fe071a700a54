"""The fleet node's estimator process (``estimator_process``, the default): it stops with the
node and never outlives it. A Ctrl-C to the node's process group (both processes get SIGINT)
stops the node cleanly, its log saved, exit code 0; the node killed, its estimator process
ends too (its pipe closes); the estimator process killed, the node logs it and exits with
code 3 (``ESTIMATOR_DIED``).

Each node runs as its own process (``python -m orasis_uncertainty.ros.fleet_node``) in a
session of its own; every wait has a deadline.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from orasis_uncertainty.estimation.fleet import FleetConfig
from orasis_uncertainty.estimation.fleet_log import load_fleet_log
from ros_harness import wait_until

pytestmark = [pytest.mark.ros, pytest.mark.slow]

TIMEOUT = 120.0
READY = re.compile(r"estimator in a child process \(pid (\d+)\)")


class _NodeProcess:
    """The fleet node of a one-robot fleet as a process in a new session; its stderr read."""

    def __init__(self, ros, *params: str) -> None:
        command = [sys.executable, "-m", "orasis_uncertainty.ros.fleet_node", "--ros-args"]
        for p in ("robot:=1", "robots:=[1]", "start_poses:=[0.0, 0.0, 0.0]", *params):
            command += ["-p", p]
        self.proc = subprocess.Popen(
            command, env=ros.env, stderr=subprocess.PIPE, text=True, start_new_session=True
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(
            target=lambda: self.lines.extend(iter(self.proc.stderr.readline, ""))
        )
        self._reader.start()

    @property
    def text(self) -> str:
        return "".join(self.lines)

    def estimator_pid(self) -> int:
        """Wait for the ready line; the pid of the estimator process it names."""
        found = wait_until(
            lambda: READY.search(self.text) or self.proc.poll() is not None,
            TIMEOUT,
            "the node ready",
        )
        assert found is not True and self.proc.poll() is None, self.text
        return int(found.group(1))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self._reader.join(timeout=10)


def _ended(pid: int) -> bool:
    """Whether process ``pid`` is gone (or a zombie: ended, not reaped yet)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def test_ctrl_c_to_the_process_group_stops_both_saves_the_log_and_exits_0(ros, tmp_path):
    log = tmp_path / "robot1.log"
    node = _NodeProcess(ros, "join_wait:=0.1", f"log_file:={log}")
    try:
        child = node.estimator_pid()
        wait_until(lambda: "numbers its measurements" in node.text, TIMEOUT, "the node joined")
        os.killpg(node.proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        code = node.proc.wait(timeout=TIMEOUT)
    finally:
        node.close()
    assert code == 0, node.text
    assert "Traceback" not in node.text
    config = FleetConfig(robots=(1,), start_poses={1: np.zeros(3)})
    assert load_fleet_log(str(log), config).log_size == 0
    wait_until(lambda: _ended(child), TIMEOUT, "the estimator process ended")


def test_the_estimator_process_ends_when_the_node_is_killed(ros):
    node = _NodeProcess(ros)
    try:
        child = node.estimator_pid()
        node.proc.kill()  # no cleanup at all: only the closed pipe tells the child
        node.proc.wait(timeout=TIMEOUT)
        wait_until(lambda: _ended(child), TIMEOUT, "the orphaned estimator process ended")
    finally:
        node.close()


def test_a_killed_estimator_process_stops_the_node_with_exit_code_3(ros):
    from orasis_uncertainty.ros.fleet_node import ESTIMATOR_DIED

    node = _NodeProcess(ros)
    try:
        os.kill(node.estimator_pid(), signal.SIGKILL)
        code = node.proc.wait(timeout=TIMEOUT)
    finally:
        node.close()
    assert code == ESTIMATOR_DIED, node.text
    assert "the estimator process ended unexpectedly" in node.text
    assert "Traceback" not in node.text
