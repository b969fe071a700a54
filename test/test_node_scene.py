"""The installed ``estimator`` on known scenes (integration tests).

- a seeded simulated drive with honest odometry and observation noise: the published beacon
  estimates are within 3 sigma of the truth and their covariance shrinks with repeated
  observations;
- Schott's Example 2 (re-observation after motion, D*_O2B = D_O2B n (D_O1O2^-1 o D_O1B))
  through the node equals the core's answer;
- the ``relations`` parameter: listed relations are published and a run-time change changes
  what is published; an invalid value is refused with a reason;
- beacon_markers: mean, 95 % ellipse and name per beacon.
"""

from __future__ import annotations

import itertools
import math
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from node_helpers import (
    EstimatorClient,
    cov36_2d,
    msg_cov2,
    msg_pose2,
    odometry_msg,
    pose_stamped_msg,
    relation_msg,
)

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.ros import conversions as cv
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform
from ros_harness import DEFAULT_PARAMS_FILE, ProcessFactory, RosTestContext, allocate_domain_id

pytestmark = pytest.mark.ros

FAST = {"publish_rate": 20.0, "diagnostics_period": 0.05}


def test_known_scene_estimates_within_3_sigma_and_covariance_shrinks(ros, estimator_process):
    rng = np.random.default_rng(7)
    proc = estimator_process(params={**FAST, "output_frame": "odom"})
    node = EstimatorClient(ros, proc)
    beacons = {"B1": SE2(3.0, 1.0, 0.5), "B2": SE2(2.0, -2.0, -1.0)}
    point = ("P3", np.array([4.0, 0.5]))
    Q = np.diag([1e-4, 1e-4, 2e-5])  # odometry noise per step (right convention)
    R = np.diag([0.01, 0.01, 0.004])  # observation noise (right convention)
    Rp = np.diag([0.01, 0.02])  # position-only observation noise (base frame)
    step = SE2(0.1, 0.0, 0.04)
    truth = SE2.identity()
    odo = SE2.identity()
    C = np.eye(3) * 1e-8
    traces: dict[str, list[float]] = {"B1": [], "B2": [], "P3": []}
    t = 10.0
    n_steps = 25
    for k in range(n_steps):
        if k > 0:
            truth = truth @ step
            odo = odo @ step @ SE2.exp(rng.multivariate_normal(np.zeros(3), Q))
            A = step.inverse().adjoint()
            C = A @ C @ A.T + Q
        t += 0.1
        odo_ut = UncertainTransform(odo, C)
        node.pub_odometry.publish(pose_stamped_msg("odom", t, odo, cov36_2d(odo_ut.parent_cov())))
        node.wait_count("accepted.odometry", k + 1)
        for name, B in beacons.items():
            z = (truth.inverse() @ B) @ SE2.exp(rng.multivariate_normal(np.zeros(3), R))
            cov = UncertainTransform(z, R).parent_cov()
            node.pub_obs.publish(odometry_msg("base_link", name, t, z, cov36_2d(cov)))
        p_base = truth.inverse() @ point[1] + rng.multivariate_normal(np.zeros(2), Rp)
        cp = np.zeros((3, 3))
        cp[:2, :2] = Rp
        cp[2, 2] = 1e6  # orientation not measured
        node.pub_obs.publish(
            odometry_msg("base_link", point[0], t, SE2(p_base[0], p_base[1], 0.0), cov36_2d(cp))
        )
        node.wait_count("accepted.observation", 3 * (k + 1), timeout=15.0)
        for name in traces:  # the estimate after this step's inputs, before the next step's
            msg = node.fresh_beacon(name)
            assert msg.header.frame_id == "odom"
            traces[name].append(float(np.trace(msg_cov2(msg)[:2, :2])))
    # covariance shrinks with repeated observations: in the odom frame it never grows, up to
    # the store's sliding-window re-solve, which relinearizes (seen: +3e-5 relative once)
    for name, tr in traces.items():
        grew = [(i, a, b) for i, (a, b) in enumerate(itertools.pairwise(tr)) if b > a * 1.001]
        assert not grew, (name, grew)
        assert tr[-1] < 0.5 * tr[0], (name, tr[0], tr[-1])
    # final estimates within 3 sigma of the truth, per axis
    final = {}
    for m in reversed(node.beacons.messages):
        final.setdefault(m.child_frame_id, m)
    for name, B in beacons.items():
        est, Cp = msg_pose2(final[name]), msg_cov2(final[name])
        err = np.array([est.x - B.x, est.y - B.y, math.remainder(est.theta - B.theta, 2 * math.pi)])
        sig = np.sqrt(np.diag(Cp))
        assert np.all(np.abs(err) < 3 * sig), (name, err, sig)
        assert err @ np.linalg.solve(Cp, err) < chi2_quantile(0.9973, 3), (name, err)
    m = final["P3"]
    cp = np.asarray(m.pose.covariance).reshape(6, 6)
    assert cp[5, 5] >= cv.NOT_MEASURED_VARIANCE  # still no orientation for a point beacon
    e = np.array([m.pose.pose.position.x, m.pose.pose.position.y]) - point[1]
    assert np.all(np.abs(e) < 3 * np.sqrt(np.diag(cp[:2, :2]))), e
    # never a stamp older than the last one published
    stamps = [cv.stamp_to_seconds(m.header.stamp) for m in node.beacons.messages]
    assert all(b >= a for a, b in itertools.pairwise(stamps))
    assert proc.stop(signal.SIGINT) == 0


