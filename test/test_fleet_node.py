"""The fleet node (``ros.fleet_node``), launchless, in one ROS domain: nodes of a simulated
fleet reach the offline map of the same measurements; a node started after the others have
sent everything catches up from the transient-local history; duplicated batches and other
robots' batches interleaved in another order give the same map; garbage on the fleet topic is
refused and counted in /diagnostics, the map unchanged.

Inputs are published one message at a time, each waited for (the node's own counters) with a
deadline: no test depends on throughput.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import struct

import numpy as np
import pytest
from node_helpers import cov36_2d, odometry_msg, pose_stamped_msg

from orasis_uncertainty.estimation.fleet import (
    FleetEstimator,
    LandmarkReading,
    Measurement,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.estimation.fleet_wire import canonical, encode_batch
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.ros import conversions as cv
from orasis_uncertainty.simulation.fleet_scene import FleetSceneConfig, simulate_fleet
from ros_harness import wait_until

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROBOTS = (1, 2, 3)
SOLVE_PERIOD = 4.0
TIMEOUT = 60.0
HANDSHAKE = "handshake"  # the frame of the messages that go first (refused: unknown_frame)


@functools.cache
def _scene():
    return simulate_fleet(FleetSceneConfig(duration=16.0))


def _as_received(m: Measurement) -> Measurement:
    """``m`` as a node reads it from its input message (stamp and yaw round-tripped through
    builtin_interfaces/Time and a quaternion)."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Pose

    t = Time()
    cv.seconds_to_stamp(float(m.stamp), t)
    stamp = cv.stamp_to_seconds(t)
    if isinstance(m, Odometry):
        pose = Pose()
        cv.fill_pose(SE2(*m.pose), pose)
        p = cv.parse_pose(pose, 2)
        return dataclasses.replace(m, stamp=stamp, pose=np.array([p.x, p.y, p.theta]))
    return dataclasses.replace(m, stamp=stamp)


def _own_stream(robot: int) -> list[Measurement]:
    """Robot ``robot``'s inputs in the order the test publishes them (stamp, kind), numbered
    as its node numbers them, in the wire's form."""
    mine = [m for m in _scene().measurements if m.robot == robot]
    order = {Odometry: 0, LandmarkReading: 1, RobotReading: 2}
    mine.sort(key=lambda m: (m.stamp, order[type(m)]))
    return [canonical(dataclasses.replace(_as_received(m), seq=k)) for k, m in enumerate(mine)]


def _config():
    return _scene().fleet_config(ROBOTS, solve_period=SOLVE_PERIOD, keep_solved_map=True)


def _offline_solves(streams: dict[int, list[Measurement]]) -> dict[float, tuple]:
    """The map at every periodic solve of one FleetEstimator fed the streams robot after
    robot (any interleaving gives the same)."""
    est = FleetEstimator(_config())
    out: dict[float, tuple] = {}
    for r in ROBOTS:
        for m in streams[r]:
            est.add(m)
            if est.solved_map is not None and est.solved_map[0] not in out:
                out[est.solved_map[0]] = est.solved_map[1:]
    return out


def _node(ros, robot: int, spin: bool = True, **params):
    """A fleet node of ``robot`` (spun by the test's executor unless not ``spin``)."""
    from rclpy.parameter import Parameter

    from orasis_uncertainty.ros.fleet_node import FleetNode

    scene = _scene()
    values = {
        "robot": robot,
        "robots": list(ROBOTS),
        "start_poses": [float(v) for r in ROBOTS for v in scene.start_poses[r]],
        "start_variances": [float(v) ** 2 for v in scene.config.start_sigma],
        "solve_period": SOLVE_PERIOD,
        "batch_period": 0.05,
        "diagnostics_period": 0.2,
        "log_throttle_period": 60.0,
        # every robot waited for always (the maps of every solve are compared with the
        # offline run's); own measurements numbered soon (no earlier ids of the robot exist)
        "silent_after": 0.0,
        "join_wait": 0.2,
        **params,
    }
    overrides = [Parameter(k, value=v) for k, v in values.items()]
    node = FleetNode(context=ros.context, namespace=f"/robot{robot}", parameter_overrides=overrides)
    return ros.add_node(node) if spin else node


