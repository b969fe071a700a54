"""The installed ``estimator`` under bad input: each case is a test.

For every case the node keeps running, logs one throttled line naming the reason, counts it
in /diagnostics (``rejected.<reason>``) and the store is unchanged: the periodic `beacons`
message of an existing beacon is identical before and after, and no beacon is added.

One estimator process is shared by the cases of this module (a module-scoped fixture in a
domain of its own); each case uses beacons of its own and stamps from one increasing clock.
The time jump (a reset by design) gets a process of its own.
"""

from __future__ import annotations

import itertools
import math
import signal
import threading
from collections.abc import Iterator

import numpy as np
import pytest
from node_helpers import (
    EstimatorClient,
    StampClock,
    beacon_state,
    cov36_2d,
    establish_with,
    msg_cov2,
    odometry_msg,
    pose_stamped_msg,
    shared_estimator,
)

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.ros import conversions as cv

pytestmark = pytest.mark.ros

C_OBS = np.diag([0.04, 0.03, 0.01])
THROTTLE_S = 60.0  # one line per reason for the whole module
PARAMS = {
    "publish_rate": 20.0,
    "diagnostics_period": 0.1,
    "log_throttle_period": THROTTLE_S,
    "max_observation_rate": 20.0,
    "rate_burst": 0.5,
    "time_jump_threshold": 5.0,
    "gate_probability": 0.997,
    "default_observation_covariance": [0.25, 0.16, 0.5, 0.5, 0.5, 0.09],
}
clock = StampClock()  # increasing stamps shared by the module's cases (10 ms apart)


@pytest.fixture(scope="module")
def node(tmp_path_factory) -> Iterator[EstimatorClient]:
    yield from shared_estimator(tmp_path_factory, "robust", PARAMS, clock)


def good(beacon: str, x: float = 2.0, y: float = 1.0, stamp: float | None = None):
    return odometry_msg(
        "base_link", beacon, clock() if stamp is None else stamp, SE2(x, y, 0.1), cov36_2d(C_OBS)
    )


def obs(beacon: str, cov36=None, parent: str = "base_link"):
    cov36 = cov36_2d(C_OBS) if cov36 is None else cov36
    return odometry_msg(parent, beacon, clock(), SE2(2.0, 1.0, 0.1), cov36)


def establish(node: EstimatorClient, beacon: str) -> tuple:
    """Add ``beacon`` with one good observation; return its periodic estimate (pose, cov)."""
    return establish_with(node, good(beacon))


state = beacon_state  # the current periodic estimate of a beacon and the beacon list


def refused(node: EstimatorClient, reason: str, msgs: list[tuple[object, object]]) -> None:
    """Publish (publisher, message) pairs; wait until all are counted under ``reason``."""
    key = f"rejected.{reason}"
    before = node.count(key)
    for pub, msg in msgs:
        pub.publish(msg)
    node.wait_count(key, before + len(msgs))


def one_line(node: EstimatorClient, reason: str) -> None:
    lines = node.log_lines(f": {reason}: ")
    assert len(lines) == 1, f"expected one throttled line for {reason}, got:\n" + "\n".join(lines)
    assert "refused" in lines[0]


def test_nan_or_inf_in_pose_or_covariance_is_refused(node):
    before = establish(node, "nan_B")
    msgs = []
    m = good("nan_B")
    m.pose.pose.position.x = math.nan
    msgs.append((node.pub_obs, m))
    m = good("nan_B")
    m.pose.pose.orientation.z = math.inf
    msgs.append((node.pub_obs, m))
    cov = cov36_2d(C_OBS)
    cov[0] = math.inf
    msgs.append((node.pub_obs, odometry_msg("base_link", "nan_B", clock(), SE2(2, 1, 0), cov)))
    cov = cov36_2d(C_OBS)
    cov[35] = math.nan
    msgs.append((node.pub_obs, odometry_msg("base_link", "nan_C", clock(), SE2(2, 1, 0), cov)))
    m = pose_stamped_msg("odom", clock(), SE2(0, 0, 0), cov36_2d(C_OBS))
    m.pose.pose.position.y = math.nan
    msgs.append((node.pub_odometry, m))
    refused(node, "non_finite", msgs)
    assert state(node, "nan_B") == before
    one_line(node, "non_finite")