# -- one process for Example 2, relations and markers ---------------------------------------


@pytest.fixture(scope="module")
def node(tmp_path_factory) -> Iterator[EstimatorClient]:
    lease = allocate_domain_id()
    ros = RosTestContext(lease)
    factory = ProcessFactory(lease.domain_id, Path(tmp_path_factory.mktemp("scene")))
    try:
        params = {
            **FAST,
            "sensor_frames": ["camera"],
            "sensor_mount_poses": [0.2, 0.0, 0.5, 0.0, 0.0, math.pi / 2],
            "sensor_mount_variances": [],
        }
        proc = factory("estimator", params=params, params_file=DEFAULT_PARAMS_FILE)
        yield EstimatorClient(ros, proc)
        assert proc.stop(signal.SIGTERM) == 0, proc.output
        assert "Traceback" not in proc.output, proc.output
    finally:
        factory.close()
        ros.close()


def test_example_2_reobservation_after_motion_matches_the_core(node):
    C_move = np.diag([0.01, 0.02, 0.005])
    D12 = UncertainTransform(SE2(1.0, 0.5, 0.3), C_move)
    D1B = UncertainTransform(SE2(3.0, 1.0, 0.1), np.diag([0.04, 0.03, 0.01]))
    predicted = D12.inverse().compound(D1B, method="first_order")
    D2B = UncertainTransform(
        predicted.mean @ SE2.exp(np.array([0.03, -0.02, 0.01])), np.diag([0.02, 0.05, 0.02])
    )
    P1 = UncertainTransform(SE2.identity(), np.eye(3) * 1e-9)
    A = D12.mean.inverse().adjoint()
    P2 = UncertainTransform(D12.mean, A @ P1.cov @ A.T + C_move)  # difference = C_move
    node.pub_odometry.publish(pose_stamped_msg("odom", 1.0, P1.mean, cov36_2d(P1.parent_cov())))
    node.wait_count("accepted.odometry", 1)
    node.pub_obs.publish(relation_msg("base_link", "B", 1.0, D1B))
    first = node.beacon_after("B", 0)
    np.testing.assert_allclose(msg_cov2(first), D1B.parent_cov(), atol=1e-12)
    node.pub_odometry.publish(pose_stamped_msg("odom", 2.0, P2.mean, cov36_2d(P2.parent_cov())))
    node.wait_count("accepted.odometry", 2)
    moved = node.fresh_beacon("B")
    assert msg_pose2(moved).is_close(predicted.mean, 1e-9)
    np.testing.assert_allclose(msg_cov2(moved), predicted.parent_cov(), atol=1e-9)
    # stamped after the odometry, so the answer is told apart from periodic messages by stamp
    node.pub_obs.publish(relation_msg("base_link", "B", 2.05, D2B))
    after = node.beacons.wait_for(
        lambda m: m.child_frame_id == "B" and cv.stamp_to_seconds(m.header.stamp) >= 2.05 - 1e-9,
        what="the answer to the re-observation",
    )
    expected = D2B.merge(predicted)
    assert msg_pose2(after).is_close(expected.mean, 1e-4)
    np.testing.assert_allclose(msg_cov2(after), expected.parent_cov(), atol=1e-4)
    assert np.trace(msg_cov2(after)) < np.trace(D2B.parent_cov())


def test_relations_parameter_is_published_and_changes_at_run_time(node):
    from rclpy.parameter import Parameter

    D56 = UncertainTransform(SE2(1.0, 0.0, 0.0), np.diag([0.01, 0.01, 0.001]))
    obs5 = UncertainTransform(SE2(2.0, 1.0, 0.5), np.diag([0.04, 0.03, 0.01]))
    n = node.count("accepted.relation")
    node.pub_rel.publish(relation_msg("B5", "B6", 3.0, D56))
    node.wait_count("accepted.relation", n + 1)
    n = node.count("accepted.observation")
    node.pub_obs.publish(relation_msg("base_link", "B5", 3.0, obs5))
    node.wait_count("accepted.observation", n + 1)

    def pair(m) -> str:
        return f"{m.header.frame_id}:{m.child_frame_id}"

    (res,) = node.ros.set_parameters("estimator", {"relations": ["B5:B6"]})
    assert res.successful, res.reason
    m = node.relations.wait_for(lambda m: pair(m) == "B5:B6", what="B5:B6 on relations")
    assert msg_pose2(m).is_close(D56.mean, 1e-9)
    np.testing.assert_allclose(msg_cov2(m), D56.parent_cov(), atol=1e-9)
    # change at run time: Example 1 through the node, D_base,B6 = D_base,B5 o D_B5B6
    (res,) = node.ros.set_parameters("estimator", {"relations": ["base_link:B6"]})
    assert res.successful, res.reason
    m = node.relations.wait_for(lambda m: pair(m) == "base_link:B6", what="base_link:B6")
    expected = obs5.compound(D56, method="first_order")
    assert msg_pose2(m).is_close(expected.mean, 1e-9)
    np.testing.assert_allclose(msg_cov2(m), expected.parent_cov(), atol=1e-9)
    first = node.relations.messages.index(m)
    node.relations.wait_for_count(first + 4)
    assert all(pair(x) == "base_link:B6" for x in node.relations.messages[first:])
    # invalid values are refused with a reason, the old value stays
    for bad in (["B5-B6"], ["B5:B5"], ["B5:"]):
        (res,) = node.ros.set_parameters("estimator", {"relations": bad})
        assert not res.successful
        assert "relations" in res.reason
    assert node.ros.get_parameters("estimator", ["relations"])["relations"] == ["base_link:B6"]
    empty = Parameter("relations", Parameter.Type.STRING_ARRAY, [])
    (res,) = node.ros.set_parameters("estimator", {"relations": empty})
    assert res.successful


