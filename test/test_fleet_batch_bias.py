"""The fleet batch optimum with a range bias per robot (``evaluation.mrclam_fleet``,
``replay --batch-range-bias``): a range offset put into one robot's readings is found as that
robot's bias, and the map it would have pulled stays where it was; bad values are refused."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from test_mrclam import dataset6_path

from orasis_uncertainty.apps import replay
from orasis_uncertainty.datasets.mrclam_fleet import FleetStream, build_fleet_stream, fleet_config
from orasis_uncertainty.datasets.mrclam_stream import ReplayOptions
from orasis_uncertainty.evaluation.mrclam_fleet import fleet_batch_reference

OFFSET = 0.15  # m, added to every range robot 2 reads


@pytest.fixture(scope="module")
def fleet() -> FleetStream:
    options = ReplayOptions(dataset=Path(dataset6_path()), robot=1, duration=120.0)
    return build_fleet_stream(options, (1, 2, 4))


def _longer_ranges(fs: FleetStream, robot: int, offset: float) -> FleetStream:
    """``fs`` with ``offset`` added to the range of every reading ``robot`` makes (both
    kinds), the directions unchanged."""

    def longer(points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        return pts * (1.0 + offset / np.linalg.norm(pts, axis=1))[:, None]

    streams = dict(fs.streams)
    streams[robot] = dataclasses.replace(
        fs.streams[robot], obs_point=longer(fs.streams[robot].obs_point)
    )
    rr_point = np.array(fs.rr_point, dtype=float, copy=True)
    mine = fs.rr_observer == robot
    rr_point[mine] = longer(rr_point[mine])
    return dataclasses.replace(fs, streams=streams, rr_point=rr_point)


def test_a_range_offset_of_one_robot_is_found_as_its_bias_and_leaves_the_map(fleet):
    config = fleet_config(fleet)
    plain = fleet_batch_reference(fleet, config, range_bias_sigma=0.5)
    shifted = _longer_ranges(fleet, 2, OFFSET)
    found = fleet_batch_reference(shifted, config, range_bias_sigma=0.5)
    unmodelled = fleet_batch_reference(shifted, config)
    assert set(found.range_bias) == {1, 2, 4}
    assert not unmodelled.range_bias
    # the offset moves robot 2's bias by itself, the other robots' by much less
    assert found.range_bias[2] - plain.range_bias[2] == pytest.approx(OFFSET, abs=0.03)
    for r in (1, 4):
        assert abs(found.range_bias[r] - plain.range_bias[r]) < 0.03
    # with the bias unknown the map stays near the unshifted one; without, it is pulled
    assert plain.names == found.names == unmodelled.names
    moved_found = np.linalg.norm(found.means - plain.means, axis=1).max()
    moved_unmodelled = np.linalg.norm(unmodelled.means - plain.means, axis=1).max()
    assert moved_found < 0.5 * moved_unmodelled


@pytest.mark.parametrize("sigma", [0.0, -0.1, float("nan"), float("inf")])
def test_a_range_bias_sigma_that_is_not_a_positive_length_is_refused(fleet, sigma):
    with pytest.raises(ValueError, match="range_bias_sigma"):
        fleet_batch_reference(fleet, fleet_config(fleet), range_bias_sigma=sigma)


def test_the_replay_refuses_a_range_bias_without_an_offline_fleet(capsys):
    data = str(dataset6_path())
    assert replay.main([data, "--robot", "1", "--batch-range-bias", "0.2", "--quiet"]) == 2
    assert "--batch-range-bias needs --robots and --offline" in capsys.readouterr().err
    assert replay.main([data, "--robots", "1,2", "--batch-range-bias", "0.2"]) == 2
    assert replay.main([data, "--robots", "1,2", "--offline", "--batch-range-bias", "-1"]) == 2
    assert "positive number of metres" in capsys.readouterr().err
