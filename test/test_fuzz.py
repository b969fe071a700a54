"""Fuzz suite: the CDR reader, the conversions and the estimator under generated
hostile input. Properties:

- no exception escapes but the documented refusal (``InvalidMessage`` from the reader and
  the conversions; the estimator returns a refused ``Outcome``);
- the CDR reader refuses exactly what rclpy's deserializer refuses, and reads the same
  fields when both accept (a differential test on mutated serialized messages);
- a refused input leaves the store bitwise unchanged (``store_state``);
- nothing non-finite reaches an output (accepted transforms, published covariances, estimates).

Each property is checked twice: on hypothesis examples (``ORASIS_FUZZ_EXAMPLES``, default
150; derandomized, no example database; a failure shrinks to its smallest input) and on a
seeded random stream of the same kinds of input (``ORASIS_FUZZ_INPUTS``, default 2000, about
50 times faster per input). ``ORASIS_FUZZ_INPUTS=100000 python -m pytest test/test_fuzz.py
-s -k seeded`` runs 1e5 inputs per entry point. Every test prints the inputs it checked.
"""

from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig  # noqa: E402
from orasis_uncertainty.geometry.se2 import SE2  # noqa: E402
from orasis_uncertainty.mapping.persistence import states_equal, store_state  # noqa: E402
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform  # noqa: E402

EXAMPLES = int(os.environ.get("ORASIS_FUZZ_EXAMPLES", "150"))
INPUTS = int(os.environ.get("ORASIS_FUZZ_INPUTS", "2000"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)

# Floats a hostile publisher would send: extremes, specials, ordinary values.
SPECIAL = [0.0, -0.0, 1.0, -1.0, 1e-300, -1e-300, 1e308, -1e308, math.inf, -math.inf, math.nan]
hostile_float = st.one_of(
    st.sampled_from(SPECIAL),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-10.0, 10.0),
)
NAMES = ["base_link", "odom", "B1", "B2", "B3", "lidar", "", "a,b", "\x00keyframe:0", "__x"]
name = st.one_of(st.sampled_from(NAMES), st.text(max_size=12))


def _report(capsys, what: str, count: int) -> None:
    with capsys.disabled():
        print(f"\nfuzz: {what}: {count} inputs")


# -- the CDR reader against rclpy ------------------------------------------------------------


def _base_messages() -> list[bytes]:
    pytest.importorskip("rclpy")
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message

    out = []
    for parent, child, cov in (
        ("base_link", "B1", True),
        ("odom", "beacon_with_a_longer_name", False),
        ("a", "bb", False),
    ):
        m = Odometry()
        m.header.frame_id = parent
        m.child_frame_id = child
        m.header.stamp.sec = 1234
        m.header.stamp.nanosec = 5678
        m.pose.pose.position.x = 1.5
        m.pose.pose.orientation.w = 1.0
        c = np.zeros(36)
        if cov:
            c[::7] = np.arange(1.0, 7.0)
        m.pose.covariance = c
        m.twist.twist.linear.x = 3.0
        out.append(serialize_message(m))
    return out


U32_AT = [12, 16, 20, 24, 28, 32]
U32_VALUES = [0, 1, 2, 3, 255, 2**31, 2**32 - 1]
HEADERS = [b"\x00\x00", b"\x00\x01", b"\x00\x03", b"\x01\x00", b"\x00\x07"]


@st.composite
def mutated(draw) -> bytes:
    data = bytearray(draw(st.sampled_from(BASES)))
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "byte", "truncate", "extend", "u32", "header"]))
        if kind == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "byte" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
        elif kind == "truncate":
            del data[draw(st.integers(0, len(data))) :]
        elif kind == "extend":
            data += draw(st.binary(max_size=64))
        elif kind == "u32" and len(data) >= 4:
            i = draw(st.sampled_from([*U32_AT, draw(st.integers(0, len(data) - 4))]))
            if i + 4 <= len(data):
                value = draw(st.sampled_from(U32_VALUES) | st.integers(0, 2**32 - 1))
                struct.pack_into("<I", data, i, value)
        elif kind == "header" and len(data) >= 4:
            data[:2] = draw(st.sampled_from(HEADERS))
    return bytes(data)


BASES: list[bytes] = []


def _fields(msg) -> tuple:
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    cov = np.asarray(msg.pose.covariance, dtype=np.float64).tobytes()
    vals = struct.pack("<7d", p.x, p.y, p.z, o.x, o.y, o.z, o.w)
    return (
        msg.header.stamp.sec,
        msg.header.stamp.nanosec,
        msg.header.frame_id,
        msg.child_frame_id,
        vals,
        cov,
    )


