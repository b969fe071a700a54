"""The fleet wire format (``estimation.fleet_wire``): batches round-trip bit for bit, every
defect is refused with a WireFormatError naming it, and seeded mutations of valid batches never
crash the decoder (they decode or are refused)."""

from __future__ import annotations

import dataclasses
import functools
import math
import struct

import numpy as np
import pytest

from orasis_uncertainty.estimation.fleet import (
    FleetEstimator,
    FleetInputError,
    LandmarkReading,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.estimation.fleet_wire import (
    HEADER_SIZE,
    WIRE_VERSION,
    WireFormatError,
    canonical,
    decode_batch,
    encode_batch,
    record_size,
)
from orasis_uncertainty.simulation.fleet_scene import FleetSceneConfig, simulate_fleet

SCENE = FleetSceneConfig(duration=20.0)


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


@functools.cache
def _scene():
    return simulate_fleet(SCENE)


def _robot_stream(robot: int):
    return [m for m in _scene().measurements if m.robot == robot]


def _valid_batch() -> bytes:
    mine = _robot_stream(1)
    kinds = [next(m for m in mine if isinstance(m, k)) for k in (Odometry, LandmarkReading)]
    kinds.append(next(m for m in mine if isinstance(m, RobotReading)))
    return encode_batch(1, kinds)


def test_every_measurement_of_a_simulated_robot_round_trips_bit_for_bit():
    mine = _robot_stream(2)
    assert {type(m) for m in mine} == {Odometry, LandmarkReading, RobotReading}
    data = encode_batch(2, mine)
    assert len(data) == HEADER_SIZE + sum(record_size(m) for m in mine)
    robot, back = decode_batch(data)
    assert robot == 2
    assert len(back) == len(mine)
    for a, b in zip(mine, back, strict=True):
        # a covariance travels as its upper triangle: the sender's, symmetrized by it
        upper = np.triu(a.cov)
        assert _same(dataclasses.replace(a, cov=upper + np.triu(upper, 1).T), b)
        assert _same(canonical(a), b)
    assert encode_batch(2, back) == data
    # what a node feeds its own estimator (canonical) and what its peers decode are the same
    # measurements: the decoded stream is all duplicates
    est = FleetEstimator(_scene().fleet_config())
    for m in mine:
        est.add(canonical(m))
    assert not any(est.add(m) for m in back)
    assert est.duplicates == len(mine)


def test_record_sizes_are_the_documented_ones():
    odo, lm, rr = decode_batch(_valid_batch())[1]
    assert record_size(odo) == 85
    assert record_size(rr) == 55
    assert record_size(lm) == 54 + len(lm.landmark.encode())


def _patched(data: bytes, offset: int, fmt: str, value) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, offset, value)
    return bytes(out)


def _defects():
    good = _valid_batch()
    first = HEADER_SIZE  # the odometry record
    odo_values = first + 13
    second = first + 85  # the landmark record
    name_len = good[second + 13]
    lm_values = second + 14 + name_len
    return {
        "truncated": [good[:5], good[:-1], good[: HEADER_SIZE + 3]],
        "trailing_bytes": [good + b"\x00"],
        "bad_magic": [b"XX" + good[2:]],
        "bad_version": [_patched(good, 2, "<B", WIRE_VERSION + 1)],
        "bad_flags": [_patched(good, 3, "<B", 1)],
        "bad_count": [_patched(good, 6, "<H", 0)],
        "unknown_kind": [_patched(good, first, "<B", 7)],
        "non_finite": [
            _patched(good, first + 5, "<d", math.nan),
            _patched(good, odo_values, "<d", math.inf),
            _patched(good, lm_values, "<d", math.nan),
        ],
        "bad_covariance": [
            _patched(good, odo_values + 8 * 3, "<d", -1.0),  # xx < 0
            _patched(good, lm_values + 8 * 2, "<d", 0.0),  # reading xx = 0: not definite
            _patched(good, lm_values + 8 * 3, "<d", 1e6),  # |xy| > sqrt(xx yy)
        ],
        "bad_name": [
            _patched(good, second + 13, "<B", 0),
            _patched(good, second + 14, "<B", 0xFF),
        ],
    }


