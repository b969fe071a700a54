"""Benchmark (a measurement, not a timing): the estimator's consistency in the simulated world.

Run: ``python bench/bench_consistency.py`` (after ``source scripts/env.sh``; set
``OPENBLAS_NUM_THREADS=1`` on a shared machine). Prints one table: per scene and reading
model, the relative and absolute joint NEES per dof summed over seeded runs, the two-sided
95 % chi-square band of that sum, and the number of runs.

The default scene is the simulator's and estimator's defaults (6 position-only beacons,
20 Hz odometry, 4 Hz readings, 60 s, seeds 1..30), once with the readings' covariances taken
as the simulator reports them (at the measured range: ``as_given``) and once with the
range-bearing reading model evaluated at the predicted reading (``range_bearing``).
``--scenes all`` adds the scenes of the test suite's consistency test (2D and 3D, full-pose
beacons, 20 Hz readings, noise x0.1 to x3). See ``orasis_uncertainty.simulation.consistency``
for the definitions, and docs/consistency.md for the results.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from orasis_uncertainty.simulation.consistency import Case, run_case, summarize

DEFAULT_SCENES = [Case()]

ALL_SCENES = [
    Case(),
    Case(observation_rate=20.0),
    Case(full_pose_fraction=1.0),
    Case(sensor_scale=3.0, motion_scale=0.1),
    Case(sensor_scale=0.1, motion_scale=3.0),
    Case(sensor_scale=3.0, motion_scale=3.0),
    Case(sensor_scale=0.1, motion_scale=0.1),
    Case(dim=3),
    Case(dim=3, full_pose_fraction=1.0, observation_rate=20.0),
    Case(dim=3, sensor_scale=3.0, motion_scale=0.1),
    Case(dim=3, sensor_scale=0.1, motion_scale=3.0),
]


_SCENE_KEYS = {
    "dim": ("dim", int),
    "full": ("full_pose_fraction", float),
    "rate": ("observation_rate", float),
    "sensor": ("sensor_scale", float),
    "motion": ("motion_scale", float),
}


def parse_scene(text: str) -> Case:
    """A Case from 'key=value,...' (keys of _SCENE_KEYS)."""
    changes = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        if not sep or key not in _SCENE_KEYS:
            raise ValueError(f"--scene: bad item {item!r} (keys: {', '.join(_SCENE_KEYS)})")
        name, kind = _SCENE_KEYS[key]
        changes[name] = kind(value)
    return replace(Case(), **changes)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Joint NEES of the estimator in the simulator, over seeded runs "
        "(relative and absolute, against the chi-square band)."
    )
    parser.add_argument("--runs", type=int, default=30, help="seeded runs per row (seeds 1..N)")
    parser.add_argument("--duration", type=float, default=60.0, help="simulated s per run")
    parser.add_argument(
        "--scenes",
        choices=("default", "all"),
        default="default",
        help="default: the simulator's defaults; all: also the test suite's scenes",
    )
    parser.add_argument(
        "--scene",
        action="append",
        default=[],
        metavar="KEY=VALUE,...",
        help="a scene of your own instead of --scenes (repeatable): keys dim, full "
        "(full-pose fraction), rate (readings Hz), sensor, motion (noise scales), e.g. "
        "'dim=3,sensor=0.1,motion=3'",
    )
    parser.add_argument(
        "--models",
        default="as_given,range_bearing",
        help="comma-separated reading models to compare (as_given, range_bearing)",
    )
    args = parser.parse_args(argv)
    if args.runs < 1 or not args.duration > 0.0:
        parser.error("--runs must be >= 1 and --duration > 0")
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    scenes = DEFAULT_SCENES if args.scenes == "default" else ALL_SCENES
    if args.scene:
        try:
            scenes = [parse_scene(text) for text in args.scene]
        except ValueError as exc:
            parser.error(str(exc))
    seeds = range(1, args.runs + 1)
    print(f"joint NEES per dof, {args.runs} seeded runs of {args.duration:g} s per row, 95 % band")
    head = f"{'scene':<42} {'model':<14} {'statistic':<9} {'NEES/dof':>8} {'band':>15}"
    print(f"{head} {'dof':>5} {'runs':>4} {'in':>3} {'s':>5}")
    for scene in scenes:
        for model in models:
            case = replace(scene, reading_model=model)
            t0 = time.perf_counter()
            runs = run_case(case, seeds, args.duration)
            sec = time.perf_counter() - t0
            label = case.label().rsplit(" ", 1)[0]
            for s in summarize(runs):
                band = f"[{s.band[0]:.2f}, {s.band[1]:.2f}]"
                print(
                    f"{label:<42} {model:<14} {s.statistic:<9} {s.nees_per_dof:>8.3f} "
                    f"{band:>15} {s.dof:>5} {s.runs:>4} {'yes' if s.inside else 'NO':>3} "
                    f"{sec:>5.0f}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
