"""What the ``estimator`` node sends and serves: the QoS of its topics, the periodic publishing
of beacons, relations and markers (spread over each period), /diagnostics, the ``~/reset`` and
``~/save`` services and the save at shutdown.

:class:`EstimatorOutputs` is the base of :class:`~.estimator_node.EstimatorNode`, which
creates the publishers, timers and state these methods use.
"""

from __future__ import annotations

import math
import os
import sqlite3
import sys
import tempfile
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from orasis_uncertainty.estimation.estimator import Estimator
from orasis_uncertainty.ros import conversions as conv
from orasis_uncertainty.ros.estimator_parameters import (
    MAX_TICK_RATE,
    TICK_BUDGET_S,
)
from orasis_uncertainty.ros.odometry_cdr import odometry_bytes
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = ["INPUT_DEPTH", "EstimatorOutputs", "input_qos", "recovery_paths", "reliable_qos"]

#: Depth of the input subscriptions. SensorDataQoS's best effort and volatility, but deeper
#: than its 5: a store update that takes several ms (a keyframe re-solve on odometry) must not
#: drop the observations that arrive meanwhile (50 = 100 ms at 500 observations/s).
INPUT_DEPTH = 50


def input_qos() -> QoSProfile:
    """QoS of every input subscription: best effort (reliable and best-effort publishers both
    connect), volatile, keep last INPUT_DEPTH."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=INPUT_DEPTH,
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


def reliable_qos(depth: int) -> QoSProfile:
    """QoS of the outputs: reliable, volatile, keep last ``depth``."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


