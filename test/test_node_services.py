"""The installed ``estimator``: ~/save, ~/reset and map_file.

With ``map_file`` set the store is loaded at start, saved on ``~/save`` and on shutdown
(SIGINT and SIGTERM, exit code 0); a restart with the same file continues with the same
beacons (same published estimates).
"""

from __future__ import annotations

import signal

import numpy as np
import pytest
from node_helpers import EstimatorClient, msg_cov2, msg_pose2

from orasis_uncertainty.geometry.se2 import SE2

pytestmark = pytest.mark.ros

FAST = {"publish_rate": 20.0, "diagnostics_period": 0.05}
C_OBS = np.diag([0.04, 0.03, 0.01])


def estimates(node: EstimatorClient, names: list[str]) -> dict[str, tuple]:
    out = {}
    for name in names:
        m = node.fresh_beacon(name)
        out[name] = (tuple(msg_pose2(m).to_array()), tuple(msg_cov2(m).ravel()))
    return out


def test_save_service_and_restart_with_map_file(ros, estimator_process, tmp_path):
    path = tmp_path / "map.sqlite"
    params = {**FAST, "map_file": str(path)}
    proc = estimator_process(params=params)
    node = EstimatorClient(ros, proc)
    node.observe("B1", SE2(2.0, 1.0, 0.3), 10.0, C_OBS)
    node.observe("B2", SE2(-1.0, 3.0, 0.0), 10.0, C_OBS)
    node.observe("B1", SE2(2.05, 0.98, 0.31), 10.1, C_OBS)
    res = ros.call_trigger("/estimator/save", timeout=10.0)
    assert res.success, res.message
    assert path.is_file()
    assert "2 beacon" in res.message
    before = estimates(node, ["B1", "B2"])
    assert proc.stop(signal.SIGTERM) == 0, proc.output
    assert "saved 2 beacon(s)" in proc.stderr
    node.diag.clear()
    node.beacons.clear()

    # restart with the same map_file: the same beacons, the same estimates
    proc2 = estimator_process(params=params)
    node2 = EstimatorClient(ros, proc2)
    assert "loaded" in proc2.stderr
    after = estimates(node2, ["B1", "B2"])
    for name in ("B1", "B2"):
        np.testing.assert_allclose(after[name][0], before[name][0], atol=1e-12)
        np.testing.assert_allclose(after[name][1], before[name][1], atol=1e-12)
    assert node2.values()["beacons_tracked"] == "2"
    # it goes on: a new observation refines B2, a new beacon B3 is added
    node2.observe("B2", SE2(-1.0, 3.0, 0.0), 5.0, C_OBS)
    node2.observe("B3", SE2(0.0, -2.0, 0.0), 5.0, C_OBS)
    assert node2.values()["beacons"].split(",") == ["B1", "B2", "B3"]
    # shutdown by SIGINT saves too
    assert proc2.stop(signal.SIGINT) == 0, proc2.output
    assert "saved 3 beacon(s)" in proc2.stderr


def test_reset_service_empties_the_store(ros, estimator_process):
    proc = estimator_process(params=FAST)
    node = EstimatorClient(ros, proc)
    node.observe("B1", SE2(2.0, 1.0, 0.3), 10.0, C_OBS)
    res = ros.call_trigger("/estimator/reset", timeout=10.0)
    assert res.success
    assert "1 beacon" in res.message
    node.wait_values(lambda v: v["beacons_tracked"] == "0", what="no beacons after reset")
    assert "store reset" in proc.stderr
    # and the estimator goes on (stamps were forgotten with the store)
    node.observe("B9", SE2(1.0, 1.0, 0.0), 1.0, C_OBS)
    assert node.values()["beacons"] == "B9"


def test_save_without_map_file_fails_with_a_reason(ros, estimator_process):
    proc = estimator_process(params=FAST)
    EstimatorClient(ros, proc)
    res = ros.call_trigger("/estimator/save", timeout=10.0)
    assert not res.success
    assert "map_file" in res.message
    assert proc.stop(signal.SIGINT) == 0


def test_unreadable_map_file_stops_the_node_and_keeps_the_file(estimator_process, tmp_path):
    path = tmp_path / "broken.sqlite"
    path.write_bytes(b"this is not a store")
    proc = estimator_process(params={**FAST, "map_file": str(path)})
    code = proc.wait(timeout=20.0)
    assert code != 0
    assert "map_file" in proc.stderr or str(path) in proc.stderr
    assert path.read_bytes() == b"this is not a store"
