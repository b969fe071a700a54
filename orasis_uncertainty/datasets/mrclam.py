"""Reader for UTIAS MRCLAM dataset folders (pure numpy, no rclpy).

Leung, Halpern, Barfoot, Liu, "The UTIAS multi-robot cooperative localization and mapping
dataset", IJRR 30(8), 2011. A dataset folder holds, with ``#`` comment headers:

- ``Barcodes.dat``: subject, barcode.
- ``Landmark_Groundtruth.dat``: subject, x [m], y [m], sigma_x [m], sigma_y [m].
- ``RobotN_Odometry.dat``: t [s], forward velocity v [m/s], angular velocity omega [rad/s]
  (velocity *commands*; integrate them to get odometry).
- ``RobotN_Measurement.dat``: t [s], barcode, range [m], bearing [rad]. The header says
  "Subject #" but the column holds barcode numbers; map them with Barcodes.dat.
- ``RobotN_Groundtruth.dat``: t [s], x [m], y [m], theta [rad] (Vicon, world frame).

Subjects listed in Landmark_Groundtruth.dat are landmarks; every other subject of
Barcodes.dat is a robot, and its subject number is the robot's number N of its
``RobotN_*.dat`` files (subjects 1-5: robots 1-5). A measurement is classified as a landmark,
another robot or an unknown barcode (rejected, counted as ``unknown_barcode``). Readings of
another robot are kept apart (``RobotRun.robot_measurements``, subject = the robot read): the
single-robot replay does not use them and counts them as ``other_robot`` (its reject stamps
``rejected_t``), the cooperative replay (``datasets.mrclam_fleet``) does. A reading whose range
and bearing repeat the previous reading of the same subject exactly is a stale frame of the
camera pipeline, not a new measurement (the robot moves between frames): it is rejected as
``repeated_reading`` (1-2 % of the landmark readings of dataset 6; for robot readings it is
counted in ``RobotRun.robot_repeated``). Malformed files raise ValueError naming the file and
the problem.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "DEFAULT_COMMAND_DELAY",
    "EVENT_MEASUREMENT",
    "EVENT_ODOMETRY",
    "REJECT_OTHER_ROBOT",
    "REJECT_REPEATED",
    "REJECT_UNKNOWN_BARCODE",
    "Measurements",
    "MrclamDataset",
    "RobotRun",
    "estimate_command_delay",
    "interpolate_groundtruth",
    "load_dataset",
    "merged_event_order",
    "read_table",
]

REJECT_OTHER_ROBOT = "other_robot"
REJECT_UNKNOWN_BARCODE = "unknown_barcode"
REJECT_REPEATED = "repeated_reading"
#: The robots execute a velocity command about 0.2 s after its stamp: the cross-correlation of
#: the commanded yaw rate with the Vicon yaw rate peaks at 0.2 s for all five robots of
#: dataset 6 (``estimate_command_delay``), while the measurements line up with the Vicon
#: clock at 0.0 s. The replay shifts the command stamps by this delay.
DEFAULT_COMMAND_DELAY = 0.2
EVENT_ODOMETRY = 0
EVENT_MEASUREMENT = 1


def read_table(path: str | Path, columns: int) -> np.ndarray:
    """Read a whitespace-separated numeric table with ``#`` comments as an (N, columns) array.

    Raises ValueError (naming the file) if the file is missing, a row has the wrong number of
    columns, a value is not a number, or a value is not finite.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"MRCLAM file not found: {path}")
    try:  # fast path; on any defect the line-by-line parser below names it
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data" for empty tables
            table = np.loadtxt(path, comments="#", dtype=float, ndmin=2)
    except ValueError:
        table = None
    if table is not None and table.size == 0:
        return np.zeros((0, columns))
    if table is not None and table.shape[1] == columns and np.all(np.isfinite(table)):
        return table
    rows: list[list[float]] = []
    with path.open("r", encoding="ascii", errors="replace") as handle:
        for line_number, line in enumerate(handle, start=1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            parts = text.split()
            if len(parts) != columns:
                raise ValueError(
                    f"{path.name} line {line_number}: expected {columns} columns, got {len(parts)}"
                )
            try:
                values = [float(p) for p in parts]
            except ValueError:
                raise ValueError(
                    f"{path.name} line {line_number}: not a number in {text!r}"
                ) from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"{path.name} line {line_number}: non-finite value")
            rows.append(values)
    if not rows:
        return np.zeros((0, columns))
    return np.asarray(rows, dtype=float)


