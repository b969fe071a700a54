"""RelationClient from a separate process against the installed estimator node: lookup,
wait_for (asking for a pair through the parameter service) and errors that explain
themselves."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest
from node_helpers import cov36_2d, odometry_msg, pose_stamped_msg, reliable

from orasis_uncertainty.geometry.se2 import SE2
from ros_harness import ros_environment

pytestmark = [pytest.mark.ros, pytest.mark.slow]

CLIENT_SCRIPT = r"""
import json, sys
import rclpy
from orasis_uncertainty.errors import UnknownFrameError
from orasis_uncertainty.ros import EstimatorNotRunning, RelationClient, RelationNotAvailable

def say(**kw):
    print(json.dumps(kw), flush=True)

rclpy.init()
with RelationClient(estimator="/nobody", service_timeout=1.0) as nobody:
    try:
        nobody.lookup("odom", "base_link")
    except EstimatorNotRunning as exc:
        say(case="not running", error=str(exc))
with RelationClient() as client:
    rel = client.wait_for("odom", "base_link", timeout=60.0)
    say(case="odom base", stamp=rel.stamp, x=rel.transform.mean.x, parent=rel.parent)
    rel = client.wait_for("base_link", "beacon_0", timeout=60.0)
    say(case="base beacon", stamp=rel.stamp, x=rel.transform.mean.x, y=rel.transform.mean.y)
    back = client.lookup("beacon_0", "base_link")
    say(case="reverse", stamp=back.stamp)
    try:
        client.lookup("odom", "no_such_frame")
    except UnknownFrameError as exc:
        say(case="unknown", error=str(exc))
    try:
        client.wait_for("odom", "beacon_7", timeout=1.0)
    except TimeoutError as exc:
        say(case="timeout", error=str(exc))
rclpy.try_shutdown()
say(case="done")
"""


@pytest.fixture
def fed_estimator(ros, estimator_process):
    """An installed estimator node fed by this process: the robot creeps forward at 20 Hz
    (odometry) and sees beacon_0 at 4 Hz (position-only observations)."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry

    estimator = estimator_process(params={"publish_rate": 10.0})
    estimator.wait_for_output("estimator ready", timeout=30.0)
    pub_odom = ros.publisher(PoseWithCovarianceStamped, "odometry", reliable())
    pub_obs = ros.publisher(Odometry, "observations", reliable())
    ros.wait_for_subscribers(pub_odom)
    ros.wait_for_subscribers(pub_obs)
    stop = threading.Event()
    odom_cov = cov36_2d(np.diag([1e-4, 1e-4, 1e-5]))
    obs_cov = cov36_2d(np.diag([0.01, 0.01, 1e6]))

    def feed() -> None:
        k = 0
        while not stop.wait(0.05):
            stamp = 1000.0 + 0.05 * k
            pub_odom.publish(pose_stamped_msg("odom", stamp, SE2(0.001 * k, 0.0, 0.0), odom_cov))
            if k % 5 == 0:
                seen = SE2(2.0 - 0.001 * k, 0.5, 0.0)
                pub_obs.publish(odometry_msg("base_link", "beacon_0", stamp, seen, obs_cov))
            k += 1

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        yield estimator
    finally:
        stop.set()
        feeder.join(timeout=5.0)


def _run(code: str, domain_id: int) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code],
        env=ros_environment(domain_id),
        capture_output=True,
        text=True,
        timeout=180,
    )


def test_relation_client_in_another_process_gets_relations_and_explains_errors(
    ros, fed_estimator, ros_domain
):
    done = _run(CLIENT_SCRIPT, ros_domain.domain_id)
    assert done.returncode == 0, done.stdout + done.stderr
    said = {d["case"]: d for d in map(json.loads, done.stdout.splitlines())}
    assert "done" in said, done.stdout + done.stderr
    assert "/nobody/get_parameters" in said["not running"]["error"]
    assert "running" in said["not running"]["error"]
    assert said["odom base"]["parent"] == "odom" and said["odom base"]["stamp"] >= 1000.0
    beacon = said["base beacon"]
    assert beacon["x"] == pytest.approx(2.0, abs=0.2) and beacon["y"] == pytest.approx(0.5, abs=0.2)
    assert said["reverse"]["stamp"] >= beacon["stamp"] - 1.0
    assert "no_such_frame" in said["unknown"]["error"] and "not known" in said["unknown"]["error"]
    assert "beacon_7" in said["timeout"]["error"] and "1 s" in said["timeout"]["error"]
    # the client asked the estimator for the pairs it did not publish (base_link -> beacon_0
    # comes on `beacons`, output_frame being the base frame, unless the client asked before
    # the first one arrived)
    relations = set(ros.get_parameters("estimator", ["relations"])["relations"])
    assert {"odom:base_link", "odom:beacon_7"} <= relations
    assert relations <= {"odom:base_link", "odom:beacon_7", "base_link:beacon_0"}


def test_readme_client_snippet_runs_as_pasted(fed_estimator, ros_domain):
    from test_readme import python_blocks

    (block,) = [b for b in python_blocks("README.md") if "RelationClient" in b]
    done = _run(block, ros_domain.domain_id)
    assert done.returncode == 0, done.stdout + done.stderr
    stamp, *_ = done.stdout.split()
    assert float(stamp) >= 1000.0
