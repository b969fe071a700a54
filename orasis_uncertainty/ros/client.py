"""``RelationClient``: the estimator's relations for other nodes, in the spirit of tf2's Buffer.

The ``estimator`` node publishes every beacon in its ``output_frame`` on ``beacons`` and each
"A:B" pair of its ``relations`` parameter on ``relations`` (nav_msgs/Odometry: the relation
header.frame_id -> child_frame_id with its ROS covariance). A client keeps the latest message
of every pair it has heard, converted to an :class:`UncertainTransform` (right-perturbation
covariance, the core's convention) with its stamp, and

- :meth:`RelationClient.lookup` returns the latest relation (a -> b) at once, or the reverse
  of (b -> a) when only that is published, exactly reversed;
- :meth:`RelationClient.wait_for` waits (up to a timeout) for the first one;
- for a pair the estimator does not publish yet, both add "a:b" to the estimator's
  ``relations`` parameter through its parameter service (``<estimator>/set_parameters``), so
  the estimator publishes it from its next round on.

Errors explain themselves: :class:`~orasis_uncertainty.errors.UnknownFrameError` (a frame the
estimator does not know), :class:`EstimatorNotRunning` (nobody answers on its parameter
service), :class:`RelationNotAvailable` (``lookup``: known, asked for, not received yet),
:class:`TimeoutError` from ``wait_for`` naming what it waited for.

Threads: the client owns a node and a single-threaded executor spun in a daemon thread (like
``tf2_ros.TransformListener(spin_thread=True)``), so its callbacks run whatever the caller's
node does, and ``wait_for`` may be called from any thread but that one.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

from orasis_uncertainty.errors import UnknownFrameError
from orasis_uncertainty.ros import conversions as conv
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "EstimatorNotRunning",
    "RelationClient",
    "RelationNotAvailable",
    "StampedRelation",
]

_instances = itertools.count()

#: A parameter-service request without a reply after this long is sent again.
RESEND_INTERVAL_S = 2.0


class EstimatorNotRunning(RuntimeError):
    """No estimator node answers on its parameter service."""


class RelationNotAvailable(LookupError):
    """Both frames are known to the estimator, but no estimate of the pair arrived yet."""


@dataclass(frozen=True)
class StampedRelation:
    """The relation ``parent`` -> ``child`` (D_parent,child) and the stamp it refers to."""

    parent: str
    child: str
    transform: UncertainTransform
    stamp: float  # seconds, the estimator's newest input when it published this


class RelationClient:
    """Latest relations of an ``estimator`` node, asked for on demand (see the module doc).

    ``estimator`` is the node's fully qualified name (default ``/estimator``); its topics are
    resolved in its namespace (``/ns/estimator`` -> ``/ns/beacons``, ``/ns/relations``).
    ``context`` is the rclpy context to join (default: the global one, which must be
    initialized); ``service_timeout`` bounds each parameter-service call.
    """

    def __init__(
        self,
        estimator: str = "/estimator",
        *,
        context: Any = None,
        service_timeout: float = 5.0,
    ) -> None:
        import rclpy
        from nav_msgs.msg import Odometry
        from rcl_interfaces.srv import GetParameters, SetParameters
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        if not estimator.startswith("/"):
            estimator = "/" + estimator
        self.estimator = estimator
        namespace = estimator.rsplit("/", 1)[0]
        self._service_timeout = float(service_timeout)
        self._lock = threading.Condition()
        self._latest: dict[tuple[str, str], StampedRelation] = {}
        self._frames: set[str] = set()
        self._requested: set[tuple[str, str]] = set()
        self._settings: dict[str, Any] | None = None
        self._node = rclpy.create_node(
            f"orasis_relation_client_{os.getpid()}_{next(_instances)}", context=context
        )
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=100,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
        for topic in ("beacons", "relations"):
            self._node.create_subscription(Odometry, f"{namespace}/{topic}", self._on_message, qos)
        self._get = self._node.create_client(GetParameters, f"{estimator}/get_parameters")
        self._set = self._node.create_client(SetParameters, f"{estimator}/set_parameters")
        self._executor = SingleThreadedExecutor(context=self._node.context)
        self._executor.add_node(self._node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="relation-client", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ plumbing
    def _spin(self) -> None:
        while not self._stop.is_set() and self._node.context.ok():
            try:
                self._executor.spin_once(timeout_sec=0.05)
            except Exception:  # the context was shut down under us: stop quietly
                if not self._node.context.ok():
                    return
                raise

    def _on_message(self, msg: Any) -> None:
        dim = (self._settings or {}).get("dim", 2)
        try:
            rel = conv.odometry_to_relation(msg, int(dim))
        except conv.InvalidMessage:
            return
        stamped = StampedRelation(rel.parent, rel.child, rel.transform, rel.stamp)
        with self._lock:
            old = self._latest.get((rel.parent, rel.child))
            if old is None or stamped.stamp >= old.stamp:
                self._latest[(rel.parent, rel.child)] = stamped
            self._frames.update((rel.parent, rel.child))
            self._lock.notify_all()

    def _call(self, client: Any, request: Any, timeout: float) -> Any:
        """One service call within ``timeout``; the request is re-sent every
        RESEND_INTERVAL_S without a reply (DDS may drop the first reply of a new client)."""
        deadline = time.monotonic() + timeout
        if not client.wait_for_service(timeout_sec=max(0.0, timeout)):
            raise EstimatorNotRunning(
                f"no estimator answers on {client.srv_name} within {timeout:g} s: is the "
                f"'{self.estimator}' node running in ROS_DOMAIN_ID "
                f"{os.environ.get('ROS_DOMAIN_ID', '0')}?"
            )
        while True:
            done = threading.Event()
            future = client.call_async(request)
            future.add_done_callback(lambda _f, event=done: event.set())
            left = deadline - time.monotonic()
            if done.wait(max(0.0, min(RESEND_INTERVAL_S, left))):
                return future.result()
            client.remove_pending_request(future)
            if time.monotonic() >= deadline:
                raise EstimatorNotRunning(
                    f"{client.srv_name} did not answer within {timeout:g} s (is "
                    f"'{self.estimator}' busy or gone?)"
                )

    def _parameters(self, names: list[str], timeout: float) -> dict[str, Any]:
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        request = GetParameters.Request()
        request.names = names
        reply = self._call(self._get, request, timeout)
        return {n: parameter_value_to_python(v) for n, v in zip(names, reply.values, strict=True)}

    def _estimator_settings(self, timeout: float) -> dict[str, Any]:
        """The estimator's frames and dimension (asked once)."""
        if self._settings is None:
            self._settings = self._parameters(
                ["dim", "base_frame", "odom_frame", "output_frame"], timeout
            )
        return self._settings

    def _known_frames(self, timeout: float) -> set[str]:
        s = self._estimator_settings(timeout)
        with self._lock:
            frames = set(self._frames)
        frames.update(str(s[k]) for k in ("base_frame", "odom_frame", "output_frame") if s[k])
        return frames

    def _request(self, a: str, b: str, timeout: float) -> None:
        """Add "a:b" to the estimator's ``relations`` parameter (once per pair)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        if (a, b) in self._requested:
            return
        current = self._parameters(["relations"], timeout)["relations"] or []
        pairs = [str(p) for p in current]
        if f"{a}:{b}" not in pairs:
            request = SetParameters.Request()
            value = Parameter("relations", Parameter.Type.STRING_ARRAY, [*pairs, f"{a}:{b}"])
            request.parameters = [value.to_parameter_msg()]
            result = self._call(self._set, request, timeout).results[0]
            if not result.successful:
                raise RuntimeError(f"{self.estimator} refused to publish {a}:{b}: {result.reason}")
        self._requested.add((a, b))

    def _cached(self, a: str, b: str) -> StampedRelation | None:
        with self._lock:
            direct = self._latest.get((a, b))
            reverse = self._latest.get((b, a))
        if direct is not None and (reverse is None or direct.stamp >= reverse.stamp):
            return direct
        if reverse is not None:
            return StampedRelation(a, b, reverse.transform.inverse(), reverse.stamp)
        return None

    # ------------------------------------------------------------------ API
    def frames(self) -> list[str]:
        """Frames heard of so far (in the estimator's messages), sorted."""
        with self._lock:
            return sorted(self._frames)

    def lookup(self, a: str, b: str) -> StampedRelation:
        """The latest relation a -> b (D_ab) with its stamp, at once.

        Raises UnknownFrameError for a frame the estimator does not know,
        EstimatorNotRunning when its parameter service does not answer, and
        RelationNotAvailable when the pair is known but was not received yet (it is then asked
        for: a later lookup, or :meth:`wait_for`, gets it)."""
        found = self._cached(a, b)
        if found is not None:
            return found
        known = self._known_frames(self._service_timeout)
        for frame in (a, b):
            if frame not in known:
                raise UnknownFrameError(
                    f"frame '{frame}' is not known to {self.estimator} (frames so far: "
                    f"{', '.join(sorted(known))}); a beacon becomes known with its first "
                    "observation"
                )
        self._request(a, b, self._service_timeout)
        raise RelationNotAvailable(
            f"no estimate of {a} -> {b} received yet; {self.estimator} was asked to publish it "
            "(its relations parameter): use wait_for"
        )

    def wait_for(self, a: str, b: str, timeout: float = 5.0) -> StampedRelation:
        """The first relation a -> b received within ``timeout`` seconds (the latest one if it
        is there already); asks the estimator for the pair when it does not publish it.

        Frames the estimator does not know yet may appear while it waits (a beacon seen for the
        first time). Raises EstimatorNotRunning when the estimator does not answer and
        TimeoutError naming the pair, the wait and the frames known when nothing came."""
        deadline = time.monotonic() + float(timeout)
        found = self._cached(a, b)
        if found is not None:
            return found
        # the service calls get their own timeout: a short wait must not turn a slow reply
        # into "estimator not running"
        self._estimator_settings(self._service_timeout)
        self._request(a, b, self._service_timeout)
        with self._lock:
            while True:
                found = self._cached(a, b)
                if found is not None:
                    return found
                left = deadline - time.monotonic()
                if left <= 0.0:
                    break
                self._lock.wait(min(left, 0.1))
        known = ", ".join(sorted(self._known_frames(self._service_timeout)))
        raise TimeoutError(
            f"no relation {a} -> {b} from {self.estimator} within {timeout:g} s (it was asked "
            f"to publish it; frames known: {known})"
        )

    def close(self) -> None:
        """Stop the spinning thread and destroy the client's node (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._executor.shutdown()
        self._node.destroy_node()

    def __enter__(self) -> RelationClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
