"""The installed ``estimator`` keeps its map under hostile input ("the map
survives"): each finding is a case. A refused message is counted under its own reason (never
``internal_error``), the store is unchanged (the beacon list and an existing beacon's estimate
are the same before and after), and nothing non-finite is published.

One estimator process is shared by the message cases (module-scoped, a domain of its own);
the lifecycle cases (map files, signals, parameters at start) start processes of their own.
"""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from node_helpers import (
    EstimatorClient,
    StampClock,
    beacon_state,
    cov36_2d,
    establish_with,
    odometry_msg,
    pose_stamped_msg,
    shared_estimator,
)

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.mapping.store import TransformStore

pytestmark = pytest.mark.ros

C_OBS = np.diag([0.04, 0.03, 0.01])
PARAMS = {
    "publish_rate": 20.0,
    "diagnostics_period": 0.1,
    "log_throttle_period": 60.0,
    "max_observation_rate": 1000.0,
}
clock = StampClock()  # increasing stamps shared by the module's cases (10 ms apart)


@pytest.fixture(scope="module")
def node(tmp_path_factory) -> Iterator[EstimatorClient]:
    yield from shared_estimator(tmp_path_factory, "survives", PARAMS, clock)


def good(beacon: str, x: float = 2.0, y: float = 1.0, stamp: float | None = None):
    return odometry_msg(
        "base_link", beacon, clock() if stamp is None else stamp, SE2(x, y, 0.1), cov36_2d(C_OBS)
    )


def establish(node: EstimatorClient, beacon: str) -> tuple:
    """Add ``beacon`` with one good observation; return its periodic estimate (pose, cov)."""
    return establish_with(node, good(beacon))


state = beacon_state  # the current periodic estimate of a beacon and the beacon list


def refused(node: EstimatorClient, reason: str, publish: list) -> None:
    """Publish (publisher, message or bytes) pairs; wait until all are counted as ``reason``;
    none of them is an internal error."""
    key = f"rejected.{reason}"
    before, errors = node.count(key), node.count("rejected.internal_error")
    for pub, msg in publish:
        pub.publish(msg)
    node.wait_count(key, before + len(publish))
    assert node.count("rejected.internal_error") == errors


def serialized(msg) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def test_one_message_with_an_old_or_far_future_stamp_does_not_wipe_the_map(node):
    before = establish(node, "stamp_B")
    establish(node, "stamp_C")
    before = state(node, "stamp_B")
    msgs = []
    for sec in (-5, 1, 2**31 - 1, 1000 ^ (1 << 20)):
        m = good("stamp_B")
        m.header.stamp.sec = sec
        msgs.append((node.pub_obs, m))
    m = pose_stamped_msg("odom", 0.0, SE2(0, 0, 0), cov36_2d(C_OBS))
    m.header.stamp.sec = 2**31 - 1
    msgs.append((node.pub_odometry, m))
    refused(node, "bad_stamp", msgs)
    # the next normal messages are taken as before: nothing was reset
    n = node.count("accepted.observation")
    node.pub_obs.publish(good("stamp_C"))
    node.wait_count("accepted.observation", n + 1)
    v = node.values()
    assert "stamp_B" in v["beacons"].split(",") and "stamp_C" in v["beacons"].split(",")
    assert node.count("warnings.time_jump") == 0
    assert state(node, "stamp_B") == before


def test_a_beacon_at_1e308_is_refused_as_out_of_range(node):
    before = establish(node, "far_B")
    refused(node, "out_of_range", [(node.pub_obs, good("far_B", x=1e308))])
    refused(node, "out_of_range", [(node.pub_obs, good("far_N", x=-2e6))])
    assert state(node, "far_B") == before


def test_variances_of_1e_300_are_refused_as_ill_conditioned(node):
    before = establish(node, "tiny_B")
    msgs = [
        (node.pub_obs, odometry_msg("base_link", "tiny_B", clock(), SE2(2, 1, 0), cov))
        for cov in (
            cov36_2d(np.eye(3) * 1e-300),
            cov36_2d(np.diag([1e-300, 0.04, 0.01])),
            cov36_2d(np.diag([1e9 * 1e-4, 1e-4, 1e-14])),
        )
    ]
    refused(node, "ill_conditioned", msgs)
    assert state(node, "tiny_B") == before


