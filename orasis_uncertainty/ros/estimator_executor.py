"""The ``estimator`` node's executor and signal handling: rclpy's EventsExecutor spun in short
slices (``ORASIS_EXECUTOR=single_threaded`` selects the SingleThreadedExecutor), SIGINT and
SIGTERM ending in a clean shutdown (see :func:`install_signal_handlers`)."""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any

import rclpy
from rclpy.executors import SingleThreadedExecutor

_STOP_REQUESTED = threading.Event()


def stop_requested() -> bool:
    """Whether SIGINT or SIGTERM arrived."""
    return _STOP_REQUESTED.is_set()


def install_signal_handlers() -> None:
    """SIGINT and SIGTERM both end in a clean shutdown with exit code 0.

    Installed before ``rclpy.init``: rclpy's own C handler (SignalHandlerOptions.ALL) shuts
    the context down, which wakes the executor, and then chains to this Python handler, which
    only makes sure of the shutdown. It neither raises KeyboardInterrupt in the middle of the
    cleanup nor lets SIGTERM kill the process.
    """

    def _handler(signum: int, frame: Any) -> None:
        _STOP_REQUESTED.set()  # also covers a signal that lands before rclpy.init
        rclpy.try_shutdown()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def ignore_further_signals() -> None:
    """From here on SIGINT and SIGTERM are ignored: the shutdown (saving the map) has begun
    and a second signal must not cut it short. Call it again after ``rclpy.try_shutdown``,
    which may restore the handlers rclpy found at init."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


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
    """Run callbacks until a signal (or anything else) shuts the context down (the
    EventsExecutor in SPIN_SLICE_S slices, see there)."""
    if isinstance(executor, SingleThreadedExecutor):
        executor.spin()
        return
    while rclpy.ok() and not _STOP_REQUESTED.is_set():
        executor.spin_once(timeout_sec=SPIN_SLICE_S)
