"""The fleet's wire format: a batch of one robot's measurements as bytes (no ROS).

A fleet node publishes its robot's measurements (:mod:`.fleet`: ``Odometry``,
``LandmarkReading``, ``RobotReading``) in batches, one batch per message (the ROS layer puts
the bytes in a ``std_msgs/msg/UInt8MultiArray``). All numbers are little-endian; floats are
IEEE 754 float64 (the values the sender's estimator uses, bit for bit).

Batch header (8 bytes)::

    0  2  magic     b"OF"
    2  1  version   WIRE_VERSION (1)
    3  1  flags     0 (reserved)
    4  2  robot     u16, the sender: every record's robot
    6  2  count     u16, the number of records that follow (1..MAX_RECORDS)

Records, one after another, each starting with (13 bytes)::

    0  1  kind      0 odometry, 1 landmark reading, 2 robot reading
    1  4  seq       u32, the measurement's sequence number (its id is (robot, seq))
    5  8  stamp     f64 [s]

then by kind: odometry (72 bytes) ``x, y, theta`` [m, rad] and the parent-convention
covariance's upper triangle ``xx, xy, xt, yy, yt, tt`` (9 f64); landmark reading
(41 + n bytes) ``n`` (u8, 1..255) and the landmark's name (n bytes of UTF-8), then ``x, y``
[m] in the base frame and the covariance's ``xx, xy, yy`` (5 f64); robot reading (42 bytes)
``observed`` (u16) then ``x, y`` and ``xx, xy, yy`` (5 f64).

A covariance travels as its upper triangle: the receiver gets the sender's matrix symmetrized
by its upper part (:func:`canonical` gives a measurement as every receiver decodes it; a node
feeds its own estimator that, so that every node holds the same measurements bit for bit).

Sizes: an odometry record is 85 bytes, a robot reading 55, a landmark reading 54 + its name.

Decoding refuses, with :class:`WireFormatError` (a ``FleetInputError``, so a ValueError) whose
``reason`` names the defect: a short or long buffer (``truncated``, ``trailing_bytes``), a
wrong ``bad_magic``, ``bad_version``, ``bad_flags``, ``bad_count``, an ``unknown_kind``, a
``bad_name`` (empty, not UTF-8), a ``non_finite`` value, a ``bad_covariance`` (odometry: not
positive semi-definite; readings: not positive definite). Whether the robot, landmark or
observed robot make sense for a fleet is the estimator's check (``FleetEstimator.add``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from orasis_uncertainty.estimation.fleet_measurements import (
    FleetInputError,
    LandmarkReading,
    Measurement,
    Odometry,
    RobotReading,
)

__all__ = [
    "EVERY_NODE",
    "HEADER_SIZE",
    "MAGIC",
    "MAX_RECORDS",
    "SYNC_MAGIC",
    "SYNC_VERSION",
    "WIRE_VERSION",
    "SyncMessage",
    "WireFormatError",
    "canonical",
    "decode_batch",
    "decode_record",
    "decode_sync",
    "encode_batch",
    "encode_record",
    "encode_records",
    "encode_sync",
    "odometry_poses",
    "record_head",
    "record_size",
]

MAGIC = b"OF"
WIRE_VERSION = 1
#: Most records in one batch (the u16 count field).
MAX_RECORDS = 65535
KIND_ODOMETRY, KIND_LANDMARK, KIND_ROBOT = 0, 1, 2

_HEADER = struct.Struct("<2sBBHH")
_RECORD = struct.Struct("<BId")
_ODOMETRY = struct.Struct("<9d")
_READING = struct.Struct("<5d")
_NAME_LENGTH = struct.Struct("<B")
_OBSERVED = struct.Struct("<H")
HEADER_SIZE = _HEADER.size
_MAX_U16 = 0xFFFF
_MAX_U32 = 0xFFFFFFFF
_ODOMETRY_UPPER = np.triu_indices(3)
_READING_UPPER = np.triu_indices(2)


class WireFormatError(FleetInputError):
    """Bytes that are not a valid fleet batch; ``reason`` is a short key naming the defect."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def record_size(m: Measurement) -> int:
    """The bytes of ``m``'s record."""
    if isinstance(m, Odometry):
        return _RECORD.size + _ODOMETRY.size
    if isinstance(m, LandmarkReading):
        name = m.landmark.encode("utf-8")
        return _RECORD.size + _NAME_LENGTH.size + len(name) + _READING.size
    return _RECORD.size + _OBSERVED.size + _READING.size


