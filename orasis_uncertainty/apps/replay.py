"""``replay``: MRCLAM real-data replay through the estimator, offline or over ROS topics.

``replay DATASET_DIR --robot N [--offline] [--rate R] [--json PATH] [--figure PATH]``

``replay DATASET_DIR --robots 1,2,3,4,5 --offline [--json PATH] [--figure PATH]
[--batch-reference] [--range-bias SIGMA] [--odometry-gain SIGMA]``: the cooperative replay
(``apps.replay_fleet``): every robot's stream, robot-robot readings included, in stamp order
into one fleet estimator, which by default also estimates each robot's camera range bias and
odometry gains (``DEFAULT_FLEET_RANGE_BIAS_SIGMA``, ``DEFAULT_FLEET_ODOMETRY_GAIN_SIGMA``;
0 turns a state off); the JSON keeps the
single-robot keys per robot (``per_robot``) and adds ``robot_rmse_m`` and ``cooperative``.
Without ``--offline`` (``apps.replay_fleet_online``): one fleet node per robot
(``ros.fleet_node``) in this process, exchanging the measurements over DDS in the domain of
``ROS_DOMAIN_ID``, each fed its robot's stream over its input topics; the same summary, with
the nodes' traffic and the largest difference between two nodes' maps.

Both modes build one message stream from the dataset (:func:`build_stream`):

- ``odometry`` (geometry_msgs/PoseWithCovarianceStamped, pose of base in odom): the
  velocity commands, delayed by ``--command-delay`` (see ``mrclam.DEFAULT_COMMAND_DELAY``),
  integrated exactly along arcs with the covariance of ``motion_model.MotionNoise``
  (ROS / parent convention), at every measurement stamp and every ``--odom-period`` s; the
  estimator anchors ``odom`` at the first one, so the odometry frame is the robot's pose at
  the start of the replay and beacon estimates can be asked for in ``odom``;
- ``observations`` (nav_msgs/Odometry, header.frame_id = base, child = ``landmark_<subject>``):
  range-bearing readings, their range corrected for the camera's bearing-dependent range
  error (``motion_model.RangeCalibration``), as a position with the covariance of
  ``motion_model.RangeBearingNoise`` at the measured range (as a sensor reports it), yaw
  variance "not measured" (1e6). The estimator gets that noise law as the base frame's
  reading model (``models.reading_model``) and evaluates it at its predicted range.

``--offline`` turns each message into the same core types with the same conversion functions
the node uses (``ros/conversions.py``, on plain stand-in objects) and calls the pure
``Estimator`` directly: no rclpy is imported on that path. The online mode publishes the
real messages into a running ``estimator`` node (started with ``output_frame: odom`` and
``relations: [odom:base_link]`` at 50 Hz) at most ``--rate`` times faster than real time, in
lock step so that the node sees exactly the offline sequence over its best-effort
subscriptions: after each odometry message it waits until the node's relation odom -> base
carries that stamp (resending a dropped message; a repeated stamp is refused, harmlessly),
after each observation until the node's ``/diagnostics`` (every 0.05 s) count of received
observations has reached it (accepted or refused alike). At the end it waits for the node's
periodic round of every beacon at the last stamp, and reads the node's counters.

The estimator runs with the store's sliding window ``--window`` (default
:data:`DEFAULT_WINDOW` keyframes, one Gauss-Newton step per intermediate re-solve,
``--window-resolve-iterations``), in both modes (the online mode passes them to the node).

Evaluation (``orasis_uncertainty.evaluation.metrics``): beacon errors in the world frame after the
SE(2) alignment given by the robot's ground-truth pose at the first replayed stamp (the
odometry frame's origin), inter-landmark distance errors (no alignment), 2-dof NEES against
the chi-square 95 % band, and the dead-reckoning position RMSE over the same span; beside
them the information floor (:func:`placement_floor`) and the band of the mean NEES when the
landmarks share the placement error (from the joint covariance of :func:`batch_reference`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from orasis_uncertainty.apps.cli import HelpFormatter, description
from orasis_uncertainty.apps.replay_fleet import (
    DEFAULT_FLEET_ODOMETRY_GAIN_SIGMA,
    DEFAULT_FLEET_RANGE_BIAS_SIGMA,
    format_fleet_summary,
    run_fleet_offline,
)
from orasis_uncertainty.apps.replay_runners import (
    fill_message,
    node_parameters,
    run_offline,
    run_online,
)
from orasis_uncertainty.blas import bound_blas_threads
from orasis_uncertainty.datasets import mrclam
from orasis_uncertainty.datasets.mrclam_fleet import build_fleet_stream
from orasis_uncertainty.datasets.mrclam_stream import (
    ANCHOR_VARIANCE,
    DEFAULT_BEARING_CORRELATION_TIME,
    DEFAULT_CORRELATION_TIME,
    DEFAULT_OBSERVATION_INTERVAL,
    DEFAULT_WINDOW,
    DEFAULT_WINDOW_RESOLVE_ITERATIONS,
    ReplayOptions,
    ReplayStream,
    build_stream,
    correlation_inflation,
    decimate,
    estimator_config,
)
from orasis_uncertainty.evaluation import metrics as ev
from orasis_uncertainty.evaluation.batch_reference import odometry_residual
from orasis_uncertainty.evaluation.mrclam_calibration import calibrate
from orasis_uncertainty.evaluation.mrclam_evaluation import (
    ReplayResult,
    batch_reference,
    batch_summary,
    evaluate,
    placement_floor,
)
from orasis_uncertainty.models import motion_model as mm

# The replay's parts live in their layers; these names stay importable from here.
__all__ = [
    "ANCHOR_VARIANCE",
    "DEFAULT_WINDOW",
    "DEFAULT_WINDOW_RESOLVE_ITERATIONS",
    "ReplayOptions",
    "ReplayResult",
    "ReplayStream",
    "batch_reference",
    "batch_summary",
    "build_stream",
    "correlation_inflation",
    "decimate",
    "estimator_config",
    "evaluate",
    "fill_message",
    "format_summary",
    "main",
    "node_parameters",
    "odometry_residual",
    "placement_floor",
    "run_offline",
    "run_online",
]


def format_summary(summary: dict[str, Any]) -> str:
    """A human-readable table of the summary."""
    lines = [
        f"MRCLAM replay: robot {summary['robot']} ({summary['mode']}), "
        f"{summary['span_s']:.0f} s of data, {summary['run_time_s']:.1f} s",
        f"{'landmark':<14}{'error [m]':>10}{'3-sigma [m]':>13}{'NEES':>9}",
    ]
    for row in summary["landmarks"]:
        lines.append(
            f"{row['name']:<14}{row['error_m']:>10.3f}{row['bound_3sigma_m']:>13.3f}"
            f"{row['nees']:>9.2f}"
        )
    lines += [
        f"landmarks seen        {summary['landmarks_seen']}",
        f"landmark RMSE         {summary['landmark_rmse_m']:.3f} m",
        f"inter-landmark RMSE   {summary['interlandmark_rmse_m']:.3f} m "
        f"({summary['interlandmark_pairs']} pairs)",
        f"after best rigid fit  {summary.get('landmark_rmse_best_fit_m', math.nan):.3f} m "
        f"(diagnostic; rotation {summary.get('best_fit_rotation_rad', math.nan):+.3f} rad)",
        f"mean NEES (2 dof)     {summary['mean_nees']:.2f} (2 on average when the covariances "
        "are right)",
    ]
    lines += ev.verdict_lines(
        summary,
        label=f"{'verdict':<22}",
        indent=" " * 22,
        shared="of landmarks with a shared placement error (batch joint covariance)",
        independent="chi-square band if the landmarks were independent",
    )
    if "placement_floor_m" in summary:
        p = summary["placement"]
        lines.append(
            f"placement floor       {summary['placement_floor_m']:.3f} m (the landmark RMSE that "
            "the dead-reckoned pose at the first kept reading alone causes: no estimator does "
            f"better; at {p['first_reading_s']:.1f} s: heading error "
            f"{p['dead_reckoning_heading_error_rad']:+.3f} rad, model sigma "
            f"{p['dead_reckoning_heading_sigma_rad']:.3f}, z {p['dead_reckoning_heading_z']:+.2f};"
            f" position error {p['dead_reckoning_position_error_m']:.3f} m)"
        )
        lines.append(
            f"placement removed     {p['landmark_rmse_placement_removed_m']:.3f} m (the map's "
            "RMSE placed from the true pose at the first kept reading: the quality of its shape)"
        )
    lines.append(f"dead reckoning RMSE   {summary['dead_reckoning_rmse_m']:.3f} m")
    if "estimator_trajectory_rmse_m" in summary:
        lines.append(f"estimator traj. RMSE  {summary['estimator_trajectory_rmse_m']:.3f} m")
    lines.append(
        "rejected              " + ", ".join(f"{k} {v}" for k, v in summary["rejected"].items())
    )
    if summary.get("warnings"):
        lines.append(
            "warnings              " + ", ".join(f"{k} {v}" for k, v in summary["warnings"].items())
        )
    if "batch_reference" in summary:
        b = summary["batch_reference"]
        band = b.get("mean_nees_band_shared", [math.nan, math.nan])
        lines.append(
            f"batch optimum         landmark RMSE {b['landmark_rmse_m']:.3f} m, inter-landmark "
            f"{b['interlandmark_rmse_m']:.3f} m, mean NEES {b['mean_nees']:.2f} (band with the "
            f"shared errors [{band[0]:.2f}, {band[1]:.2f}]), gated {b['gated']}"
        )
        if "estimator_minus_batch_rms_m" in b:
            lines.append(
                f"estimator vs batch    landmarks {b['estimator_minus_batch_rms_m']:.3f} m RMS "
                f"apart, covariance trace ratio {b['covariance_trace_ratio']:.2f}"
            )
    return "\n".join(lines)


#: Deprecated options (read for one release, with a warning) -> the current option.
DEPRECATED_FLAGS = {
    "--store-resolve-iterations": "--window-resolve-iterations",
    "--store-window": "--window",
}


def _deprecated_dest(flag: str) -> str:
    return "deprecated_" + flag.lstrip("-").replace("-", "_")


def _apply_deprecated_flags(args: argparse.Namespace) -> None:
    """Move the values given under a deprecated option to the current one, warning on stderr."""
    for old, new in DEPRECATED_FLAGS.items():
        value = getattr(args, _deprecated_dest(old))
        if value is None:
            continue
        print(
            f"replay: {old} is deprecated (it goes in the next release): use {new}",
            file=sys.stderr,
        )
        setattr(args, new.lstrip("-").replace("-", "_"), value)


def main(argv: list[str] | None = None) -> int:
    bound_blas_threads()
    parser = argparse.ArgumentParser(
        prog="replay", description=description(__doc__), formatter_class=HelpFormatter
    )
    parser.add_argument(
        "dataset", type=Path, help="MRCLAM dataset folder (holding Robot<N>_*.dat, Barcodes.dat)"
    )
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--robot", type=int, metavar="N", help="replay this robot (1-5)")
    which.add_argument(
        "--robots",
        type=str,
        metavar="N,M,...",
        help="cooperative replay of these robots (e.g. 1,2,3,4,5) into one shared map, their "
        "robot-robot readings included (with --offline one fleet estimator in-process, "
        "otherwise one fleet node per robot over DDS)",
    )
    which.add_argument(
        "--calibrate",
        type=int,
        nargs="*",
        metavar="ROBOT",
        help="instead of replaying: refit the sensor and motion models against the ground "
        "truth of these robots (none given: all) and print the checks",
    )
    parser.add_argument(
        "--offline",
        action="store_true",
        help="no ROS graph: feed the pure Estimator in-process (otherwise a fresh estimator "
        "node is started and fed over ROS topics)",
    )
    parser.add_argument(
        "--rate",
        type=float,
        default=20.0,
        help="online: at most this many times real time (the lock step may be slower)",
    )
    parser.add_argument(
        "--json", type=Path, help="write the summary as JSON to this file (default: none)"
    )
    parser.add_argument(
        "--figure", type=Path, help="write a PNG figure to this file (matplotlib; default: none)"
    )
    parser.add_argument(
        "--start", type=float, default=0.0, help="s after the first command to start at"
    )
    parser.add_argument(
        "--duration", type=float, default=None, help="s of data to replay (default: all)"
    )
    parser.add_argument(
        "--odom-period",
        type=float,
        default=0.1,
        help="s between odometry messages (besides one at every reading)",
    )
    parser.add_argument(
        "--command-delay",
        type=float,
        default=mrclam.DEFAULT_COMMAND_DELAY,
        help="s by which the robots execute a velocity command after its stamp",
    )
    parser.add_argument(
        "--gate-probability",
        type=float,
        default=0.997,
        help="probability mass of the estimator's chi-square gate on each reading",
    )
    parser.add_argument(
        "--observation-interval",
        type=float,
        default=DEFAULT_OBSERVATION_INTERVAL,
        help="s between used readings of one landmark (0: all, as independent)",
    )
    parser.add_argument(
        "--correlation-time",
        type=float,
        default=DEFAULT_CORRELATION_TIME,
        help="s, AR(1) correlation time of the range errors",
    )
    parser.add_argument(
        "--bearing-correlation-time",
        type=float,
        default=DEFAULT_BEARING_CORRELATION_TIME,
        help="s, AR(1) correlation time of the bearing errors",
    )
    parser.add_argument(
        "--range-calibration",
        type=str,
        default=None,
        help="d,c0,c2,c4 of r_meas = d + r (1 + c0 + c2 b^2 + c4 b^4) (default: the dataset-6 "
        "fit of motion_model.RangeCalibration; 'none' for raw ranges)",
    )
    parser.add_argument(
        "--window",
        type=int,
        default=DEFAULT_WINDOW,
        help="the store's sliding window in keyframes (the replay's own default; the "
        "estimator node has its own)",
    )
    parser.add_argument(
        "--window-resolve-iterations",
        type=int,
        default=DEFAULT_WINDOW_RESOLVE_ITERATIONS,
        help="Gauss-Newton steps per intermediate window re-solve (0: to convergence)",
    )
    for old in DEPRECATED_FLAGS:  # the old names, read for one release (with a warning)
        parser.add_argument(old, type=int, dest=_deprecated_dest(old), help=argparse.SUPPRESS)
    parser.add_argument(
        "--batch-reference",
        action="store_true",
        help="also solve the same inputs as one full batch (diagnostic: the model's optimum)",
    )
    _add_range_bias_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    args = parser.parse_args(argv)
    _apply_deprecated_flags(args)
    if args.calibrate is not None:
        return _calibrate(args)
    robots = _parse_robots(args)
    if isinstance(robots, str):
        print(f"replay: {robots}", file=sys.stderr)
        return 2
    refused = _refuse_range_bias(args, robots)
    if refused:
        print(f"replay: {refused}", file=sys.stderr)
        return 2
    try:
        options = ReplayOptions(
            dataset=args.dataset,
            robot=args.robot if robots is None else robots[0] if robots else 1,
            start=args.start,
            duration=args.duration,
            odom_period=args.odom_period,
            command_delay=args.command_delay,
            gate_probability=args.gate_probability,
            observation_interval=args.observation_interval,
            correlation_time=args.correlation_time,
            bearing_correlation_time=args.bearing_correlation_time,
            range_calibration=_parse_calibration(args.range_calibration),
            window=args.window,
            window_resolve_iterations=None
            if args.window_resolve_iterations == 0
            else args.window_resolve_iterations,
        )
        if robots is not None:
            return _cooperative(build_fleet_stream(options, robots), args)
        stream = build_stream(options)
    except ValueError as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    if args.offline:
        result = run_offline(stream, progress=not args.quiet)
    else:
        result = run_online(stream, rate=args.rate, progress=not args.quiet)
    batch = batch_reference(stream) if stream.obs_stamp.size else None
    summary = evaluate(result, batch)
    if args.batch_reference and batch is not None:
        summary["batch_reference"] = batch_summary(stream, result, batch)
    print(format_summary(summary))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    if args.figure:
        from orasis_uncertainty.evaluation import plotting

        try:
            plotting.replay_figure(result, summary, args.figure)
        except ImportError as exc:
            print(f"replay: no figure: {exc}", file=sys.stderr)
            return 1
        print(f"figure: {args.figure}")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    """``--calibrate``: refit the models and print the checks."""
    try:
        print(calibrate(args.dataset, args.calibrate or None))
    except ValueError as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    return 0


def _add_range_bias_arguments(parser: argparse.ArgumentParser) -> None:
    """``--batch-range-bias`` and ``--range-bias`` (cooperative replay)."""
    parser.add_argument(
        "--batch-range-bias",
        type=float,
        metavar="SIGMA",
        help="with --robots and --offline: also solve the fleet's batch with one unknown range "
        "bias per robot, prior sigma SIGMA m (a diagnostic of the reading model)",
    )
    parser.add_argument(
        "--range-bias",
        type=float,
        metavar="SIGMA",
        help="with --robots: each robot's camera has a range-bias state, estimated with the "
        "map, prior sigma SIGMA m (the fleet node's range_bias_sigma; default "
        f"{DEFAULT_FLEET_RANGE_BIAS_SIGMA}; 0: no bias state)",
    )
    parser.add_argument(
        "--odometry-gain",
        type=float,
        metavar="SIGMA",
        help="with --robots: each robot has a yaw-rate gain and a speed gain state, "
        "estimated with the map, prior sigma SIGMA (dimensionless; the fleet node's "
        f"odometry_gain_sigma; default {DEFAULT_FLEET_ODOMETRY_GAIN_SIGMA}; 0: no gain states)",
    )
    parser.add_argument(
        "--batch-odometry-gain",
        type=float,
        metavar="SIGMA",
        help="with --batch-range-bias: that batch also has each robot's yaw-rate gain and speed "
        "gain as unknowns, prior sigma SIGMA (dimensionless; a diagnostic of the motion model)",
    )


def _refuse_range_bias(args: argparse.Namespace, robots: list[int] | None) -> str | None:
    """Why ``--range-bias``, ``--odometry-gain``, ``--batch-range-bias`` or
    ``--batch-odometry-gain`` cannot be used here (None: they can, or were not given).
    ``--range-bias`` and ``--odometry-gain`` take 0 for "no state"."""
    for flag, value, unit in (
        ("--range-bias", args.range_bias, " of metres"),
        ("--odometry-gain", args.odometry_gain, ""),
    ):
        if value is None:
            continue
        if robots is None:
            return f"{flag} needs --robots"
        if not (math.isfinite(value) and value >= 0.0):
            return f"{flag} must be 0 (no state) or a positive number{unit}, got {value}"
    checks = (
        (
            "--batch-range-bias",
            args.batch_range_bias,
            " of metres",
            robots is None or not args.offline,
            "--robots and --offline",
        ),
        (
            "--batch-odometry-gain",
            args.batch_odometry_gain,
            "",
            args.batch_range_bias is None,
            "--batch-range-bias",
        ),
    )
    for flag, value, unit, missing, needs in checks:
        if value is None:
            continue
        if missing:
            return f"{flag} needs {needs}"
        if not (math.isfinite(value) and value > 0.0):
            return f"{flag} must be a positive number{unit}, got {value}"
    return None


def _state_sigma(given: float | None, default: float) -> float | None:
    """A calibration state's prior sigma from its flag: the default when not given, None
    (no state) for 0."""
    if given is None:
        return default
    return given if given > 0.0 else None


def _parse_robots(args: argparse.Namespace) -> list[int] | str | None:
    """The robots of ``--robots`` (None without it), or the message refusing them."""
    if args.robots is None:
        return None
    try:
        return [int(v) for v in args.robots.split(",") if v.strip()]
    except ValueError:
        return f"--robots: not robot numbers: {args.robots!r}"


def _cooperative(fleet: Any, args: argparse.Namespace) -> int:
    """The cooperative replay's output: table, JSON, figure."""
    range_bias = _state_sigma(args.range_bias, DEFAULT_FLEET_RANGE_BIAS_SIGMA)
    odometry_gain = _state_sigma(args.odometry_gain, DEFAULT_FLEET_ODOMETRY_GAIN_SIGMA)
    if args.offline:
        summary = run_fleet_offline(
            fleet,
            batch_reference=args.batch_reference,
            progress=not args.quiet,
            batch_range_bias=args.batch_range_bias,
            range_bias_sigma=range_bias,
            batch_odometry_gain=args.batch_odometry_gain,
            odometry_gain_sigma=odometry_gain,
        )
    else:
        from orasis_uncertainty.apps.replay_fleet_online import run_fleet_online

        summary = run_fleet_online(
            fleet,
            batch_reference=args.batch_reference,
            progress=not args.quiet,
            range_bias_sigma=range_bias,
            odometry_gain_sigma=odometry_gain,
        )
    print(format_fleet_summary(summary))
    public = {k: v for k, v in summary.items() if not k.startswith("_")}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(public, indent=2, default=_json_default) + "\n")
    if args.figure:
        from orasis_uncertainty.evaluation.fleet_plotting import fleet_figure

        try:
            fleet_figure(fleet, summary, args.figure)
        except ImportError as exc:
            print(f"replay: no figure: {exc}", file=sys.stderr)
            return 1
        print(f"figure: {args.figure}")
    return 0


def _parse_calibration(text: str | None) -> mm.RangeCalibration:
    if text is None:
        return mm.RangeCalibration()
    if text.strip().lower() == "none":
        return mm.RangeCalibration.none()
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--range-calibration: not numbers: {text!r}") from None
    if len(values) != 4:
        raise ValueError(f"--range-calibration: need 4 values d,c0,c2,c4, got {len(values)}")
    return mm.RangeCalibration(*values)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serializable: {type(value)}")


if __name__ == "__main__":
    sys.exit(main())
