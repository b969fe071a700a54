"""Running the estimator on a MRCLAM stream: in-process (:func:`run_offline`) or over ROS
topics into a fresh ``estimator`` node in lock step (:func:`run_online`), with the same
inputs and the same numbers (docs/mrclam.md)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from orasis_uncertainty.apps.executables import find_executable
from orasis_uncertainty.blas import small_matrix_blas
from orasis_uncertainty.datasets.mrclam_stream import (
    OBSERVATION_YAW_VARIANCE,
    ReplayOptions,
    ReplayStream,
    estimator_config,
    reading_model,
)
from orasis_uncertainty.estimation.estimator import Estimator
from orasis_uncertainty.evaluation.mrclam_evaluation import ReplayResult
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.ros import conversions as conv

__all__ = ["fill_message", "node_parameters", "run_offline", "run_online"]


# ------------------------------------------------------------------ message fields
def _covariance36(block: np.ndarray) -> list[float]:
    out = np.zeros(36)
    out[conv.FLAT_2D] = np.asarray(block, dtype=float).ravel()
    return out.tolist()


def _observation_block(cov2: np.ndarray) -> np.ndarray:
    block = np.zeros((3, 3))
    block[:2, :2] = cov2
    block[2, 2] = OBSERVATION_YAW_VARIANCE
    return block


def _fill_header(msg: Any, frame: str, stamp: float) -> None:
    msg.header.frame_id = frame
    conv.seconds_to_stamp(stamp, msg.header.stamp)


def fill_message(stream: ReplayStream, kind: str, index: int, msg: Any) -> Any:
    """Fill a PoseWithCovarianceStamped ('odometry') or Odometry ('observation') in place."""
    o = stream.options
    if kind == "odometry":
        _fill_header(msg, o.odom_frame, float(stream.stamps[index]))
        x, y, th = stream.poses[index]
        conv.fill_pose(SE2(float(x), float(y), float(th)), msg.pose.pose)
        msg.pose.covariance = _covariance36(stream.parent_covs[index])
    elif kind == "observation":
        _fill_header(msg, o.base_frame, float(stream.obs_stamp[index]))
        msg.child_frame_id = stream.obs_name[index]
        px, py = stream.obs_point[index]
        conv.fill_pose(SE2(float(px), float(py), 0.0), msg.pose.pose)
        msg.pose.covariance = _covariance36(_observation_block(stream.obs_cov[index]))
    else:
        raise ValueError(f"unknown message kind {kind!r}")
    return msg


def _observation_done(diagnostics: list, sent: int) -> bool:
    """Whether the node has processed the ``sent``-th observation (online lock step): its
    /diagnostics count of received observations has reached ``sent`` (a callback counts and
    processes in one go; accepted or refused alike)."""
    if not diagnostics:
        return False
    return int(diagnostics[-1].get("observations_received", "-1")) >= sent


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _stand_in() -> SimpleNamespace:
    """A plain object with the fields of PoseWithCovarianceStamped / Odometry (no rclpy)."""

    def vec():
        return SimpleNamespace(x=0.0, y=0.0, z=0.0)

    return SimpleNamespace(
        header=SimpleNamespace(frame_id="", stamp=SimpleNamespace(sec=0, nanosec=0)),
        child_frame_id="",
        pose=SimpleNamespace(
            pose=SimpleNamespace(
                position=vec(), orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0)
            ),
            covariance=[0.0] * 36,
        ),
    )


def _beacon_from_transform(ut) -> tuple[np.ndarray, np.ndarray]:
    cov36 = np.asarray(conv.transform_to_covariance(ut))
    cov = cov36[[0, 1, 6, 7]].reshape(2, 2)
    return np.array([float(ut.mean.x), float(ut.mean.y)]), cov


def node_parameters(options: ReplayOptions) -> dict[str, Any]:
    """The ``estimator`` node's parameters for the online mode: the settings of
    :func:`estimator_config` under the node's names, plus the replay's publishing needs."""
    params: dict[str, Any] = {
        "base_frame": options.base_frame,
        "odom_frame": options.odom_frame,
        "output_frame": options.odom_frame,
        "gate_probability": options.gate_probability,
        "publish_rate": 50.0,
        "relations": [f"{options.odom_frame}:{options.base_frame}"],
        "diagnostics_period": 0.05,
    }
    model = reading_model(options)
    params["reading_model_frames"] = [options.base_frame]
    params["reading_models"] = ["range_bearing"]
    params["reading_model_coefficients"] = [
        model.range_sigma0,
        model.range_sigma_slope,
        model.bearing_sigma,
        model.elevation,
    ]
    if options.window is not None:
        params["window"] = int(options.window)
    # the node's 0 means "to convergence" (None in EstimatorConfig)
    params["window_resolve_iterations"] = int(options.window_resolve_iterations or 0)
    # the offline estimator's schedule (EstimatorConfig's, not the node's default), so that
    # both modes make the same re-solves
    params["window_resolve_every"] = int(estimator_config(options).window_resolve_every)
    return params


def _progress(done: int, total: int, started: float, last: list[float], label: str) -> None:
    now = time.monotonic()
    if now - last[0] < 2.0 and done < total:
        return
    last[0] = now
    print(
        f"[replay {label}] {done}/{total} messages ({100.0 * done / max(total, 1):.0f} %), "
        f"{now - started:.1f} s",
        file=sys.stderr,
        flush=True,
    )


@small_matrix_blas
def run_offline(stream: ReplayStream, progress: bool = True) -> ReplayResult:
    """Feed the stream to the pure Estimator through the node's conversion functions."""
    o = stream.options
    est = Estimator(estimator_config(o))
    history: list = []
    trajectory: list = []
    rejected: dict[str, int] = dict(stream.rejected)
    total = stream.stamps.size + stream.obs_stamp.size
    started = time.monotonic()
    last = [started]
    next_checkpoint = stream.t0 + o.checkpoint_period
    for done, (kind, stamp, index) in enumerate(stream.messages(), start=1):
        msg = fill_message(stream, kind, index, _stand_in())
        if kind == "odometry":
            if stamp >= next_checkpoint:
                history.append((stamp, _snapshot(est, o)))
                next_checkpoint += o.checkpoint_period
            rel = conv.pose_stamped_to_relation(msg, o.base_frame, 2)
            est.odometry(rel.transform, rel.stamp)
            trajectory.append(_robot_pose(est, o, rel.stamp))
        else:
            rel = conv.odometry_to_relation(msg, 2)
            est.observe(rel.parent, rel.child, rel.transform, rel.stamp)
        if progress:
            _progress(done, total, started, last, "offline")
    final = _snapshot(est, o)
    history.append((float(stream.stamps[-1]), final))
    for reason, count in est.rejected.items():
        rejected[reason] = rejected.get(reason, 0) + int(count)
    traj = np.array([p for p in trajectory if p is not None]) if trajectory else np.zeros((0, 4))
    return ReplayResult(
        stream,
        "offline",
        final,
        history,
        traj.reshape(-1, 4),
        rejected,
        dict(est.accepted),
        time.monotonic() - started,
        {k: int(v) for k, v in est.warnings.items() if v},
    )


