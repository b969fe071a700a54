"""One robot's own fleet inputs, put in stamp order before they are numbered (no ROS).

A fleet node gets its robot's odometry and readings on separate topics, so they may arrive a
little out of stamp order. :class:`FleetOutbox` holds them and releases, in stamp order
(odometry before readings at one stamp, then arrival), those stamped at least
``reorder_delay`` s before the newest odometry; ``release(flush=True)`` releases all. An input
stamped at or before the last released stamp arrived too late to be put in order: it is
refused (``push`` returns False) and counted, never reordered into the released stream. The
caller numbers what is released (its ids ``(robot, seq)``) and gives it to the estimator, so
that a robot's stream is in stamp order, as :class:`~.fleet.FleetEstimator` takes it.
"""

from __future__ import annotations

import heapq
import math

from orasis_uncertainty.estimation.fleet import (
    FleetInputError,
    LandmarkReading,
    Measurement,
    Odometry,
)

__all__ = ["FleetOutbox"]


class FleetOutbox:
    """Stamp-ordering buffer of one robot's own measurements (see the module docstring)."""

    def __init__(self, reorder_delay: float) -> None:
        if not (math.isfinite(reorder_delay) and reorder_delay >= 0.0):
            raise FleetInputError(f"reorder_delay must be finite and >= 0, got {reorder_delay}")
        self.reorder_delay = float(reorder_delay)
        self._heap: list[tuple[float, int, int, Measurement]] = []
        self._arrivals = 0
        self._newest_odometry = -math.inf
        self.released_until = -math.inf
        self.late = 0

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, m: Measurement) -> bool:
        """Hold ``m`` (its seq is the caller's to set at release); False, and counted as
        late, if its stamp is at or before the last released stamp."""
        stamp = float(m.stamp)
        if stamp <= self.released_until:
            self.late += 1
            return False
        kind = 0 if isinstance(m, Odometry) else 1 if isinstance(m, LandmarkReading) else 2
        heapq.heappush(self._heap, (stamp, kind, self._arrivals, m))
        self._arrivals += 1
        if kind == 0:
            self._newest_odometry = max(self._newest_odometry, stamp)
        return True

    def release(self, flush: bool = False) -> list[Measurement]:
        """The held measurements that are due, in stamp order (all of them with ``flush``)."""
        until = math.inf if flush else self._newest_odometry - self.reorder_delay
        out = []
        while self._heap and self._heap[0][0] <= until:
            stamp, _kind, _n, m = heapq.heappop(self._heap)
            self.released_until = max(self.released_until, stamp)
            out.append(m)
        return out