def check_cdr(data: bytes, seen: dict) -> None:
    """The reader refuses (bad_message) exactly what rclpy refuses, reads what it reads."""
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message

    from orasis_uncertainty.ros import conversions as conv
    from orasis_uncertainty.ros.odometry_cdr import odometry_view, read_odometry

    seen["n"] += 1
    try:
        ref = deserialize_message(data, Odometry)
    except Exception:
        ref = None
    reason = None
    try:
        got = read_odometry(data)
    except conv.InvalidMessage as exc:
        reason, got = exc.reason, None
    if got is None:
        assert reason == "bad_message"
        assert ref is None, "the reader refused what rclpy reads"
        seen["refused"] += 1
        return
    assert ref is not None, "the reader accepted what rclpy refuses"
    assert _fields(got) == _fields(ref)
    seen["view"] += odometry_view(data) is not None


def _cdr_seen() -> dict:
    pytest.importorskip("rclpy")
    BASES[:] = _base_messages()
    return {"n": 0, "view": 0, "refused": 0}


def _cdr_report(capsys, how: str, seen: dict) -> None:
    what = f"CDR reader vs rclpy, {how} ({seen['refused']} refused, {seen['view']} by the view)"
    _report(capsys, what, seen["n"])


def test_cdr_reader_refuses_exactly_what_rclpy_refuses(capsys):
    seen = _cdr_seen()

    @FUZZ
    @given(mutated())
    def check(data: bytes) -> None:
        check_cdr(data, seen)

    check()
    _cdr_report(capsys, "hypothesis", seen)
    assert seen["n"] >= min(EXAMPLES, 100)


def seeded_mutation(rng: np.random.Generator) -> bytes:
    data = bytearray(BASES[rng.integers(len(BASES))])
    for _ in range(rng.integers(1, 5)):
        kind = rng.integers(6)
        if kind == 0 and data:
            data[rng.integers(len(data))] ^= 1 << int(rng.integers(8))
        elif kind == 1 and data:
            data[rng.integers(len(data))] = int(rng.integers(256))
        elif kind == 2:
            del data[rng.integers(len(data) + 1) :]
        elif kind == 3:
            data += rng.bytes(int(rng.integers(65)))
        elif kind == 4 and len(data) >= 4:
            i = int(rng.choice([*U32_AT, int(rng.integers(len(data) - 3))]))
            if i + 4 <= len(data):
                value = U32_VALUES[rng.integers(len(U32_VALUES))] if rng.random() < 0.5 else None
                value = int(rng.integers(2**32)) if value is None else value
                struct.pack_into("<I", data, i, value)
        elif kind == 5 and len(data) >= 4:
            data[:2] = HEADERS[rng.integers(len(HEADERS))]
    return bytes(data)


def test_seeded_cdr_reader_refuses_exactly_what_rclpy_refuses(capsys):
    seen = _cdr_seen()
    rng = np.random.default_rng(1)
    for _ in range(INPUTS):
        check_cdr(seeded_mutation(rng), seen)
    _cdr_report(capsys, "seeded", seen)
    assert seen["n"] == INPUTS


# -- the conversions --------------------------------------------------------------------------


class _Obj:
    def __init__(self, **kw) -> None:
        self.__dict__.update(kw)


VALID_NAMES = ["base_link", "odom", "B1", "beacon_7", "robot1/lidar"]


