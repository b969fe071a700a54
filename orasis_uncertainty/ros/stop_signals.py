"""SIGINT and SIGTERM in the package's ROS executables (``estimator``, ``simulator``, the fleet
node): either signal, at any moment after ``main`` has called :func:`install_stop_handlers`,
ends the process through its normal shutdown and with its normal exit code (0, or 1 when the
save at shutdown failed): never a KeyboardInterrupt traceback, never death by the signal.

- Before ``rclpy.init`` has installed rclpy's own handler, a signal only sets the stop flag;
  ``main`` reads it (:func:`stop_requested`) before it builds the node and before it spins.
- Afterwards rclpy's C handler shuts the context down from its own thread (which wakes the
  executor) and chains to the Python handler, which again only sets the flag: it takes no lock
  and raises nothing, so wherever the main thread is (inside rclpy, holding the context's
  lock, in a callback, in the cleanup) it goes on undisturbed.
- The context can go away under a callback or under the node's construction: an rclpy error
  raised then is the requested stop, not a failure (:func:`stopped`).
- :func:`begin_shutdown`, first in the cleanup, ignores further signals, so that a second one
  cannot cut a save short; :func:`end_shutdown` shuts rclpy down and ignores them again (rclpy
  restores, at shutdown, the handlers it found at init).

The ``estimator`` and ``simulator`` console scripts (:mod:`~orasis_uncertainty.ros.executables`)
install the handlers before they import their node's module, so a signal during those imports
is a clean stop too. A signal during the interpreter's own start, before that (and, for the
fleet node run with ``python -m``, during its module's imports), ends the process by that
signal, as for any program (exit status 130 / 143 in a shell).
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

__all__ = [
    "begin_shutdown",
    "end_shutdown",
    "init_ros",
    "install_stop_handlers",
    "spin_until_stopped",
    "stop_requested",
    "stopped",
]

_STOP_REQUESTED = threading.Event()
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _on_stop_signal(signum: int, frame: Any) -> None:
    _STOP_REQUESTED.set()


def install_stop_handlers() -> None:
    """SIGINT and SIGTERM set the stop flag, nothing else; call it first in ``main``, before
    ``rclpy.init`` (whose C handler then chains to this one). Main thread only."""
    for signum in _STOP_SIGNALS:
        signal.signal(signum, _on_stop_signal)


def stop_requested() -> bool:
    """Whether SIGINT or SIGTERM arrived since :func:`install_stop_handlers`."""
    return _STOP_REQUESTED.is_set()


def _context_ok() -> bool:
    rclpy = sys.modules.get("rclpy")
    return rclpy is not None and bool(rclpy.ok())


def stopped() -> bool:
    """Whether the process is stopping: a stop signal arrived, or the default rclpy context is
    shut down (what rclpy's handler does on a signal). An error raised while this holds is
    the consequence of the stop (e.g. a publish or a service creation on the shut-down
    context), not a failure."""
    return stop_requested() or not _context_ok()


def spin_until_stopped(
    executor: Any, slice_s: float = 0.1, keep_going: Callable[[], bool] | None = None
) -> None:
    """Run ``executor``'s callbacks in ``spin_once`` slices of at most ``slice_s`` s until the
    process is stopping (:func:`stopped`) or ``keep_going()`` is false. rclpy's
    ExternalShutdownException, and any exception raised once the process is stopping, end
    the loop quietly; any other exception propagates."""
    from rclpy.executors import ExternalShutdownException

    try:
        while not stopped() and (keep_going is None or keep_going()):
            executor.spin_once(timeout_sec=slice_s)
    except ExternalShutdownException:
        pass
    except Exception:
        if not stopped():
            raise


def begin_shutdown() -> None:
    """From here on SIGINT and SIGTERM are ignored: the cleanup (saving) has begun."""
    for signum in _STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)


def end_shutdown() -> None:
    """Shut rclpy's default context down (if it is up) and keep ignoring the signals."""
    rclpy = sys.modules.get("rclpy")
    if rclpy is not None:
        rclpy.try_shutdown()
    begin_shutdown()


def init_ros(program: str, argv: list[str]) -> bool:
    """``rclpy.init(args=argv)``; False (after one line on stderr naming ``program`` and the
    shutdown of :func:`end_shutdown`) if rcl refused the ROS arguments: the caller exits 2."""
    import rclpy

    try:
        rclpy.init(args=argv)
    except Exception as exc:  # rcl refused the ROS arguments (it logs its own line too)
        print(f"{program}: bad ROS arguments: {str(exc).splitlines()[0]}", file=sys.stderr)
        end_shutdown()
        return False
    return True