class EstimatorOutputs(Node):
    """Publishing, diagnostics and services of the estimator node (its base class)."""

    estimator: Estimator
    map_file: str
    _sim_time: bool
    _relations: tuple[tuple[str, str], ...]
    _publish_rate: float
    _publish_timer: Any
    _pub_beacons: Any
    _pub_relations: Any
    _pub_markers: Any
    _pub_diag: Any
    _arrivals: Counter[str]
    _arrivals_prev: Counter[str]
    _diag_time: float
    _last_accept_wall: float | None
    _rejected_prev: int
    _last_pub_stamp: float
    _beacons_published: int
    _periodic: dict[str, tuple[tuple, bytes, UncertainTransform]]
    _queue: deque[str]
    _ticks_left: int
    _ticks_per_round: int
    _beacon_cost_s: float
    _round_estimates: list[tuple[str, UncertainTransform]]
    _round_markers: bool
    _log_refusal: Callable[[str, str, str], None]

    def _now_s(self) -> float:
        """Time for the diagnostics' rates and ages [s]: the node's clock under use_sim_time
        (so they follow /clock), else the monotonic wall clock."""
        if self._sim_time:
            return self.get_clock().now().nanoseconds * 1e-9
        return time.monotonic()

    # -- outputs ---------------------------------------------------------------------------

    def _out_stamp(self) -> float:
        """The newest accepted stamp, never older than the last one published."""
        s = self.estimator.stamp
        if s is not None and s > self._last_pub_stamp:
            self._last_pub_stamp = s
        return self._last_pub_stamp

    def _publish_beacon(self, beacon: str | None) -> None:
        if beacon is None:
            return
        try:
            ut = self.estimator.estimate(beacon)
        except ValueError:
            return  # not related to output_frame (yet)
        # serialized here (the message conv.fill_odometry would fill, see odometry_bytes)
        frame = self.estimator.config.publish_frame
        self._pub_beacons.publish(odometry_bytes(frame, beacon, self._out_stamp(), ut))
        self._beacons_published += 1

    def _plan_round(self) -> None:
        """Plan the next round of periodic publishing (one 1 / publish_rate period): every
        beacon is queued and the period split into ticks enough for TICK_BUDGET_S of beacon
        messages each at the measured cost, plus one (capped at MAX_TICK_RATE); the timer's
        period becomes period / ticks."""
        self._queue = deque(self.estimator.beacons)
        if len(self._periodic) > len(self._queue):  # beacons dropped (reset): forget them
            names = set(self._queue)
            self._periodic = {b: v for b, v in self._periodic.items() if b in names}
        per_tick = max(1, int(TICK_BUDGET_S / self._beacon_cost_s))
        max_ticks = max(1, int(MAX_TICK_RATE / self._publish_rate))
        ticks = min(math.ceil(len(self._queue) / per_tick) + 1, max_ticks)
        self._ticks_left = ticks
        self._round_estimates = []
        self._round_markers = self._pub_markers.get_subscription_count() > 0
        period_ns = round(1e9 / (self._publish_rate * ticks))
        if ticks != self._ticks_per_round or self._publish_timer.timer_period_ns != period_ns:
            self._ticks_per_round = ticks
            self._publish_timer.timer_period_ns = period_ns

    def _publish_tick(self) -> None:
        """One tick of the periodic publishing: beacons from the round's queue for about
        TICK_BUDGET_S (at least one); once the round's ticks are used up and the queue is
        empty, the relations and the markers, which completes the round. Every beacon is
        published once per round and a round lasts 1 / publish_rate, so each beacon goes out
        at publish_rate; when the messages got dearer than planned, the round finishes in a
        few extra ticks (the next one is planned with the new cost) rather than in one long
        callback."""
        if self._ticks_left <= 0 and not self._queue:
            self._plan_round()
        self._ticks_left -= 1
        stamp = self._out_stamp()
        frame = self.estimator.config.publish_frame
        key = (self.estimator.version, stamp, frame)
        queue = self._queue
        t0 = time.perf_counter()
        n = 0
        while queue and (n == 0 or time.perf_counter() - t0 < TICK_BUDGET_S):
            beacon = queue.popleft()
            n += 1
            cached = self._periodic.get(beacon)
            if cached is None or cached[0] != key:
                try:
                    ut = self.estimator.estimate(beacon)
                except ValueError:
                    continue  # not related to output_frame (yet)
                cached = (key, odometry_bytes(frame, beacon, stamp, ut), ut)
                self._periodic[beacon] = cached  # unchanged since: republish this one
            self._pub_beacons.publish(cached[1])
            self._beacons_published += 1
            if self._round_markers:
                self._round_estimates.append((beacon, cached[2]))
        if n:
            cost = (time.perf_counter() - t0) / n
            self._beacon_cost_s += 0.2 * (cost - self._beacon_cost_s)
        if self._ticks_left > 0 or queue:
            return
        self._ticks_left = 0  # the round is complete: the next tick plans a new one
        for a, b in self._relations:
            try:
                ut = self.estimator.relation(a, b)
            except ValueError as exc:
                self._log_refusal("relation query", "relation_unavailable", f"{a}:{b}: {exc}")
                continue
            msg = Odometry()
            conv.fill_odometry(msg, a, b, stamp, ut)
            self._pub_relations.publish(msg)
        if self._round_markers:
            self._pub_markers.publish(
                conv.beacon_markers(frame, stamp, self._round_estimates, MarkerArray, Marker)
            )

    def diagnostics_values(self) -> dict[str, str]:
        """The key/values of the /diagnostics status (also used by tests)."""
        now = self._now_s()
        dt = max(now - self._diag_time, 1e-9)
        est = self.estimator
        values: dict[str, str] = {}
        for topic in ("odometry", "observations", "relations_in"):
            rate = (self._arrivals[topic] - self._arrivals_prev[topic]) / dt
            values[f"{topic}_rate_hz"] = f"{rate:.3f}"
            values[f"{topic}_received"] = str(self._arrivals[topic])
        for kind in ("odometry", "observation", "relation"):
            values[f"accepted.{kind}"] = str(est.accepted[kind])
        for reason, n in sorted(est.rejected.items()):
            values[f"rejected.{reason}"] = str(n)
        values["rejected_total"] = str(sum(est.rejected.values()))
        for name, n in sorted(est.warnings.items()):
            values[f"warnings.{name}"] = str(n)
        values["beacons_tracked"] = str(len(est.beacons))
        values["beacons"] = ",".join(est.beacons)
        values["beacons_published"] = str(self._beacons_published)
        age = -1.0 if self._last_accept_wall is None else now - self._last_accept_wall
        values["last_update_age_s"] = f"{age:.3f}"
        values["last_update_stamp"] = "" if est.stamp is None else f"{est.stamp:.9f}"
        return values

    def _publish_diagnostics(self) -> None:
        values = self.diagnostics_values()
        self._arrivals_prev = Counter(self._arrivals)
        self._diag_time = self._now_s()
        total = int(values["rejected_total"])
        new = total - self._rejected_prev
        self._rejected_prev = total
        status = DiagnosticStatus()
        status.name = f"{self.get_name()}: estimator"
        status.hardware_id = self.get_fully_qualified_name()
        if new > 0:
            status.level = DiagnosticStatus.WARN
            status.message = f"{new} input(s) refused since the last report"
        else:
            status.level = DiagnosticStatus.OK
            status.message = f"{values['beacons_tracked']} beacon(s) tracked"
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [status]
        self._pub_diag.publish(arr)

    # -- services --------------------------------------------------------------------------

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        n = len(self.estimator.beacons)
        self.estimator.reset()
        self.get_logger().warning(f"store reset by ~/reset ({n} beacon(s) dropped)")
        response.success = True
        response.message = f"reset: {n} beacon(s) dropped"
        return response

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if not self.map_file:
            response.success = False
            response.message = "map_file is not set"
            return response
        try:
            self.estimator.save(self.map_file)
        except (OSError, ValueError, sqlite3.Error) as exc:
            response.success = False
            response.message = f"save failed: {exc}"
            return response
        response.success = True
        response.message = f"saved {len(self.estimator.beacons)} beacon(s) to {self.map_file}"
        return response

    def save_on_shutdown(self) -> bool:
        """Save the store to map_file (if set); called after the executor has stopped.

        On failure (a read-only or missing folder, a full disk) the map is written to a
        recovery copy (:func:`recovery_path`) and one line on stderr names both; returns
        False then (the executable exits with code 1)."""
        if not self.map_file:
            return True
        try:
            self.estimator.save(self.map_file)
        except (OSError, ValueError, sqlite3.Error) as exc:
            kept = "and no recovery copy could be written"
            for copy in recovery_paths(self.map_file):
                try:
                    self.estimator.save(copy)
                except (OSError, ValueError, sqlite3.Error):
                    continue
                kept = f"the map is kept in {copy}"
                break
            print(f"estimator: could not save {self.map_file} ({exc}); {kept}", file=sys.stderr)
            return False
        print(
            f"estimator: saved {len(self.estimator.beacons)} beacon(s) to {self.map_file}",
            file=sys.stderr,
        )
        return True


def recovery_paths(map_file: str) -> list[str]:
    """Where a map that could not be saved to ``map_file`` is written instead, in order of
    preference: ``$ROS_HOME`` (default ``~/.ros``), then the temporary folder; the name has
    the map file's name, the time and the process id, so it never replaces another file."""
    name = f"{os.path.basename(map_file) or 'map'}.{time.strftime('%Y%m%dT%H%M%S')}"
    name += f".{os.getpid()}.recovered"
    ros_home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return [os.path.join(folder, name) for folder in (ros_home, tempfile.gettempdir())]
