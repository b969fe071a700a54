"""Message <-> core conversions (orasis_uncertainty.ros.conversions); no ROS graph needed.

Messages are plain Python objects here (constructed without rclpy.init).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovariance, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from node_helpers import odometry_msg
from visualization_msgs.msg import Marker, MarkerArray

from orasis_uncertainty.geometry import so3
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.ros import conversions as cv
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

COV2 = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, -0.003], [0.002, -0.003, 0.02]])


def _cov6() -> np.ndarray:
    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 6)) * 0.1
    return A @ A.T + 1e-3 * np.eye(6)


def _odom(
    mean: SE2 | SE3,
    cov36: np.ndarray,
    parent: str = "base_link",
    child: str = "B1",
    stamp: float = 12.5,
) -> Odometry:
    return odometry_msg(parent, child, stamp, mean, cov36)


def _flat2(C: np.ndarray) -> np.ndarray:
    out = np.zeros(36)
    out[cv.FLAT_2D] = C.ravel()
    return out


# -- layout -------------------------------------------------------------------------------


def test_2d_block_indices_are_x_y_yaw_of_row_major_6x6():
    assert cv.FLAT_2D.tolist() == [0, 1, 5, 6, 7, 11, 30, 31, 35]


def test_2d_round_trip_through_odometry_matches_parent_cov():
    ut = UncertainTransform.from_parent_cov(SE2(1.0, -2.0, 0.7), COV2)
    msg = Odometry()
    cv.fill_odometry(msg, "base_link", "B1", 3.25, ut)
    flat = np.asarray(msg.pose.covariance)
    # written in the parent (ROS) convention, only in the (x, y, yaw) block
    np.testing.assert_allclose(flat[cv.FLAT_2D].reshape(3, 3), COV2, atol=1e-12)
    others = np.delete(flat, cv.FLAT_2D)
    assert not others.any()
    rel = cv.odometry_to_relation(msg, 2)
    assert (rel.parent, rel.child, rel.covariance_kind) == ("base_link", "B1", "full")
    assert rel.stamp == pytest.approx(3.25)
    assert rel.transform.mean.is_close(ut.mean, 1e-12)
    np.testing.assert_allclose(rel.transform.cov, ut.cov, atol=1e-12)


def test_2d_conversion_uses_right_perturbation_not_the_raw_message_block():
    # the ROS block is parent-frame: the core's cov must be R^T-rotated (B = diag(R, 1))
    theta = 0.9
    msg = _odom(SE2(0.0, 0.0, theta), _flat2(np.diag([0.04, 0.0001, 0.01])))
    ut = cv.odometry_to_relation(msg, 2).transform
    c, s = math.cos(theta), math.sin(theta)
    B = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(B @ ut.cov @ B.T, np.diag([0.04, 0.0001, 0.01]), atol=1e-12)
    np.testing.assert_allclose(
        ut.cov, UncertainTransform.from_parent_cov(ut.mean, np.diag([0.04, 0.0001, 0.01])).cov
    )


def test_2d_ignores_z_roll_pitch_rows_and_never_inverts_the_6x6():
    flat = _flat2(COV2)
    flat[14] = 123.0  # z variance, garbage for a 2D reader
    flat[21] = -5.0  # roll variance negative: the 6x6 is not PSD, the 3x3 block is
    msg = _odom(SE2(0.3, 0.2, -1.0), flat)
    ref = cv.odometry_to_relation(_odom(SE2(0.3, 0.2, -1.0), _flat2(COV2)), 2).transform
    got = cv.odometry_to_relation(msg, 2).transform
    np.testing.assert_allclose(got.cov, ref.cov)


def test_yaw_is_read_from_a_planar_quaternion():
    msg = _odom(SE2(0.0, 0.0, 0.0), _flat2(COV2))
    yaw = 2.5
    msg.pose.pose.orientation.z = math.sin(yaw / 2)
    msg.pose.pose.orientation.w = math.cos(yaw / 2)
    assert cv.odometry_to_relation(msg, 2).transform.mean.theta == pytest.approx(yaw)


def test_3d_round_trip_through_odometry_matches_parent_cov():
    mean = SE3.from_xyz_rpy(1.0, 2.0, -0.5, 0.3, -0.2, 1.1)
    C = _cov6()
    ut = UncertainTransform.from_parent_cov(mean, C)
    msg = Odometry()
    cv.fill_odometry(msg, "map", "B7", 100.0, ut)
    np.testing.assert_allclose(np.asarray(msg.pose.covariance).reshape(6, 6), C, atol=1e-12)
    rel = cv.odometry_to_relation(msg, 3)
    assert rel.transform.mean.is_close(mean, 1e-9)
    np.testing.assert_allclose(rel.transform.cov, ut.cov, atol=1e-12)
    np.testing.assert_allclose(rel.transform.parent_cov(), C, atol=1e-12)


def test_pose_with_covariance_stamped_names_the_given_child():
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = "odom"
    cv.seconds_to_stamp(5.0, msg.header.stamp)
    cv.fill_pose(SE2(1.0, 0.0, 0.1), msg.pose.pose)
    msg.pose.covariance = _flat2(COV2)
    rel = cv.pose_stamped_to_relation(msg, "base_link", 2)
    assert (rel.parent, rel.child) == ("odom", "base_link")


# -- invalid input ------------------------------------------------------------------------


def _reason(fn, *args) -> str:
    with pytest.raises(cv.InvalidMessage) as info:
        fn(*args)
    assert isinstance(info.value, ValueError)
    return info.value.reason


@pytest.mark.parametrize("index", [0, 7, 14, 35])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_covariance_is_refused(index, bad):
    flat = _flat2(COV2)
    flat[index] = bad
    assert _reason(cv.odometry_to_relation, _odom(SE2(0, 0, 0), flat), 2) == "non_finite"


@pytest.mark.parametrize("field", ["x", "y", "z"])
def test_non_finite_pose_is_refused(field):
    msg = _odom(SE2(0, 0, 0), _flat2(COV2))
    setattr(msg.pose.pose.position, field, math.nan)
    assert _reason(cv.odometry_to_relation, msg, 2) == "non_finite"
    msg = _odom(SE2(0, 0, 0), _flat2(COV2))
    msg.pose.pose.orientation.w = math.inf
    assert _reason(cv.odometry_to_relation, msg, 3) == "non_finite"


def test_non_symmetric_covariance_is_refused():
    C = COV2.copy()
    C[0, 1] += 1e-3
    assert _reason(cv.parse_covariance, _flat2(C), 2) == "bad_covariance"
    C6 = _cov6()
    C6[2, 4] += 1e-3
    assert _reason(cv.parse_covariance, C6.ravel(), 3) == "bad_covariance"


def test_non_psd_covariance_is_refused():
    C = np.array([[0.04, 0.1, 0.0], [0.1, 0.04, 0.0], [0.0, 0.0, 0.01]])  # eig -0.06
    assert _reason(cv.parse_covariance, _flat2(C), 2) == "bad_covariance"
    assert _reason(cv.parse_covariance, _flat2(-np.eye(3) * 0.01 + 0.0), 2) == "bad_covariance"


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.01), (0.5, 0.5, 0.5, 0.4)])
def test_zero_or_unnormalized_quaternion_is_refused(q):
    for dim in (2, 3):
        msg = _odom(SE2(0, 0, 0), _flat2(COV2) if dim == 2 else _cov6().ravel())
        o = msg.pose.pose.orientation
        o.x, o.y, o.z, o.w = q
        assert _reason(cv.odometry_to_relation, msg, dim) == "bad_quaternion"


def test_quaternion_within_tolerance_is_accepted():
    msg = _odom(SE2(0, 0, 0), _cov6().ravel())
    msg.pose.pose.orientation.w = 1.0005
    rel = cv.odometry_to_relation(msg, 3)
    np.testing.assert_allclose(rel.transform.mean.rotation, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(("parent", "child"), [("", "B1"), ("base_link", "")])
def test_empty_frame_is_refused(parent, child):
    msg = _odom(SE2(0, 0, 0), _flat2(COV2), parent=parent, child=child)
    assert _reason(cv.odometry_to_relation, msg, 2) == "empty_frame"


def test_zero_stamp_is_refused():
    msg = _odom(SE2(0, 0, 0), _flat2(COV2), stamp=0.0)
    assert _reason(cv.odometry_to_relation, msg, 2) == "zero_stamp"


# -- unknown and partial covariances --------------------------------------------------------


def test_all_zero_covariance_is_unknown_and_takes_the_default():
    msg = _odom(SE2(1.0, 1.0, 0.5), np.zeros(36))
    assert cv.parse_covariance(msg.pose.covariance, 2).kind == "unknown"
    assert _reason(cv.odometry_to_relation, msg, 2) == "unknown_covariance"
    default = np.diag([0.25, 0.25, 0.1])
    rel = cv.odometry_to_relation(msg, 2, default)
    assert rel.covariance_kind == "unknown"
    np.testing.assert_allclose(rel.transform.parent_cov(), default, atol=1e-12)


def test_position_only_observation_is_partial_with_no_yaw_information():
    theta = 0.6
    Cpos = np.array([[0.04, 0.01], [0.01, 0.09]])
    C = np.zeros((3, 3))
    C[:2, :2] = Cpos
    C[2, 2] = 1e6
    msg = _odom(SE2(2.0, 1.0, theta), _flat2(C))
    parsed = cv.parse_covariance(msg.pose.covariance, 2)
    assert parsed.kind == "partial"
    assert parsed.measured.tolist() == [True, True, False]
    rel = cv.odometry_to_relation(msg, 2)
    assert rel.covariance_kind == "partial"
    info = rel.transform.information
    # right-perturbation information: R^T Cpos^-1 R on position, nothing on yaw
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(info[:2, :2], R.T @ np.linalg.inv(Cpos) @ R, rtol=1e-10)
    np.testing.assert_allclose(info[2, :], 0.0, atol=1e-12)
    np.testing.assert_allclose(info[:, 2], 0.0, atol=1e-12)
    # and back: 1e6 on the unmeasured axis, the measured block unchanged
    out = cv.transform_to_covariance(rel.transform)
    np.testing.assert_allclose(out[cv.FLAT_2D].reshape(3, 3), C, rtol=1e-9, atol=1e-12)


def test_minus_one_in_element_0_marks_x_not_measured():
    C = np.diag([-1.0, 0.04, 0.01])
    parsed = cv.parse_covariance(_flat2(C), 2)
    assert parsed.kind == "partial"
    assert parsed.measured.tolist() == [False, True, True]


def test_3d_position_only_observation_has_no_rotation_information():
    C = np.zeros((6, 6))
    C[:3, :3] = np.diag([0.01, 0.02, 0.03])
    C[3:, 3:] = np.eye(3) * 1e6
    mean = SE3.from_xyz_rpy(1, 2, 3, 0.1, 0.2, 0.3)
    rel = cv.odometry_to_relation(_odom(mean, C.ravel()), 3)
    info = rel.transform.information
    Rm = mean.rotation
    np.testing.assert_allclose(
        info[:3, :3], Rm.T @ np.diag([100.0, 50.0, 1 / 0.03]) @ Rm, rtol=1e-10
    )
    np.testing.assert_allclose(info[3:, :], 0.0, atol=1e-9)


def test_all_axes_not_measured_carries_no_information():
    assert _reason(cv.parse_covariance, _flat2(np.eye(3) * 1e6), 2) == "no_information"


# -- stamps and markers -------------------------------------------------------------------


@pytest.mark.parametrize("t", [1.0, 1.5, 1234567.123456789, 0.999999999999])
def test_stamp_round_trip(t):
    msg = Odometry()
    cv.seconds_to_stamp(t, msg.header.stamp)
    assert 0 <= msg.header.stamp.nanosec < 1_000_000_000
    assert cv.stamp_to_seconds(msg.header.stamp) == pytest.approx(t, abs=1e-9)


def test_ellipse_semi_axes_are_the_95_percent_region():
    semi, V = cv.position_ellipse(np.diag([4.0, 1.0]))
    k = chi2_quantile(0.95, 2)
    np.testing.assert_allclose(sorted(semi), [math.sqrt(k), 2 * math.sqrt(k)])
    assert np.linalg.det(V) == pytest.approx(1.0)


def test_markers_have_mean_ellipse_and_name_per_beacon():
    b1 = UncertainTransform.from_parent_cov(SE2(1.0, 2.0, 0.0), np.diag([0.04, 0.01, 0.01]))
    b2 = UncertainTransform.from_parent_cov(
        SE3.from_xyz_rpy(0, 1, 2, 0, 0, 0), np.diag([0.04, 0.01, 0.09, 0.1, 0.1, 0.1])
    )
    arr = cv.beacon_markers("base_link", 4.0, [("B1", b1), ("B2", b2)], MarkerArray, Marker)
    assert arr.markers[0].action == Marker.DELETEALL
    body = arr.markers[1:]
    assert len(body) == 6
    assert [m.type for m in body] == [
        Marker.SPHERE,
        Marker.CYLINDER,
        Marker.TEXT_VIEW_FACING,
        Marker.SPHERE,
        Marker.SPHERE,
        Marker.TEXT_VIEW_FACING,
    ]
    k2, k3 = math.sqrt(chi2_quantile(0.95, 2)), math.sqrt(chi2_quantile(0.95, 3))
    ell2 = body[1]
    assert sorted([ell2.scale.x, ell2.scale.y]) == pytest.approx([2 * 0.1 * k2, 2 * 0.2 * k2])
    ell3 = body[4]
    assert sorted([ell3.scale.x, ell3.scale.y, ell3.scale.z]) == pytest.approx(
        [2 * 0.1 * k3, 2 * 0.2 * k3, 2 * 0.3 * k3]
    )
    # the 2D ellipse's major axis is along x here (sigma_x = 0.2 > sigma_y = 0.1)
    ang = 2 * math.atan2(ell2.pose.orientation.z, ell2.pose.orientation.w)
    major = ell2.scale.x > ell2.scale.y
    axis = (math.cos(ang), math.sin(ang)) if major else (-math.sin(ang), math.cos(ang))
    assert abs(axis[0]) == pytest.approx(1.0, abs=1e-9)
    assert body[2].text == "B1"
    assert body[5].text == "B2"
    assert all(m.header.frame_id == "base_link" for m in body)


def test_3d_ellipsoid_orientation_matches_covariance_axes():
    R = so3.from_rpy(0.2, -0.4, 1.0)
    Cp = R @ np.diag([0.01, 0.04, 0.09]) @ R.T
    C = np.zeros((6, 6))
    C[:3, :3] = Cp
    C[3:, 3:] = np.eye(3) * 0.01
    ut = UncertainTransform.from_parent_cov(SE3.identity(), C)
    arr = cv.beacon_markers("map", 1.0, [("B", ut)], MarkerArray, Marker)
    ell = arr.markers[2]
    o = ell.pose.orientation
    Rm = so3.from_quaternion(np.array([o.x, o.y, o.z, o.w]))
    k = chi2_quantile(0.95, 3)
    S = np.diag([(ell.scale.x / 2) ** 2, (ell.scale.y / 2) ** 2, (ell.scale.z / 2) ** 2]) / k
    np.testing.assert_allclose(Rm @ S @ Rm.T, Cp, atol=1e-12)


def test_pose_with_covariance_type_is_accepted_directly():
    pwc = PoseWithCovariance()
    cv.fill_pose(SE2(0.5, 0.5, 0.5), pwc.pose)
    pwc.covariance = _flat2(COV2)
    ut, kind = cv.pose_with_covariance_to_transform(pwc, 2)
    assert kind == "full"
    np.testing.assert_allclose(ut.parent_cov(), COV2, atol=1e-12)


def test_position_covariances_36_are_those_of_position_only_beacons():
    """The vectorized 36-vectors of position-only 2D beacons (the fleet node's beacons) are
    transform_to_covariance's of each beacon as an information form, to round-off."""
    from orasis_uncertainty.ros.conversions import position_covariances_36, transform_to_covariance

    rng = np.random.default_rng(3)
    a = rng.normal(size=(20, 2, 2))
    cov = a @ np.transpose(a, (0, 2, 1)) + 1e-3 * np.eye(2)
    flat = position_covariances_36(cov)
    for k in range(len(cov)):
        info = np.zeros((3, 3))
        info[:2, :2] = np.linalg.inv(cov[k])
        ut = UncertainTransform.from_information(SE2(*rng.normal(size=2), 0.0), info)
        np.testing.assert_allclose(flat[k], transform_to_covariance(ut), rtol=1e-9, atol=1e-15)