def test_a_truncated_or_undeserializable_cdr_payload_is_a_bad_message(node):
    before = establish(node, "cdr_B")
    data = serialized(good("cdr_B"))
    garbage = [
        data[:380],
        data[:-9],  # (a few bytes less could come back as transport padding)
        b"\x00\x00" + data[2:],  # big-endian header on little-endian data
        data[:12] + struct.pack("<I", 2**31) + data[16:],  # a string length past the end
    ]
    v0 = node.values()
    for g in garbage:
        node.pub_obs.publish(g)
    # a sentinel after them on the same topic: once it is taken, all that arrived were read
    n = node.count("accepted.observation")
    node.pub_obs.publish(good("cdr_C"))
    v = node.wait_count("accepted.observation", n + 1)

    def delta(key: str) -> int:
        return int(v.get(key, "0")) - int(v0.get(key, "0"))

    # the middleware may drop a sample with a broken header; every one it delivered is a
    # bad_message, none an internal error
    assert delta("observations_received") - 1 >= 2
    assert delta("rejected.bad_message") == delta("observations_received") - 1
    assert delta("rejected.internal_error") == 0
    refused(node, "bad_message", [(node.pub_rel, data[:380])])
    assert state(node, "cdr_B")[:2] == before[:2]


@pytest.mark.parametrize(
    ("name", "reason"),
    [
        ("ctl\x07name", "bad_frame_name"),
        ("comma,name", "bad_frame_name"),
        ("__hidden", "bad_frame_name"),
        ("x" * 50_000, "bad_frame_name"),  # (a best-effort subscription drops MB samples)
        ("caf\xe9", "bad_frame_name"),
        ("\x00keyframe:1", "empty_frame"),  # rclpy reads a C string: ""
        ("nul\x00name", None),  # rclpy reads "nul": a name, never one with a NUL in it
    ],
    ids=["control", "comma", "reserved", "50kB", "non_ascii", "keyframe_prefix", "nul"],
)
def test_an_odd_name_is_refused_and_reaches_nothing(node, name, reason):
    from orasis_uncertainty.ros.odometry_cdr import odometry_bytes
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    before = establish(node, "name_B")
    # as bytes: the sender's rclpy would refuse to convert some of these names
    payload = odometry_bytes("base_link", name, clock(), UncertainTransform(SE2(2, 1, 0), C_OBS))
    if reason is not None:
        refused(node, reason, [(node.pub_obs, payload)])
    else:
        n = node.count("observations_received")
        node.pub_obs.publish(payload)
        node.wait_count("observations_received", n + 1)
    assert node.count("rejected.internal_error") == 0
    after = state(node, "name_B")
    if reason is not None:  # refused: the store is untouched, so the same numbers
        assert after[:2] == before[:2]
    else:  # a new beacon "nul" joined the store, which first applies the filter's pending
        # low-rank corrections: name_B's estimate is the same to round-off
        for got, was in zip(after[:2], before[:2], strict=True):
            assert np.allclose(got, was, rtol=1e-12, atol=1e-15)
    names = after[2].split(",")
    assert all(b and "\x00" not in b and len(b) < 300 for b in names), names
    assert name not in names


def test_a_roll_of_180_degrees_in_2d_is_refused_not_dropped(node):
    before = establish(node, "roll_B")
    m = good("roll_B")
    o = m.pose.pose.orientation
    o.x, o.y, o.z, o.w = 1.0, 0.0, 0.0, 0.0  # roll pi
    refused(node, "not_planar", [(node.pub_obs, m)])
    assert state(node, "roll_B") == before


def test_output_frame_must_name_a_known_frame(node):
    establish(node, "out_B")
    (res,) = node.ros.set_parameters("estimator", {"output_frame": "no_such_frame"})
    assert not res.successful
    assert "no_such_frame" in res.reason and "not a frame of the store" in res.reason
    (res,) = node.ros.set_parameters("estimator", {"output_frame": "out_B"})
    assert res.successful, res.reason
    (res,) = node.ros.set_parameters("estimator", {"output_frame": ""})
    assert res.successful, res.reason


def test_array_parameters_change_at_run_time(node):
    from rclpy.parameter import Parameter

    for name, value in (
        ("motion_noise", [0.02, 0.002, 0.002, 0.02]),
        ("default_observation_covariance", [0.3, 0.3, 0.3, 0.2, 0.2, 0.2]),
    ):
        p = Parameter(name, Parameter.Type.DOUBLE_ARRAY, value)
        (res,) = node.ros.set_parameters("estimator", {name: p})
        assert res.successful, res.reason
        got = node.ros.get_parameters("estimator", [name])[name]
        assert list(got) == value


