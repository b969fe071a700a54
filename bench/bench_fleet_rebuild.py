"""What a rebuild of the fleet map from its measurement log costs, against the run
that built the map by feeding the measurements (the peer: the offline cooperative replay's
estimator), on the same measurements, in the same run.

Three timings, each ending with the final landmark map (``landmark_map``): feeding every
measurement in stamp order into a ``FleetEstimator`` (``add``); ``rebuild()`` of that
estimator from its log; ``load_fleet_log`` of the log file it saves (a node restarting from
its file). The two rebuilt maps are checked bit for bit against the fed one. Also the log
file's size.

Stream: MRCLAM dataset 6, the cooperative replay's measurements of ``--robots`` (from
``$ORASIS_MRCLAM_DATASET`` or ``../shared/data/mrclam/MRCLAM_Dataset6`` next to the
repository).

Run: ``OPENBLAS_NUM_THREADS=1 python bench/bench_fleet_rebuild.py [--robots 1,2,3,4,5]``.
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="1,2,3,4,5")
    args = parser.parse_args()
    robots = tuple(int(r) for r in args.robots.split(","))
    fs = build_fleet_stream(ReplayOptions(dataset=_dataset(), robot=robots[0]), robots)
    config = fleet_config(fs)
    est = FleetEstimator(config)
    t0 = time.monotonic()
    for m in fs.measurements:
        est.add(m)
    fed = est.landmark_map()
    t_feed = time.monotonic() - t0
    t0 = time.monotonic()
    est.rebuild()
    rebuilt = est.landmark_map()
    t_rebuild = time.monotonic() - t0
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fleet.log"
        size = save_fleet_log(path, est)
        t0 = time.monotonic()
        loaded = load_fleet_log(path, config).landmark_map()
        t_load = time.monotonic() - t0
    n = len(fs.measurements)
    print(f"MRCLAM dataset 6, robots {args.robots}: {n} measurements, log file {size} bytes")
    print(f"{'run':<34}{'time [s]':>10}{'ratio to feeding':>18}{'map bit for bit':>17}")
    print(f"{'feeding (the peer: offline replay)':<34}{t_feed:>10.1f}{1.0:>18.2f}{'-':>17}")
    print(
        f"{'rebuild() from the log':<34}{t_rebuild:>10.1f}{t_rebuild / t_feed:>18.2f}"
        f"{_same(fed, rebuilt)!s:>17}"
    )
    print(
        f"{'load_fleet_log (a node restart)':<34}{t_load:>10.1f}{t_load / t_feed:>18.2f}"
        f"{_same(fed, loaded)!s:>17}"
    )
    print(f"load average: {' '.join(f'{v:.1f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
