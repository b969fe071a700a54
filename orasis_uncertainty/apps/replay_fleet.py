"""The cooperative replay: ``replay DATASET --robots 1,2,3,4,5 --offline``.

Every robot's stream (``datasets.mrclam_fleet``: odometry, landmark readings, robot-robot
readings) goes in stamp order into one :class:`~orasis_uncertainty.estimation.fleet.
FleetEstimator` in this process; the shared map and every robot's trajectory are then
evaluated per robot with the single-robot figures (``evaluation.mrclam_fleet``). The online
mode (one fleet node per robot over DDS) is ``apps.replay_fleet_online``.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from orasis_uncertainty.datasets.mrclam_fleet import FleetStream, fleet_config
from orasis_uncertainty.estimation.fleet import FleetEstimator
from orasis_uncertainty.evaluation import metrics as ev
from orasis_uncertainty.evaluation.mrclam_evaluation import batch_summary, evaluate
from orasis_uncertainty.evaluation.mrclam_fleet import (
    fleet_batch_reference,
    fleet_summary,
    robot_batch,
    robot_results,
)

__all__ = [
    "DEFAULT_FLEET_ODOMETRY_GAIN_SIGMA",
    "DEFAULT_FLEET_RANGE_BIAS_SIGMA",
    "fleet_summary_of",
    "format_fleet_summary",
    "run_fleet_offline",
]

#: The cooperative replay's default prior sigma [m] of each robot's camera range bias
#: (``replay --range-bias``; 0 turns the state off). MRCLAM's range errors have a slow part
#: that is mostly a bias per robot (``datasets.mrclam_stream``); 0.1 m is wide against the
#: few centimetres the readings determine, and 0.05 or 0.2 m give the same map (docs/fleet.md).
DEFAULT_FLEET_RANGE_BIAS_SIGMA = 0.1
#: The cooperative replay's default prior sigma (dimensionless) of each robot's yaw-rate and
#: speed gains (``replay --odometry-gain``; 0: off): a drive executes its commands up to about
#: 20 % off (two sigma); 0.05 and 0.2 give the same map to 1 mm (docs/fleet.md).
DEFAULT_FLEET_ODOMETRY_GAIN_SIGMA = 0.1


def run_fleet_offline(
    fs: FleetStream,
    batch_reference: bool = False,
    progress: bool = True,
    batch_range_bias: float | None = None,
    range_bias_sigma: float | None = None,
    batch_odometry_gain: float | None = None,
    odometry_gain_sigma: float | None = None,
) -> dict[str, Any]:
    """Feed every measurement to one FleetEstimator and evaluate it; the summary (JSON).
    ``odometry_gain_sigma``: the estimator's odometry gain states (``FleetConfig``; None: off).
    ``range_bias_sigma`` (m): the estimator's range-bias state (``FleetConfig``; None: off).
    ``batch_range_bias`` (m): also solve the fleet batch with a range bias per robot of that
    prior sigma (``fleet_batch_reference``; key ``batch_range_bias``), with
    ``batch_odometry_gain`` also each robot's yaw-rate and speed gains of that prior sigma."""
    config = fleet_config(
        fs, range_bias_sigma=range_bias_sigma, odometry_gain_sigma=odometry_gain_sigma
    )
    est = FleetEstimator(config)
    started = time.monotonic()
    last = started
    total = len(fs.measurements)
    for done, m in enumerate(fs.measurements, start=1):
        est.add(m)
        now = time.monotonic()
        if progress and (now - last >= 2.0 or done == total):
            last = now
            print(
                f"[replay fleet] {done}/{total} measurements ({100.0 * done / total:.0f} %), "
                f"{now - started:.1f} s",
                file=sys.stderr,
                flush=True,
            )
    return fleet_summary_of(
        fs, est, started, batch_reference, "offline", batch_range_bias, batch_odometry_gain
    )