def test_non_symmetric_or_non_psd_covariance_is_refused(node):
    before = establish(node, "cov_B")
    asym = C_OBS.copy()
    asym[0, 1] = 0.01
    not_psd = np.array([[0.04, 0.1, 0.0], [0.1, 0.04, 0.0], [0.0, 0.0, 0.01]])
    msgs = [
        (node.pub_obs, odometry_msg("base_link", "cov_B", clock(), SE2(2, 1, 0), cov36_2d(asym))),
        (
            node.pub_obs,
            odometry_msg("base_link", "cov_B", clock(), SE2(2, 1, 0), cov36_2d(not_psd)),
        ),
        (node.pub_odometry, pose_stamped_msg("odom", clock(), SE2(0, 0, 0), cov36_2d(not_psd))),
    ]
    refused(node, "bad_covariance", msgs)
    assert state(node, "cov_B") == before
    one_line(node, "bad_covariance")


def test_zero_or_unnormalized_quaternion_is_refused(node):
    before = establish(node, "quat_B")
    msgs = []
    for q in [(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.1, 1.05)]:
        m = good("quat_B")
        o = m.pose.pose.orientation
        o.x, o.y, o.z, o.w = q
        msgs.append((node.pub_obs, m))
    refused(node, "bad_quaternion", msgs)
    assert state(node, "quat_B") == before
    one_line(node, "bad_quaternion")


def test_unknown_or_empty_frame_is_refused(node):
    before = establish(node, "frame_B")
    refused(
        node,
        "unknown_frame",
        [
            (
                node.pub_obs,
                odometry_msg("lidar", "frame_B", clock(), SE2(2, 1, 0), cov36_2d(C_OBS)),
            ),
            (node.pub_odometry, pose_stamped_msg("map", clock(), SE2(0, 0, 0), cov36_2d(C_OBS))),
        ],
    )
    refused(
        node,
        "empty_frame",
        [
            (node.pub_obs, odometry_msg("", "frame_B", clock(), SE2(2, 1, 0), cov36_2d(C_OBS))),
            (node.pub_obs, odometry_msg("base_link", "", clock(), SE2(2, 1, 0), cov36_2d(C_OBS))),
        ],
    )
    assert state(node, "frame_B") == before
    one_line(node, "unknown_frame")
    one_line(node, "empty_frame")


def test_all_zero_covariance_applies_the_default_with_a_warning(node):
    n = node.count("warnings.unknown_covariance")
    for _ in range(2):
        node.pub_obs.publish(
            odometry_msg("base_link", "zero_B", clock(), SE2(3, 0, 0), np.zeros(36))
        )
    node.wait_count("warnings.unknown_covariance", n + 2)
    msg = node.beacon_after("zero_B", 0)
    # the first published estimate is the default (parent frame: x, y, yaw of the parameter)
    np.testing.assert_allclose(msg_cov2(msg), np.diag([0.25, 0.16, 0.09]), atol=1e-9)
    lines = node.log_lines("unknown_covariance")
    assert len(lines) == 1, lines
    assert "default_observation_covariance" in lines[0]


def test_stamps_out_of_order_are_refused(node):
    t = clock()
    before = establish(node, "order_B")
    n = node.count("accepted.observation")
    node.pub_obs.publish(good("order_B", stamp=clock() + 0.5))
    node.wait_count("accepted.observation", n + 1)
    before = state(node, "order_B")
    refused(
        node,
        "out_of_order",
        [
            (node.pub_obs, good("order_B", stamp=t)),  # older than the last of this beacon
            (node.pub_odometry, pose_stamped_msg("odom", t - 0.5, SE2(0, 0, 0), cov36_2d(C_OBS))),
        ],
    )
    assert state(node, "order_B") == before
    one_line(node, "out_of_order")


def test_observation_far_outside_the_gate_is_refused(node):
    before = establish(node, "gate_B")
    refused(node, "gated", [(node.pub_obs, good("gate_B", x=40.0, y=-30.0))])
    assert state(node, "gate_B") == before
    one_line(node, "gated")
    assert "d^2" in node.log_lines(": gated: ")[0]