def _check_times(name: str, times: np.ndarray) -> None:
    if times.size > 1 and np.any(np.diff(times) < 0.0):
        first = int(np.argmax(np.diff(times) < 0.0))
        raise ValueError(f"{name}: time goes backwards at data row {first + 2}")


@dataclass(frozen=True)
class Measurements:
    """Range-bearing measurements of landmarks (accepted ones only), time-ordered."""

    t: np.ndarray  # (M,) s
    subject: np.ndarray  # (M,) int landmark subject
    range: np.ndarray  # (M,) m
    bearing: np.ndarray  # (M,) rad, counter-clockwise from the robot's x axis

    def __len__(self) -> int:
        return int(self.t.size)

    def slice_time(self, t0: float, t1: float) -> Measurements:
        keep = (self.t >= t0) & (self.t <= t1)
        return Measurements(self.t[keep], self.subject[keep], self.range[keep], self.bearing[keep])


@dataclass(frozen=True)
class RobotRun:
    """One robot's streams, with measurements already classified."""

    robot: int
    odometry: np.ndarray  # (N, 3): t, v, omega
    groundtruth: np.ndarray  # (K, 4): t, x, y, theta (world frame)
    measurements: Measurements  # landmark measurements only
    rejected: dict[str, int] = field(default_factory=dict)  # counts by reason
    rejected_t: dict[str, np.ndarray] = field(default_factory=dict)  # stamps by reason
    raw_measurement_count: int = 0
    #: readings of other robots' barcodes (subject = the robot read), repeats removed
    robot_measurements: Measurements | None = None
    robot_repeated: int = 0  # robot readings that repeat the previous one of that robot

    @property
    def start_time(self) -> float:
        return float(self.odometry[0, 0]) if len(self.odometry) else math.nan

    def groundtruth_pose(self, t: np.ndarray | float) -> np.ndarray:
        """Ground-truth (x, y, theta) at time(s) t, linearly interpolated (heading unwrapped).

        Times outside the ground-truth span are clamped to its ends.
        """
        x, y, th = interpolate_groundtruth(self.groundtruth, t)
        th = (th + np.pi) % (2.0 * np.pi) - np.pi
        return np.stack([x, y, th], axis=-1)


