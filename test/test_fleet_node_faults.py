"""Fleet node faults over DDS, launchless, in one ROS domain: a robot's node drops out mid-run
(its transient-local history goes with it), the others' map goes on without it, it restarts
from its log file and rejoins, gets its own measurements that the file lacks back from the
others by sync, and every node ends with the offline map of all measurements; a bad log file
stops the node with exit code 2 and is left as it is; SIGINT and SIGTERM stop it with its
log saved and exit code 0.

Inputs are published one message at a time, each waited for; every wait has a deadline.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
from test_fleet_node import ROBOTS, TIMEOUT, _config, _feed, _feed_together, _node, _own_stream

from orasis_uncertainty.estimation.fleet import FleetEstimator
from orasis_uncertainty.estimation.fleet_log import load_fleet_log
from ros_harness import SHUTDOWN_WAIT_S, spin_until, wait_until

pytestmark = [pytest.mark.ros, pytest.mark.slow]

FAULT_PARAMS = {
    "silent_after": 3.0,
    "rebuild_delay": 0.3,
    "announce_period": 0.3,
    "sync_retry": 1.0,
    "join_wait": 0.5,
}


def _in_node(node, fn, timeout: float = TIMEOUT):
    """Run ``fn`` in the node's own executor thread (serialized with its callbacks)."""
    done = threading.Event()
    box: dict = {}

    def run() -> None:
        timer.cancel()
        if done.is_set():
            return
        try:
            box["value"] = fn()
        except BaseException as exc:  # re-raised in the test thread
            box["error"] = exc
        done.set()

    timer = node.create_timer(0.001, run)
    if not done.wait(timeout):
        raise TimeoutError(f"timed out after {timeout} s waiting for {fn} in {node}")
    node.destroy_timer(timer)
    if "error" in box:
        raise box["error"]
    return box.get("value")


class _Spun:
    """A node spun by an executor of its own in a thread, so that it can go away mid-test
    (:meth:`drop`: its executor stops, then the node is destroyed, its writers and their
    transient-local history with it)."""

    def __init__(self, ros, node) -> None:
        from rclpy.executors import SingleThreadedExecutor

        self.node = node
        self.executor = SingleThreadedExecutor(context=ros.context)
        self.executor.add_node(node)
        self._stopping = threading.Event()
        self._error: BaseException | None = None
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        self._error = spin_until(self.executor, self._stopping)  # surfaced by drop()

    def drop(self) -> None:
        # The spin loop ends before the executor shuts down (as in ros_harness): a slice
        # still running after shutdown would use the executor's destroyed guard conditions.
        self._stopping.set()
        self.thread.join(timeout=SHUTDOWN_WAIT_S)
        assert not self.thread.is_alive()
        self.executor.shutdown(timeout_sec=5.0)
        self.node.destroy_node()
        if self._error is not None:
            raise RuntimeError("the node's executor thread failed") from self._error


def _before(stream, t):
    return [m for m in stream if m.stamp < t]


def _between(stream, t0, t1):
    return [m for m in stream if t0 <= m.stamp < t1]


def _offline(streams) -> FleetEstimator:
    """One estimator fed every robot's whole stream (the map every node must end with)."""
    offline = FleetEstimator(_config())
    for r in ROBOTS:
        for m in streams[r]:
            offline.add(m)
    return offline


def test_a_robot_drops_out_restarts_from_its_log_file_and_rejoins(ros, tmp_path):
    streams = {r: _own_stream(r) for r in ROBOTS}
    offline = _offline(streams)
    names, means, cov = offline.landmark_map()
    log = tmp_path / "robot2.log"
    n2 = len(streams[2])
    saved, dropped = n2 // 3, n2 // 2
    nodes = {r: _node(ros, r, **FAULT_PARAMS) for r in (1, 3)}
    first_run = _Spun(ros, _node(ros, 2, spin=False, log_file=str(log), **FAULT_PARAMS))
    nodes[2] = first_run.node
    t_saved, t_dropped = streams[2][saved].stamp, streams[2][dropped].stamp
    saved, dropped = len(_before(streams[2], t_saved)), len(_before(streams[2], t_dropped))
    _feed_together(ros, {r: (nodes[r], _before(streams[r], t_saved)) for r in ROBOTS})
    from std_srvs.srv import Trigger

    _in_node(nodes[2], nodes[2].flush)
    reply = ros.call_service(Trigger, "/robot2/fleet/save", timeout=TIMEOUT)
    assert reply.success, reply.message
    _feed_together(ros, {r: (nodes[r], _between(streams[r], t_saved, t_dropped)) for r in ROBOTS})
    _in_node(nodes[2], nodes[2].flush)
    for r in (1, 3):
        wait_until(
            lambda r=r: nodes[r].fleet.received_by_robot[2] == dropped,
            TIMEOUT,
            f"robot {r}'s node holding robot 2's first {dropped} measurements",
        )
    nodes.pop(2)
    first_run.drop()
    solves = nodes[1].fleet.solves
    _feed_together(ros, {r: (nodes[r], _between(streams[r], t_dropped, 1e9)) for r in (1, 3)})
    wait_until(
        lambda: nodes[1].fleet.solves > solves and 2 not in nodes[1].fleet.waiting,
        TIMEOUT,
        "robot 1's map going on without robot 2",
    )
    # the restart: the file holds robot 2's first `saved` measurements, the others the rest
    # (read before the node spins: the others' history and sync answers then fill the rest)
    restarted = _node(ros, 2, spin=False, log_file=str(log), **FAULT_PARAMS)
    assert restarted.fleet.held_ranges(2) == [(0, saved - 1)]
    nodes[2] = ros.add_node(restarted)
    _feed(ros, nodes[2], streams[2][dropped:])  # the same as its stamps from t_dropped on
    for node in nodes.values():
        _in_node(node, node.flush)
    assert nodes[2].next_seq == n2  # numbered on after the ids the others held

    def complete() -> bool:
        return all(
            node.fleet.received_by_robot[r] == len(streams[r]) and not node.fleet.stale
            for node in nodes.values()
            for r in ROBOTS
        )

    try:
        wait_until(complete, TIMEOUT, "every node holding every measurement, its map rebuilt")
    except TimeoutError as exc:
        state = {r: (n.fleet.received_by_robot, n.fleet.stale) for r, n in nodes.items()}
        raise TimeoutError(f"{exc}; (held, stale) per node: {state}") from None
    for r, node in nodes.items():
        got_names, got_means, got_cov = _in_node(node, node.fleet.landmark_map)
        assert got_names == names, r
        np.testing.assert_allclose(got_means, means, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got_cov, cov, rtol=1e-9, atol=1e-15)
        assert not {k for k in node.refused if k != "unknown_frame"}, (r, node.refused)
    assert nodes[1].fleet.rebuilds >= 1  # robot 2's return made its map stale
    assert nodes[2].fleet.received_by_robot[2] == n2  # its own measurements came back