def test_relations_cannot_be_unset(node):
    from rclpy.parameter import Parameter

    (res,) = node.ros.set_parameters(
        "estimator", {"relations": Parameter("relations", Parameter.Type.NOT_SET, None)}
    )
    assert not res.successful
    assert "unset" in res.reason
    # still declared: it can be set (an undeclared parameter could not)
    (res,) = node.ros.set_parameters("estimator", {"relations": ["odom:base_link"]})
    assert res.successful, res.reason
    (res,) = node.ros.set_parameters(
        "estimator", {"relations": [f"a{k}:b{k}" for k in range(1001)]}
    )
    assert not res.successful and "max_relation_pairs" in res.reason


def test_no_output_ever_carries_a_nan(node):
    for m in node.beacons.messages:
        p = m.pose.pose.position
        assert all(math.isfinite(v) for v in (p.x, p.y, p.z, *m.pose.covariance))


# -- lifecycle: map files, signals, parameters at start ----------------------------------------


def _map_with_beacon(path: Path) -> None:
    from orasis_uncertainty.estimation.estimator import Estimator
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    est = Estimator()
    est.odometry(UncertainTransform(SE2(0, 0, 0), np.eye(3) * 1e-6), 1.0)
    est.observe("base_link", "B1", UncertainTransform(SE2(2, 1, 0), C_OBS), 1.0)
    est.save(str(path))


@pytest.mark.parametrize("odd", ["#", "?", "%", "%41", "a?mode=rw#x"])
def test_a_map_file_name_with_uri_characters_saves_and_loads(estimator_process, tmp_path, odd):
    folder = tmp_path / "maps"
    folder.mkdir()
    path = folder / f"map{odd}.db"
    _map_with_beacon(path)
    proc = estimator_process(params={"map_file": str(path)})
    proc.wait_for_output("loaded", timeout=30.0)
    assert "1 beacon(s)" in proc.output
    assert proc.stop(signal.SIGTERM) == 0, proc.output
    assert sorted(os.listdir(folder)) == [path.name]  # no stray files beside it
    assert TransformStore.load(str(path)).has_frame("B1")


@pytest.mark.parametrize("case", ["missing_folder", "parent_is_a_file", "read_only_folder"])
def test_a_failed_save_at_shutdown_exits_nonzero_and_keeps_a_copy(
    estimator_process, tmp_path, case
):
    if case == "read_only_folder" and os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    folder = tmp_path / "gone"
    if case == "parent_is_a_file":
        folder.write_text("a file, not a folder")
    if case == "read_only_folder":
        folder.mkdir()
        folder.chmod(0o500)
    ros_home = tmp_path / "ros_home"
    ros_home.mkdir()
    proc = estimator_process(
        params={"map_file": str(folder / "map.db")}, env={"ROS_HOME": str(ros_home)}
    )
    proc.wait_for_output("spinning", timeout=30.0)
    code = proc.stop(signal.SIGTERM)
    assert code == 1, proc.output
    lines = [ln for ln in proc.stderr.splitlines() if "could not save" in ln]
    assert len(lines) == 1, proc.stderr
    copies = list(ros_home.iterdir())
    assert len(copies) == 1 and str(copies[0]) in lines[0]
    TransformStore.load(str(copies[0]))  # a loadable map
    assert "Traceback" not in proc.output


def _corrupt(path: Path, how: str) -> None:
    con = sqlite3.connect(path)
    with con:
        if how == "nan_covariance":
            (blob,) = con.execute("SELECT P FROM components WHERE cid = 0").fetchone()
            P = np.load(__import__("io").BytesIO(blob))
            P[-1, -1] = np.nan
            buf = __import__("io").BytesIO()
            np.save(buf, P)
            con.execute("UPDATE components SET P = ? WHERE cid = 0", (buf.getvalue(),))
        elif how == "not_positive_definite":
            (blob,) = con.execute("SELECT P FROM components WHERE cid = 0").fetchone()
            P = np.load(__import__("io").BytesIO(blob))
            P[-3:, -3:] = -np.eye(3)
            buf = __import__("io").BytesIO()
            np.save(buf, P)
            con.execute("UPDATE components SET P = ? WHERE cid = 0", (buf.getvalue(),))
        elif how == "bad_name":
            con.execute("UPDATE frames SET name = 'a,b' WHERE name = 'B1'")
        elif how == "schema":
            con.execute("DROP TABLE factors")
    con.close()


