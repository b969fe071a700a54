"""SIGINT and SIGTERM at any moment once ``main`` runs (ros.stop_signals): the ``estimator``,
the ``simulator`` and the fleet node each exit with code 0 and no traceback, whether the signal
lands before ``rclpy.init``, while the node is being built, or right after the node has logged
that it started and then again during the cleanup (the second is ignored: the fleet node's log
is still saved). The ``estimator`` and ``simulator`` console scripts
(:mod:`orasis_uncertainty.ros.executables`) stop as cleanly on a signal during the imports of
their node's module, before its ``main`` runs.

The moment is made exact, not left to the scheduler: the node's ``main`` runs in a child
process in which the rclpy call that marks the moment (``rclpy.init``, the end of
``Node.__init__``, the logger's line, ``Node.destroy_node``) sends the signal to its own
process.
"""

from __future__ import annotations

import signal
import subprocess
import sys

import numpy as np
import pytest

from orasis_uncertainty.estimation.fleet import FleetConfig
from orasis_uncertainty.estimation.fleet_log import load_fleet_log
from ros_harness import ros_environment

pytestmark = pytest.mark.ros

#: the child: patches the rclpy call of ``phase`` to signal its own process, then runs main
CHILD = r"""
import functools, os, signal, sys
import rclpy, rclpy.node

executable, phase, signum = sys.argv[1], sys.argv[2], int(sys.argv[3])
ros_args = sys.argv[4:]
STARTED = {"estimator": "spinning on", "simulator": "real time", "fleet_node": " ready, fleet"}


def hit():
    os.kill(os.getpid(), signum)


def signal_around(owner, name, after=False):
    real = getattr(owner, name)

    @functools.wraps(real)
    def wrapper(*args, **kwargs):
        if not after:
            hit()
        value = real(*args, **kwargs)
        if after:
            hit()
        return value

    setattr(owner, name, wrapper)


if phase == "init":
    signal_around(rclpy, "init")
elif phase == "node":
    signal_around(rclpy.node.Node, "__init__", after=True)
elif phase == "cleanup":  # a first signal after the line "started", a second in the cleanup
    from rclpy.impl.rcutils_logger import RcutilsLogger

    real_info = RcutilsLogger.info

    def info(self, message, **kwargs):
        value = real_info(self, message, **kwargs)
        if STARTED[executable] in str(message):
            hit()
        return value

    RcutilsLogger.info = info
    signal_around(rclpy.node.Node, "destroy_node")
if executable == "estimator":
    from orasis_uncertainty.ros.estimator_node import main
elif executable == "simulator":
    from orasis_uncertainty.ros.simulator_node import main
else:
    from orasis_uncertainty.ros.fleet_node import main
sys.exit(main([executable, "--ros-args", *ros_args]))
"""


def _exits_0_without_a_traceback(ros_domain, tmp_path, child: list[str]) -> None:
    """``python -c *child`` in the test's domain exits with 0 and prints no traceback."""
    env = ros_environment(ros_domain.domain_id)
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    done = subprocess.run(
        [sys.executable, "-c", *child],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    output = done.stdout + done.stderr
    assert done.returncode == 0, output
    assert "Traceback" not in output, output


CASES = [
    (executable, phase, signum)
    for executable in ("estimator", "simulator", "fleet_node")
    for phase, signum in (
        ("init", signal.SIGINT),
        ("node", signal.SIGTERM),
        ("cleanup", signal.SIGINT),
    )
]


@pytest.mark.parametrize(
    ("executable", "phase", "signum"), CASES, ids=[f"{e}-{p}-{s.name}" for e, p, s in CASES]
)
def test_a_signal_at_any_moment_of_main_exits_0_without_a_traceback(
    ros_domain, tmp_path, executable, phase, signum
):
    log = tmp_path / "robot1.log"
    params: list[str] = []
    if executable == "fleet_node":
        for p in ("robot:=1", "robots:=[1]", "start_poses:=[0.0,0.0,0.0]", f"log_file:={log}"):
            params += ["-p", p]
    _exits_0_without_a_traceback(
        ros_domain, tmp_path, [CHILD, executable, phase, str(int(signum)), *params]
    )
    if executable == "fleet_node" and phase == "cleanup":  # built, so saved at shutdown
        config = FleetConfig(robots=(1,), start_poses={1: np.zeros(3)})
        assert load_fleet_log(str(log), config).log_size == 0


#: the child: the console script's function, with a signal to its own process when the node's
#: module first imports numpy (the library and rclpy are not loaded yet at that moment)
IMPORT_CHILD = r"""
import importlib.abc, os, sys

executable, signum = sys.argv[1], int(sys.argv[2])
ros_args = sys.argv[3:]


class SignalAtNumpy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "numpy":
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signum)
        return None


assert "numpy" not in sys.modules
sys.meta_path.insert(0, SignalAtNumpy())
from orasis_uncertainty.ros import executables

assert "numpy" not in sys.modules, "importing the console scripts' module loaded numpy"
sys.exit(getattr(executables, executable)([executable, "--ros-args", *ros_args]))
"""

IMPORT_CASES = [
    (executable, signum)
    for executable in ("estimator", "simulator", "fleet_node")
    for signum in (signal.SIGINT, signal.SIGTERM)
]


@pytest.mark.parametrize(
    ("executable", "signum"), IMPORT_CASES, ids=[f"{e}-{s.name}" for e, s in IMPORT_CASES]
)
def test_a_signal_during_the_node_module_imports_exits_0_without_a_traceback(
    ros_domain, tmp_path, executable, signum
):
    _exits_0_without_a_traceback(ros_domain, tmp_path, [IMPORT_CHILD, executable, str(int(signum))])
