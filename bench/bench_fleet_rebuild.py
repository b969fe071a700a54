"""What a rebuild of the fleet map from its measurement log costs, against the run
that built the map by feeding the measurements (the peer: the offline cooperative replay's
estimator), on the same measurements, in the same run.

Rows, each ending with the final landmark map (``landmark_map``), CPU seconds of this
process (one BLAS thread): feeding every measurement in stamp order into a
``FleetEstimator`` (``add``) without checkpoints (``checkpoint_period`` 0: the peer) and with
the default ones; ``rebuild(full=True)``, a replay of the whole log; a partition that heals:
robot ``--robot`` (default the last) is left out of the watermark for its last ``--heal`` s
(default 60) while the others go on, then its held-back measurements arrive, and the
rebuild they cause starts from the newest checkpoint before them; ``load_fleet_log`` of the
log file (a node restarting from its file). Every map is checked bit for bit against the
fed one. Also the log file's size.

Stream: MRCLAM dataset 6, the cooperative replay's measurements of ``--robots`` (from
``$ORASIS_MRCLAM_DATASET`` or ``../shared/data/mrclam/MRCLAM_Dataset6`` next to the
repository).

Run: ``OPENBLAS_NUM_THREADS=1 python bench/bench_fleet_rebuild.py [--robots 1,2,3,4,5]
[--heal 60]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from orasis_uncertainty.datasets.mrclam_fleet import build_fleet_stream, fleet_config
from orasis_uncertainty.datasets.mrclam_stream import ReplayOptions
from orasis_uncertainty.estimation.fleet import FleetEstimator
from orasis_uncertainty.estimation.fleet_log import load_fleet_log, save_fleet_log

REPO = Path(__file__).resolve().parent.parent


def _dataset() -> Path:
    env = os.environ.get("ORASIS_MRCLAM_DATASET")
    return Path(env) if env else REPO.parent / "shared" / "data" / "mrclam" / "MRCLAM_Dataset6"


def _same(a, b) -> bool:
    return a[0] == b[0] and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])


def _timed(run):
    t0 = time.process_time()
    out = run()
    return out, time.process_time() - t0


class _TimedCheckpoints(FleetEstimator):
    """The estimator, with the CPU time of its checkpoints added up."""

    checkpoint_cpu = 0.0
    checkpoints_taken = 0

    def _take_checkpoint(self) -> None:
        t0 = time.process_time()
        super()._take_checkpoint()
        self.checkpoint_cpu += time.process_time() - t0
        self.checkpoints_taken += 1


def _fed_map(config, measurements):
    """(the estimator fed ``measurements`` in order, its final landmark map)."""
    est = _TimedCheckpoints(config)
    for m in measurements:
        est.add(m)
    return est, est.landmark_map()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="1,2,3,4,5", help="robots of the fleet")
    parser.add_argument("--robot", type=int, default=None, help="the robot of the partition")
    parser.add_argument(
        "--heal", type=float, default=60.0, help="s of data the partition holds back"
    )
    parser.add_argument(
        "--checkpoint-period",
        type=float,
        default=None,
        help="s of data between checkpoints (default: FleetConfig's)",
    )
    args = parser.parse_args()
    robots = tuple(int(r) for r in args.robots.split(","))
    cut_robot = robots[-1] if args.robot is None else args.robot
    fs = build_fleet_stream(ReplayOptions(dataset=_dataset(), robot=robots[0]), robots)
    config = fleet_config(fs)
    if args.checkpoint_period is not None:
        config = dataclasses.replace(config, checkpoint_period=args.checkpoint_period)
    ms = fs.measurements
    rows = []
    peer_config = dataclasses.replace(config, checkpoint_period=0.0)
    (_peer, fed0), t_peer = _timed(lambda: _fed_map(peer_config, ms))
    rows.append(("feeding, no checkpoints (the peer)", t_peer, None))
    (est, fed), t_feed = _timed(lambda: _fed_map(config, ms))
    every = (
        f"feeding, checkpoints every {config.checkpoint_period:g} s "
        f"({est.checkpoints_taken} taken: {est.checkpoint_cpu:.2f} s of it)"
    )
    rows.append((every, t_feed, _same(fed0, fed)))

    def full_replay():
        est.rebuild(full=True)
        return est.landmark_map()

    rebuilt, t_full = _timed(full_replay)
    rows.append(("rebuild(full=True): the whole log", t_full, _same(fed0, rebuilt)))
    begin, end = min(m.stamp for m in ms), max(m.stamp for m in ms)
    cut = {(m.robot, m.seq) for m in ms if m.robot == cut_robot and m.stamp >= end - args.heal}
    part = FleetEstimator(config)
    part.set_waiting(set(robots) - {cut_robot})
    for m in ms:
        if (m.robot, m.seq) not in cut:
            part.add(m)
    part.set_waiting(robots)
    for m in ms:
        if (m.robot, m.seq) in cut:
            part.add(m, apply=False)

    def heal():
        part.apply_due()
        return part.landmark_map()

    healed, t_heal = _timed(heal)
    start = part.last_rebuild_from
    rows.append((
        f"healed partition: robot {cut_robot}'s last {args.heal:g} s (from {start - begin:.0f} s)"
        if start is not None else "healed partition (a full replay)",
        t_heal, _same(fed0, healed)))  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fleet.log"
        size = save_fleet_log(path, est)
        loaded, t_load = _timed(lambda: load_fleet_log(path, config).landmark_map())
    rows.append(("load_fleet_log (a node restart)", t_load, _same(fed0, loaded)))
    print(
        f"MRCLAM dataset 6, robots {args.robots}: {len(ms)} measurements over {end - begin:.0f} s, "
        f"log file {size} bytes"
    )
    print("| run | CPU [s] | ratio to the peer | map bit for bit |\n|---|---|---|---|")
    for what, t, same in rows:
        print(f"| {what} | {t:.1f} | {t / t_peer:.2f} | {'-' if same is None else same} |")
    print(f"load average: {' '.join(f'{v:.1f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