@pytest.mark.parametrize(
    "how", ["nan_covariance", "not_positive_definite", "bad_name", "schema", "not_sqlite"]
)
def test_a_bad_map_file_stops_the_node_with_exit_code_2_and_is_untouched(
    estimator_process, tmp_path, how
):
    path = tmp_path / "map.db"
    if how == "not_sqlite":
        path.write_bytes(b"not a map at all\n" * 10)
    else:
        _map_with_beacon(path)
        _corrupt(path, how)
    before = path.read_bytes()
    proc = estimator_process(params={"map_file": str(path)})
    assert proc.wait(timeout=30.0) == 2, proc.output
    assert "map_file" in proc.stderr
    assert "Traceback" not in proc.output, proc.output
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == sorted({"map.db", *os.listdir(tmp_path)})


def test_a_stray_tmp_file_is_removed_at_the_next_start(estimator_process, tmp_path):
    path = tmp_path / "map.db"
    _map_with_beacon(path)
    stray = tmp_path / ".map.db.abc123.tmp"
    stray.write_bytes(b"half a map")
    other = tmp_path / ".other.db.x.tmp"
    other.write_bytes(b"not ours")
    proc = estimator_process(params={"map_file": str(path)})
    proc.wait_for_output("loaded", timeout=30.0)
    assert not stray.exists()
    assert other.exists()
    assert proc.stop(signal.SIGINT) == 0


@pytest.mark.parametrize("delay", [0.05, 0.15, 0.2, 0.25])
def test_a_second_signal_during_shutdown_still_saves_and_exits_0(
    estimator_process, tmp_path, delay
):
    import time

    path = tmp_path / "map.db"
    proc = estimator_process(params={"map_file": str(path)})
    proc.wait_for_output("spinning", timeout=30.0)
    proc.popen.send_signal(signal.SIGTERM)
    time.sleep(delay)
    if proc.running():
        proc.popen.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20.0) == 0, proc.output
    assert path.exists()


def test_an_unknown_output_frame_at_start_exits_with_code_2(estimator_process):
    proc = estimator_process(params={"output_frame": "nowhere"})
    assert proc.wait(timeout=30.0) == 2, proc.output
    assert "output_frame" in proc.stderr and "nowhere" in proc.stderr
    assert "Traceback" not in proc.output


def test_use_sim_time_follows_clock_and_a_clock_going_back_resets(ros, estimator_process):
    import threading

    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock

    from ros_harness import wait_until

    proc = estimator_process(
        params={**PARAMS, "diagnostics_period": 0.5}, ros_args=["-p", "use_sim_time:=true"]
    )
    pub_clock = ros.publisher(Clock, "/clock", 10)
    diag = ros.collector(DiagnosticArray, "/diagnostics")
    sim = {"t": 500.0, "run": True}

    def ticker() -> None:  # /clock at 50 Hz, sim time at 2.5x
        stop = threading.Event()
        while sim["run"]:
            sim["t"] += 0.05
            msg = Clock()
            msg.clock.sec = int(sim["t"])
            msg.clock.nanosec = round((sim["t"] % 1.0) * 1e9) % 1_000_000_000
            pub_clock.publish(msg)
            stop.wait(0.02)

    thread = threading.Thread(target=ticker, daemon=True)
    thread.start()
    try:
        # diagnostics come with /clock, stamped in sim time
        wait_until(lambda: any(m.header.stamp.sec >= 500 for m in diag.messages), 20.0, "diag")
        node = EstimatorClient(ros, proc)
        t = sim["t"]
        node.pub_odometry.publish(pose_stamped_msg("odom", t, SE2(0, 0, 0), cov36_2d(C_OBS)))
        node.wait_count("accepted.odometry", 1)
        node.pub_obs.publish(good("sim_B", stamp=t + 0.01))
        node.wait_count("accepted.observation", 1)
        node.next_beacon("sim_B")  # the periodic output runs on sim time
        # stamped far ahead of /clock: refused
        node.pub_obs.publish(good("sim_B", stamp=sim["t"] + 100.0))
        node.wait_count("rejected.bad_stamp", 1)
        # /clock goes back (a bag loop): the store is reset at once
        sim["t"] = 100.0
        node.wait_count("warnings.time_jump", 1)
        assert node.values()["beacons_tracked"] == "0"
    finally:
        sim["run"] = False
        thread.join(5.0)
    assert proc.stop(signal.SIGINT) == 0, proc.output