def interpolate_groundtruth(
    groundtruth: np.ndarray, t: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y and the (unwrapped, not yet wrapped) heading of rows (time, x, y, theta) at time(s)
    t, linearly interpolated; times outside the rows' span are clamped to its ends."""
    heading = np.unwrap(groundtruth[:, 3])
    t_arr = np.asarray(t, dtype=float)
    stamps = groundtruth[:, 0]
    return (
        np.interp(t_arr, stamps, groundtruth[:, 1]),
        np.interp(t_arr, stamps, groundtruth[:, 2]),
        np.interp(t_arr, stamps, heading),
    )


@dataclass(frozen=True)
class MrclamDataset:
    """A dataset folder: barcode table, landmark truth, and access to each robot's run."""

    path: Path
    barcode_to_subject: dict[int, int]
    landmarks: dict[int, np.ndarray]  # subject -> (x, y, sigma_x, sigma_y)
    robot_subjects: tuple[int, ...]

    def landmark_name(self, subject: int) -> str:
        return f"landmark_{int(subject)}"

    def landmark_truth(self) -> dict[int, np.ndarray]:
        """Subject -> true (x, y) in the world frame."""
        return {s: v[:2].copy() for s, v in self.landmarks.items()}

    def robot_files(self, robot: int) -> dict[str, Path]:
        return {
            kind: self.path / f"Robot{robot}_{kind}.dat"
            for kind in ("Odometry", "Measurement", "Groundtruth")
        }

    def load_robot(self, robot: int) -> RobotRun:
        """Read one robot's odometry, measurements and ground truth; classify measurements."""
        if int(robot) != robot or robot < 1:
            raise ValueError(f"robot number must be a positive integer, got {robot!r}")
        files = self.robot_files(int(robot))
        for kind, file in files.items():
            if not file.is_file():
                raise ValueError(f"robot {robot}: {kind} file not found: {file}")
        odometry = read_table(files["Odometry"], 3)
        measurement = read_table(files["Measurement"], 4)
        groundtruth = read_table(files["Groundtruth"], 4)
        if len(odometry) < 2:
            raise ValueError(f"{files['Odometry'].name}: fewer than two odometry rows")
        if len(groundtruth) < 2:
            raise ValueError(f"{files['Groundtruth'].name}: fewer than two ground-truth rows")
        _check_times(files["Odometry"].name, odometry[:, 0])
        _check_times(files["Measurement"].name, measurement[:, 0])
        _check_times(files["Groundtruth"].name, groundtruth[:, 0])
        if np.any(measurement[:, 2] < 0.0):
            raise ValueError(f"{files['Measurement'].name}: negative range")
        measurements, rejected_t = self.classify(measurement)
        robots, robot_repeated = self.robot_readings(measurement)
        return RobotRun(
            robot=int(robot),
            odometry=odometry,
            groundtruth=groundtruth,
            measurements=measurements,
            rejected={reason: int(t.size) for reason, t in rejected_t.items()},
            rejected_t=rejected_t,
            raw_measurement_count=len(measurement),
            robot_measurements=robots,
            robot_repeated=robot_repeated,
        )

    def classify(self, measurement: np.ndarray) -> tuple[Measurements, dict[str, np.ndarray]]:
        """Split raw (t, barcode, range, bearing) rows into landmark measurements and rejects.

        Returns the landmark measurements and, per rejection reason, the stamps rejected.
        """
        barcodes = measurement[:, 1]
        if np.any(barcodes != np.round(barcodes)):
            raise ValueError("measurement barcode column holds a non-integer value")
        codes = barcodes.astype(int)
        subjects = np.array([self.barcode_to_subject.get(int(c), -1) for c in codes], dtype=int)
        is_unknown = subjects < 0
        is_robot = np.isin(subjects, np.asarray(self.robot_subjects, dtype=int))
        is_landmark = ~is_unknown & ~is_robot
        is_repeat = _repeats(measurement, subjects, is_landmark)
        is_landmark &= ~is_repeat
        rejected_t = {
            REJECT_OTHER_ROBOT: measurement[is_robot, 0],
            REJECT_UNKNOWN_BARCODE: measurement[is_unknown, 0],
            REJECT_REPEATED: measurement[is_repeat, 0],
        }
        kept = measurement[is_landmark]
        return (
            Measurements(kept[:, 0], subjects[is_landmark], kept[:, 2], kept[:, 3]),
            rejected_t,
        )

    def robot_readings(self, measurement: np.ndarray) -> tuple[Measurements, int]:
        """The raw (t, barcode, range, bearing) rows that read another robot's barcode, as
        measurements whose subject is the robot read, without the exact repeats (stale camera
        frames); and the number of repeats removed."""
        codes = np.round(measurement[:, 1]).astype(int)
        subjects = np.array([self.barcode_to_subject.get(int(c), -1) for c in codes], dtype=int)
        is_robot = np.isin(subjects, np.asarray(self.robot_subjects, dtype=int))
        is_repeat = _repeats(measurement, subjects, is_robot)
        keep = is_robot & ~is_repeat
        kept = measurement[keep]
        return (
            Measurements(kept[:, 0], subjects[keep], kept[:, 2], kept[:, 3]),
            int(np.count_nonzero(is_repeat)),
        )


def _repeats(measurement: np.ndarray, subjects: np.ndarray, among: np.ndarray) -> np.ndarray:
    """Mask of the rows ``among`` whose (range, bearing) equal the previous row of the same
    subject exactly."""
    is_repeat = np.zeros(len(measurement), dtype=bool)
    previous: dict[int, tuple[float, float]] = {}
    for k in np.flatnonzero(among):
        reading = (float(measurement[k, 2]), float(measurement[k, 3]))
        if previous.get(int(subjects[k])) == reading:
            is_repeat[k] = True
        previous[int(subjects[k])] = reading
    return is_repeat


def load_dataset(path: str | Path) -> MrclamDataset:
    """Read Barcodes.dat and Landmark_Groundtruth.dat of an MRCLAM folder."""
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"MRCLAM dataset folder not found: {root}")
    barcodes = read_table(root / "Barcodes.dat", 2)
    landmarks = read_table(root / "Landmark_Groundtruth.dat", 5)
    if len(barcodes) == 0:
        raise ValueError("Barcodes.dat holds no rows")
    if len(landmarks) == 0:
        raise ValueError("Landmark_Groundtruth.dat holds no rows")
    mapping: dict[int, int] = {}
    for subject, code in barcodes:
        if subject != round(subject) or code != round(code):
            raise ValueError(f"Barcodes.dat: non-integer entry {subject} {code}")
        if int(code) in mapping:
            raise ValueError(f"Barcodes.dat: barcode {int(code)} listed twice")
        mapping[int(code)] = int(subject)
    truth: dict[int, np.ndarray] = {}
    for row in landmarks:
        subject = int(row[0])
        if subject in truth:
            raise ValueError(f"Landmark_Groundtruth.dat: subject {subject} listed twice")
        truth[subject] = row[1:].copy()
    missing = sorted(set(truth) - set(mapping.values()))
    if missing:
        raise ValueError(f"Landmark_Groundtruth.dat: subjects {missing} have no barcode")
    robots = tuple(sorted(set(mapping.values()) - set(truth)))
    return MrclamDataset(
        path=root, barcode_to_subject=mapping, landmarks=truth, robot_subjects=robots
    )