def _robot1_command(*params: str) -> list[str]:
    """The fleet node of a one-robot fleet (robot 1 at the origin) as a process, with
    ``params`` (``name:=value``) added."""
    command = [sys.executable, "-m", "orasis_uncertainty.ros.fleet_node", "--ros-args"]
    for p in ("robot:=1", "robots:=[1]", "start_poses:=[0.0, 0.0, 0.0]", *params):
        command += ["-p", p]
    return command


def test_a_bad_log_file_stops_the_node_with_exit_code_2_and_is_left_untouched(ros, tmp_path):
    bad = tmp_path / "bad.log"
    raw = b"OFLOG\x01\x01\x00\x01\x00" + b"not a batch"
    bad.write_bytes(raw)
    command = _robot1_command(f"log_file:={bad}")
    done = subprocess.run(command, env=ros.env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert f"fleet log {bad}" in done.stderr
    assert "Traceback" not in done.stderr
    assert bad.read_bytes() == raw


def test_a_node_started_after_the_history_is_gone_catches_up_by_sync(ros):
    """The history keeps 2 batches per writer: robot 3's node, started after robots 1 and 2
    have sent everything, gets almost nothing from it and the rest by sync requests; every
    node ends with the offline map of all measurements."""
    streams = {r: _own_stream(r) for r in ROBOTS}
    offline = _offline(streams)
    names, means, _cov = offline.landmark_map()
    params = {**FAULT_PARAMS, "fleet_history": 2, "silent_after": 0.0}
    nodes = {r: _node(ros, r, **params) for r in (1, 2)}
    _feed_together(ros, {r: (nodes[r], streams[r]) for r in (1, 2)})
    for node in nodes.values():
        _in_node(node, node.flush)
    wait_until(lambda: all(not n._unsent for n in nodes.values()), TIMEOUT, "batches sent")
    nodes[3] = _node(ros, 3, **params)
    _feed(ros, nodes[3], streams[3])
    _in_node(nodes[3], nodes[3].flush)
    wait_until(
        lambda: all(
            n.fleet.received_by_robot[r] == len(streams[r]) for n in nodes.values() for r in ROBOTS
        ),
        TIMEOUT,
        "every node holding every measurement",
    )
    assert nodes[3].traffic["sync_answers_received"] > 0
    for r, node in nodes.items():
        got_names, got_means, _ = _in_node(node, node.fleet.landmark_map)
        assert got_names == names, r
        np.testing.assert_allclose(got_means, means, rtol=0, atol=1e-9)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_node_and_its_worker_saves_the_log_and_exits_0(ros, tmp_path, signum):
    """SIGINT / SIGTERM: the executor stops, the estimator's worker thread is joined, the log
    is saved (save_on_shutdown) and loads, exit code 0."""
    log = tmp_path / "robot1.log"
    command = _robot1_command("join_wait:=0.1", f"log_file:={log}")
    proc = subprocess.Popen(command, env=ros.env, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")))
    reader.start()
    try:
        wait_until(
            lambda: any("numbers its measurements" in line for line in lines) or proc.poll(),
            TIMEOUT,
            "the node running and numbering its measurements",
        )
        assert proc.poll() is None, "".join(lines)
        proc.send_signal(signum)
        code = proc.wait(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=10)
    text = "".join(lines)
    assert code == 0, text
    assert "Traceback" not in text
    assert load_fleet_log(str(log), _single_config()).log_size == 0


def _single_config():
    from orasis_uncertainty.estimation.fleet import FleetConfig

    return FleetConfig(robots=(1,), start_poses={1: np.zeros(3)})


def test_the_short_switch_interval_lasts_while_a_worker_runs(ros):
    from orasis_uncertainty.ros.fleet_node import WORKER_SWITCH_INTERVAL

    before = sys.getswitchinterval()
    threaded = {"estimator_process": False}  # the worker thread of the node's own process
    first, second = _node(ros, 1, spin=False, **threaded), _node(ros, 2, spin=False, **threaded)
    try:
        assert sys.getswitchinterval() <= WORKER_SWITCH_INTERVAL
        first.destroy_node()
        assert sys.getswitchinterval() <= WORKER_SWITCH_INTERVAL  # the second still runs
    finally:
        second.destroy_node()
    assert sys.getswitchinterval() == before
