"""The fleet node's log file: every measurement it holds, in wire form (no ROS).

A fleet node saves its estimator's measurement log to a file (on shutdown and on its save
service) and, started again with that file, rebuilds the same estimator from it: the map is a
function of the measurements. Layout (little-endian)::

    0  5  magic     b"OFLOG"
    5  1  version   LOG_VERSION (1)
    6  2  n         u16, the fleet's robot count
    8  2n robots    u16 each, the fleet's robots in the configured order

then batches (:mod:`.fleet_wire`, version 1), each preceded by its length (u32): per robot its
measurements in seq order, at most ``MAX_RECORDS`` a batch. Written atomically (a ``.tmp``
beside it, then renamed).

:func:`load_fleet_log` refuses a file that is not one (:class:`FleetLogFileError`, a
ValueError naming the file and the defect: short, bad magic or version, a batch that does not
decode, another fleet, a measurement the estimator refuses); it only reads the file.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

from orasis_uncertainty.estimation.fleet import FleetConfig, FleetEstimator, FleetInputError
from orasis_uncertainty.estimation.fleet_wire import (
    MAX_RECORDS,
    WireFormatError,
    decode_batch,
    encode_records,
)

__all__ = ["LOG_MAGIC", "LOG_VERSION", "FleetLogFileError", "load_fleet_log", "save_fleet_log"]

LOG_MAGIC = b"OFLOG"
LOG_VERSION = 1
_HEAD = struct.Struct("<5sBH")
_LENGTH = struct.Struct("<I")


class FleetLogFileError(FleetInputError):
    """A fleet log file refused (it is left as it is)."""


def log_bytes(est: FleetEstimator) -> bytes:
    """The file's bytes of ``est``'s log."""
    robots = [int(r) for r in est.config.robots]
    parts = [
        _HEAD.pack(LOG_MAGIC, LOG_VERSION, len(robots)),
        struct.pack(f"<{len(robots)}H", *robots),
    ]
    for r in robots:
        for first, last in est.held_ranges(r):
            records = est.records(r, first, last)
            for i in range(0, len(records), MAX_RECORDS):
                batch = encode_records(r, records[i : i + MAX_RECORDS])
                parts.append(_LENGTH.pack(len(batch)))
                parts.append(batch)
    return b"".join(parts)


def save_fleet_log(path: str | os.PathLike[str], est: FleetEstimator) -> int:
    """Write ``est``'s log to ``path`` atomically; the bytes written. OSError if it cannot."""
    target = Path(path)
    data = log_bytes(est)
    tmp = target.with_name(target.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, target)
    return len(data)


def load_fleet_log(path: str | os.PathLike[str], config: FleetConfig) -> FleetEstimator:
    """A new estimator of ``config`` holding the log of the file ``path``, applied as far as
    its watermark allows (the rest buffered, as before the save).

    FleetLogFileError (naming the file) if the file is not a log of this fleet; OSError if it
    cannot be read. Cost: the whole log's replay.
    """
    where = str(path)
    data = Path(path).read_bytes()

    def refuse(detail: str) -> FleetLogFileError:
        return FleetLogFileError(f"fleet log {where}: {detail}")

    if len(data) < _HEAD.size:
        raise refuse(f"{len(data)} bytes, shorter than the header")
    magic, version, n = _HEAD.unpack_from(data, 0)
    if magic != LOG_MAGIC:
        raise refuse(f"magic {bytes(magic)!r}, expected {LOG_MAGIC!r} (not a fleet log)")
    if version != LOG_VERSION:
        raise refuse(f"version {version}, this reads {LOG_VERSION}")
    at = _HEAD.size + 2 * n
    if len(data) < at:
        raise refuse("the robot list is cut short")
    robots = struct.unpack_from(f"<{n}H", data, _HEAD.size)
    if tuple(robots) != tuple(int(r) for r in config.robots):
        raise refuse(f"it is the log of fleet {list(robots)}, this fleet is {list(config.robots)}")
    est = FleetEstimator(config)
    k = 0
    while at < len(data):
        if at + _LENGTH.size > len(data):
            raise refuse(f"batch {k}: its length is cut short")
        (size,) = _LENGTH.unpack_from(data, at)
        at += _LENGTH.size
        if at + size > len(data):
            raise refuse(f"batch {k}: {size} bytes announced, {len(data) - at} left")
        try:
            sender, measurements = decode_batch(data[at : at + size])
        except WireFormatError as exc:
            raise refuse(f"batch {k}: {exc}") from None
        for m in measurements:
            try:
                est.add(m, apply=False)
            except FleetInputError as exc:
                raise refuse(f"batch {k} (robot {sender}, seq {m.seq}): {exc}") from None
        at += size
        k += 1
    est.apply_due()
    return est