def merged_event_order(odometry_t: np.ndarray, measurement_t: np.ndarray) -> np.ndarray:
    """Time-ordered merge of two streams as an (N + M, 2) int array of (kind, index).

    kind is EVENT_ODOMETRY or EVENT_MEASUREMENT. At equal stamps odometry comes first, so
    a measurement is applied after the motion up to its own time.
    """
    odometry_t = np.asarray(odometry_t, dtype=float)
    measurement_t = np.asarray(measurement_t, dtype=float)
    times = np.concatenate([odometry_t, measurement_t])
    kinds = np.concatenate(
        [
            np.full(odometry_t.size, EVENT_ODOMETRY, dtype=int),
            np.full(measurement_t.size, EVENT_MEASUREMENT, dtype=int),
        ]
    )
    index = np.concatenate([np.arange(odometry_t.size), np.arange(measurement_t.size)])
    order = np.lexsort((index, kinds, times))
    return np.stack([kinds[order], index[order]], axis=1)


def estimate_command_delay(
    run: RobotRun, delays: np.ndarray | None = None, smoothing: float = 0.5
) -> tuple[float, dict[float, float]]:
    """Delay [s] between the command stamps and the motion, from the yaw rates.

    The commanded yaw rate (box-smoothed over ``smoothing`` s) shifted by each candidate delay
    is compared with the Vicon yaw rate (central difference over ``smoothing`` s) on a 20 Hz
    grid; returns the delay of least mean squared difference and the whole table.
    """
    if delays is None:
        delays = np.round(np.arange(-0.5, 1.0001, 0.1), 3)
    odo, gt = run.odometry, run.groundtruth
    t0 = max(odo[0, 0], gt[0, 0]) + 5.0
    t1 = min(odo[-1, 0], gt[-1, 0]) - 5.0
    if t1 <= t0:
        raise ValueError("estimate_command_delay: odometry and ground truth barely overlap")
    grid = np.arange(t0, t1, 0.05)
    heading = np.unwrap(gt[:, 3])
    half = 0.5 * smoothing
    true_rate = (
        np.interp(grid + half, gt[:, 0], heading) - np.interp(grid - half, gt[:, 0], heading)
    ) / smoothing
    width = max(1, round(smoothing / 0.05))
    table = {}
    for delay in delays:
        idx = np.clip(np.searchsorted(odo[:, 0], grid - delay, side="right") - 1, 0, len(odo) - 1)
        commanded = np.convolve(odo[idx, 2], np.ones(width) / width, mode="same")
        table[float(delay)] = float(np.mean((commanded - true_rate) ** 2))
    best = min(table, key=lambda d: table[d])
    return best, table
