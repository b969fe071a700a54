"""MRCLAM reader: parsing, barcode mapping and rejection counts on dataset 6 (real data).

Facts pinned here come from the dataset itself (Leung et al., IJRR 2011; found in
``$ORASIS_MRCLAM_DATASET``, ``$ORASIS_DATA/mrclam`` or ``../shared/data/mrclam`` beside the
repository): 20 subjects, robots 1-5 with barcodes 5, 14, 41, 32, 23, 15 landmarks
(subjects 6-20), and Robot1_Measurement.dat holding one unknown barcode (43).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from orasis_uncertainty.datasets import mrclam

_CANDIDATES = [
    os.environ.get("ORASIS_MRCLAM_DATASET", ""),
    str(Path(os.environ.get("ORASIS_DATA", "")) / "mrclam/MRCLAM_Dataset6")
    if os.environ.get("ORASIS_DATA")
    else "",
    str(Path(__file__).resolve().parents[2] / "shared/data/mrclam/MRCLAM_Dataset6"),
]


def dataset6_path() -> Path:
    for candidate in _CANDIDATES:
        if candidate and (Path(candidate) / "Barcodes.dat").is_file():
            return Path(candidate)
    if os.environ.get("CI"):
        pytest.fail("MRCLAM dataset 6 not found (set ORASIS_MRCLAM_DATASET)")
    pytest.skip("MRCLAM dataset 6 not found (set ORASIS_MRCLAM_DATASET)")


@pytest.fixture(scope="module")
def dataset() -> mrclam.MrclamDataset:
    return mrclam.load_dataset(dataset6_path())


def test_barcodes_map_to_subjects_and_robots_are_the_subjects_without_truth(dataset):
    assert dataset.robot_subjects == (1, 2, 3, 4, 5)
    assert sorted(dataset.landmarks) == list(range(6, 21))
    assert dataset.barcode_to_subject[5] == 1
    assert dataset.barcode_to_subject[23] == 5
    assert dataset.barcode_to_subject[63] == 6
    assert dataset.barcode_to_subject[25] == 20
    np.testing.assert_allclose(dataset.landmarks[6][:2], [0.58831396, -4.28264845])


def test_robot1_measurements_are_classified_and_rejections_counted(dataset):
    run = dataset.load_robot(1)
    assert run.raw_measurement_count == 1942
    assert run.rejected == {"other_robot": 407, "unknown_barcode": 1, "repeated_reading": 29}
    assert len(run.measurements) == 1942 - 407 - 1 - 29
    assert set(np.unique(run.measurements.subject)) <= set(range(6, 21))
    # the first row of the file: t 1248444189.599, barcode 14 (robot 2) -> rejected; the
    # second row: barcode 90 = subject 15, range 6.758, bearing -0.005
    assert run.measurements.t[0] == pytest.approx(1248444189.599)
    assert run.measurements.subject[0] == 15
    assert run.measurements.range[0] == pytest.approx(6.758)
    assert run.measurements.bearing[0] == pytest.approx(-0.005)


def test_every_robot_loads_with_time_ordered_streams(dataset):
    for robot in range(1, 6):
        run = dataset.load_robot(robot)
        assert len(run.odometry) > 50_000
        assert np.all(np.diff(run.odometry[:, 0]) >= 0)
        assert np.all(np.diff(run.measurements.t) >= 0)
        total = len(run.measurements) + sum(run.rejected.values())
        assert total == run.raw_measurement_count


def test_groundtruth_interpolation_hits_rows_and_wraps_heading(dataset):
    run = dataset.load_robot(2)
    row = run.groundtruth[100]
    np.testing.assert_allclose(run.groundtruth_pose(row[0]), row[1:], atol=1e-12)
    mid = run.groundtruth_pose(np.array([0.5 * (run.groundtruth[0, 0] + run.groundtruth[1, 0])]))
    assert mid.shape == (1, 3)
    assert np.all(np.abs(run.groundtruth_pose(run.groundtruth[:, 0])[:, 2]) <= np.pi)


def test_merged_event_order_is_by_time_with_odometry_first_at_ties():
    order = mrclam.merged_event_order(np.array([0.0, 1.0, 2.0]), np.array([1.0, 0.5, 3.0]))
    kinds = order[:, 0].tolist()
    index = order[:, 1].tolist()
    assert kinds == [0, 1, 0, 1, 0, 1]
    assert index == [0, 1, 1, 0, 2, 2]


def _write_folder(tmp_path: Path, measurement_rows: str) -> Path:
    (tmp_path / "Barcodes.dat").write_text("# header\n1 5\n2 14\n6 63\n7 81\n")
    (tmp_path / "Landmark_Groundtruth.dat").write_text("# h\n6 1.0 2.0 0.001 0.001\n7 3 4 0 0\n")
    (tmp_path / "Robot1_Odometry.dat").write_text("# h\n0.0 0.1 0.0\n1.0 0.1 0.0\n")
    (tmp_path / "Robot1_Groundtruth.dat").write_text("# h\n0.0 0 0 0\n1.0 0.1 0 0\n")
    (tmp_path / "Robot1_Measurement.dat").write_text("# h\n" + measurement_rows)
    return tmp_path


def test_small_folder_classifies_landmark_robot_and_unknown(tmp_path):
    rows = "0.1 63 1.0 0.1\n0.2 14 2.0 0.0\n0.3 99 1.0 0.0\n0.4 81 1.0 0.1\n0.5 63 1.0 0.1\n"
    folder = _write_folder(tmp_path, rows)
    data = mrclam.load_dataset(folder)
    assert data.robot_subjects == (1, 2)
    run = data.load_robot(1)
    # the reading of 63 at 0.5 repeats the one at 0.1 exactly (81 in between is another one)
    assert run.rejected == {"other_robot": 1, "unknown_barcode": 1, "repeated_reading": 1}
    assert run.measurements.subject.tolist() == [6, 7]


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        ("0.1 63 1.0\n", "expected 4 columns"),
        ("0.1 63 abc 0.1\n", "not a number"),
        ("0.1 63 nan 0.1\n", "non-finite"),
        ("0.5 63 1.0 0.1\n0.1 63 1.0 0.1\n", "time goes backwards"),
        ("0.1 63 -1.0 0.1\n", "negative range"),
    ],
)
def test_malformed_measurement_file_raises_value_error_naming_it(tmp_path, rows, message):
    folder = _write_folder(tmp_path, rows)
    data = mrclam.load_dataset(folder)
    with pytest.raises(ValueError, match=message):
        data.load_robot(1)


def test_missing_files_raise_value_error(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        mrclam.load_dataset(tmp_path / "nope")
    folder = _write_folder(tmp_path, "")
    data = mrclam.load_dataset(folder)
    with pytest.raises(ValueError, match="Odometry file not found"):
        data.load_robot(2)
    with pytest.raises(ValueError, match="positive integer"):
        data.load_robot(0)


def test_command_delay_estimate_is_about_0_2_s_on_robot_3(dataset):
    delay, table = mrclam.estimate_command_delay(dataset.load_robot(3))
    assert delay == pytest.approx(mrclam.DEFAULT_COMMAND_DELAY, abs=0.101)
    assert table[delay] < 0.6 * table[0.0]
