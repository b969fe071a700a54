"""Helpers for the estimator node's integration tests (test/test_node_*.py).

:class:`EstimatorClient` wraps a running ``estimator`` subprocess and the test's own rclpy
node: publishers for its inputs, collectors for its outputs, and waits (with deadlines) on
its /diagnostics key/values. Messages are built with orasis_uncertainty.ros.conversions.
"""

from __future__ import annotations

import itertools
import math
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.ros import conversions as cv
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform
from ros_harness import (
    DEFAULT_PARAMS_FILE,
    NodeProcess,
    ProcessFactory,
    RosTestContext,
    allocate_domain_id,
    wait_until,
)


def cov36_2d(C3: np.ndarray) -> np.ndarray:
    """A (3, 3) (x, y, yaw) parent-frame covariance as the ROS 36-vector."""
    out = np.zeros(36)
    out[cv.FLAT_2D] = np.asarray(C3, dtype=float).ravel()
    return out


def odometry_msg(parent: str, child: str, stamp: float, mean, cov36) -> Any:
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.frame_id = parent
    msg.child_frame_id = child
    cv.seconds_to_stamp(stamp, msg.header.stamp)
    cv.fill_pose(mean, msg.pose.pose)
    msg.pose.covariance = np.asarray(cov36, dtype=float)
    return msg


def relation_msg(parent: str, child: str, stamp: float, ut: UncertainTransform) -> Any:
    from nav_msgs.msg import Odometry

    msg = Odometry()
    cv.fill_odometry(msg, parent, child, stamp, ut)
    return msg


def pose_stamped_msg(frame: str, stamp: float, mean, cov36) -> Any:
    from geometry_msgs.msg import PoseWithCovarianceStamped

    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame
    cv.seconds_to_stamp(stamp, msg.header.stamp)
    cv.fill_pose(mean, msg.pose.pose)
    msg.pose.covariance = np.asarray(cov36, dtype=float)
    return msg


def msg_pose2(msg) -> SE2:
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    return SE2(p.x, p.y, 2.0 * math.atan2(o.z, o.w))


def msg_cov2(msg) -> np.ndarray:
    return np.asarray(msg.pose.covariance)[cv.FLAT_2D].reshape(3, 3)


def reliable(depth: int = 1000):
    """Reliable, volatile, keep last ``depth`` (the node's output QoS)."""
    from orasis_uncertainty.ros.estimator_outputs import reliable_qos

    return reliable_qos(depth)


