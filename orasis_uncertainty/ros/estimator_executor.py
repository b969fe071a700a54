"""The ``estimator`` node's executor: rclpy's EventsExecutor spun in short slices
(``ORASIS_EXECUTOR=single_threaded`` selects the SingleThreadedExecutor) until SIGINT or
SIGTERM (:mod:`orasis_uncertainty.ros.stop_signals`: either ends in a clean shutdown)."""

from __future__ import annotations

import os
import sys

from rclpy.executors import SingleThreadedExecutor

from orasis_uncertainty.ros.stop_signals import spin_until_stopped

#: Environment switch for the executor: ``events`` (default, rclpy's C++ EventsExecutor) or
#: ``single_threaded`` (rclpy's SingleThreadedExecutor, e.g. on an rclpy without
#: ``rclpy.experimental``, or to rule the executor out when debugging).
EXECUTOR_ENV = "ORASIS_EXECUTOR"
EXECUTORS = ("events", "single_threaded")

#: Longest time one EventsExecutor.spin_once call waits for work. Its spin() cannot be used:
#: in rclpy 7.1.6 and 9.1.2 (as tried here) it ran no timers and did not return when a signal
#: shut the context down (the process then hung, later spinning at full CPU); short slices
#: return to Python, where the loop sees the shutdown.
SPIN_SLICE_S = 0.1


def make_executor(choice: str | None = None):
    """The executor named by ``choice`` (default: ``$ORASIS_EXECUTOR``, else ``events``).

    ``events`` falls back to the SingleThreadedExecutor (with a message on stderr) when this
    rclpy has no EventsExecutor. Raises ValueError for an unknown name.
    """
    if choice is None:
        choice = os.environ.get(EXECUTOR_ENV, "") or "events"
    if choice not in EXECUTORS:
        raise ValueError(f"{EXECUTOR_ENV}={choice!r}: must be one of {', '.join(EXECUTORS)}")
    if choice == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            print(
                "estimator: rclpy has no EventsExecutor, using SingleThreadedExecutor",
                file=sys.stderr,
            )
        else:
            return EventsExecutor()
    return SingleThreadedExecutor()


def spin(executor) -> None:
    """Run callbacks until a signal (or anything else) shuts the context down, in slices of
    SPIN_SLICE_S (see there)."""
    spin_until_stopped(executor, SPIN_SLICE_S)