def test_beacon_markers_show_mean_ellipse_and_name(node):
    from visualization_msgs.msg import Marker, MarkerArray

    col = node.ros.collector(MarkerArray, "beacon_markers", 5)
    arr = col.wait_for(lambda a: len(a.markers) > 1, timeout=10.0, what="markers")
    assert arr.markers[0].action == Marker.DELETEALL
    texts = {m.text for m in arr.markers if m.type == Marker.TEXT_VIEW_FACING}
    assert {"B", "B5"} <= texts
    ellipses = [m for m in arr.markers if m.type == Marker.CYLINDER]
    assert len(ellipses) == len(texts)
    assert all(m.header.frame_id == "base_link" for m in arr.markers[1:])
    k = math.sqrt(chi2_quantile(0.95, 2))
    assert all(min(m.scale.x, m.scale.y) > 2 * k * 0.01 for m in ellipses)


def test_run_time_parameter_changes_apply_and_frames_are_read_only(node):
    (res,) = node.ros.set_parameters("estimator", {"base_frame": "robot"})
    assert not res.successful
    assert res.reason
    (res,) = node.ros.set_parameters("estimator", {"gate_probability": 0.99})
    assert res.successful
    (res,) = node.ros.set_parameters("estimator", {"output_frame": "B5"})
    assert res.successful
    m = node.beacons.wait_for(
        lambda m: m.header.frame_id == "B5" and m.child_frame_id == "B", what="B in frame B5"
    )
    assert m.header.frame_id == "B5"
    (res,) = node.ros.set_parameters("estimator", {"output_frame": ""})
    assert res.successful


def test_observation_from_a_mounted_sensor_is_compounded_with_the_mount(node):
    obs = UncertainTransform(SE2(2.0, 0.0, 0.0), np.diag([0.04, 0.03, 0.01]))
    node.pub_obs.publish(relation_msg("camera", "C1", 4.0, obs))
    m = node.beacon_after("C1", 0)
    assert m.header.frame_id == "base_link"
    # mount (0.2, 0, yaw pi/2) o (2, 0, 0) = (0.2, 2.0, pi/2)
    assert msg_pose2(m).is_close(SE2(0.2, 2.0, math.pi / 2), 1e-9)
    mount = UncertainTransform(SE2(0.2, 0.0, math.pi / 2), np.eye(3) * 1e-12)
    expected = mount.compound(obs, method="first_order")
    np.testing.assert_allclose(msg_cov2(m), expected.parent_cov(), atol=1e-9)


def test_3d_odometry_on_odom_topic_and_observation(ros, estimator_process):
    from nav_msgs.msg import Odometry

    from orasis_uncertainty.geometry.se3 import SE3

    proc = estimator_process(params={**FAST, "dim": 3, "use_odom_topic": True})
    node = EstimatorClient(ros, proc)
    odom_pub = ros.publisher(Odometry, "odom", 10)
    ros.wait_for_subscribers(odom_pub, 1, 15.0)
    P = UncertainTransform(SE3.identity(), np.eye(6) * 1e-6)
    ros.publish_until(
        odom_pub,
        relation_msg("odom", "base_link", 1.0, P),
        lambda: node.count("accepted.odometry") >= 1,
        what="the first odometry on odom",
    )
    C = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    obs = UncertainTransform.from_parent_cov(SE3.from_xyz_rpy(1.0, 2.0, 0.5, 0.1, -0.2, 0.3), C)
    node.pub_obs.publish(relation_msg("base_link", "B3d", 1.0, obs))
    m = node.beacon_after("B3d", 0)
    got = np.asarray(m.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(got, C, atol=1e-9)
    p = m.pose.pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], [1.0, 2.0, 0.5], atol=1e-12)
    o = m.pose.pose.orientation
    q = obs.mean.quaternion()
    assert abs(abs(np.dot([o.x, o.y, o.z, o.w], q)) - 1.0) < 1e-12
    assert proc.stop(signal.SIGINT) == 0