REASONS = (
    "truncated",
    "trailing_bytes",
    "bad_magic",
    "bad_version",
    "bad_flags",
    "bad_count",
    "unknown_kind",
    "non_finite",
    "bad_covariance",
    "bad_name",
)


def test_the_defect_list_covers_every_reason():
    assert set(_defects()) == set(REASONS)


@pytest.mark.parametrize("reason", REASONS)
def test_each_defect_is_refused_naming_it(reason):
    for data in _defects()[reason]:
        with pytest.raises(WireFormatError) as info:
            decode_batch(data)
        assert info.value.reason == reason
        assert reason in str(info.value)
    assert issubclass(WireFormatError, FleetInputError)
    assert issubclass(WireFormatError, ValueError)


def test_unwritable_measurements_are_refused_by_the_encoder():
    odo, lm, rr = decode_batch(_valid_batch())[1]

    with pytest.raises(WireFormatError, match="bad_robot"):
        encode_batch(2, [odo])
    with pytest.raises(WireFormatError, match="bad_count"):
        encode_batch(1, [])
    with pytest.raises(WireFormatError, match="bad_seq"):
        encode_batch(1, [dataclasses.replace(odo, seq=2**32)])
    with pytest.raises(WireFormatError, match="bad_name"):
        encode_batch(1, [dataclasses.replace(lm, landmark="x" * 256)])
    with pytest.raises(WireFormatError, match="bad_robot"):
        encode_batch(1, [dataclasses.replace(rr, observed=70000)])


def test_seeded_mutations_never_crash_the_decoder():
    """2000 mutated batches (byte flips, insertions, deletions, truncations; seed 16): each
    decodes or is refused with a WireFormatError, and what decodes is a list of measurements
    that re-encode to the same bytes."""
    good = _valid_batch()
    rng = np.random.default_rng(16)
    refused = decoded = 0
    for _ in range(2000):
        data = bytearray(good)
        for _k in range(int(rng.integers(1, 4))):
            op = int(rng.integers(4))
            at = int(rng.integers(len(data))) if data else 0
            if op == 0 and data:
                data[at] = int(rng.integers(256))
            elif op == 1:
                data[at:at] = bytes(
                    rng.integers(0, 256, size=int(rng.integers(1, 9)), dtype=np.uint8)
                )
            elif op == 2 and data:
                del data[at : at + int(rng.integers(1, 9))]
            else:
                data = data[:at]
        try:
            robot, ms = decode_batch(bytes(data))
        except WireFormatError:
            refused += 1
            continue
        decoded += 1
        assert encode_batch(robot, ms) == bytes(data)
    assert refused > 1000  # most mutations break a batch ...
    assert decoded > 0  # ... some (a changed value) leave a valid one


def test_the_outbox_releases_in_stamp_order_behind_the_newest_odometry_and_refuses_late():
    from orasis_uncertainty.estimation.fleet_outbox import FleetOutbox

    odo, lm, _rr = decode_batch(_valid_batch())[1]
    box = FleetOutbox(reorder_delay=0.5)

    def at(m, t):
        return dataclasses.replace(m, stamp=t)

    # a reading and odometry out of order, then odometry far enough ahead
    assert box.push(at(odo, 1.0)) and box.push(at(lm, 1.0)) and box.push(at(odo, 0.9))
    assert box.release() == []  # nothing is 0.5 s behind the newest odometry (1.0)
    assert box.push(at(odo, 1.5))
    got = box.release()
    assert [(type(m), m.stamp) for m in got] == [
        (Odometry, 0.9),
        (Odometry, 1.0),
        (LandmarkReading, 1.0),
    ]
    assert not box.push(at(lm, 1.0))  # behind what was released: refused, counted
    assert box.late == 1
    assert [m.stamp for m in box.release(flush=True)] == [1.5]
    with pytest.raises(FleetInputError):
        FleetOutbox(reorder_delay=math.nan)