def fleet_summary_of(
    fs: FleetStream,
    est: FleetEstimator,
    started: float,
    batch_reference: bool,
    mode: str,
    batch_range_bias: float | None = None,
    batch_odometry_gain: float | None = None,
) -> dict[str, Any]:
    """The replay's summary (JSON) of a fleet estimator that has taken ``fs``'s stream: the
    final map and trajectories (everything buffered applied), evaluated per robot; the run
    time is from ``started`` (time.monotonic) to the final map and trajectories. The batch
    reference is the optimum of the estimator's model: with its range-bias state, the batch
    with a range bias per robot of the same prior, with its odometry gain states the same
    gains."""
    config = est.config
    biases = est.range_biases()
    gains = est.odometry_gains()
    names, means, cov = est.landmark_map()
    trajectories = {r: est.trajectory(r) for r in fs.robots}
    run_time = time.monotonic() - started
    results = robot_results(
        fs,
        (names, means, cov),
        trajectories,
        (est.rejected_by_robot, est.accepted_by_robot),
        run_time,
    )
    batch = biased = None
    if names:
        # initial values: the estimator's solution (the same values a GTSAM comparison would
        # start from); from dead reckoning Gauss-Newton takes hundreds of iterations here
        initial = (
            {r: _pose_lookup(*est.keyframes(r)) for r in fs.robots},
            {n: means[k] for k, n in enumerate(names)},
        )
        batch = fleet_batch_reference(
            fs,
            config,
            initial=initial,
            range_bias_sigma=config.range_bias_sigma,
            odometry_gain_sigma=config.odometry_gain_sigma,
        )
        if batch_range_bias is not None:
            biased = fleet_batch_reference(
                fs,
                config,
                initial=initial,
                range_bias_sigma=batch_range_bias,
                odometry_gain_sigma=batch_odometry_gain,
            )
    per_robot: dict[str, Any] = {}
    for r in fs.robots:
        rb = robot_batch(fs, batch, r) if batch is not None else None
        summary = evaluate(results[r], rb)
        summary["robot_rmse_m"] = summary.get("estimator_trajectory_rmse_m", float("nan"))
        summary["cooperative"] = True
        summary["robot_readings"] = fs.robot_counts[r]
        if batch_reference and rb is not None:
            summary["batch_reference"] = batch_summary(fs.streams[r], results[r], rb)
        per_robot[str(r)] = summary
    world_err = [float(np.hypot(*(means[k] - fs.truth[n]))) for k, n in enumerate(names)]
    out: dict[str, Any] = {
        "dataset": str(fs.options.dataset),
        "robots": list(fs.robots),
        "mode": mode,
        "cooperative": True,
        "run_time_s": run_time,
        "landmark_rmse_m": ev.rmse(world_err),
        "landmarks_seen": len(names),
        "robot_rmse_m": {str(r): per_robot[str(r)]["robot_rmse_m"] for r in fs.robots},
        "counts": est.counts(),
        "per_robot": per_robot,
    }
    if biases:
        out["range_bias"] = {
            "prior_sigma_m": config.range_bias_sigma,
            "range_bias_m": {str(r): b for r, (b, _v) in biases.items()},
            "range_bias_sd_m": {str(r): float(np.sqrt(v)) for r, (_b, v) in biases.items()},
        }
    if gains:
        out["odometry_gain"] = {
            "prior_sigma": config.odometry_gain_sigma,
            "yaw_rate_gain": {str(r): a[0] for r, (a, _b) in gains.items()},
            "yaw_rate_gain_sd": {str(r): float(np.sqrt(a[1])) for r, (a, _b) in gains.items()},
            "speed_gain": {str(r): b[0] for r, (_a, b) in gains.items()},
            "speed_gain_sd": {str(r): float(np.sqrt(b[1])) for r, (_a, b) in gains.items()},
        }
    if batch_reference:
        out["batch_reference"] = fleet_summary(batch, fs.truth)
        if batch is not None:
            diff = [
                float(np.hypot(*(means[names.index(n)] - batch.means[k])))
                for k, n in enumerate(batch.names)
                if n in names
            ]
            out["batch_reference"]["estimator_minus_batch_rms_m"] = ev.rmse(diff)
    if biased is not None:
        out["batch_range_bias"] = {"prior_sigma_m": batch_range_bias}
        if batch_odometry_gain is not None:
            out["batch_range_bias"]["odometry_gain_prior_sigma"] = batch_odometry_gain
        out["batch_range_bias"].update(fleet_summary(biased, fs.truth))
    out["_results"] = results
    out["_trajectories"] = trajectories
    out["_map"] = (names, means, cov)
    return out