def _snapshot(est: Estimator, o: ReplayOptions) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name in est.beacons:
        try:
            out[name] = _beacon_from_transform(est.relation(o.odom_frame, name))
        except ValueError:
            continue
    return out


def _robot_pose(est: Estimator, o: ReplayOptions, stamp: float):
    try:
        ut = est.relation(o.odom_frame, o.base_frame)
    except ValueError:
        return None
    m = ut.mean
    assert isinstance(m, SE2)  # the replay is planar
    return (stamp, float(m.x), float(m.y), float(m.theta))


# ------------------------------------------------------------------ online
def run_online(
    stream: ReplayStream,
    rate: float = 20.0,
    estimator_params: dict[str, Any] | None = None,
    start_estimator: bool = True,
    echo_timeout: float = 0.5,
    progress: bool = True,
    domain_id: int | None = None,
    final_wait: float = 5.0,
    resend_attempts: int = 5,
) -> ReplayResult:
    """Publish the stream into an ``estimator`` node and collect its ``beacons``.

    With ``start_estimator`` the installed ``estimator`` executable is started as a
    subprocess in the same ROS domain (``domain_id``, default $ROS_DOMAIN_ID; discovery
    LOCALHOST) with ``output_frame`` = odom, and stopped at the end.
    """
    import os
    import subprocess
    import tempfile

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if not rate > 0.0:
        raise ValueError(f"rate must be > 0, got {rate}")
    o = stream.options
    if domain_id is None:
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    # this process joins the graph too: never beyond this machine (docs/conventions.md)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    proc = None
    params_file = None
    if start_estimator:
        params = node_parameters(o)
        params.update(estimator_params or {})
        fd, params_name = tempfile.mkstemp(suffix=".yaml", prefix="orasis-replay-")
        with open(fd, "w") as handle:
            handle.write("estimator:\n  ros__parameters:\n")
            for key, value in params.items():
                handle.write(f"    {key}: {json.dumps(value)}\n")
        params_file = Path(params_name)
        proc = subprocess.Popen(
            [
                find_executable("estimator"),
                "--ros-args",
                "--params-file",
                str(params_file),
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node("orasis_replay", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    reliable = QoSProfile(
        depth=1000,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
        history=HistoryPolicy.KEEP_LAST,
    )
    pub_odom = node.create_publisher(PoseWithCovarianceStamped, "odometry", reliable)
    pub_obs = node.create_publisher(Odometry, "observations", reliable)
    received: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}
    latest_ns: dict[str, int] = {}

    def on_beacon(msg: Odometry) -> None:
        try:
            rel = conv.odometry_to_relation(msg, 2)
        except conv.InvalidMessage:
            return
        ns = _stamp_ns(msg.header.stamp)
        mean, cov = _beacon_from_transform(rel.transform)
        if ns >= latest_ns.get(rel.child, -1):
            received[rel.child] = (rel.stamp, mean, cov)
            latest_ns[rel.child] = ns

    anchored_flag: list[bool] = []
    relation_ns = [-1]

    def on_relation(msg: Odometry) -> None:
        if msg.header.frame_id == o.odom_frame and msg.child_frame_id == o.base_frame:
            anchored_flag.append(True)
            relation_ns[0] = max(relation_ns[0], _stamp_ns(msg.header.stamp))

    node.create_subscription(Odometry, "beacons", on_beacon, reliable)
    node.create_subscription(Odometry, "relations", on_relation, reliable)
    diagnostics: list[dict[str, str]] = []

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if "rejected_total" in values:
                diagnostics.append(values)

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, reliable)
    started = time.monotonic()
    history: list = []
    unconfirmed = 0
    unconfirmed_obs = 0
    obs_sent = 0
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and (
            pub_odom.get_subscription_count() == 0 or pub_obs.get_subscription_count() == 0
        ):
            if proc is not None and proc.poll() is not None:
                err = proc.stderr.read() if proc.stderr is not None else ""
                raise RuntimeError(f"estimator exited early: {err[-2000:]}")
            executor.spin_once(timeout_sec=0.05)
        if pub_odom.get_subscription_count() == 0:
            raise RuntimeError("no estimator subscribed to odometry within 30 s")
        # handshake: the first odometry message anchors odom, so it must not be lost to a
        # subscription still matching. Resend it (a repeated stamp is refused as out of order)
        # until the node publishes the relation odom -> base it creates.
        first = fill_message(stream, "odometry", 0, PoseWithCovarianceStamped())
        deadline = time.monotonic() + 30.0
        next_send = 0.0
        while not anchored_flag and time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                pub_odom.publish(first)
                next_send = time.monotonic() + 0.2
            executor.spin_once(timeout_sec=0.02)
        if not anchored_flag:
            raise RuntimeError("the estimator did not anchor odom on the first odometry in 30 s")
        total = stream.stamps.size + stream.obs_stamp.size
        last = [started]
        data_start = stream.t0
        wall_start = time.monotonic()
        next_checkpoint = stream.t0 + o.checkpoint_period
        for done, (kind, stamp, index) in enumerate(stream.messages(), start=1):
            if done == 1:
                continue  # the first odometry message went out in the handshake
            target = wall_start + (stamp - data_start) / rate
            while time.monotonic() < target:
                executor.spin_once(timeout_sec=max(0.0, min(0.01, target - time.monotonic())))
            if kind == "odometry":
                if stamp >= next_checkpoint:
                    history.append((stamp, {k: (v[1], v[2]) for k, v in received.items()}))
                    next_checkpoint += o.checkpoint_period
                msg = fill_message(stream, kind, index, PoseWithCovarianceStamped())
                stamp_ns = _stamp_ns(msg.header.stamp)
                for _attempt in range(resend_attempts):
                    pub_odom.publish(msg)
                    # lock step: the node's relation odom -> base reaches this stamp
                    wait_until = time.monotonic() + echo_timeout
                    while relation_ns[0] < stamp_ns and time.monotonic() < wait_until:
                        executor.spin_once(timeout_sec=0.002)
                    if relation_ns[0] >= stamp_ns:
                        break
                else:
                    unconfirmed += 1
            else:
                msg = fill_message(stream, kind, index, Odometry())
                pub_obs.publish(msg)
                obs_sent += 1

                wait_until = time.monotonic() + max(echo_timeout, 10.0)
                while not _observation_done(diagnostics, obs_sent) and (
                    time.monotonic() < wait_until
                ):
                    executor.spin_once(timeout_sec=0.002)
                if not _observation_done(diagnostics, obs_sent):
                    unconfirmed_obs += 1
            if progress:
                _progress(done, total, started, last, f"online x{rate:g}")
        # the final state: the node publishes every beacon at publish_rate, stamped with its
        # newest input (the last odometry); wait for that round for every beacon seen
        final_ns = _stamp_ns(
            fill_message(stream, "odometry", stream.stamps.size - 1, _stand_in()).header.stamp
        )
        wait_until = time.monotonic() + final_wait
        while time.monotonic() < wait_until and not (
            received and all(ns >= final_ns for ns in latest_ns.values())
        ):
            executor.spin_once(timeout_sec=0.02)
        # the node's counters after everything was processed: the next /diagnostics report
        seen_reports = len(diagnostics)
        wait_until = time.monotonic() + final_wait
        while len(diagnostics) < seen_reports + 2 and time.monotonic() < wait_until:
            executor.spin_once(timeout_sec=0.02)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        if proc is not None:
            proc.send_signal(2)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if params_file is not None:
            params_file.unlink(missing_ok=True)
    final = {k: (v[1], v[2]) for k, v in received.items()}
    history.append((float(stream.stamps[-1]), final))
    rejected = dict(stream.rejected)
    accepted: dict[str, int] = {}
    warnings: dict[str, int] = {}
    if diagnostics:
        # the node's refusals, as the offline Estimator counts them; "out_of_order" can only
        # come from this protocol's resent odometry (the stream's stamps strictly increase)
        for key, value in diagnostics[-1].items():
            if key.startswith("rejected.") and int(value):
                reason = key[len("rejected.") :]
                if reason == "out_of_order":
                    reason = "online_resent_odometry"
                rejected[reason] = rejected.get(reason, 0) + int(value)
            elif key.startswith("accepted.") and int(value):
                accepted[key[len("accepted.") :]] = int(value)
            elif key.startswith("warnings.") and int(value):
                warnings[key[len("warnings.") :]] = int(value)
    else:
        rejected["online_no_diagnostics"] = 1
    if unconfirmed:
        rejected["online_unconfirmed_odometry"] = unconfirmed
    if unconfirmed_obs:
        rejected["online_unconfirmed_observation"] = unconfirmed_obs
    return ReplayResult(
        stream,
        f"online x{rate:g}",
        final,
        history,
        np.zeros((0, 4)),
        rejected,
        accepted,
        time.monotonic() - started,
        warnings,
    )