def encode_record(m: Measurement) -> bytes:
    """The record of ``m`` (its robot goes in the batch header, not the record).

    WireFormatError if it cannot be written (a number out of its field's range, a landmark
    name that is empty or longer than 255 bytes in UTF-8, not a measurement).
    """
    if not 0 <= int(m.seq) <= _MAX_U32:
        raise WireFormatError("bad_seq", f"seq {m.seq} does not fit a u32")
    if isinstance(m, Odometry):
        cov = np.asarray(m.cov, dtype=float)
        return _RECORD.pack(KIND_ODOMETRY, int(m.seq), float(m.stamp)) + _ODOMETRY.pack(
            *np.asarray(m.pose, float), *cov[_ODOMETRY_UPPER]
        )
    if isinstance(m, LandmarkReading):
        name = m.landmark.encode("utf-8")
        if not 1 <= len(name) <= 255:
            raise WireFormatError("bad_name", f"landmark name of {len(name)} bytes (1..255)")
        head = _RECORD.pack(KIND_LANDMARK, int(m.seq), float(m.stamp))
        head += _NAME_LENGTH.pack(len(name)) + name
    elif isinstance(m, RobotReading):
        if not 0 <= int(m.observed) <= _MAX_U16:
            raise WireFormatError("bad_robot", f"observed robot {m.observed} is not a u16")
        head = _RECORD.pack(KIND_ROBOT, int(m.seq), float(m.stamp))
        head += _OBSERVED.pack(int(m.observed))
    else:
        raise WireFormatError("unknown_kind", f"not a fleet measurement: {type(m).__name__}")
    cov = np.asarray(m.cov, dtype=float)
    return head + _READING.pack(*np.asarray(m.point, dtype=float), *cov[_READING_UPPER])


def decode_record(record: bytes, robot: int) -> Measurement:
    """The measurement of robot ``robot`` that ``record`` (one whole record) holds;
    WireFormatError as :func:`decode_batch`."""
    m, at = _read_record(bytes(record), 0, int(robot), "record")
    if at != len(record):
        raise WireFormatError("trailing_bytes", f"{len(record) - at} bytes after the record")
    return m


def record_head(record: bytes) -> tuple[int, int, float]:
    """(kind, seq, stamp) of a record written by :func:`encode_record` (not checked)."""
    kind, seq, stamp = _RECORD.unpack_from(record, 0)
    return int(kind), int(seq), float(stamp)


_ODOMETRY_DTYPE = np.dtype([("kind", "u1"), ("seq", "<u4"), ("stamp", "<f8"), ("values", "<f8", 9)])