def _pose_lookup(stamps: np.ndarray, poses: np.ndarray):
    """A function of stamps giving the poses at those (keyframe) stamps."""

    def at(t: np.ndarray) -> np.ndarray:
        idx = np.clip(np.searchsorted(stamps, t), 0, stamps.size - 1)
        if not np.array_equal(stamps[idx], t):
            raise ValueError("batch initial values: a batch pose stamp is not a keyframe stamp")
        return poses[idx]

    return at


def format_fleet_summary(summary: dict[str, Any]) -> str:
    """A table: one line per robot, then the fleet's map."""
    lines = [
        f"MRCLAM cooperative replay: robots {','.join(map(str, summary['robots']))} "
        f"({summary['mode']}), {summary['run_time_s']:.1f} s",
        f"{'robot':<6}{'landmarks':>10}{'RMSE [m]':>10}{'mean NEES':>11}{'band (shared)':>18}"
        f"{'verdict':>9}{'robot RMSE [m]':>16}{'batch RMSE [m]':>16}",
    ]
    for r, s in summary["per_robot"].items():
        band = s.get("nees_band_shared", [float("nan")] * 2)
        b = s.get("batch_reference", {})
        lines.append(
            f"{r:<6}{s['landmarks_seen']:>10}{s['landmark_rmse_m']:>10.3f}{s['mean_nees']:>11.2f}"
            f"{f'[{band[0]:.2f}, {band[1]:.2f}]':>18}{s.get('nees_verdict', 'none'):>9}"
            f"{s['robot_rmse_m']:>16.3f}{b.get('landmark_rmse_m', float('nan')):>16.3f}"
        )
    lines.append(
        f"shared map: {summary['landmarks_seen']} landmarks, "
        f"RMSE {summary['landmark_rmse_m']:.3f} m"
    )
    c = summary["counts"]
    lines.append(
        f"accepted {c['accepted']}, refused {c['rejected']}, duplicates {c['duplicates']}, "
        f"solves {c['solves']}, keyframes {c['keyframes']}"
    )
    if "batch_reference" in summary:
        b = summary["batch_reference"]
        lines.append(
            f"batch optimum: landmark RMSE {b.get('landmark_rmse_m', float('nan')):.3f} m, gated "
            f"{b.get('gated')}, estimator {b.get('estimator_minus_batch_rms_m', float('nan')):.3f}"
            " m RMS from it"
        )
    if "range_bias" in summary:
        b = summary["range_bias"]
        found = ", ".join(
            f"{r}: {v:+.3f} +- {b['range_bias_sd_m'][r]:.3f}" for r, v in b["range_bias_m"].items()
        )
        lines.append(f"range bias per robot (prior sigma {b['prior_sigma_m']} m) [m]: {found}")
    if "odometry_gain" in summary:
        b = summary["odometry_gain"]
        found = ", ".join(
            f"{r}: {v:+.3f} +- {b['yaw_rate_gain_sd'][r]:.3f} / {b['speed_gain'][r]:+.3f} +- "
            f"{b['speed_gain_sd'][r]:.3f}"
            for r, v in b["yaw_rate_gain"].items()
        )
        lines.append(f"yaw-rate / speed gain per robot (prior sigma {b['prior_sigma']}): {found}")
    if "batch_range_bias" in summary:
        b = summary["batch_range_bias"]
        biases = ", ".join(f"{r}: {v:+.3f}" for r, v in b.get("range_bias_m", {}).items())
        lines.append(
            f"batch optimum with a range bias per robot (prior sigma {b['prior_sigma_m']} m): "
            f"landmark RMSE {b.get('landmark_rmse_m', float('nan')):.3f} m, gated "
            f"{b.get('gated')}, biases [m] {biases}"
        )
        if "yaw_rate_gain" in b:
            gains = ", ".join(
                f"{r}: {v:+.3f} / {b['speed_gain'][r]:+.3f}" for r, v in b["yaw_rate_gain"].items()
            )
            lines.append(
                "  with odometry gains (prior sigma "
                f"{b['odometry_gain_prior_sigma']}), yaw-rate / speed gain per robot: {gains}"
            )
    return "\n".join(lines)
