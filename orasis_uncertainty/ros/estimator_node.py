"""The ``estimator`` node (``ros2 run orasis_uncertainty estimator --ros-args --params-file
config/estimator.yaml``): messages -> conversions -> Estimator/store -> conversions -> messages.

The node only translates: every decision (odometry increments, gating, stamps, flood
protection, counters) is in :class:`~orasis_uncertainty.estimation.estimator.Estimator`,
every message layout in :mod:`orasis_uncertainty.ros.conversions`.

Interface (relative names, so they can be remapped; docs/node.md is the reference):

- subscribes ``odometry`` (geometry_msgs/PoseWithCovarianceStamped: base_frame in
  odom_frame), ``odom`` (nav_msgs/Odometry, when ``use_odom_topic``), ``observations`` and
  ``relations_in`` (nav_msgs/Odometry as uncertain relations header.frame_id -> child_frame_id),
  all best effort (so reliable and best-effort publishers both connect), depth 50;
- publishes (reliable) ``beacons`` (nav_msgs/Odometry, one per beacon, in output_frame),
  ``relations`` (nav_msgs/Odometry per "A:B" of the ``relations`` parameter),
  ``beacon_markers`` (visualization_msgs/MarkerArray) and ``/diagnostics``;
- services ``~/reset`` and ``~/save`` (std_srvs/Trigger).

Stamps: a published stamp is the newest accepted input stamp and never older than the last
one published. Refused inputs are counted by reason (diagnostics) and logged at most once per
``log_throttle_period`` per reason.

Every parameter is declared from :data:`PARAMETERS` (name, default, description, unit,
range, check), so the node, ``config/estimator.yaml`` and the table of docs/node.md stay in step.

Publishing, /diagnostics and the services are written in :mod:`.estimator_outputs` (the
node's base class), the parameters in :mod:`.estimator_parameters`.

Executor: rclpy's EventsExecutor, spun in short slices (``ORASIS_EXECUTOR=single_threaded``
selects the SingleThreadedExecutor; see :func:`make_executor` and :func:`spin`); the periodic
publishing is spread over each period (:meth:`EstimatorNode._publish_tick`).

Hot path (:mod:`.odometry_cdr`): ``observations`` and ``relations_in`` are taken serialized
and read by ``odometry_view`` (only the fields the conversions use, rclpy's deserialization as
the fallback), and the answer to an observation is published as the bytes ``odometry_bytes``
packs (the message ``conv.fill_odometry`` would fill): rclpy's Python message conversions in
both directions cost more per observation than the rest of the node's own glue.

Portability (rclpy 7.1 on Jazzy and 9.1 on Kilted): no context-manager init, no Duration
arithmetic, no MessageInfo imports; SIGINT and SIGTERM, at any moment once ``main`` runs, end
in a clean shutdown with exit code 0 (:mod:`.stop_signals`: rclpy's signal handler shuts the
context down, the spin loop returns, the map is saved and the node destroyed before
``rclpy.try_shutdown()``).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from orasis_uncertainty.allocator import retain_freed_memory
from orasis_uncertainty.blas import bound_blas_threads
from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.persistence import remove_stale_temporaries
from orasis_uncertainty.models.reading_model import reading_models_from_lists
from orasis_uncertainty.ros import cli
from orasis_uncertainty.ros import conversions as conv
from orasis_uncertainty.ros.estimator_executor import (
    EXECUTOR_ENV,
    EXECUTORS,
    SPIN_SLICE_S,
    make_executor,
    spin,
)
from orasis_uncertainty.ros.estimator_outputs import (
    INPUT_DEPTH,
    EstimatorOutputs,
    input_qos,
    recovery_paths,
    reliable_qos,
)
from orasis_uncertainty.ros.estimator_parameters import (
    DEPRECATED_ALIASES,
    LIVE_CONFIG,
    MAX_TICK_RATE,
    PARAMETERS,
    SPECS,
    TICK_BUDGET_S,
    ParameterSpec,
    check_value,
    default_covariance,
    normalized,
    parameters_markdown,
    parse_relation_pairs,
)
from orasis_uncertainty.ros.odometry_cdr import read_odometry
from orasis_uncertainty.ros.stop_signals import (
    begin_shutdown,
    end_shutdown,
    init_ros,
    install_stop_handlers,
    stop_requested,
    stopped,
)
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "EXECUTORS",
    "EXECUTOR_ENV",
    "INPUT_DEPTH",
    "MAX_TICK_RATE",
    "NODE_NAME",
    "PARAMETERS",
    "SPIN_SLICE_S",
    "TICK_BUDGET_S",
    "EstimatorNode",
    "ParameterSpec",
    "default_covariance",
    "input_qos",
    "main",
    "make_executor",
    "parameters_markdown",
    "recovery_paths",
    "spin",
]

NODE_NAME = "estimator"

#: Python thread switch interval [s] with window_resolve = background (see there).
BACKGROUND_SWITCH_INTERVAL = 5e-4


# --------------------------------------------------------------------------------------------
# the node


class EstimatorNode(EstimatorOutputs):
    """Translates topics into :class:`Estimator` calls and its answers into topics."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, spec.descriptor())
        for old in DEPRECATED_ALIASES:
            self.declare_parameter(
                old,
                None,
                ParameterDescriptor(
                    name=old,
                    description=f"deprecated: use {DEPRECATED_ALIASES[old]}",
                    dynamic_typing=True,
                    read_only=True,
                ),
            )
        # Initial values (defaults or params-file overrides) go through the same checks.
        errors = [
            f"{spec.name}: {err}"
            for spec in PARAMETERS
            if (err := check_value(spec, self.get_parameter(spec.name).value)) is not None
        ]
        if errors:
            raise ValueError("invalid estimator parameters: " + "; ".join(errors))
        self._aliased = self._deprecated_values()
        self.dim = int(self.param("dim"))
        self.base_frame = self.param("base_frame")
        self.odom_frame = self.param("odom_frame")
        self._default_cov = default_covariance(
            self.param("default_observation_covariance"), self.dim
        )
        relations = parse_relation_pairs(self.param("relations"))
        assert not isinstance(relations, str)  # validated with the other parameters above
        self._relations = relations
        self._throttle = float(self.param("log_throttle_period"))
        self._max_tilt = float(self.param("max_tilt"))
        self.estimator = Estimator(self._config())
        if self.estimator.config.window_resolve == "background":
            # the re-solve's thread holds the GIL in its Python steps: an observation waits
            # at most this long for it (Python's default is 5 ms)
            sys.setswitchinterval(min(sys.getswitchinterval(), BACKGROUND_SWITCH_INTERVAL))
        self.estimator.clock = self._clock_seconds
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(
                min_forward=None,
                min_backward=Duration(nanoseconds=-int(1e9 * self.param("time_jump_threshold"))),
                on_clock_change=False,
            ),
            post_callback=self._on_clock_jump,
        )

        self.map_file = self.param("map_file")
        if self.map_file:
            for tmp in remove_stale_temporaries(self.map_file):
                self.get_logger().warning(f"removed {tmp}, left by an interrupted save")
        if self.map_file and os.path.exists(self.map_file):
            try:
                self.estimator.load(self.map_file)
            except Exception as exc:  # sqlite3 errors too: exit code 2, the file is untouched
                raise ValueError(f"map_file {self.map_file}: cannot load ({exc})") from None
            self.get_logger().info(
                f"loaded {self.map_file}: {len(self.estimator.beacons)} beacon(s) "
                f"({', '.join(self.estimator.beacons)})"
            )
        elif self.map_file:
            self.get_logger().info(f"map_file {self.map_file} does not exist yet: empty store")
        if (err := self._output_frame_error(self.param("output_frame"))) is not None:
            raise ValueError(f"output_frame: {err}")
        if len(self._relations) > int(self.param("max_relation_pairs")):
            raise ValueError("relations: more entries than max_relation_pairs")

        # bookkeeping for diagnostics and logs
        self._arrivals: Counter[str] = Counter()
        self._arrivals_prev: Counter[str] = Counter()
        self._diag_time = self._now_s()
        self._last_accept_wall: float | None = None
        self._rejected_prev = 0
        self._last_log: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()
        self._last_pub_stamp = 0.0
        self._beacons_published = 0  # messages on `beacons` so far (diagnostics)
        # periodic publishing in slices (see _publish_tick)
        self._periodic: dict[str, tuple[tuple, bytes, UncertainTransform]] = {}
        self._queue: deque[str] = deque()  # beacons still to publish in this round
        self._ticks_left = 0
        self._ticks_per_round = 1
        self._beacon_cost_s = 1e-4  # running mean wall time of one periodic beacon message
        self._round_estimates: list[tuple[str, UncertainTransform]] = []
        self._round_markers = False

        sensor = input_qos()
        guard = self._guarded
        self.create_subscription(
            PoseWithCovarianceStamped,
            "odometry",
            guard("odometry", self._on_odometry_stamped),
            sensor,
        )
        if self.param("use_odom_topic"):
            self.create_subscription(Odometry, "odom", guard("odometry", self._on_odom), sensor)
        # observations and relations_in arrive serialized (raw=True) and are read by
        # read_odometry: the same fields as rclpy's message, without building the whole tree
        self.create_subscription(
            Odometry,
            "observations",
            guard("observation", self._on_raw("observations", "observation", self._on_observation)),
            sensor,
            raw=True,
        )
        self.create_subscription(
            Odometry,
            "relations_in",
            guard("relation", self._on_raw("relations_in", "relation", self._on_relation)),
            sensor,
            raw=True,
        )
        self._pub_beacons = self.create_publisher(Odometry, "beacons", reliable_qos(100))
        self._pub_relations = self.create_publisher(Odometry, "relations", reliable_qos(20))
        self._pub_markers = self.create_publisher(MarkerArray, "beacon_markers", reliable_qos(2))
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", reliable_qos(10))
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_service(Trigger, "~/save", self._on_save)
        self._publish_rate = float(self.param("publish_rate"))
        self._publish_timer = self.create_timer(1.0 / self._publish_rate, self._publish_tick)
        self._diag_timer = self.create_timer(
            float(self.param("diagnostics_period")), self._publish_diagnostics
        )
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            "estimator ready: " + ", ".join(f"{s.name}={self.param(s.name)!r}" for s in PARAMETERS)
        )

    # -- parameters ------------------------------------------------------------------------

    def param(self, name: str) -> Any:
        """Current value of a declared parameter, normalized (arrays -> tuples)."""
        if name in self._aliased:
            return self._aliased[name]
        return normalized(name, self.get_parameter(name).value)

    def _deprecated_values(self) -> dict[str, Any]:
        """Values given under a deprecated name (DEPRECATED_ALIASES), with a warning each;
        the current name wins when both are given and differ from its default."""
        values = {}
        for old, new in DEPRECATED_ALIASES.items():
            value = self.get_parameter(old).value
            if value is None:
                continue
            spec = SPECS[new]
            if (err := check_value(spec, value)) is not None or type(value) is not type(
                spec.default
            ):
                raise ValueError(f"{old} (deprecated name of {new}): {err or 'wrong type'}")
            if self.get_parameter(new).value != spec.default:
                self.get_logger().warning(
                    f"parameter {old} is deprecated and ignored: {new} is set; remove {old}"
                )
                continue
            self.get_logger().warning(
                f"parameter {old} is deprecated (it goes in the next release): use {new}"
            )
            values[new] = value
        return values

    def _on_clock_jump(self, jump: TimeJump) -> None:
        """/clock went back by more than time_jump_threshold (use_sim_time: a bag loop)."""
        if jump.delta.nanoseconds >= 0:
            return
        n = len(self.estimator.beacons)
        self.estimator.clock_jumped()
        self.get_logger().warning(
            f"/clock went back {-jump.delta.nanoseconds * 1e-9:.3f} s: store reset "
            f"({n} beacon(s) dropped)"
        )

    def _clock_seconds(self) -> float | None:
        """The node's clock [s] (wall time, or /clock under use_sim_time), None before
        /clock has given a time."""
        ns = self.get_clock().now().nanoseconds
        return None if ns == 0 else ns * 1e-9

    def _output_frame_error(self, frame: str) -> str | None:
        """Why ``frame`` cannot be the output frame: it must be empty (base_frame), a robot
        frame or a frame of the store."""
        if not frame:
            return None
        cfg = self.estimator.config
        if frame in (cfg.base_frame, cfg.odom_frame) or frame in cfg.sensor_mounts:
            return None
        if self.estimator.store.has_frame(frame) and frame in self.estimator.store.frames():
            return None
        return (
            f"{frame!r} is not a frame of the store (robot frames, beacons, related frames; "
            "empty means base_frame)"
        )

    @property
    def output_frame(self) -> str:
        """The frame estimates are published in (output_frame, or base_frame when empty)."""
        return self.param("output_frame") or self.param("base_frame")

    def _sensor_mounts(self) -> dict[str, UncertainTransform]:
        frames = self.param("sensor_frames")
        poses = self.param("sensor_mount_poses")
        variances = self.param("sensor_mount_variances")
        if len(poses) != 6 * len(frames):
            raise ValueError(
                f"sensor_mount_poses: need 6 values per sensor frame ({6 * len(frames)}), "
                f"got {len(poses)}"
            )
        if variances and len(variances) != 6 * len(frames):
            raise ValueError(
                f"sensor_mount_variances: need [] or 6 values per sensor frame "
                f"({6 * len(frames)}), got {len(variances)}"
            )
        mounts = {}
        for i, frame in enumerate(frames):
            x, y, z, roll, pitch, yaw = poses[6 * i : 6 * i + 6]
            var = np.array(variances[6 * i : 6 * i + 6]) if variances else np.zeros(6)
            var = np.maximum(var, 1e-12)  # an exact mount, kept positive definite
            if self.dim == 2:
                mean = SE2(x, y, yaw)
                cov = np.diag(var[[0, 1, 5]])
            else:
                mean = SE3.from_xyz_rpy(x, y, z, roll, pitch, yaw)
                cov = np.diag(var)
            mounts[frame] = UncertainTransform.from_parent_cov(mean, cov)
        return mounts

    def _config(self, overrides: dict[str, Any] | None = None) -> EstimatorConfig:
        def get(name: str) -> Any:
            if overrides and name in overrides:
                return normalized(name, overrides[name])
            return self.param(name)

        return EstimatorConfig(
            dim=self.dim,
            base_frame=self.base_frame,
            odom_frame=self.odom_frame,
            output_frame=get("output_frame"),
            sensor_mounts=self._sensor_mounts(),
            reading_models=reading_models_from_lists(
                self.param("reading_model_frames"),
                self.param("reading_models"),
                self.param("reading_model_coefficients"),
            ),
            odometry_covariance=get("odometry_covariance"),
            motion_noise=tuple(get("motion_noise")),
            motion_noise_floor=float(get("motion_noise_floor")),
            gate_probability=float(get("gate_probability")),
            max_odometry_rate=float(get("max_odometry_rate")),
            max_observation_rate=float(get("max_observation_rate")),
            max_relation_rate=float(get("max_relation_rate")),
            rate_burst=float(get("rate_burst")),
            time_jump_threshold=float(get("time_jump_threshold")),
            time_jump_evidence=int(get("time_jump_evidence")),
            max_stamp_lead=float(get("max_stamp_lead")),
            max_observation_delay=float(get("max_observation_delay")),
            max_beacons=int(get("max_beacons")),
            max_frames=int(get("max_frames")),
            max_relation_pairs=int(get("max_relation_pairs")),
            window=int(self.param("window")),
            window_resolve_iterations=int(self.param("window_resolve_iterations")) or None,
            window_resolve=str(self.param("window_resolve")),
            window_resolve_every=int(self.param("window_resolve_every")),
            recovery=bool(get("recovery")),
            recovery_probability=float(get("recovery_probability")),
            recovery_span=float(get("recovery_span")),
            recovery_min_beacons=int(get("recovery_min_beacons")),
        )

    def _on_set_parameters(self, params: Sequence[Parameter]) -> SetParametersResult:
        """Validate every changed parameter, then apply them all (or none)."""
        changes: dict[str, Any] = {}
        for p in params:
            spec = SPECS.get(p.name)
            if spec is None:
                continue
            if p.type_ == Parameter.Type.NOT_SET:
                return SetParametersResult(
                    successful=False, reason=f"{p.name}: cannot be unset (give [] for none)"
                )
            err = check_value(spec, p.value)
            if err is not None:
                return SetParametersResult(successful=False, reason=f"{p.name}: {err}")
            changes[p.name] = p.value
        if "output_frame" in changes:
            err = self._output_frame_error(changes["output_frame"])
            if err is not None:
                return SetParametersResult(successful=False, reason=f"output_frame: {err}")
        pairs_limit = int(changes.get("max_relation_pairs", self.param("max_relation_pairs")))
        pairs = parse_relation_pairs(changes.get("relations", self.param("relations")))
        if len(pairs) > pairs_limit:
            return SetParametersResult(
                successful=False,
                reason=f"relations: {len(pairs)} entries, more than max_relation_pairs "
                f"{pairs_limit}",
            )
        live = {LIVE_CONFIG[n]: normalized(n, v) for n, v in changes.items() if n in LIVE_CONFIG}
        if live:
            try:
                new = self._config(changes)
                new.validate()
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            self.estimator.set_config(**{k: getattr(new, k) for k in live})
        if "relations" in changes:
            relations = parse_relation_pairs(changes["relations"])
            assert not isinstance(relations, str)  # validated above
            self._relations = relations
        if "default_observation_covariance" in changes:
            self._default_cov = default_covariance(
                changes["default_observation_covariance"], self.dim
            )
        if "log_throttle_period" in changes:
            self._throttle = float(changes["log_throttle_period"])
        if "max_tilt" in changes:
            self._max_tilt = float(changes["max_tilt"])
        if "publish_rate" in changes:
            # takes effect with the next round (its tick period is set when it is planned)
            self._publish_rate = float(changes["publish_rate"])
        if "diagnostics_period" in changes:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(
                float(changes["diagnostics_period"]), self._publish_diagnostics
            )
        return SetParametersResult(successful=True)

    # -- logging ---------------------------------------------------------------------------

    def _log_refusal(self, what: str, reason: str, detail: str) -> None:
        """One warning per reason per log_throttle_period, naming the reason."""
        now = time.monotonic()
        last = self._last_log.get(reason)
        if last is not None and now - last < self._throttle:
            self._suppressed[reason] += 1
            return
        more = self._suppressed.pop(reason, 0)
        extra = f" ({more} more since the last report)" if more else ""
        self._last_log[reason] = now
        self.get_logger().warning(f"refused {what}: {reason}: {detail}{extra}")

    def _refuse(self, what: str, reason: str, detail: str) -> None:
        self.estimator.reject(reason, detail)
        self._log_refusal(what, reason, detail)

    def _outcome(self, what: str, out) -> bool:
        if not out.accepted:
            self._log_refusal(what, out.reason, out.detail)
            return False
        if out.reset:
            self._log_refusal(
                what, "time_jump", "stamps jumped back in time (bag loop?): store reset"
            )
        self._last_accept_wall = self._now_s()
        return True

    # -- inputs ----------------------------------------------------------------------------

    def _guarded(self, what: str, callback: Callable[[Any], None]) -> Callable[[Any], None]:
        """A subscription callback that cannot stop the node: an unexpected exception (a bug,
        never bad input, which is refused with a reason) is counted as ``internal_error``
        and logged (throttled) with its type and text."""

        def run(msg: Any) -> None:
            try:
                callback(msg)
            except Exception as exc:  # keep running; the failure is counted and logged
                self._refuse(what, "internal_error", f"{type(exc).__name__}: {exc}")

        return run

    def _on_raw(
        self, topic: str, what: str, callback: Callable[[Any], None]
    ) -> Callable[[bytes], None]:
        """A serialized-message callback: read_odometry, then ``callback``; a payload that
        cannot be deserialized is refused as ``bad_message`` (counted as received)."""

        def run(data: bytes) -> None:
            try:
                msg = read_odometry(data)
            except conv.InvalidMessage as exc:
                self._arrivals[topic] += 1
                return self._refuse(what, exc.reason, exc.detail)
            callback(msg)

        return run

    def _on_odometry_stamped(self, msg: PoseWithCovarianceStamped) -> None:
        self._arrivals["odometry"] += 1
        self._odometry(msg.header, msg.pose, self.base_frame)

    def _on_odom(self, msg: Odometry) -> None:
        self._arrivals["odometry"] += 1
        self._odometry(msg.header, msg.pose, msg.child_frame_id or self.base_frame)

    def _odometry(self, header, pwc, child: str) -> None:
        what = "odometry"
        if not header.frame_id:
            return self._refuse(what, "empty_frame", "header.frame_id is empty")
        if header.frame_id != self.odom_frame or child != self.base_frame:
            return self._refuse(
                what,
                "unknown_frame",
                f"{header.frame_id!r} -> {child!r}, expected {self.odom_frame!r} -> "
                f"{self.base_frame!r}",
            )
        stamp = conv.stamp_to_seconds(header.stamp)
        if stamp == 0.0:
            return self._refuse(what, "zero_stamp", "header.stamp is zero (not set)")
        try:
            pose, kind = conv.pose_with_covariance_to_transform(
                pwc, self.dim, max_tilt=self._max_tilt
            )
        except conv.InvalidMessage as exc:
            if exc.reason != "unknown_covariance":
                return self._refuse(what, exc.reason, exc.detail)
            try:
                pose, kind = conv.parse_pose(pwc.pose, self.dim, self._max_tilt), "unknown"
            except conv.InvalidMessage as exc2:
                return self._refuse(what, exc2.reason, exc2.detail)
        if kind != "full" and self.param("odometry_covariance") == "difference":
            self._log_refusal(
                what, "unknown_covariance", "odometry covariance unusable: motion_noise applies"
            )
        self._outcome(what, self.estimator.odometry(pose, stamp))

    def _on_observation(self, msg: Odometry) -> None:
        self._arrivals["observations"] += 1
        try:
            rel = conv.odometry_to_relation(msg, self.dim, self._default_cov, self._max_tilt)
        except conv.InvalidMessage as exc:
            return self._refuse("observation", exc.reason, exc.detail)
        if rel.covariance_kind == "unknown":
            self.estimator.warnings["unknown_covariance"] += 1
            self._log_refusal(
                "observation",
                "unknown_covariance",
                f"all-zero covariance for {rel.child!r}: default_observation_covariance applied",
            )
        out = self.estimator.observe(rel.parent, rel.child, rel.transform, rel.stamp)
        if self._outcome("observation", out):
            self._publish_beacon(out.beacon)

    def _on_relation(self, msg: Odometry) -> None:
        self._arrivals["relations_in"] += 1
        try:
            rel = conv.odometry_to_relation(msg, self.dim, self._default_cov, self._max_tilt)
        except conv.InvalidMessage as exc:
            return self._refuse("relation", exc.reason, exc.detail)
        if rel.covariance_kind == "unknown":
            self.estimator.warnings["unknown_covariance"] += 1
            self._log_refusal(
                "relation",
                "unknown_covariance",
                f"all-zero covariance for {rel.parent!r} -> {rel.child!r}: default applied",
            )
        self._outcome(
            "relation", self.estimator.add_relation(rel.parent, rel.child, rel.transform, rel.stamp)
        )


