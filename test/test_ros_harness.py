"""The test harness itself: domain locks, deadlines, pub/sub, services, parameters."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

import pytest

from ros_harness import (
    DOMAIN_LOCK_DIR,
    allocate_domain_id,
    wait_until,
    write_params_file,
)


def test_domain_ids_are_exclusive_between_processes():
    first = allocate_domain_id()
    try:
        # Another process asking for the same id must be refused while we hold it.
        code = textwrap.dedent(
            f"""
            import fcntl, os, sys
            fd = os.open({str(DOMAIN_LOCK_DIR / f"{first.domain_id}.lock")!r}, os.O_RDWR)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                sys.exit(3)
            sys.exit(0)
            """
        )
        assert subprocess.run([sys.executable, "-c", code], timeout=30).returncode == 3
        second = allocate_domain_id()
        try:
            assert second.domain_id != first.domain_id
            for lease in (first, second):
                assert 0 <= lease.domain_id <= 101
                assert not 60 <= lease.domain_id <= 69
        finally:
            second.release()
    finally:
        first.release()


def test_allocate_domain_id_refuses_coordinator_range():
    with pytest.raises(ValueError, match="60-69"):
        allocate_domain_id(order=[65])


def test_wait_until_raises_timeout_naming_what_was_awaited():
    start = time.monotonic()
    with pytest.raises(TimeoutError, match="the impossible"):
        wait_until(lambda: False, timeout=0.2, what="the impossible")
    assert time.monotonic() - start < 2.0


def test_wait_until_returns_the_predicate_value():
    assert wait_until(lambda: 42, timeout=0.1) == 42


def test_write_params_file_keeps_floats_as_doubles(tmp_path):
    import yaml

    path = write_params_file(
        tmp_path / "p.yaml",
        {"rate": 9.0, "n": 3, "name": 'a"b', "rel": ["x", "y"], "enabled": True},
    )
    data = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
    assert data == {"rate": 9.0, "n": 3, "name": 'a"b', "rel": ["x", "y"], "enabled": True}
    assert isinstance(data["rate"], float)
    assert "9.0" in path.read_text()


@pytest.mark.ros
def test_publish_until_reaches_a_late_subscription(ros):
    from std_msgs.msg import String

    pub = ros.publisher(String, "/harness_chatter")
    other = ros.create_node("harness_listener")
    got = threading.Event()
    other.create_subscription(String, "/harness_chatter", lambda _m: got.set(), 10)
    ros.wait_for_subscribers(pub, 1, timeout=10.0)
    assert ros.publish_until(pub, String(data="hi"), got, timeout=10.0) is True


@pytest.mark.ros
def test_collector_gathers_count_messages_in_order(ros):
    from std_msgs.msg import Int32

    col = ros.collector(Int32, "/harness_numbers")
    pub = ros.publisher(Int32, "/harness_numbers")
    ros.wait_for_subscribers(pub, 1, timeout=10.0)
    for i in range(5):
        pub.publish(Int32(data=i))
    msgs = col.wait_for_count(5, timeout=10.0)
    assert [m.data for m in msgs] == [0, 1, 2, 3, 4]
    assert col.wait_for(lambda m: m.data == 3).data == 3


@pytest.mark.ros
def test_call_trigger_and_parameters_of_an_in_process_node(ros):
    from std_srvs.srv import Trigger

    server = ros.create_node("harness_server")
    server.declare_parameter("gain", 1.5)

    def on_trigger(_req, res):
        res.success = True
        res.message = "triggered"
        return res

    server.create_service(Trigger, "/harness_server/poke", on_trigger)
    ros.wait_for_node("harness_server", timeout=10.0)
    res = ros.call_trigger("/harness_server/poke", timeout=10.0)
    assert (res.success, res.message) == (True, "triggered")
    (result,) = ros.set_parameters("harness_server", {"gain": 2.5})
    assert result.successful
    assert ros.get_parameters("harness_server", ["gain"]) == {"gain": 2.5}
    (bad,) = ros.set_parameters("harness_server", {"gain": "text"})
    assert not bad.successful


@pytest.mark.ros
def test_wait_for_node_times_out_for_an_absent_node(ros):
    with pytest.raises(TimeoutError, match="no_such_node"):
        ros.wait_for_node("no_such_node", timeout=0.5)
