"""MRCLAM replay: the stream it builds, an offline replay of a short slice (metrics and JSON),
and the online mode over ROS giving the same numbers on a short slice."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from test_mrclam import dataset6_path

from orasis_uncertainty.apps import replay

SLICE = {"robot": 2, "start": 120.0, "duration": 40.0}
JSON_KEYS = (
    "landmark_rmse_m",
    "interlandmark_rmse_m",
    "mean_nees",
    "nees_dof",
    "dead_reckoning_rmse_m",
    "landmarks_seen",
    "rejected",
)


@pytest.fixture(scope="module")
def stream() -> replay.ReplayStream:
    return replay.build_stream(replay.ReplayOptions(dataset=dataset6_path(), **SLICE))


def test_stream_starts_at_the_odom_origin_and_orders_its_messages(stream):
    assert np.all(np.diff(stream.stamps) > 0)
    np.testing.assert_allclose(stream.poses[0], 0.0, atol=1e-12)
    assert stream.stamps[-1] - stream.stamps[0] == pytest.approx(40.0, abs=0.11)
    # every observation follows the odometry message of its own stamp
    np.testing.assert_array_equal(stream.stamps[stream.obs_after], stream.obs_stamp)
    kinds = [k for k, _, _ in stream.messages()]
    assert kinds[0] == "odometry"
    assert kinds.count("observation") == stream.obs_stamp.size
    # growing, symmetric positive definite odometry covariance (ROS convention)
    assert np.all(np.linalg.eigvalsh(stream.parent_covs)[:, 0] > 0)
    assert np.trace(stream.parent_covs[-1]) > np.trace(stream.parent_covs[1])


def test_readings_are_thinned_per_landmark_and_inflated(stream):
    for name in set(stream.obs_name):
        t = stream.obs_stamp[[n == name for n in stream.obs_name]]
        assert np.all(np.diff(t) >= stream.options.observation_interval - 1e-9)
    o = stream.options
    rho_r = math.exp(-5.0 / o.correlation_time)
    rho_b = math.exp(-5.0 / o.bearing_correlation_time)
    assert stream.inflation == pytest.approx(((1 + rho_r) / (1 - rho_r), (1 + rho_b) / (1 - rho_b)))
    assert stream.raw_counts["readings_thinned"] > stream.obs_stamp.size
    assert replay.correlation_inflation(0.0, 7.4) == 1.0
    # each observation: the calibrated range and its bearing, with the covariance of the
    # sensor model whose range and bearing variances carry their own AR(1) factor
    from orasis_uncertainty.models import motion_model as mm

    rng = np.linalg.norm(stream.obs_point, axis=1)
    bearing = np.arctan2(stream.obs_point[:, 1], stream.obs_point[:, 0])
    n = o.sensor_noise
    _, expected = mm.range_bearing_to_point(
        rng,
        bearing,
        mm.RangeBearingNoise(
            n.range_sigma0 * math.sqrt(stream.inflation[0]),
            n.range_sigma_slope * math.sqrt(stream.inflation[0]),
            n.bearing_sigma * math.sqrt(stream.inflation[1]),
        ),
    )
    np.testing.assert_allclose(stream.obs_cov, expected, rtol=1e-12, atol=1e-15)


def test_ranges_are_calibrated_before_they_become_points(stream):
    import dataclasses

    from orasis_uncertainty.models import motion_model as mm

    raw = replay.build_stream(
        dataclasses.replace(stream.options, range_calibration=mm.RangeCalibration.none())
    )
    np.testing.assert_array_equal(raw.obs_stamp, stream.obs_stamp)
    r_raw = np.linalg.norm(raw.obs_point, axis=1)
    bearing = np.arctan2(raw.obs_point[:, 1], raw.obs_point[:, 0])
    expected = stream.options.range_calibration.correct(r_raw, bearing)
    np.testing.assert_allclose(np.linalg.norm(stream.obs_point, axis=1), expected, rtol=1e-12)
    assert not np.allclose(r_raw, expected, atol=0.01)
    assert replay.decimate(np.array([0.0, 1.0, 2.0]), np.array([6, 6, 6]), 0.0).all()


def test_odometry_messages_carry_the_motion_model_increments(stream):
    # what the estimator derives from two consecutive messages ("difference" covariance) is the
    # motion model's own increment covariance
    from orasis_uncertainty.geometry.se2 import SE2
    from orasis_uncertainty.models import motion_model as mm
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    k = 50
    a = UncertainTransform.from_parent_cov(SE2(*stream.poses[k]), stream.parent_covs[k])
    b = UncertainTransform.from_parent_cov(SE2(*stream.poses[k + 1]), stream.parent_covs[k + 1])
    d = a.mean.inverse() @ b.mean
    ad = d.inverse().adjoint()
    derived = b.cov - ad @ a.cov @ ad.T
    i = np.searchsorted(stream.track_t, stream.stamps[k])
    j = np.searchsorted(stream.track_t, stream.stamps[k + 1])
    track = mm.integrate_commands(
        stream.track_t,
        *_commands(stream),
        stream.options.motion_noise,
        initial_left_cov=np.eye(3) * replay.ANCHOR_VARIANCE,
    )
    _, expected = track.increment(int(i), int(j))
    np.testing.assert_allclose(derived, expected, rtol=1e-5, atol=1e-12)


def _commands(stream):
    from orasis_uncertainty.datasets import mrclam

    run = mrclam.load_dataset(stream.options.dataset).load_robot(stream.options.robot)
    cmd = run.odometry.copy()
    cmd[:, 0] += stream.options.command_delay
    idx = np.clip(np.searchsorted(cmd[:, 0], stream.track_t, side="right") - 1, 0, len(cmd) - 1)
    return cmd[idx, 1], cmd[idx, 2]


def test_offline_slice_writes_the_summary_without_importing_rclpy(tmp_path):
    out = tmp_path / "summary.json"
    code = (
        "import sys\n"
        "from orasis_uncertainty.apps import replay\n"
        f"rc = replay.main([{str(dataset6_path())!r}, '--robot', '2', '--offline', '--quiet',\n"
        f"    '--start', '120', '--duration', '40', '--json', {str(out)!r}])\n"
        "assert 'rclpy' not in sys.modules, 'rclpy imported on the offline path'\n"
        "sys.exit(rc)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "landmark RMSE" in done.stdout
    summary = json.loads(out.read_text())
    for key in JSON_KEYS:
        assert key in summary
    assert summary["nees_dof"] == 2
    assert summary["landmarks_seen"] >= 3
    assert math.isfinite(summary["landmark_rmse_m"]) and summary["landmark_rmse_m"] < 5.0
    assert math.isfinite(summary["dead_reckoning_rmse_m"])
    assert summary["rejected"]["other_robot"] > 0
    assert set(summary["rejected"]) >= {"other_robot", "unknown_barcode", "repeated_reading"}
    assert len(summary["landmarks"]) == summary["landmarks_seen"]
    assert isinstance(summary["warnings"], dict)
    # the information floor and the band of the mean NEES under the shared placement error
    assert 0.0 <= summary["placement_floor_m"] < 5.0
    assert summary["placement"]["landmarks"] == summary["landmarks_seen"]
    assert math.isfinite(summary["placement"]["dead_reckoning_heading_z"])
    low, high = summary["nees_band_shared"]
    assert 0.0 < low < high and isinstance(summary["nees_consistent_shared"], bool)


def test_bad_arguments_are_refused(tmp_path):
    assert replay.main([str(tmp_path), "--robot", "1", "--offline"]) == 2
    assert replay.main([str(dataset6_path()), "--robot", "9", "--offline"]) == 2
    for bad in ("1,2,3", "a,b,c,d", "0,-1,0,0"):
        assert replay.main([str(dataset6_path()), "--robot", "1", "--range-calibration", bad]) == 2
    with pytest.raises(ValueError, match="observation_interval"):
        replay.ReplayOptions(dataset=dataset6_path(), robot=1, observation_interval=-1.0)
    with pytest.raises(ValueError, match="window must be an integer"):
        replay.ReplayOptions(dataset=dataset6_path(), robot=1, window=-3)
    assert replay.main([str(dataset6_path()), "--robot", "1", "--window", "-1"]) == 2
    o = replay.ReplayOptions(dataset=dataset6_path(), robot=1, window=40)
    assert replay.estimator_config(o).window == 40
    default = replay.ReplayOptions(dataset=dataset6_path(), robot=1)
    config = replay.estimator_config(default)
    assert config.window == replay.DEFAULT_WINDOW
    assert config.window_resolve_iterations == replay.DEFAULT_WINDOW_RESOLVE_ITERATIONS
    # the online mode hands the node the same settings under its parameter names
    params = replay.node_parameters(default)
    assert params["window"] == replay.DEFAULT_WINDOW
    assert params["window_resolve_iterations"] == replay.DEFAULT_WINDOW_RESOLVE_ITERATIONS
    exact = replay.ReplayOptions(dataset=dataset6_path(), robot=1, window_resolve_iterations=None)
    assert replay.estimator_config(exact).window_resolve_iterations is None
    assert replay.node_parameters(exact)["window_resolve_iterations"] == 0
    with pytest.raises(ValueError, match="window_resolve_iterations"):
        replay.ReplayOptions(dataset=dataset6_path(), robot=1, window_resolve_iterations=0)
    assert (
        replay.main([str(dataset6_path()), "--robot", "1", "--window-resolve-iterations", "-2"])
        == 2
    )


def test_the_deprecated_store_resolve_iterations_flag_still_applies_with_a_warning(capsys):
    # the old flag's value reaches the options (and -2 is refused there: exit code 2)
    code = replay.main([str(dataset6_path()), "--robot", "1", "--store-resolve-iterations", "-2"])
    assert code == 2
    err = capsys.readouterr().err
    assert "--store-resolve-iterations is deprecated" in err
    assert "window_resolve_iterations" in err


def test_the_deprecated_store_window_flag_still_applies_with_a_warning(capsys):
    # the old flag's value reaches the options (and -1 is refused there: exit code 2)
    code = replay.main([str(dataset6_path()), "--robot", "1", "--store-window", "-1"])
    assert code == 2
    err = capsys.readouterr().err
    assert "--store-window is deprecated" in err
    assert "window must be an integer >= 0, got -1" in err


@pytest.mark.slow
@pytest.mark.ros
def test_online_replay_gives_the_offline_numbers_on_a_short_slice(ros_domain):
    # 15 s of robot 2 (167 odometry messages, 19 observations of 8 landmarks) published into
    # the installed estimator at 5x real time; the beacons it publishes must be the offline
    # estimates (same core code, same message conversions, same order).
    options = replay.ReplayOptions(dataset=dataset6_path(), robot=2, start=60.0, duration=15.0)
    stream = replay.build_stream(options)
    offline = replay.run_offline(stream, progress=False)
    online = replay.run_online(
        stream, rate=5.0, progress=False, domain_id=ros_domain.domain_id, echo_timeout=2.0
    )
    assert "online_unconfirmed_odometry" not in online.rejected
    assert "online_unconfirmed_observation" not in online.rejected
    assert set(online.beacons) == set(offline.beacons)
    assert offline.beacons
    for name, (mean, cov) in offline.beacons.items():
        np.testing.assert_allclose(online.beacons[name][0], mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(online.beacons[name][1], cov, rtol=1e-7, atol=1e-12)
    assert online.accepted == offline.accepted  # the node's counters (its /diagnostics)
    assert online.warnings == offline.warnings
    resent = online.rejected.pop("online_resent_odometry", 0)
    assert resent >= 0
    assert online.rejected == offline.rejected
    a, b = replay.evaluate(offline), replay.evaluate(online)
    for key in ("landmark_rmse_m", "interlandmark_rmse_m", "mean_nees", "landmarks_seen"):
        assert a[key] == pytest.approx(b[key], rel=1e-7)


@pytest.mark.slow
@pytest.mark.ros
def test_online_replay_passes_the_window_to_the_node(ros_domain):
    # the same slice with a 3-keyframe window (the replay's default is 200) and one
    # Gauss-Newton step per re-solve (the replay's default): online equals
    # offline, and the window really acts (the estimates differ from the default window's)
    base = {"dataset": dataset6_path(), "robot": 2, "start": 60.0, "duration": 15.0}
    stream = replay.build_stream(replay.ReplayOptions(**base, window=3))
    offline = replay.run_offline(stream, progress=False)
    online = replay.run_online(
        stream, rate=5.0, progress=False, domain_id=ros_domain.domain_id, echo_timeout=2.0
    )
    default = replay.run_offline(replay.build_stream(replay.ReplayOptions(**base)), progress=False)
    assert set(online.beacons) == set(offline.beacons) == set(default.beacons)
    for name, (mean, _) in offline.beacons.items():
        np.testing.assert_allclose(online.beacons[name][0], mean, rtol=0, atol=1e-9)
    assert (
        max(np.abs(default.beacons[n][0] - m).max() for n, (m, _) in offline.beacons.items()) > 1e-3
    )
    # the node also got the replay's window_resolve_iterations (1): re-solving to convergence
    # instead moves the estimates by ~3e-6 m here, far more than online and offline differ
    exact = replay.run_offline(
        replay.build_stream(replay.ReplayOptions(**base, window=3, window_resolve_iterations=None)),
        progress=False,
    )
    assert (
        max(np.abs(exact.beacons[n][0] - online.beacons[n][0]).max() for n in exact.beacons) > 3e-7
    )


def test_best_fit_alignment_recovers_a_rigid_motion():
    from orasis_uncertainty.evaluation import metrics as ev

    rng = np.random.default_rng(4)
    pts = rng.uniform(-5, 5, size=(8, 2))
    pose = np.array([1.5, -0.7, 0.4])
    moved = ev.align_points(pose, pts)
    np.testing.assert_allclose(ev.best_fit_alignment(pts, moved), pose, atol=1e-12)
    with pytest.raises(ValueError):
        ev.best_fit_alignment(pts[:1], moved[:1])


def test_beacon_errors_align_with_the_anchor_pose_and_rotate_covariances():
    from orasis_uncertainty.evaluation import metrics as ev

    anchor = np.array([2.0, 1.0, np.pi / 2])
    truth = {"a": np.array([2.0, 4.0]), "b": np.array([0.0, 1.0])}
    # in the anchor frame, a is 3 m ahead and b 2 m to the left; estimates off by 0.1 m in x
    est = {
        "a": (np.array([3.1, 0.0]), np.diag([0.01, 0.04])),
        "b": (np.array([0.1, 2.0]), np.diag([0.01, 0.04])),
        "c": (np.zeros(2), np.eye(2)),  # no truth: ignored
    }
    errs = ev.beacon_errors(est, truth, anchor)
    assert [e.name for e in errs] == ["a", "b"]
    np.testing.assert_allclose(errs[0].error, [0.0, 0.1], atol=1e-12)  # anchor x = world y
    np.testing.assert_allclose(errs[0].cov, np.diag([0.04, 0.01]), atol=1e-15)
    assert errs[0].nees == pytest.approx(1.0)  # 0.1^2 / 0.01
    assert errs[0].bound_3sigma == pytest.approx(0.6)
    inter = ev.interlandmark_errors({e.name: e.estimate for e in errs}, truth)
    assert inter.shape == (1,)
    with pytest.raises(ValueError, match="positive definite"):
        ev.beacon_errors({"a": (np.zeros(2), np.zeros((2, 2)))}, truth, anchor)


def test_nees_summary_uses_the_chi_square_band_of_the_trials():
    from orasis_uncertainty.evaluation import metrics as ev
    from orasis_uncertainty.uncertainty.statistics import nees_band

    s = ev.nees_summary(np.array([1.0, 2.0, 3.0]), dof=2)
    assert s["mean_nees"] == pytest.approx(2.0)
    assert s["nees_band"] == pytest.approx(list(nees_band(2, 3)))
    assert s["nees_consistent"] is True
    assert ev.nees_summary(np.array([50.0]), dof=2)["nees_consistent"] is False


def test_batch_reference_recovers_a_consistent_map_and_gates_a_gross_error(stream):
    # Readings made noise-free and consistent with the odometry messages: the landmarks sit
    # where the first reading puts them; the full batch must return them (and gate nothing).
    # One reading then moved by 3 m must be gated and leave the others where they were.
    import dataclasses

    from orasis_uncertainty.geometry import se2

    first: dict[str, np.ndarray] = {}
    points = stream.obs_point.copy()
    for k, name in enumerate(stream.obs_name):
        pose = stream.poses[stream.obs_after[k]]
        if name not in first:
            first[name] = se2.compose(pose, np.array([*points[k], 0.0]))[:2]
        points[k] = se2.compose(se2.inverse(pose), np.array([*first[name], 0.0]))[:2]
    clean = dataclasses.replace(stream, obs_point=points)
    beacons, names, joint, gated = replay.batch_reference(clean)
    assert gated == 0 and names == sorted(first)
    assert joint.shape == (2 * len(names), 2 * len(names))
    for name, (mean, cov) in beacons.items():
        np.testing.assert_allclose(mean, first[name], atol=1e-6)
        assert np.linalg.eigvalsh(cov)[0] > 0
    k = next(i for i, n in enumerate(stream.obs_name) if stream.obs_name.count(n) >= 3)
    bad_points = points.copy()
    bad_points[k] += np.array([3.0, 0.0])
    bad = dataclasses.replace(stream, obs_point=bad_points)
    beacons_bad, _, _, gated_bad = replay.batch_reference(bad)
    assert gated_bad == 1
    for name, (mean, _) in beacons_bad.items():
        np.testing.assert_allclose(mean, first[name], atol=1e-6)
    # the summary beside an estimator result: an estimator that returned the batch's own
    # landmarks is 0 m from it with covariance ratio 1
    same = replay.ReplayResult(clean, "x", beacons, [], np.zeros((0, 4)), {}, {}, 0.0)
    summary = replay.batch_summary(clean, same)
    assert summary["estimator_minus_batch_rms_m"] == pytest.approx(0.0, abs=1e-6)
    assert summary["covariance_trace_ratio"] == pytest.approx(1.0, rel=1e-6)
    assert summary["gated"] == 0 and len(summary["mean_nees_band_shared"]) == 2
    moved = {n: (m + np.array([0.3, 0.4]), 4.0 * c) for n, (m, c) in beacons.items()}
    other = replay.ReplayResult(clean, "x", moved, [], np.zeros((0, 4)), {}, {}, 0.0)
    summary = replay.batch_summary(clean, other)
    assert summary["estimator_minus_batch_rms_m"] == pytest.approx(0.5, abs=1e-6)
    assert summary["covariance_trace_ratio"] == pytest.approx(4.0, rel=1e-6)


def test_the_online_replay_waits_as_long_as_the_nodes_make_progress(monkeypatch):
    # The final wait gives up only after STALL_TIMEOUT_S without progress, however long the
    # nodes take in all (a loaded machine's estimator processes applying their backlog).
    from orasis_uncertainty.apps import replay_fleet_online as online

    monkeypatch.setattr(online, "STALL_TIMEOUT_S", 0.2)
    clock = {"t": 0.0}
    monkeypatch.setattr(online.time, "monotonic", lambda: clock["t"])

    class Executor:
        def spin_once(self, timeout_sec: float) -> None:
            clock["t"] += 0.05

    held = {"n": 0}

    def progress() -> int:  # grows for 3 s of the fake clock, then stops
        if clock["t"] < 3.0:
            held["n"] += 1
        return held["n"]

    def reached() -> tuple[bool, int]:
        n = progress()
        return n >= 55, n  # reached at 2.7 s: well past the 0.2 s timeout

    online._spin_until(Executor(), reached, "everything")
    assert held["n"] >= 55

    def never() -> tuple[bool, int]:
        return False, progress()

    clock["t"] = 0.0
    with pytest.raises(RuntimeError, match="no everything after 0 s without progress"):
        online._spin_until(Executor(), never, "everything")
    assert clock["t"] > 3.0  # it waited through the progress, then gave up