def _feed(ros, node, stream: list[Measurement]) -> None:
    """Publish a robot's inputs to its node one at a time, each waited for."""
    _feed_together(ros, {node.robot: (node, stream)})


def _feed_together(ros, feeds: dict[int, tuple]) -> None:
    """Publish the inputs of several robots to their nodes ({robot: (node, stream)}) one at a
    time in stamp order (the robots' streams interleaved as in the field), each waited for."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry as OdometryMsg

    # one pair of publishers per robot for the whole test, never destroyed while the
    # executor spins (a publisher destroyed then can break the executor's wait set)
    cache = ros.__dict__.setdefault("fleet_input_publishers", {})
    pubs = {}
    for r, (node, _stream) in feeds.items():
        ns = f"/robot{r}"
        if r not in cache:
            cache[r] = (
                ros.publisher(PoseWithCovarianceStamped, f"{ns}/odometry", 10),
                ros.publisher(OdometryMsg, f"{ns}/observations", 10),
            )
        pubs[r] = pub_odo, pub_obs = cache[r]
        # handshake: a best-effort sample sent before the node's reader has matched the
        # writer is lost, so messages of another frame (refused, unknown_frame) go first on
        # every new publisher until one arrives
        for pub, key, make in (
            (pub_odo, "odometry_in", pose_stamped_msg),
            (pub_obs, "observations_in", lambda *a: odometry_msg(HANDSHAKE, "x", *a[1:])),
        ):
            msg = make(HANDSHAKE, 1.0, SE2(0.0, 0.0, 0.0), cov36_2d(np.eye(3)))
            seen = node.traffic[key]
            ros.publish_until(
                pub, msg, lambda key=key, seen=seen, n=node: n.traffic[key] > seen, TIMEOUT
            )

    def taken(node) -> int:  # the stream's messages received (not the handshake's)
        t = node.traffic
        return t["odometry_in"] + t["observations_in"] - node.refused["unknown_frame"]

    merged = sorted(
        ((m.stamp, r, k) for r, (_n, stream) in feeds.items() for k, m in enumerate(stream)),
    )
    for _stamp, r, k in merged:
        node, stream = feeds[r]
        m = stream[k]
        pub_odo, pub_obs = pubs[r]
        before = taken(node)
        if isinstance(m, Odometry):
            pub_odo.publish(pose_stamped_msg("odom", m.stamp, SE2(*m.pose), cov36_2d(m.cov)))
        else:
            child = m.landmark if isinstance(m, LandmarkReading) else f"robot{m.observed}"
            cov = np.eye(3) * cv.NOT_MEASURED_VARIANCE
            cov[:2, :2] = m.cov
            msg = odometry_msg("base_link", child, m.stamp, SE2(*m.point, 0.0), cov36_2d(cov))
            pub_obs.publish(msg)
        wait_until(
            lambda before=before, node=node: taken(node) > before,
            TIMEOUT,
            f"/robot{r} taking {m}",
        )


class _Beacons:
    """Every node's published beacons, by solve stamp."""

    def __init__(self, ros) -> None:
        from nav_msgs.msg import Odometry as OdometryMsg

        from orasis_uncertainty.ros.estimator_outputs import reliable_qos

        self.collectors = {
            r: ros.collector(OdometryMsg, f"/robot{r}/beacons", reliable_qos(1000)) for r in ROBOTS
        }

    def maps(self, robot: int) -> dict[float, dict[str, tuple[np.ndarray, np.ndarray]]]:
        out: dict[float, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
        for msg in self.collectors[robot].messages:
            t = cv.stamp_to_seconds(msg.header.stamp)
            p = msg.pose.pose.position
            cov = np.asarray(msg.pose.covariance)[cv.FLAT_2D].reshape(3, 3)[:2, :2]
            out.setdefault(t, {})[msg.child_frame_id] = (np.array([p.x, p.y]), cov)
        return out

    def wait_for(self, robot: int, stamps, landmarks: dict[float, int]) -> None:
        def done():
            maps = self.maps(robot)
            return all(len(maps.get(_stamp(t), {})) == landmarks[t] for t in stamps)

        wait_until(done, TIMEOUT, f"robot {robot}'s beacons of the solves {sorted(stamps)}")


def _stamp(t: float) -> float:
    """A stamp as it reads back from a message."""
    from builtin_interfaces.msg import Time

    m = Time()
    cv.seconds_to_stamp(t, m)
    return cv.stamp_to_seconds(m)


def _check_maps(beacons: _Beacons, offline: dict[float, tuple], stamps) -> None:
    for r in ROBOTS:
        got = beacons.maps(r)
        assert set(got) <= {_stamp(t) for t in offline}, "a solve the offline run did not make"
        for t in stamps:
            names, means, cov = offline[t]
            node_map = got[_stamp(t)]
            assert set(node_map) == set(names)
            for k, name in enumerate(names):
                mean, c = node_map[name]
                np.testing.assert_allclose(mean, means[k], rtol=0, atol=1e-9)
                block = cov[k]
                np.testing.assert_allclose(c, block, rtol=1e-9, atol=1e-15)


def _reachable(offline: dict[float, tuple], streams) -> list[float]:
    """The offline solves every node makes too: before the inputs every node still holds
    (the last reorder_delay of each robot's stream, and what the watermark waits for)."""
    end = min(s[-1].stamp for s in streams.values()) - 1.0
    return [t for t in offline if t < end]


def test_fleet_nodes_reach_the_offline_map_and_a_late_joiner_catches_up(ros):
    streams = {r: _own_stream(r) for r in ROBOTS}
    offline = _offline_solves(streams)
    stamps = _reachable(offline, streams)
    assert len(stamps) >= 2
    beacons = _Beacons(ros)
    nodes = {r: _node(ros, r) for r in (1, 2)}
    for r in (1, 2):
        _feed(ros, nodes[r], streams[r])
    # everything of robots 1 and 2 is sent before robot 3's node exists; nothing is applied
    # yet (the watermark waits for robot 3's odometry)
    wait_until(lambda: all(not n._unsent for n in nodes.values()), TIMEOUT, "batches sent")
    assert all(n.fleet.solves == 0 for n in nodes.values())
    nodes[3] = _node(ros, 3)
    _feed(ros, nodes[3], streams[3])
    counts = {t: len(offline[t][0]) for t in stamps}
    for r in ROBOTS:
        beacons.wait_for(r, stamps, counts)
    _check_maps(beacons, offline, stamps)
    assert all(set(n.refused) <= {"unknown_frame"} for n in nodes.values())


def _probe_publisher(ros):
    from std_msgs.msg import UInt8MultiArray

    from orasis_uncertainty.ros.fleet_node import fleet_qos

    return ros.publisher(UInt8MultiArray, "/fleet/measurements", fleet_qos(2000))


def _batch_msg(data: bytes):
    from std_msgs.msg import UInt8MultiArray

    msg = UInt8MultiArray()
    msg.data = data
    return msg


@pytest.mark.parametrize("estimator_process", [True, False], ids=["process", "thread"])
def test_duplicated_and_reinterleaved_batches_give_the_same_map(ros, estimator_process):
    """Robots 2 and 3 are played from the test, every batch sent twice and the whole stream
    once more in other batch boundaries, all of these batches in a random order (seed 5:
    robots interleaved, each robot's batches out of its order): robot 1's node has the
    offline map at every solve and counts the duplicates; with its estimator in a child
    process and on a worker thread."""
    streams = {r: _own_stream(r) for r in ROBOTS}
    offline = _offline_solves(streams)
    stamps = _reachable(offline, streams)
    beacons = _Beacons(ros)
    node = _node(ros, 1, estimator_process=estimator_process)
    pub = _probe_publisher(ros)
    rng = np.random.default_rng(5)
    queues = {}
    for r in (2, 3):
        size = int(rng.integers(5, 40))
        chunks = [streams[r][i : i + size] for i in range(0, len(streams[r]), size)]
        again = [streams[r][i : i + 7] for i in range(0, len(streams[r]), 7)]
        queues[r] = [c for c in chunks for _ in range(2)] + again
    order = [encode_batch(r, chunk) for r, q in queues.items() for chunk in q]
    order = [order[k] for k in rng.permutation(len(order))]  # each robot's out of its order too
    wait_until(lambda: pub.get_subscription_count() > 0, TIMEOUT, "robot 1's fleet subscription")
    for data in order:
        pub.publish(_batch_msg(data))
    _feed(ros, node, streams[1])
    beacons.wait_for(1, stamps, {t: len(offline[t][0]) for t in stamps})
    got = beacons.maps(1)
    for t in stamps:
        names, means, _cov = offline[t]
        for k, name in enumerate(names):
            np.testing.assert_allclose(got[_stamp(t)][name][0], means[k], rtol=0, atol=1e-9)
    n23 = len(streams[2]) + len(streams[3])
    wait_until(lambda: node.fleet.duplicates == 2 * n23, TIMEOUT, "every duplicate counted")
    assert set(node.refused) <= {"unknown_frame"}  # only the handshake


def _garbage_batches() -> list[tuple[str, bytes]]:
    """(the refusal reason expected, the bytes) robot 2 sends."""
    s2 = _own_stream(2)
    odo = next(m for m in s2 if isinstance(m, Odometry))
    lm = next(m for m in s2 if isinstance(m, LandmarkReading))
    good = encode_batch(2, [odo, lm])
    nan = bytearray(good)
    struct.pack_into("<d", nan, 8 + 5, math.nan)
    return [
        ("refused_wire_bad_magic", b"XX" + good[2:]),
        ("refused_wire_bad_version", good[:2] + b"\x09" + good[3:]),
        ("refused_wire_truncated", good[:-3]),
        ("refused_wire_non_finite", bytes(nan)),
        ("refused_wire_unknown_kind", good[:8] + b"\x05" + good[9:]),
        # decodes, but the estimator refuses it: another landmark under robot 2's id of odo
        # (an id reused), a reading of an unknown robot
        ("refused_bad_measurement", encode_batch(2, [dataclasses.replace(lm, seq=odo.seq)])),
        (
            "refused_bad_measurement",
            encode_batch(2, [RobotReading(2, 10**6, lm.stamp, 9, lm.point, lm.cov)]),
        ),
    ]


def test_garbage_from_one_robot_is_refused_counted_and_leaves_the_map(ros):
    from diagnostic_msgs.msg import DiagnosticArray

    streams = {r: _own_stream(r) for r in ROBOTS}
    offline = _offline_solves(streams)
    stamps = _reachable(offline, streams)
    beacons = _Beacons(ros)
    diagnostics = ros.collector(DiagnosticArray, "/diagnostics", 50)
    nodes = {r: _node(ros, r) for r in (1, 3)}
    pub = _probe_publisher(ros)
    wait_until(lambda: pub.get_subscription_count() >= 2, TIMEOUT, "the fleet subscriptions")
    pub.publish(_batch_msg(encode_batch(2, streams[2])))  # robot 2's real stream, then garbage
    expected: dict[str, int] = {}
    for key, data in _garbage_batches():
        pub.publish(_batch_msg(data))
        expected[key] = expected.get(key, 0) + 1
    for r in (1, 3):
        _feed(ros, nodes[r], streams[r])

    def counted(robot: int) -> bool:
        for msg in reversed(diagnostics.messages):
            for status in msg.status:
                if status.hardware_id == f"robot{robot}":
                    values = {kv.key: kv.value for kv in status.values}
                    return all(values.get(k) == str(n) for k, n in expected.items())
        return False

    for r in (1, 3):
        wait_until(lambda r=r: counted(r), TIMEOUT, f"robot {r}'s refusals in /diagnostics")
    counts = {t: len(offline[t][0]) for t in stamps}
    for r in (1, 3):
        beacons.wait_for(r, stamps, counts)
    got = {r: beacons.maps(r) for r in (1, 3)}
    for t in stamps:
        names, means, _cov = offline[t]
        for r in (1, 3):
            for k, name in enumerate(names):
                np.testing.assert_allclose(got[r][_stamp(t)][name][0], means[k], atol=1e-9)