USAGE = """usage: estimator [-h] [--ros-args [--params-file FILE] [-p NAME:=VALUE] ...]

The estimator node: odometry and beacon observations in, beacon estimates (mean and
covariance) out; topics, services and the refusal reasons are described in docs/node.md.
Exit codes: 0 after SIGINT / SIGTERM (the map saved), 1 when the map could not be saved at
shutdown (a recovery copy is named), 2 for a bad params file, bad parameters or a map_file
that cannot be loaded. Deprecated parameter names still read (with a warning): """ + ", ".join(
    f"{old} -> {new}" for old, new in DEPRECATED_ALIASES.items()
)


def help_rows() -> list[tuple[str, str, str, str, str]]:
    """The parameter table of ``--help``: (name, type, default, unit, meaning)."""
    return [(s.name, s.ros_type, json.dumps(s.default), s.unit, s.description) for s in PARAMETERS]


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``estimator`` executable. Returns 0 on SIGINT/SIGTERM (and for
    ``--help``), 1 when the map could not be saved at shutdown, 2 for a bad params file, bad
    parameters or an unreadable map_file."""
    install_stop_handlers()
    argv = list(args) if args is not None else list(sys.argv)
    if (code := cli.early_exit("estimator", argv, USAGE, help_rows)) is not None:
        return code
    # One BLAS thread unless the user set a count: the store's matrices are small, and
    # threaded BLAS made its keyframe update 2-5x slower on a 2-core machine.
    bound_blas_threads()
    # The window's dense solves allocate megabyte temporaries: keep freed ones in the heap
    # rather than paying fresh pages (page faults) at every solve (orasis_uncertainty.allocator).
    retain_freed_memory()
    if not init_ros("estimator", argv):
        return 2
    node: EstimatorNode | None = None
    executor = None
    code = 0
    try:
        if not stop_requested():
            # The executor first: a signal that lands while the (slower) node is being built
            # then only interrupts the node's construction, handled below as a clean stop.
            executor = make_executor()
            node = EstimatorNode()
            problems = cli.override_warnings(
                argv, node.get_fully_qualified_name(), node.has_parameter
            )
            if problems:
                node.get_logger().warning("; ".join(problems))
            executor.add_node(node)
            node.get_logger().info(f"spinning on {type(executor).__name__}")
            spin(executor)
    except Exception as exc:
        if stopped():
            # A signal shut the context down while the node was being built (rcl then refuses
            # to create its services): that is a requested shutdown, not a failure.
            pass
        elif isinstance(exc, ValueError) or "Parameter" in type(exc).__name__:
            # Bad parameters (ours, or a type/range rclpy refused at declaration), an unknown
            # executor name or an unreadable map_file: say which.
            print(f"estimator: {type(exc).__name__}: {exc}", file=sys.stderr)
            code = 2
        else:
            raise
    finally:
        begin_shutdown()  # a second signal must not cut the save short
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            if not node.save_on_shutdown() and code == 0:
                code = 1
            node.destroy_node()
        end_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