class EstimatorClient:
    """The test side of one running estimator: inputs, outputs, diagnostics."""

    def __init__(self, ros: RosTestContext, proc: NodeProcess, timeout: float = 20.0) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry

        self.ros = ros
        self.proc = proc
        self.pub_odometry = ros.publisher(PoseWithCovarianceStamped, "odometry", reliable(100))
        self.pub_obs = ros.publisher(Odometry, "observations", reliable(100))
        self.pub_rel = ros.publisher(Odometry, "relations_in", reliable(100))
        self.beacons = ros.collector(Odometry, "beacons", reliable(), with_info=True)
        self.relations = ros.collector(Odometry, "relations", reliable())
        self.diag = ros.collector(DiagnosticArray, "/diagnostics", reliable(100))
        for pub in (self.pub_odometry, self.pub_obs, self.pub_rel):
            ros.wait_for_subscribers(pub, 1, timeout)
        self.diag.wait_for_count(1, timeout)
        # The publisher may see the subscription before the (best-effort) subscription has
        # matched the publisher; until then messages are lost. Prime every input topic with a
        # message the node refuses (stamp zero: reason "zero_stamp") until it is counted.
        for pub, key, msg in (
            (
                self.pub_odometry,
                "odometry_received",
                pose_stamped_msg("odom", 0.0, SE2(0, 0, 0), np.zeros(36)),
            ),
            (
                self.pub_obs,
                "observations_received",
                odometry_msg("base_link", "x", 0.0, SE2(0, 0, 0), np.zeros(36)),
            ),
            (
                self.pub_rel,
                "relations_in_received",
                odometry_msg("a", "b", 0.0, SE2(0, 0, 0), np.zeros(36)),
            ),
        ):
            ros.publish_until(pub, msg, lambda key=key: self.count(key) > 0, timeout, 0.05, key)

    # -- diagnostics -------------------------------------------------------------------------
    def values(self) -> dict[str, str]:
        """Key/values of the newest /diagnostics status of the estimator ({} if none)."""
        msgs = self.diag.messages
        for arr in reversed(msgs):
            for st in arr.status:
                if st.name.endswith(": estimator"):
                    return {kv.key: kv.value for kv in st.values}
        return {}

    def count(self, key: str) -> int:
        return int(self.values().get(key, "0") or 0)

    def wait_values(
        self, pred: Callable[[dict[str, str]], bool], timeout: float = 10.0, what: str = ""
    ) -> dict[str, str]:
        try:
            return wait_until(
                lambda: (v := self.values()) and pred(v) and v,
                timeout,
                what or "a diagnostics status satisfying the condition",
            )
        except TimeoutError as exc:
            raise TimeoutError(f"{exc}; last diagnostics: {self.values()}") from None

    def observe(self, beacon: str, pose: SE2, stamp: float, cov3: np.ndarray) -> None:
        """Publish the observation base_link -> ``beacon`` (2D covariance ``cov3``) and wait
        until the node counts it accepted."""
        n = self.count("accepted.observation")
        self.pub_obs.publish(odometry_msg("base_link", beacon, stamp, pose, cov36_2d(cov3)))
        self.wait_count("accepted.observation", n + 1)

    def wait_count(self, key: str, at_least: int, timeout: float = 10.0) -> dict[str, str]:
        return self.wait_values(
            lambda v: int(v.get(key, "0") or 0) >= at_least,
            timeout,
            f"diagnostics {key} >= {at_least} (now {self.count(key)})",
        )

    # -- outputs -----------------------------------------------------------------------------
    def beacon_after(self, name: str, index: int, timeout: float = 10.0):
        """The first `beacons` message for ``name`` received after message number ``index``."""

        def find():
            msgs = self.beacons.messages
            for m in msgs[index:]:
                if m.child_frame_id == name:
                    return (m,)
            return None

        return wait_until(find, timeout, f"a beacons message for {name!r}")[0]

    def next_beacon(self, name: str, timeout: float = 10.0):
        """The next `beacons` message for ``name`` (received from now on)."""
        return self.beacon_after(name, len(self.beacons), timeout)

    def fresh_beacon(self, name: str, timeout: float = 10.0):
        """A `beacons` message for ``name`` published after everything the node has reported
        in /diagnostics so far.

        The newest status counts the messages the node had sent on `beacons`
        (``beacons_published``, N); the message returned is one whose publication sequence
        number (the node's writer numbers its messages 1, 2, ...) is above N: sent after that
        status, however far behind the test's own executor runs and whatever was lost on the
        way (a bound on how late an older message can arrive, such as "the first one from now
        on may still be in flight", does not hold on a loaded machine). Each poll reads only
        the messages received since the previous one.
        """
        values = self.values()
        if "beacons_published" not in values:
            raise AssertionError(f"no beacons_published in the diagnostics: {values}")
        sent = int(values["beacons_published"])
        scanned = [0]

        def find():
            new = self.beacons.numbered_from(scanned[0])
            scanned[0] += len(new)
            for m, number in new:
                if number is None:
                    raise AssertionError("the middleware gives no publication sequence number")
                if number > sent and m.child_frame_id == name:
                    return (m,)
            return None

        what = f"a beacons message for {name!r} published after the first {sent}"
        return wait_until(find, timeout, what)[0]

    def log_lines(self, needle: str) -> list[str]:
        return [ln for ln in self.proc.stderr.splitlines() if needle in ln]


class StampClock:
    """Increasing stamps for the cases of one module: ``start + step k`` for k = 1, 2, ...
    (well behind the wall clock, so no stamp is ahead of the node's clock)."""

    def __init__(self, start: float = 1000.0, step: float = 0.01) -> None:
        self._ticks = itertools.count(1)
        self.start = start
        self.step = step

    def __call__(self) -> float:
        return self.start + self.step * next(self._ticks)


def shared_estimator(
    tmp_path_factory, name: str, params: dict, clock: Callable[[], float]
) -> Iterator[EstimatorClient]:
    """The body of a module-scoped fixture: one ``estimator`` process in a domain of its own,
    anchored by one odometry message (no motion afterwards), checked at the end to have run
    to a clean SIGINT exit without a traceback."""
    lease = allocate_domain_id()
    ros = RosTestContext(lease)
    factory = ProcessFactory(lease.domain_id, Path(tmp_path_factory.mktemp(name)))
    try:
        proc = factory("estimator", params=params, params_file=DEFAULT_PARAMS_FILE)
        client = EstimatorClient(ros, proc)
        client.pub_odometry.publish(
            pose_stamped_msg("odom", clock(), SE2(0.0, 0.0, 0.0), cov36_2d(np.eye(3) * 1e-6))
        )
        client.wait_count("accepted.odometry", 1)
        yield client
        assert proc.running(), proc.output
        assert proc.stop(signal.SIGINT) == 0, proc.output
        assert "Traceback" not in proc.output, proc.output
    finally:
        factory.close()
        ros.close()


def beacon_state(node: EstimatorClient, beacon: str) -> tuple:
    """The current periodic estimate of ``beacon`` (pose, covariance) and the beacon list."""
    msg = node.fresh_beacon(beacon)
    return (
        tuple(msg_pose2(msg).to_array()),
        tuple(msg_cov2(msg).ravel()),
        node.values()["beacons"],
    )


def establish_with(node: EstimatorClient, observation) -> tuple:
    """Publish one good ``observation`` of a beacon, wait until it is accepted and return the
    beacon's :func:`beacon_state`."""
    n = node.count("accepted.observation")
    node.pub_obs.publish(observation)
    node.wait_count("accepted.observation", n + 1)
    return beacon_state(node, observation.child_frame_id)
