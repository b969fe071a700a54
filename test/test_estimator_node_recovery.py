"""The estimator node's recovery from unmodelled motion, end to end: the counters in /diagnostics
and the estimates after a kidnap (odometry reports a 0.5 rad turn that did not happen)."""

from __future__ import annotations

import numpy as np
import pytest
from node_helpers import EstimatorClient, cov36_2d, msg_pose2, odometry_msg, pose_stamped_msg

from orasis_uncertainty.geometry.se2 import SE2

pytestmark = pytest.mark.ros

FAST = {"publish_rate": 20.0, "diagnostics_period": 0.05}
C_OBS = np.diag([0.04, 0.03, 0.01])
C_ODOM = cov36_2d(np.diag([1e-4, 1e-4, 1e-4]))
BEACONS = {"B1": SE2(2.0, 1.0, 0.3), "B2": SE2(-1.0, 3.0, 0.0), "B3": SE2(1.0, -2.0, 0.5)}


def _odometry(node: EstimatorClient, pose: SE2, stamp: float) -> None:
    n = node.count("accepted.odometry")
    node.pub_odometry.publish(pose_stamped_msg("odom", stamp, pose, C_ODOM))
    node.wait_count("accepted.odometry", n + 1)


def _publish_observation(node: EstimatorClient, name: str, stamp: float) -> None:
    node.pub_obs.publish(odometry_msg("base_link", name, stamp, BEACONS[name], cov36_2d(C_OBS)))


@pytest.mark.parametrize("recovery", [True, False])
def test_node_recovers_after_a_kidnap_and_reports_it(ros, estimator_process, recovery):
    proc = estimator_process(params={**FAST, "recovery": recovery})
    node = EstimatorClient(ros, proc)
    for stamp in (1.0, 2.0):
        _odometry(node, SE2(0.0, 0.0, 0.0), stamp)
        for name, pose in BEACONS.items():
            node.observe(name, pose, stamp, C_OBS)
    # the kidnap: odometry says the robot turned by 0.5 rad; it did not (the beacons are seen
    # where they were, far outside the gate of the turned pose)
    _odometry(node, SE2(0.0, 0.0, 0.5), 3.0)
    _publish_observation(node, "B1", 3.0)
    node.wait_count("rejected.gated", 1)
    _publish_observation(node, "B2", 3.0)
    node.wait_count("rejected.gated", 2)
    _publish_observation(node, "B3", 3.0)
    if recovery:
        values = node.wait_count("warnings.recovery", 1)
        assert values["warnings.recovered_observation"] == "2"
        assert values["rejected.gated"] == "2" and values["accepted.observation"] == "7"
        for name, pose in BEACONS.items():  # back where they are seen from the base
            est = msg_pose2(node.fresh_beacon(name))
            assert np.allclose(est.to_array(), pose.to_array(), atol=0.05), (name, est)
    else:
        values = node.wait_count("rejected.gated", 3)
        assert "warnings.recovery" not in values and values["accepted.observation"] == "6"
