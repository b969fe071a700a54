"""The node's raw input path (odometry_cdr.odometry_view / read_odometry): the fields it reads
from a serialized nav_msgs/Odometry equal rclpy's deserialization, the conversions decide the
same on both (accepted relation, or the same refusal reason), and anything it cannot read falls
back to rclpy; and the answers it publishes as bytes (odometry_bytes) read back by rclpy as
exactly the message conv.fill_odometry fills (same length as rclpy's serialization)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.ros import conversions as conv
from orasis_uncertainty.ros.odometry_cdr import odometry_bytes, odometry_view, read_odometry
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform


def _message(frame: str, child: str, pose: tuple, cov: np.ndarray) -> Odometry:
    m = Odometry()
    m.header.frame_id = frame
    m.child_frame_id = child
    m.header.stamp.sec = 1234
    m.header.stamp.nanosec = 567_000_001
    p, o = m.pose.pose.position, m.pose.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = pose
    m.pose.covariance = cov
    m.twist.twist.linear.x = 9.0  # not read: must not disturb the layout
    m.twist.covariance = np.arange(36.0)
    return m


def _full_2d(c: np.ndarray) -> np.ndarray:
    cov = np.zeros(36)
    cov[conv.FLAT_2D] = c.ravel()
    return cov


GOOD_COV = _full_2d(np.diag([0.04, 0.03, 0.01]))
INF_COV = _full_2d(np.diag([0.04, math.inf, 0.01]))
Q_YAW = (0.0, 0.0, math.sin(0.2), math.cos(0.2))
CASES = {
    "plain": ("base_link", "B01", (1.0, -2.0, 0.0, *Q_YAW), GOOD_COV),
    "odd names": ("a", "é☃-beacon_with_a_long_name", (1.0, 2.0, 0.5, *Q_YAW), GOOD_COV),
    "name lengths 3 and 4": ("abc", "abcd", (1.0, 2.0, 0.0, *Q_YAW), GOOD_COV),
    "empty frame": ("", "B01", (1.0, 2.0, 0.0, *Q_YAW), GOOD_COV),
    "empty child": ("base_link", "", (1.0, 2.0, 0.0, *Q_YAW), GOOD_COV),
    "nan position": ("base_link", "B01", (math.nan, 2.0, 0.0, *Q_YAW), GOOD_COV),
    "inf covariance": ("base_link", "B01", (1.0, 2.0, 0.0, *Q_YAW), INF_COV),
    "zero quaternion": ("base_link", "B01", (1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0), GOOD_COV),
    "zero covariance": ("base_link", "B01", (1.0, 2.0, 0.0, *Q_YAW), np.zeros(36)),
    "non-symmetric": (
        "base_link",
        "B01",
        (1.0, 2.0, 0.0, *Q_YAW),
        _full_2d(np.array([[0.04, 0.02, 0.0], [0.0, 0.03, 0.0], [0.0, 0.0, 0.01]])),
    ),
}


def _decide(msg) -> tuple:
    try:
        rel = conv.odometry_to_relation(msg, 2, np.diag([0.25, 0.25, 0.1]))
    except conv.InvalidMessage as exc:
        return ("refused", exc.reason)
    ut = rel.transform
    return (rel.parent, rel.child, rel.stamp, rel.covariance_kind, ut.mean.log().tolist())


@pytest.mark.parametrize("case", sorted(CASES))
def test_odometry_view_reads_what_rclpy_deserializes(case: str) -> None:
    data = serialize_message(_message(*CASES[case]))
    ros = deserialize_message(data, Odometry)
    view = read_odometry(data)
    assert odometry_view(data) is not None  # empty strings too (length 1: the NUL)
    assert view.header.frame_id == ros.header.frame_id
    assert view.child_frame_id == ros.child_frame_id
    assert (view.header.stamp.sec, view.header.stamp.nanosec) == (1234, 567_000_001)
    for part in ("position", "orientation"):
        for axis in "xyzw" if part == "orientation" else "xyz":
            a = getattr(getattr(view.pose.pose, part), axis)
            b = getattr(getattr(ros.pose.pose, part), axis)
            assert a == b or (math.isnan(a) and math.isnan(b))
    cov = view.pose.covariance
    assert cov.dtype == np.float64 and cov.shape == (36,) and cov.flags.writeable
    np.testing.assert_array_equal(cov, ros.pose.covariance)
    assert _decide(view) == _decide(ros)


def test_odometry_view_leaves_other_encodings_and_short_buffers_to_rclpy() -> None:
    data = serialize_message(_message(*CASES["plain"]))
    assert odometry_view(b"\x00\x00" + data[2:]) is None  # big-endian encapsulation
    assert odometry_view(data[:40]) is None  # truncated in the pose
    assert odometry_view(data[:14]) is None  # truncated in the first string's length
    bad_utf8 = bytearray(data)
    bad_utf8[16] = 0xFF  # first byte of frame_id
    assert odometry_view(bytes(bad_utf8)) is None


def _estimates() -> dict[str, UncertainTransform]:
    c2 = np.array([[0.04, 0.01, 0.0], [0.01, 0.03, 0.002], [0.0, 0.002, 0.01]])
    c3 = np.diag([0.04, 0.03, 0.02, 0.01, 0.02, 0.03])
    info2 = np.diag([25.0, 30.0, 0.0])  # position only
    info3 = np.diag([25.0, 30.0, 20.0, 0.0, 0.0, 0.0])
    m2, m3 = SE2(1.5, -2.0, 2.9), SE3.from_xyz_rpy(1.0, -2.0, 0.5, 0.1, -0.2, 2.5)
    return {
        "2d full": UncertainTransform(m2, c2),
        "2d position only": UncertainTransform.from_parent_information(m2, info2),
        "3d full": UncertainTransform(m3, c3),
        "3d position only": UncertainTransform.from_parent_information(m3, info3),
    }


@pytest.mark.parametrize("case", ["2d full", "2d position only", "3d full", "3d position only"])
@pytest.mark.parametrize("names", [("base_link", "B01"), ("odom", "é☃"), ("abc", "abcd")])
def test_odometry_bytes_is_rclpys_serialization_of_the_filled_message(
    case: str, names: tuple[str, str]
) -> None:
    ut = _estimates()[case]
    msg = Odometry()
    conv.fill_odometry(msg, names[0], names[1], 1234.567000001, ut)
    data = odometry_bytes(names[0], names[1], 1234.567000001, ut)
    # rclpy leaves its alignment padding uninitialized: compare the length and the fields
    assert len(data) == len(serialize_message(msg))
    assert deserialize_message(data, Odometry) == msg
