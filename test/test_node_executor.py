"""The installed ``estimator`` on its executors, and its sliced periodic publishing.

- Default executor: rclpy's EventsExecutor, spun in short slices; a SIGINT or SIGTERM in the
  middle of a flood of observations still ends in a saved map and exit code 0.
- ``ORASIS_EXECUTOR=single_threaded`` runs the node on the SingleThreadedExecutor (same
  answers, same clean stop); an unknown name stops it with exit code 2 naming the variable.
- Periodic publishing is spread over the period in slices: with more beacons than one tick
  sends, every beacon (and every listed relation) is still published again and again.
"""

from __future__ import annotations

import signal
import threading

import numpy as np
import pytest
from node_helpers import EstimatorClient, cov36_2d, odometry_msg

from orasis_uncertainty.geometry.se2 import SE2
from ros_harness import wait_until

pytestmark = pytest.mark.ros

FAST = {"publish_rate": 20.0, "diagnostics_period": 0.05}
C_OBS = np.diag([0.04, 0.03, 0.01])


def test_default_executor_is_the_events_executor(ros, estimator_process):
    proc = estimator_process(params=FAST)
    proc.wait_for_output("spinning on EventsExecutor", timeout=20.0)
    EstimatorClient(ros, proc)
    assert proc.stop(signal.SIGINT) == 0, proc.output


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_during_a_flood_of_observations_saves_and_exits_zero(
    ros, estimator_process, tmp_path, sig
):
    path = tmp_path / "map.sqlite"
    proc = estimator_process(
        params={**FAST, "map_file": str(path), "max_observation_rate": 1e5, "rate_burst": 1.0}
    )
    node = EstimatorClient(ros, proc)
    node.observe("B0", SE2(2.0, 1.0, 0.0), 10.0, C_OBS)
    stop = threading.Event()

    def flood() -> None:
        k = 0
        while not stop.is_set():
            k += 1
            msg = odometry_msg(
                "base_link", "B0", 10.0 + 1e-3 * k, SE2(2.0, 1.0, 0.0), cov36_2d(C_OBS)
            )
            node.pub_obs.publish(msg)
            stop.wait(0.001)

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:
        node.wait_count("accepted.observation", 50, timeout=20.0)
        # the behaviour, not the speed: saved and exit code 0 (a loaded machine under the
        # flood took more than 5 s)
        code = proc.stop(sig, timeout=30.0)
    finally:
        stop.set()
        thread.join(2.0)
    assert code == 0, proc.output
    assert "saved 1 beacon(s)" in proc.stderr
    assert path.is_file()
    assert "Traceback" not in proc.output, proc.output


def test_single_threaded_executor_switch(ros, estimator_process, tmp_path):
    path = tmp_path / "map.sqlite"
    proc = estimator_process(
        params={**FAST, "map_file": str(path)}, env={"ORASIS_EXECUTOR": "single_threaded"}
    )
    proc.wait_for_output("spinning on SingleThreadedExecutor", timeout=20.0)
    node = EstimatorClient(ros, proc)
    node.observe("B1", SE2(2.0, 1.0, 0.3), 10.0, C_OBS)
    assert node.fresh_beacon("B1").child_frame_id == "B1"
    assert proc.stop(signal.SIGTERM) == 0, proc.output
    assert "saved 1 beacon(s)" in proc.stderr


def test_unknown_executor_name_exits_2(estimator_process):
    proc = estimator_process(env={"ORASIS_EXECUTOR": "turbo"})
    assert proc.wait(timeout=20.0) == 2, proc.output
    assert "ORASIS_EXECUTOR" in proc.stderr
    assert "Traceback" not in proc.output, proc.output


def test_every_beacon_and_relation_is_republished_with_sliced_publishing(ros, estimator_process):
    proc = estimator_process(params={**FAST, "relations": ["base_link:B6"]})
    node = EstimatorClient(ros, proc)
    names = [f"B{i}" for i in range(7)]  # more than one tick sends: several slices
    for i, name in enumerate(names):
        node.observe(name, SE2(1.0 + i, 0.5 * i, 0.1 * i), 10.0, C_OBS)
    start_beacons, start_relations = len(node.beacons), len(node.relations)

    def republished() -> bool:
        got = [m.child_frame_id for m in node.beacons.messages[start_beacons:]]
        rel = node.relations.messages[start_relations:]
        return all(got.count(name) >= 3 for name in names) and len(rel) >= 3

    wait_until(republished, 20.0, "every beacon and the relation published 3 times")
    assert proc.stop(signal.SIGINT) == 0, proc.output