def odometry_poses(records: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (N,), poses (N, 3)) of odometry records (each from :func:`encode_record`), in
    the order given. Cost: one pass over the bytes."""
    if not records:
        return np.zeros(0), np.zeros((0, 3))
    rows = np.frombuffer(b"".join(records), dtype=_ODOMETRY_DTYPE)
    return rows["stamp"].astype(float), rows["values"][:, :3].astype(float)


def encode_batch(robot: int, measurements: Sequence[Measurement]) -> bytes:
    """The batch of robot ``robot``'s ``measurements`` (1..MAX_RECORDS of them, in order).

    WireFormatError if a measurement cannot be written (another robot, a number out of its
    field's range, a landmark name that is empty or longer than 255 bytes in UTF-8).
    """
    if not 0 <= int(robot) <= _MAX_U16:
        raise WireFormatError("bad_robot", f"robot {robot} does not fit a u16")
    if not 1 <= len(measurements) <= MAX_RECORDS:
        raise WireFormatError("bad_count", f"{len(measurements)} records (1..{MAX_RECORDS})")
    parts = [_HEADER.pack(MAGIC, WIRE_VERSION, 0, int(robot), len(measurements))]
    for m in measurements:
        if int(m.robot) != int(robot):
            raise WireFormatError("bad_robot", f"a measurement of robot {m.robot} in {robot}'s")
        parts.append(encode_record(m))
    return b"".join(parts)


def encode_records(robot: int, records: Sequence[bytes]) -> bytes:
    """The batch of robot ``robot``'s ``records`` (each from :func:`encode_record`)."""
    if not 1 <= len(records) <= MAX_RECORDS:
        raise WireFormatError("bad_count", f"{len(records)} records (1..{MAX_RECORDS})")
    return _HEADER.pack(MAGIC, WIRE_VERSION, 0, int(robot), len(records)) + b"".join(records)


def canonical(m: Measurement) -> Measurement:
    """``m`` as it is decoded from the wire (its covariance symmetrized by its upper part)."""
    return decode_batch(encode_batch(int(m.robot), [m]))[1][0]


def _symmetric(upper: tuple[float, ...], n: int) -> np.ndarray:
    c = np.zeros((n, n))
    c[np.triu_indices(n)] = upper
    return c + np.triu(c, 1).T


def _check_covariance(c: np.ndarray, definite: bool, where: str) -> None:
    scale = max(float(np.abs(c).max()), 1e-300)
    shift = 0.0 if definite else 1e-9 * scale
    try:  # a Cholesky factorization exists exactly for positive definite matrices
        np.linalg.cholesky(c + np.eye(len(c)) * shift)
    except np.linalg.LinAlgError:
        kind = "definite" if definite else "semi-definite"
        raise WireFormatError("bad_covariance", f"{where}: not positive {kind}") from None


def decode_batch(data: bytes | bytearray | memoryview) -> tuple[int, list[Measurement]]:
    """(sender robot, its measurements) of a batch; WireFormatError if the bytes are not one
    (see the module docstring). Cost: linear in the bytes."""
    buf = bytes(data)
    if len(buf) < HEADER_SIZE:
        raise WireFormatError("truncated", f"{len(buf)} bytes, shorter than the header")
    magic, version, flags, robot, count = _HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise WireFormatError("bad_magic", f"magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != WIRE_VERSION:
        raise WireFormatError("bad_version", f"version {version}, this reads {WIRE_VERSION}")
    if flags != 0:
        raise WireFormatError("bad_flags", f"flags {flags:#04x}, expected 0")
    if count == 0:
        raise WireFormatError("bad_count", "a batch of no records")
    out: list[Measurement] = []
    at = HEADER_SIZE
    for i in range(count):
        m, at = _read_record(buf, at, robot, f"record {i}")
        out.append(m)
    if at != len(buf):
        raise WireFormatError("trailing_bytes", f"{len(buf) - at} bytes after record {count - 1}")
    return robot, out


def _take(buf: bytes, at: int, n: int, where: str, what: str) -> int:
    """The offset after ``n`` bytes at ``at``; WireFormatError if the buffer ends first."""
    if at + n > len(buf):
        raise WireFormatError("truncated", f"{where}: the buffer ends in its {what}")
    return at + n


def _read_record(buf: bytes, at: int, robot: int, where: str) -> tuple[Measurement, int]:
    """The record at ``at`` and the offset after it."""
    end = _take(buf, at, _RECORD.size, where, "header")
    kind, seq, stamp = _RECORD.unpack_from(buf, at)
    at = end
    if kind == KIND_ODOMETRY:
        end = _take(buf, at, _ODOMETRY.size, where, "odometry")
        values = _ODOMETRY.unpack_from(buf, at)
        _finite((stamp, *values), where)
        cov = _symmetric(values[3:], 3)
        _check_covariance(cov, definite=False, where=f"{where} (odometry)")
        return Odometry(robot, seq, stamp, np.array(values[:3]), cov), end
    label: str | int
    if kind == KIND_LANDMARK:
        at = _take(buf, at, 1, where, "name")
        n = buf[at - 1]
        if n == 0 or at + n > len(buf):
            raise WireFormatError("bad_name", f"{where}: a name of {n} bytes does not fit")
        try:
            label = buf[at : at + n].decode("utf-8")
        except UnicodeDecodeError:
            raise WireFormatError("bad_name", f"{where}: the name is not UTF-8") from None
        at += n
    elif kind == KIND_ROBOT:
        end = _take(buf, at, _OBSERVED.size, where, "robot")
        (label,) = _OBSERVED.unpack_from(buf, at)
        at = end
    else:
        raise WireFormatError("unknown_kind", f"{where}: kind {kind} (0, 1 or 2)")
    end = _take(buf, at, _READING.size, where, "reading")
    values = _READING.unpack_from(buf, at)
    _finite((stamp, *values), where)
    cov = _symmetric(values[2:], 2)
    _check_covariance(cov, definite=True, where=f"{where} (reading)")
    point = np.array(values[:2])
    if isinstance(label, str):
        return LandmarkReading(robot, seq, stamp, label, point, cov), end
    return RobotReading(robot, seq, stamp, label, point, cov), end


def _finite(values: tuple[float, ...], where: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise WireFormatError("non_finite", f"{where}: a value is NaN or infinite")


# ---------------------------------------------------------------------------------- sync
#: Magic of a sync message (an announcement or a request; docs/fleet.md).
SYNC_MAGIC = b"OS"
SYNC_VERSION = 1
#: The target of an announcement: every node.
EVERY_NODE = 0xFFFF
SYNC_KINDS = ("announce", "request", "answer")
_SYNC_HEADER = struct.Struct("<2sBBHHH")
_RANGE = struct.Struct("<HII")


@dataclass(frozen=True)
class SyncMessage:
    """An announcement (``kind`` "announce": the ids ``sender`` holds), a request ("request":
    the ids ``sender`` asks ``target`` for) or an answer ("answer": ``sender``'s reply to
    ``target``, ``batch`` the bytes of one batch, :func:`decode_batch`); ``ranges`` are
    (robot, first, last) inclusive seq ranges (none in an answer)."""

    kind: str
    sender: int
    target: int
    ranges: tuple[tuple[int, int, int], ...] = ()
    batch: bytes = b""


def encode_sync(message: SyncMessage) -> bytes:
    """The bytes of a sync message (header 10 bytes, then 10 bytes per range, or an answer's
    batch); WireFormatError if a field does not fit."""
    if message.kind not in SYNC_KINDS:
        raise WireFormatError("unknown_kind", f"sync kind {message.kind!r} ({SYNC_KINDS})")
    for value in (message.sender, message.target):
        if not 0 <= int(value) <= _MAX_U16:
            raise WireFormatError("bad_robot", f"robot {value} does not fit a u16")
    if len(message.ranges) > _MAX_U16:
        raise WireFormatError("bad_count", f"{len(message.ranges)} ranges (at most {_MAX_U16})")
    parts = [
        _SYNC_HEADER.pack(
            SYNC_MAGIC,
            SYNC_VERSION,
            SYNC_KINDS.index(message.kind),
            int(message.sender),
            int(message.target),
            len(message.ranges),
        )
    ]
    for robot, first, last in message.ranges:
        if not (0 <= robot <= _MAX_U16 and 0 <= first <= last <= _MAX_U32):
            raise WireFormatError("bad_range", f"range (robot {robot}, {first} .. {last})")
        parts.append(_RANGE.pack(int(robot), int(first), int(last)))
    if message.kind == "answer":
        if message.ranges:
            raise WireFormatError("bad_count", "an answer holds a batch, not ranges")
        parts.append(bytes(message.batch))
    return b"".join(parts)


def decode_sync(data: bytes | bytearray | memoryview) -> SyncMessage:
    """The sync message of ``data``; WireFormatError (``truncated``, ``trailing_bytes``,
    ``bad_magic``, ``bad_version``, ``unknown_kind``, ``bad_range``: first after last,
    ``bad_count``: ranges in an answer). An answer's batch is not decoded here."""
    buf = bytes(data)
    if len(buf) < _SYNC_HEADER.size:
        raise WireFormatError("truncated", f"{len(buf)} bytes, shorter than the sync header")
    magic, version, kind, sender, target, count = _SYNC_HEADER.unpack_from(buf, 0)
    if magic != SYNC_MAGIC:
        raise WireFormatError("bad_magic", f"magic {bytes(magic)!r}, expected {SYNC_MAGIC!r}")
    if version != SYNC_VERSION:
        raise WireFormatError("bad_version", f"sync version {version}, this reads {SYNC_VERSION}")
    if kind >= len(SYNC_KINDS):
        raise WireFormatError("unknown_kind", f"sync kind {kind} (0, 1 or 2)")
    if SYNC_KINDS[kind] == "answer":
        if count:
            raise WireFormatError("bad_count", f"an answer with {count} ranges")
        return SyncMessage("answer", sender, target, (), buf[_SYNC_HEADER.size :])
    end = _SYNC_HEADER.size + count * _RANGE.size
    if len(buf) < end:
        raise WireFormatError("truncated", f"{count} ranges need {end} bytes, got {len(buf)}")
    if len(buf) > end:
        raise WireFormatError("trailing_bytes", f"{len(buf) - end} bytes after the ranges")
    ranges = tuple(
        _RANGE.unpack_from(buf, _SYNC_HEADER.size + k * _RANGE.size) for k in range(count)
    )
    for robot, first, last in ranges:
        if first > last:
            raise WireFormatError("bad_range", f"robot {robot}: first {first} after last {last}")
    return SyncMessage(SYNC_KINDS[kind], sender, target, ranges)
