"""nav_msgs/Odometry in its serialized form (plain CDR, little endian): the node's hot path.

rclpy's deserialization builds the whole rosidl message tree (11 Python message objects, the
twist and its covariance included, which the node never reads): ~40 us per message here, while
reading the fields the conversions use straight from the CDR bytes takes ~1.5 us. Likewise an
answer packed as bytes skips rclpy's Python-to-C message conversion on publish. Both sides
produce exactly what :mod:`.conversions` reads and writes (tests: test/test_node_raw_input.py);
anything this cannot read goes through rclpy's deserialization, which decides: the reader
refuses exactly what rclpy refuses (a truncated buffer, a bad encapsulation or string length;
like rclpy it ignores bytes after the message), with reason ``"bad_message"``
(test/test_fuzz.py compares both on mutated messages).
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message

from orasis_uncertainty.ros import conversions as conv
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

_CDR_LE = b"\x00\x01"  # encapsulation: plain CDR (XCDR1), little endian (Fast DDS, Cyclone)
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_POSE7 = struct.Struct("<7d")
#: Bytes after the pose covariance: the twist (6 float64) and its covariance (36 float64).
_TWIST_BYTES = 8 * (6 + 36)


class _Fields:
    """Attribute holder standing in for a message part (header, stamp, pose, ...)."""

    __slots__ = ("__dict__",)

    def __init__(self, **fields: Any) -> None:
        self.__dict__.update(fields)

    def __getattr__(self, name: str) -> Any:  # for the type checker: fields are dynamic
        raise AttributeError(name)


def odometry_view(data: bytes) -> Any:
    """The fields of a serialized nav_msgs/Odometry that the conversions read, as an object
    with the message's attribute names: header (stamp.sec, stamp.nanosec, frame_id),
    child_frame_id, pose.pose (position x, y, z, orientation x, y, z, w) and pose.covariance
    (float64 (36,) array, a copy). The twist is not read.

    Layout (plain CDR, little endian; alignment relative to the data after the 4-byte
    encapsulation header): int32 sec, uint32 nanosec, string frame_id (uint32 length with the
    terminating NUL, the bytes), string child_frame_id (aligned to 4), then aligned to 8:
    7 float64 (position, orientation), 36 float64 (covariance), then the twist (not read,
    but it must be there). Returns None for any other encapsulation (big endian, XCDR2), a
    buffer too short for the whole message, a string without its terminating NUL, with an
    inner NUL or not UTF-8: rclpy's deserialization then decides (it keeps such strings in
    its own way or refuses the buffer).
    """
    if data[:2] != _CDR_LE:
        return None
    try:
        sec, nanosec = _STAMP.unpack_from(data, 4)
        n = _U32.unpack_from(data, 12)[0]
        end = 16 + n
        if n == 0 or end > len(data) or data[end - 1] != 0:
            return None
        raw = data[16 : end - 1]
        if b"\x00" in raw:
            return None
        frame = raw.decode()
        o = end + (-(end - 4) % 4)
        n = _U32.unpack_from(data, o)[0]
        end = o + 4 + n
        if n == 0 or end > len(data) or data[end - 1] != 0:
            return None
        raw = data[o + 4 : end - 1]
        if b"\x00" in raw:
            return None
        child = raw.decode()
        o = end + (-(end - 4) % 8)
        if o + 56 + 288 + _TWIST_BYTES > len(data):
            return None  # truncated (rclpy refuses it)
        px, py, pz, qx, qy, qz, qw = _POSE7.unpack_from(data, o)
        cov = np.frombuffer(data, np.float64, 36, o + 56).copy()
    except (struct.error, ValueError, IndexError):  # short buffer, bad UTF-8
        return None
    return _Fields(
        header=_Fields(stamp=_Fields(sec=sec, nanosec=nanosec), frame_id=frame),
        child_frame_id=child,
        pose=_Fields(
            pose=_Fields(
                position=_Fields(x=px, y=py, z=pz),
                orientation=_Fields(x=qx, y=qy, z=qz, w=qw),
            ),
            covariance=cov,
        ),
    )


def read_odometry(data: bytes) -> Any:
    """A received serialized nav_msgs/Odometry: :func:`odometry_view`, or rclpy's
    deserialization when the view cannot read it. Raises ``conv.InvalidMessage`` with reason
    ``"bad_message"`` for what rclpy cannot deserialize either."""
    view = odometry_view(data)
    if view is not None:
        return view
    try:
        return deserialize_message(data, Odometry)
    except Exception as exc:  # rclpy's RMWError (or a TypeError for a non-bytes payload)
        raise conv.InvalidMessage(
            "bad_message", f"cannot deserialize {len(data)} bytes as nav_msgs/Odometry"
        ) from exc


_ZERO_TWIST = bytes(8 * (6 + 36))  # twist (linear, angular) and its covariance: all zero


def _cdr_string(data: list[bytes], offset: int, text: str) -> int:
    """Append a CDR string at absolute ``offset`` (aligned to 4 relative to the data after the
    4-byte encapsulation header, the same as absolute); returns the offset after it."""
    pad = -offset % 4
    raw = text.encode()
    data.append(b"\x00" * pad + _U32.pack(len(raw) + 1) + raw + b"\x00")
    return offset + pad + 4 + len(raw) + 1


def odometry_bytes(parent: str, child: str, stamp: float, ut: UncertainTransform) -> bytes:
    """The serialized nav_msgs/Odometry (plain CDR, little endian) that
    ``conv.fill_odometry`` on a fresh message and rclpy's serialization would give (the
    same field values: conv.seconds_to_stamp, conv.fill_pose, conv.transform_to_covariance;
    the twist zero), for ``Publisher.publish`` (which sends bytes as they are)."""
    st = _Fields(sec=0, nanosec=0)
    conv.seconds_to_stamp(stamp, st)
    pose = _Fields(position=_Fields(), orientation=_Fields())
    conv.fill_pose(ut.mean, pose)
    p, q = pose.position, pose.orientation
    data = [_CDR_LE + b"\x00\x00" + _STAMP.pack(st.sec, st.nanosec)]
    o = _cdr_string(data, 12, parent)
    o = _cdr_string(data, o, child)
    cov = np.ascontiguousarray(conv.transform_to_covariance(ut), dtype=np.float64)
    data.append(b"\x00" * (-(o - 4) % 8) + _POSE7.pack(p.x, p.y, p.z, q.x, q.y, q.z, q.w))
    data.append(cov.tobytes())
    data.append(_ZERO_TWIST)
    return b"".join(data)
