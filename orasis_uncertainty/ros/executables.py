"""The console scripts of the ROS executables (``estimator``, ``simulator``, ``fleet_node``).

Each installs the stop handlers of :mod:`~orasis_uncertainty.ros.stop_signals` before it
imports its node's module (numpy, rclpy and the library: about a second, several under load),
so that SIGINT or SIGTERM during those imports is a clean stop (exit 0, no traceback) like a
signal at any later moment. Only a signal during the interpreter's own start, before this
module runs, ends the process by the signal.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from orasis_uncertainty.ros.stop_signals import install_stop_handlers

__all__ = ["estimator", "fleet_node", "simulator"]


def estimator(args: Sequence[str] | None = None) -> int:
    """``ros2 run orasis_uncertainty estimator``: :func:`estimator_node.main`."""
    install_stop_handlers()
    from orasis_uncertainty.ros.estimator_node import main

    return main(args if args is not None else sys.argv)


def simulator(args: Sequence[str] | None = None) -> int:
    """``ros2 run orasis_uncertainty simulator``: :func:`simulator_node.main`."""
    install_stop_handlers()
    from orasis_uncertainty.ros.simulator_node import main

    return main(list(args) if args is not None else sys.argv)


def fleet_node(args: Sequence[str] | None = None) -> int:
    """``ros2 run orasis_uncertainty fleet_node``: :func:`fleet_node.main` (one robot's node of
    a fleet sharing one map; ``fleet_node --help`` lists its parameters)."""
    install_stop_handlers()
    from orasis_uncertainty.ros.fleet_node import main

    return main(list(args) if args is not None else sys.argv)