@st.composite
def messages(draw):
    """Odometry-like messages, each field valid 4 times in 5 and hostile otherwise."""

    def valid() -> bool:
        return draw(st.integers(0, 4)) > 0

    def number(lo: float = -50.0, hi: float = 50.0) -> float:
        return draw(st.floats(lo, hi)) if valid() else draw(hostile_float)

    def frame() -> str:
        return draw(st.sampled_from(VALID_NAMES)) if valid() else draw(name)

    def cov() -> np.ndarray:
        kind = draw(st.sampled_from(["diag", "random", "zero", "hostile", "not_measured"]))
        c = np.zeros(36)
        if kind == "diag" or (kind == "hostile" and valid()):
            c[::7] = [draw(st.floats(1e-6, 1e3)) for _ in range(6)]
        elif kind == "random":
            a = np.array([draw(st.floats(-3, 3)) for _ in range(36)]).reshape(6, 6)
            c = (a @ a.T + np.eye(6) * draw(st.floats(0, 1))).ravel()
            c *= draw(st.sampled_from([1e-300, 1e-12, 1e-3, 1.0, 1e12]))
        elif kind == "hostile":
            c = np.array([draw(hostile_float) for _ in range(36)])
        elif kind == "not_measured":
            c[::7] = [draw(st.sampled_from([0.04, 0.5, 1e6, -1.0, 1e9])) for _ in range(6)]
        return c

    if valid():
        yaw = draw(st.floats(-4.0, 4.0))
        tilt = draw(st.sampled_from([0.0, 0.0, 0.01, 0.2, math.pi]))
        q = [math.sin(tilt / 2), 0.0, math.sin(yaw / 2) * math.cos(tilt / 2), 0.0]
        q[3] = math.cos(yaw / 2) * math.cos(tilt / 2)
        n = math.sqrt(sum(v * v for v in q))
        q = [v / n for v in q]
    else:
        q = [draw(hostile_float) for _ in range(4)]
    pose = _Obj(
        position=_Obj(x=number(), y=number(), z=number()),
        orientation=_Obj(x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    if valid():
        stamp = _Obj(sec=draw(st.integers(1, 2**31 - 1)), nanosec=draw(st.integers(0, 10**9 - 1)))
    else:
        sec = draw(st.integers(-(2**31), 2**31 - 1))
        stamp = _Obj(sec=sec, nanosec=draw(st.integers(0, 2**32 - 1)))
    return _Obj(
        header=_Obj(stamp=stamp, frame_id=frame()),
        child_frame_id=frame(),
        pose=_Obj(pose=pose, covariance=cov()),
    )


def _finite_transform(ut: UncertainTransform) -> None:
    m = ut.mean.to_array() if isinstance(ut.mean, SE2) else ut.mean.matrix()
    assert np.isfinite(m).all()
    M = ut.information if ut.is_partial else ut.cov
    assert np.isfinite(np.asarray(M)).all()


def check_message(msg, dim: int, seen: dict) -> None:
    """A refusal is an InvalidMessage with a documented reason; an accepted message gives a
    finite relation and a finite published covariance."""
    from orasis_uncertainty.ros import conversions as conv

    seen["n"] += 1
    default = np.eye(3 if dim == 2 else 6) * 0.1
    reason = None
    try:
        rel = conv.odometry_to_relation(msg, dim, default)
    except conv.InvalidMessage as exc:
        rel, reason = None, exc.reason
    if rel is None:
        assert reason in conv.REASONS, reason
        return
    seen["accepted"] += 1
    assert math.isfinite(rel.stamp) and rel.stamp > 0
    _finite_transform(rel.transform)
    assert np.isfinite(conv.transform_to_covariance(rel.transform)).all()


@pytest.mark.parametrize("dim", [2, 3])
def test_conversions_refuse_with_a_reason_and_never_output_non_finite(capsys, dim):
    seen = {"n": 0, "accepted": 0}

    @FUZZ
    @given(messages())
    def check(msg) -> None:
        check_message(msg, dim, seen)

    check()
    _report(capsys, f"conversions {dim}D, hypothesis ({seen['accepted']} accepted)", seen["n"])


def _hostile(rng: np.random.Generator) -> float:
    r = rng.random()
    if r < 0.5:
        return SPECIAL[rng.integers(len(SPECIAL))]
    return float(rng.standard_normal() * 10.0 ** rng.integers(-300, 300))


def seeded_message(rng: np.random.Generator):
    """The kinds of message of ``messages()``, from a seeded stream."""

    def valid() -> bool:
        return rng.random() < 0.8

    def number() -> float:
        return float(rng.uniform(-50, 50)) if valid() else _hostile(rng)

    def frame() -> str:
        if valid():
            return VALID_NAMES[rng.integers(len(VALID_NAMES))]
        return (
            NAMES[rng.integers(len(NAMES))]
            if rng.random() < 0.7
            else rng.bytes(4).decode("latin-1")
        )

    kind = rng.integers(5)
    c = np.zeros(36)
    if kind == 0 or (kind == 3 and valid()):
        c[::7] = rng.uniform(1e-6, 1e3, 6)
    elif kind == 1:
        a = rng.uniform(-3, 3, (6, 6))
        c = (a @ a.T + np.eye(6) * rng.random()).ravel()
        c *= [1e-300, 1e-12, 1e-3, 1.0, 1e12][rng.integers(5)]
    elif kind == 3:
        c = np.array([_hostile(rng) for _ in range(36)])
    elif kind == 4:
        c[::7] = rng.choice([0.04, 0.5, 1e6, -1.0, 1e9], 6)
    if valid():
        yaw = rng.uniform(-4, 4)
        tilt = [0.0, 0.0, 0.01, 0.2, math.pi][rng.integers(5)]
        q = [math.sin(tilt / 2), 0.0, math.sin(yaw / 2) * math.cos(tilt / 2)]
        q.append(math.cos(yaw / 2) * math.cos(tilt / 2))
    else:
        q = [_hostile(rng) for _ in range(4)]
    if valid():
        stamp = _Obj(sec=int(rng.integers(1, 2**31)), nanosec=int(rng.integers(10**9)))
    else:
        stamp = _Obj(sec=int(rng.integers(-(2**31), 2**31)), nanosec=int(rng.integers(2**32)))
    pose = _Obj(
        position=_Obj(x=number(), y=number(), z=number()),
        orientation=_Obj(x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    return _Obj(
        header=_Obj(stamp=stamp, frame_id=frame()),
        child_frame_id=frame(),
        pose=_Obj(pose=pose, covariance=c),
    )


@pytest.mark.parametrize("dim", [2, 3])
def test_seeded_conversions_refuse_with_a_reason_and_never_output_non_finite(capsys, dim):
    seen = {"n": 0, "accepted": 0}
    rng = np.random.default_rng(2 + dim)
    with np.errstate(all="ignore"):
        for _ in range(INPUTS):
            check_message(seeded_message(rng), dim, seen)
    _report(capsys, f"conversions {dim}D, seeded ({seen['accepted']} accepted)", seen["n"])
    assert seen["n"] == INPUTS


# -- the estimator ------------------------------------------------------------------------------


def _ut(x: float, y: float, th: float, var: float) -> UncertainTransform:
    return UncertainTransform(SE2(x, y, th), np.eye(3) * var)


op = st.tuples(
    st.sampled_from(["odometry", "observe", "relation", "observe", "observe"]),
    st.sampled_from([*NAMES, "B4", "B5", "B1", "B2"]),
    st.sampled_from([*NAMES, "B1", "B2"]),
    st.sampled_from([-1.0, 0.0, 0.01, 0.05, 0.5, 2.0, -5.0, 1e6, math.nan, -1e-9]),
    st.floats(-20.0, 20.0),
    st.floats(-20.0, 20.0),
    st.sampled_from([1e-6, 1e-3, 0.04, 1.0]),
)


def run_ops(ops, seen: dict) -> None:
    """Apply ``ops`` to a fresh estimator (small limits, so they are reached): every refusal
    has a reason and leaves the store bitwise unchanged; every estimate stays finite."""
    est = Estimator(EstimatorConfig(max_beacons=4, max_frames=8, max_relation_pairs=3))
    t = 100.0
    for kind, a, b, dt, x, y, var in ops:
        seen["n"] += 1
        t = t + dt if math.isfinite(dt) else dt
        before = store_state(est.store)
        beacons = est.beacons
        if kind == "odometry":
            out = est.odometry(_ut(x * 0.01, y * 0.01, 0.0, var), t)
        elif kind == "observe":
            out = est.observe("base_link", a, _ut(x, y, 0.1, var), t)
        else:
            out = est.add_relation(a, b, _ut(x, y, 0.0, var), t)
        if not out.accepted:
            seen["refused"] += 1
            assert out.reason, out
            assert states_equal(before, store_state(est.store)), out
            assert est.beacons == beacons
        for _beacon, ut in est.estimates():
            _finite_transform(ut)
        if not math.isfinite(t):
            t = 100.0


def test_estimator_refusals_leave_the_store_unchanged_and_outputs_finite(capsys):
    seen = {"n": 0, "refused": 0}

    @FUZZ
    @given(st.lists(op, min_size=1, max_size=25))
    def check(ops) -> None:
        run_ops(ops, seen)

    check()
    _report(capsys, f"estimator, hypothesis ({seen['refused']} refused)", seen["n"])


OP_KINDS = ["odometry", "observe", "relation", "observe", "observe"]
OP_NAMES = [*NAMES, "B4", "B5", "B1", "B2"]
OP_STEPS = [-1.0, 0.0, 0.01, 0.05, 0.5, 2.0, -5.0, 1e6, math.nan, -1e-9]
OP_VARS = [1e-6, 1e-3, 0.04, 1.0]


def test_seeded_estimator_refusals_leave_the_store_unchanged_and_outputs_finite(capsys):
    seen = {"n": 0, "refused": 0}
    rng = np.random.default_rng(7)
    while seen["n"] < INPUTS:
        n = min(int(rng.integers(1, 26)), INPUTS - seen["n"])
        ops = [
            (
                OP_KINDS[rng.integers(len(OP_KINDS))],
                OP_NAMES[rng.integers(len(OP_NAMES))],
                OP_NAMES[rng.integers(len(OP_NAMES))],
                OP_STEPS[rng.integers(len(OP_STEPS))],
                float(rng.uniform(-20, 20)),
                float(rng.uniform(-20, 20)),
                OP_VARS[rng.integers(len(OP_VARS))],
            )
            for _ in range(n)
        ]
        run_ops(ops, seen)
    _report(capsys, f"estimator, seeded ({seen['refused']} refused)", seen["n"])
    assert seen["n"] == INPUTS
