"""Bandwidth of the fleet topic per robot, against one nav_msgs/Odometry per
measurement (the plain ROS layout), on the same measurements.

For each robot of a stream, the fleet node's bytes are the wire batches
(``estimation.fleet_wire``) of its measurements cut at every ``--batch-period`` s of stamps
(at the nominal, real-time rate a node sends one batch per ``batch_period`` of wall time),
each in a std_msgs/UInt8MultiArray serialized by rclpy (CDR: the payload and 16 bytes). The
peer is every measurement as its own nav_msgs/Odometry (pose, 36-covariance, twist; frame
names and stamp) serialized by rclpy. Both leave out the RTPS headers of each sample (tens of
bytes a sample; the peer sends several times more samples). Figures are bytes per second of
data: the robot's bytes over its stamp span.

Streams: ``mrclam`` (dataset 6, the cooperative replay's measurements of ``--robots``; from
``$ORASIS_MRCLAM_DATASET`` or ``../shared/data/mrclam/MRCLAM_Dataset6`` next to the repository)
and ``nominal`` (a robot at 10 Hz odometry and 5 landmark readings a second, named
``landmark_<k>`` with k < 200, with 1 robot reading a second: the fleet scale goal's point; the
bytes do not depend on the values).

Run: ``python bench/bench_fleet_bandwidth.py [--robots 1,2,3,4,5] [--batch-period 0.2]``.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from orasis_uncertainty.estimation.fleet import (
    LandmarkReading,
    Measurement,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.estimation.fleet_wire import encode_batch

REPO = Path(__file__).resolve().parent.parent


def _dataset() -> Path:
    env = os.environ.get("ORASIS_MRCLAM_DATASET")
    return Path(env) if env else REPO.parent / "shared" / "data" / "mrclam" / "MRCLAM_Dataset6"


def _fleet_bytes(robot: int, ms: Sequence[Measurement], period: float) -> tuple[int, int]:
    """(bytes, messages) of the node's batches: a batch per ``period`` s of stamps."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import UInt8MultiArray

    total = messages = 0
    stamps = np.array([m.stamp for m in ms])
    bins = np.floor((stamps - stamps[0]) / period).astype(int)
    cuts = np.flatnonzero(np.diff(bins)) + 1
    for chunk in np.split(np.arange(len(ms)), cuts):
        msg = UInt8MultiArray()
        msg.data = encode_batch(robot, [ms[i] for i in chunk])
        total += len(serialize_message(msg))
        messages += 1
    return total, messages


def _peer_bytes(ms: Sequence[Measurement]) -> int:
    """Bytes of one serialized nav_msgs/Odometry per measurement."""
    from nav_msgs.msg import Odometry as OdometryMsg
    from rclpy.serialization import serialize_message

    total = 0
    for m in ms:
        msg = OdometryMsg()
        msg.header.frame_id = "odom" if isinstance(m, Odometry) else "base_link"
        msg.child_frame_id = (
            "base_link"
            if isinstance(m, Odometry)
            else m.landmark
            if isinstance(m, LandmarkReading)
            else f"robot{m.observed}"
        )
        total += len(serialize_message(msg))
    return total


def _nominal(robot: int, seconds: float = 60.0) -> list[Measurement]:
    out: list[Measurement] = []
    cov3, cov2 = np.eye(3) * 1e-4, np.eye(2) * 1e-2
    seq = 0
    for k in range(int(seconds * 10)):
        t = 1000.0 + 0.1 * k
        out.append(Odometry(robot, seq, t, np.zeros(3), cov3))
        seq += 1
        if k % 2 == 0:
            name = f"landmark_{100 + k % 100}"
            out.append(LandmarkReading(robot, seq, t, name, np.ones(2), cov2))
            seq += 1
        if k % 10 == 0:
            out.append(RobotReading(robot, seq, t, robot + 1, np.ones(2), cov2))
            seq += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="1,2,3,4,5", help="MRCLAM robots (default all)")
    parser.add_argument("--batch-period", type=float, default=0.2, help="s of stamps a batch")
    args = parser.parse_args(argv)
    streams: dict[str, list[Measurement]] = {"nominal": _nominal(1)}
    dataset = _dataset()
    if (dataset / "Barcodes.dat").is_file():
        from orasis_uncertainty.datasets.mrclam_fleet import build_fleet_stream
        from orasis_uncertainty.datasets.mrclam_stream import ReplayOptions

        robots = [int(r) for r in args.robots.split(",")]
        fs = build_fleet_stream(ReplayOptions(dataset=dataset, robot=robots[0]), robots)
        for r in robots:
            streams[f"mrclam robot {r}"] = [m for m in fs.measurements if m.robot == r]
    else:
        print(f"(no MRCLAM dataset at {dataset.name}: the nominal stream only)")
    print(
        f"{'stream':<16}{'span [s]':>10}{'meas/s':>9}{'fleet B/s':>11}{'batches/s':>11}"
        f"{'peer B/s':>10}{'peer msgs/s':>12}{'fleet/peer':>12}"
    )
    for name, ms in streams.items():
        span = ms[-1].stamp - ms[0].stamp
        fleet, batches = _fleet_bytes(ms[0].robot, ms, args.batch_period)
        peer = _peer_bytes(ms)
        print(
            f"{name:<16}{span:>10.1f}{len(ms) / span:>9.1f}{fleet / span:>11.0f}"
            f"{batches / span:>11.2f}{peer / span:>10.0f}{len(ms) / span:>12.1f}"
            f"{fleet / peer:>12.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
