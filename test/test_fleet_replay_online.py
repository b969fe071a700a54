"""The online cooperative replay (``replay DATASET --robots ...`` without --offline): one fleet
node per robot over DDS in one domain gives the offline replay's figures, without and with
the calibration states (on by default: ``--range-bias``, the nodes' ``range_bias_sigma``,
with ``--odometry-gain``, the nodes' ``odometry_gain_sigma``; 0 turns them off)."""

from __future__ import annotations

import json
import math

import pytest
from test_mrclam import dataset6_path

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROBOTS = "1,2,4"
DURATION = "90"


def _figures(summary: dict) -> dict[str, float]:
    out = {"landmark_rmse_m": summary["landmark_rmse_m"]}
    for r, s in summary["per_robot"].items():
        for key in ("landmark_rmse_m", "robot_rmse_m", "mean_nees"):
            out[f"{r}/{key}"] = s[key]
    for r, b in summary.get("range_bias", {}).get("range_bias_m", {}).items():
        out[f"{r}/range_bias_m"] = b
    gains = summary.get("odometry_gain", {})
    for key in ("yaw_rate_gain", "speed_gain"):
        for r, v in gains.get(key, {}).items():
            out[f"{r}/{key}"] = v
    return out


@pytest.mark.parametrize(
    ("bias", "figures"),
    [(["--range-bias", "0", "--odometry-gain", "0"], 10), ([], 19)],
    ids=["no_calibration", "range_bias_and_odometry_gains_by_default"],
)
def test_online_cooperative_replay_gives_the_offline_figures(
    ros_domain, tmp_path, monkeypatch, bias, figures
):
    from orasis_uncertainty.apps.replay import main

    monkeypatch.setenv("ROS_DOMAIN_ID", str(ros_domain.domain_id))
    dataset = str(dataset6_path())
    common = [dataset, "--robots", ROBOTS, "--duration", DURATION, "--quiet", *bias]
    assert main([*common, "--offline", "--json", str(tmp_path / "offline.json")]) == 0
    assert main([*common, "--json", str(tmp_path / "online.json")]) == 0
    offline = json.loads((tmp_path / "offline.json").read_text())
    online = json.loads((tmp_path / "online.json").read_text())
    assert (offline["mode"], online["mode"]) == ("offline", "online")
    # duplicates are counted, never applied: a sync answer may cross a live batch online
    online["counts"].pop("duplicates"), offline["counts"].pop("duplicates")
    assert online["counts"] == offline["counts"]
    assert online["counts"]["accepted"]["robot"] > 0  # robot-robot readings crossed over
    a, b = _figures(offline), _figures(online)
    assert set(a) == set(b) and len(a) == figures
    for key in a:
        assert math.isfinite(a[key])
        assert abs(a[key] - b[key]) <= 1e-6, (key, a[key], b[key])
    assert online["online_node_difference_m"] <= 1e-9
    # nothing refused but the handshake that goes first on each input topic
    assert all(set(r) <= {"unknown_frame"} for r in online["online_refused"].values())
    for traffic in online["online_traffic"].values():
        assert traffic["bytes_received"] > 0 and traffic["batches_sent"] > 0