def test_flood_at_ten_times_the_rate_is_limited(node):
    # max_observation_rate 20 Hz per beacon; a 200 Hz flood for 1 s (stamps 5 ms apart),
    # paced at 200 Hz in wall time too (the subscription is best effort)
    start = clock()
    v0 = node.values()
    n = 200
    ticker = threading.Event()
    for k in range(n):
        node.pub_obs.publish(good("flood_B", stamp=start + 0.005 * k))
        ticker.wait(0.005)
    # a sentinel on another beacon: once it is counted, every flood message that arrived was
    # processed (one publisher, one topic: in order)
    sentinel = start + 1.5
    node.pub_obs.publish(good("flood_C", stamp=sentinel))
    node.wait_values(lambda v: "flood_C" in v["beacons"].split(","), what="the sentinel")
    v = node.values()

    def delta(key: str) -> int:
        return int(v.get(key, 0)) - int(v0.get(key, 0))

    received = delta("observations_received") - 1
    accepted = delta("accepted.observation") - 1
    limited = delta("rejected.rate_limited")
    assert received >= 0.9 * n, f"only {received} of {n} flood messages reached the node"
    # token bucket: 10 tokens of burst + 20/s over 1 s -> about 30 accepted
    assert 25 <= accepted <= 35, (accepted, limited, received)
    assert limited == received - accepted
    # only the accepted ones are in the store: equal observations -> covariance / accepted.
    # An estimate stamped with the sentinel's stamp was published after the whole flood was
    # processed (the answers to the flood may still be queued behind it at this receiver).
    msg = node.beacons.wait_for(
        lambda m: (
            m.child_frame_id == "flood_B" and cv.stamp_to_seconds(m.header.stamp) >= sentinel - 1e-6
        ),
        timeout=10.0,
        what="a flood_B estimate published after the sentinel",
    )
    np.testing.assert_allclose(msg_cov2(msg), C_OBS / accepted, rtol=1e-6, atol=1e-12)
    one_line(node, "rate_limited")


def test_time_jump_backwards_resets_with_a_warning(ros, estimator_process):
    proc = estimator_process(params={**PARAMS, "time_jump_threshold": 1.0})
    node = EstimatorClient(ros, proc)
    node.pub_odometry.publish(pose_stamped_msg("odom", 100.0, SE2(0, 0, 0), cov36_2d(C_OBS)))
    node.wait_count("accepted.odometry", 1)
    node.pub_obs.publish(good("jump_B", stamp=100.1))
    node.wait_count("accepted.observation", 1)
    node.next_beacon("jump_B")
    # the bag loops: odometry and observations from 10 s again; one message is refused
    # (bad_stamp), the jump is believed once three of two kinds agree
    node.pub_odometry.publish(pose_stamped_msg("odom", 10.0, SE2(0, 0, 0), cov36_2d(C_OBS)))
    node.wait_count("rejected.bad_stamp", 1)
    assert node.values()["beacons"] == "jump_B"
    node.pub_obs.publish(good("jump_B", stamp=10.02))
    node.wait_count("rejected.bad_stamp", 2)
    node.pub_odometry.publish(pose_stamped_msg("odom", 10.04, SE2(0, 0, 0), cov36_2d(C_OBS)))
    v = node.wait_count("warnings.time_jump", 1)
    assert v["beacons_tracked"] == "0"
    lines = node.log_lines(": time_jump: ")
    assert len(lines) == 1, lines
    assert "reset" in lines[0]
    # the new epoch goes on normally
    node.pub_obs.publish(good("jump_C", stamp=10.05))
    node.wait_values(lambda v: v["beacons"] == "jump_C", what="jump_C alone in the new epoch")
    node.next_beacon("jump_C")
    # output stamps never go back, not even across the reset (docs/conventions.md)
    stamps = [cv.stamp_to_seconds(m.header.stamp) for m in node.beacons.messages]
    assert all(b >= a for a, b in itertools.pairwise(stamps))
    assert proc.running()
    assert proc.stop(signal.SIGTERM) == 0


def test_an_unexpected_error_in_a_callback_is_counted_not_fatal(ros):
    # in-process node: a bug (not bad input) inside a callback must not stop the node
    from orasis_uncertainty.ros.estimator_node import EstimatorNode

    node = EstimatorNode(context=ros.context)
    try:

        def broken(msg):
            raise RuntimeError("boom")

        node._guarded("observation", broken)(None)
        node._guarded("observation", broken)(None)
        assert node.estimator.rejected["internal_error"] == 2
        assert node.diagnostics_values()["rejected.internal_error"] == "2"
    finally:
        node.destroy_node()
