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

Executor: rclpy's EventsExecutor, spun in short slices (``ORASIS_EXECUTOR=single_threaded``
selects the SingleThreadedExecutor; see :func:`make_executor` and :func:`spin`); the periodic
publishing is spread over each period (:meth:`EstimatorNode._publish_tick`).

Hot path (:mod:`.odometry_cdr`): ``observations`` and ``relations_in`` are taken serialized
and read by ``odometry_view`` (only the fields the conversions use, rclpy's deserialization as
the fallback), and the answer to an observation is published as the bytes ``odometry_bytes``
packs (the message ``conv.fill_odometry`` would fill): rclpy's Python message conversions in
both directions cost more per observation than the rest of the node's own glue.

Portability (rclpy 7.1 on Jazzy and 9.1 on Kilted): no context-manager init, no Duration
arithmetic, no MessageInfo imports; SIGINT and SIGTERM both end in a clean shutdown with exit
code 0 (rclpy's signal handlers shut the context down, the spin loop returns, the map is
saved and the node destroyed before ``rclpy.try_shutdown()``).
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

if "numpy" not in sys.modules:
    # The `estimator` executable (this module is what it imports first): one OpenBLAS thread
    # unless the user set OPENBLAS_NUM_THREADS. The store's matrices are small; threaded BLAS
    # made its keyframe update 2-5x slower on a 2-core machine. Read when numpy loads, so
    # it only applies (and is only set) in a process that has not imported numpy yet.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from orasis_uncertainty.estimation.estimator import (
    RECOVERY_MAX_READINGS,
    Estimator,
    EstimatorConfig,
)
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.ros import conversions as conv
from orasis_uncertainty.ros.odometry_cdr import odometry_bytes, read_odometry
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

NODE_NAME = "estimator"

#: Periodic publishing is spread over timer ticks that each publish beacons for about this
#: long (wall time), so no periodic callback holds up the observations for long. The number
#: of ticks per period follows the measured cost per beacon message (0.03 ms republishing an
#: unchanged estimate, 0.1-0.2 ms after a change, here).
TICK_BUDGET_S = 0.0004
#: Highest tick rate of the periodic publishing (beyond it, slices grow instead).
MAX_TICK_RATE = 500.0


# --------------------------------------------------------------------------------------------
# parameter checks


def _frame_name(value: Any, *, allow_empty: bool = False) -> str | None:
    """Return an error for an unusable tf frame id (REP 105 names, no leading '/')."""
    if not isinstance(value, str):
        return "must be a string"
    if value == "":
        return None if allow_empty else "must not be empty"
    if value.startswith("/"):
        return "must not start with '/' (tf2 frame ids are relative)"
    if any(c.isspace() for c in value):
        return "must not contain whitespace"
    return None


def _string_list(value: Any) -> tuple[str, ...] | None:
    """Normalize a string-array parameter: unset / any empty array -> (), strings -> tuple."""
    if value is None:  # `[]` in a params file arrives as an unset value
        return ()
    if isinstance(value, list | tuple) and len(value) == 0:  # [] from Python is a BYTE_ARRAY
        return ()
    if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
        return tuple(value)
    return None


def _float_list(value: Any) -> tuple[float, ...] | None:
    """Normalize a double-array parameter: unset / empty -> (), numbers -> tuple of float."""
    if value is None:
        return ()
    if isinstance(value, list | tuple | np.ndarray) and len(value) == 0:
        return ()
    if isinstance(value, list | tuple | np.ndarray) and all(
        isinstance(v, float | int) and not isinstance(v, bool) for v in value
    ):
        return tuple(float(v) for v in value)
    return None


def parse_relation_pairs(value: Any) -> tuple[tuple[str, str], ...] | str:
    """``["A:B", ...]`` -> ((A, B), ...), or an error text."""
    items = _string_list(value)
    if items is None:
        return "must be a string array of 'A:B' pairs"
    pairs = []
    for item in items:
        parts = item.split(":")
        if len(parts) != 2:
            return f"entry {item!r} is not of the form 'A:B'"
        a, b = parts
        for f in (a, b):
            err = _frame_name(f)
            if err is not None:
                return f"entry {item!r}: frame {f!r} {err}"
        if a == b:
            return f"entry {item!r} relates a frame to itself"
        pairs.append((a, b))
    return tuple(pairs)


def _relations_error(value: Any) -> str | None:
    got = parse_relation_pairs(value)
    return got if isinstance(got, str) else None


def _sensor_frames_error(value: Any) -> str | None:
    items = _string_list(value)
    if items is None:
        return "must be a string array"
    for f in items:
        err = _frame_name(f)
        if err is not None:
            return f"frame {f!r} {err}"
    if len(set(items)) != len(items):
        return "frames must be distinct"
    return None


def _floats_error(
    *, lengths: tuple[int, ...] | None = None, multiple: int | None = None, nonneg: bool = True
) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        vals = _float_list(value)
        if vals is None:
            return "must be an array of numbers"
        if lengths is not None and len(vals) not in lengths:
            return f"must have {' or '.join(map(str, lengths))} values, got {len(vals)}"
        if multiple is not None and len(vals) % multiple:
            return f"must have a multiple of {multiple} values, got {len(vals)}"
        if not all(math.isfinite(v) for v in vals):
            return "values must be finite"
        if nonneg and any(v < 0 for v in vals):
            return "values must be >= 0"
        return None

    return check


def _default_cov_error(value: Any) -> str | None:
    err = _floats_error(lengths=(6, 36), nonneg=False)(value)
    if err is not None:
        return err
    try:
        default_covariance(value, 3)
    except ValueError as exc:
        return str(exc)
    return None


def _choice(*options: str) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        if value not in options:
            return f"must be one of {', '.join(options)}"
        return None

    return check


def default_covariance(value: Any, dim: int) -> np.ndarray:
    """``default_observation_covariance`` -> the parent-frame (3, 3) or (6, 6) covariance.

    6 values: variances of x, y, z, roll, pitch, yaw (2D uses x, y, yaw); 36 values: the
    row-major 6x6 (2D takes its (x, y, yaw) block). Must be a valid full covariance.
    """
    vals = np.asarray(_float_list(value), dtype=float)
    if vals.size == 6:
        flat = np.zeros(36)
        flat[np.arange(6) * 7] = vals
    elif vals.size == 36:
        flat = vals
    else:
        raise ValueError(f"need 6 or 36 values, got {vals.size}")
    try:
        parsed = conv.parse_covariance(flat, dim)
    except conv.InvalidMessage as exc:
        raise ValueError(f"not a valid covariance ({exc})") from None
    if parsed.kind != "full":
        raise ValueError("must be a full covariance (no zero, -1 or >= 1e6 'not measured' axes)")
    if np.linalg.eigvalsh(parsed.block)[0] <= 0.0:
        raise ValueError("must be positive definite")
    return parsed.block


# --------------------------------------------------------------------------------------------
# the parameter table


@dataclass(frozen=True)
class ParameterSpec:
    """One declared parameter: the row a README table is generated from.

    ``value_range`` is inclusive (from, to) and becomes a FloatingPointRange (float default) or
    IntegerRange (int default) on the descriptor, which rclpy enforces on every set.
    ``check`` returns an error text for values the range cannot express, or None.
    ``dynamic_typing`` is only for parameters whose empty default has no ROS type (``[]``).
    ``read_only``: fixed at start (rclpy refuses run-time changes with a reason).
    """

    name: str
    default: Any
    description: str
    unit: str = ""
    value_range: tuple[float, float] | None = None
    check: Callable[[Any], str | None] | None = None
    dynamic_typing: bool = False
    type_name: str = ""
    read_only: bool = False

    @property
    def ros_type(self) -> str:
        """Human-readable type for docs (string, double, integer, bool, *_array)."""
        if self.type_name:
            return self.type_name
        if isinstance(self.default, bool):
            return "bool"
        if isinstance(self.default, int):
            return "integer"
        if isinstance(self.default, float):
            return "double"
        if isinstance(self.default, str):
            return "string"
        raise TypeError(f"{self.name}: give type_name for default {self.default!r}")

    def descriptor(self) -> ParameterDescriptor:
        unit = f" [{self.unit}]" if self.unit else ""
        desc = ParameterDescriptor(
            name=self.name,
            description=f"{self.description}{unit}",
            dynamic_typing=self.dynamic_typing,
            read_only=self.read_only,
        )
        if self.dynamic_typing:
            desc.type = ParameterType.PARAMETER_NOT_SET
        if self.value_range is not None:
            lo, hi = self.value_range
            if isinstance(self.default, float):
                desc.floating_point_range = [
                    FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
                ]
            elif isinstance(self.default, int) and not isinstance(self.default, bool):
                desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
            else:
                raise TypeError(f"{self.name}: a range needs a numeric default")
            desc.additional_constraints = f"{lo} <= {self.name} <= {hi}"
        elif self.check is not None and self.type_name.endswith("array"):
            desc.additional_constraints = "see the description"
        return desc


PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec(
        "base_frame",
        "base_link",
        "Robot body frame (REP 105) that odometry and observations refer to (fixed at start)",
        check=_frame_name,
        read_only=True,
    ),
    ParameterSpec(
        "odom_frame",
        "odom",
        "Odometry frame (REP 105), parent of base_frame in odometry messages (fixed at start)",
        check=_frame_name,
        read_only=True,
    ),
    ParameterSpec(
        "output_frame",
        "",
        "Frame the beacon estimates are published in (any frame of the store, e.g. odom or a "
        "beacon); empty means base_frame",
        check=lambda v: _frame_name(v, allow_empty=True),
    ),
    ParameterSpec(
        "dimension",
        2,
        "2 for SE(2) (reads the x, y, yaw block of covariances), 3 for SE(3) (fixed at start)",
        value_range=(2, 3),
        read_only=True,
    ),
    ParameterSpec(
        "publish_rate",
        10.0,
        "Rate at which all beacons, the relations and the markers are published (spread "
        f"over each period: timer ticks of about {1e3 * TICK_BUDGET_S:g} ms of beacon messages "
        f"each, at most {MAX_TICK_RATE:g} ticks/s, then the relations and the markers; every "
        "beacon goes out once per period, a period whose messages got dearer than planned "
        "ends a few ticks late)",
        unit="Hz",
        value_range=(0.1, 1000.0),
    ),
    ParameterSpec(
        "gate_probability",
        0.997,
        "Probability mass of the chi-square gate on the squared Mahalanobis distance of an "
        "observation (or relation) against the store; outside it the input is refused",
        unit="probability",
        value_range=(0.5, 0.999999),
    ),
    ParameterSpec(
        "recovery",
        True,
        "Recover from unmodelled motion (a wheel slip, a kidnap): when gated observations of "
        "recovery_min_beacons distinct beacons within recovery_span agree on one correction of "
        "the base pose (joint chi-square test), the base takes one extra motion step sized by "
        "that correction and they are re-applied through the gate (counted as "
        "warnings.recovery and warnings.recovered_observation); false keeps every gated input "
        "refused",
    ),
    ParameterSpec(
        "recovery_probability",
        0.997,
        "Probability mass of the joint chi-square test of a recovery (squared residual of the "
        "gated observations after the best base-pose offset, dof = their dof minus the pose's); "
        "the default equals the gate's, so a set that agrees is refused as often as one "
        "consistent observation is gated",
        unit="probability",
        value_range=(0.5, 0.999999),
    ),
    ParameterSpec(
        "recovery_span",
        5.0,
        "How long (observation stamps) a gated observation stays a recovery candidate, carried "
        "along by the odometry since, whose noise the test includes (at most the newest "
        f"{RECOVERY_MAX_READINGS})",
        unit="s",
        value_range=(0.01, 3600.0),
    ),
    ParameterSpec(
        "recovery_min_beacons",
        3,
        "Distinct beacons the gated observations of a recovery must cover (3: with "
        "position-only beacons in 2D the fewest for which any two still over-determine the "
        "3-dof correction, so no single beacon decides it)",
        unit="beacons",
        value_range=(2, 1000),
    ),
    ParameterSpec(
        "map_file",
        "",
        "SQLite store file: loaded at start if it exists, saved on ~/save and at shutdown; "
        "empty disables both (fixed at start)",
        unit="path",
        read_only=True,
    ),
    ParameterSpec(
        "store_window",
        50,
        "Sliding-window smoothing of the store: base poses that observed something are kept as "
        "keyframes, re-solved by Gauss-Newton and marginalized after this many (against the "
        "filter's linearization overconfidence); 0 = plain iterated EKF; longer windows end "
        "nearer the optimum after long stretches without beacons and cost more per keyframe "
        "(docs/node.md, 'Store window'; fixed at start)",
        unit="keyframes",
        value_range=(0, 1000),
        read_only=True,
    ),
    ParameterSpec(
        "store_resolve_iterations",
        1,
        "Gauss-Newton iterations of the window's re-solve at each keyframe: 0 = to "
        "convergence; 1 = one step per keyframe, which makes windows of a few hundred "
        "keyframes affordable (the window's closing solve converges either way; fixed at start)",
        unit="iterations",
        value_range=(0, 100),
        read_only=True,
    ),
    ParameterSpec(
        "relations",
        [],
        "Relations to publish on `relations`, as 'A:B' pairs (D_AB, A = header.frame_id); "
        "[] or unset means none",
        check=_relations_error,
        dynamic_typing=True,
        type_name="string_array",
    ),
    ParameterSpec(
        "use_odom_topic",
        False,
        "Also subscribe nav_msgs/Odometry on `odom` (same meaning as `odometry`) (fixed at start)",
        read_only=True,
    ),
    ParameterSpec(
        "odometry_covariance",
        "difference",
        "Covariance of the motion between two odometry messages: 'difference' (from the two "
        "messages' covariances, floored to PSD) or 'motion_model' (motion_noise)",
        check=_choice("difference", "motion_model"),
    ),
    ParameterSpec(
        "motion_noise",
        [0.01, 0.001, 0.001, 0.01],
        "Motion-noise model a1..a4 per odometry step of d metres and a radians: translation "
        "variance a1 d + a2 a, rotation variance a3 d + a4 a (per axis)",
        unit="m^2/m, m^2/rad, rad^2/m, rad^2/rad",
        check=_floats_error(lengths=(4,)),
        type_name="double_array",
    ),
    ParameterSpec(
        "motion_noise_floor",
        1e-9,
        "Variance added to every axis of an odometry step (keeps it positive definite)",
        unit="m^2 or rad^2",
        value_range=(1e-15, 1.0),
    ),
    ParameterSpec(
        "default_observation_covariance",
        [0.25, 0.25, 0.25, 0.1, 0.1, 0.1],
        "Covariance applied (with a warning) to an observation or relation whose covariance "
        "is all zeros: 6 variances (x, y, z, roll, pitch, yaw; 2D uses x, y, yaw) or the "
        "row-major 6x6, parent-frame (ROS) convention",
        unit="m^2, rad^2",
        check=_default_cov_error,
        type_name="double_array",
    ),
    ParameterSpec(
        "sensor_frames",
        [],
        "Sensor frames observations may come from besides base_frame (fixed at start)",
        check=_sensor_frames_error,
        dynamic_typing=True,
        type_name="string_array",
        read_only=True,
    ),
    ParameterSpec(
        "sensor_mount_poses",
        [],
        "Mount of each sensor frame on base_frame, 6 values per sensor (x, y, z, roll, pitch, "
        "yaw), in the order of sensor_frames (fixed at start)",
        unit="m, rad",
        check=_floats_error(multiple=6, nonneg=False),
        dynamic_typing=True,
        type_name="double_array",
        read_only=True,
    ),
    ParameterSpec(
        "sensor_mount_variances",
        [],
        "Variances of each mount, 6 per sensor (x, y, z, roll, pitch, yaw; parent-frame "
        "convention); [] means exact mounts (fixed at start)",
        unit="m^2, rad^2",
        check=_floats_error(multiple=6),
        dynamic_typing=True,
        type_name="double_array",
        read_only=True,
    ),
    ParameterSpec(
        "max_odometry_rate",
        500.0,
        "Flood limit on odometry (token bucket on the stamps); faster input is refused",
        unit="Hz",
        value_range=(0.1, 1e6),
    ),
    ParameterSpec(
        "max_observation_rate",
        100.0,
        "Flood limit per observed beacon (token bucket on the stamps)",
        unit="Hz",
        value_range=(0.1, 1e6),
    ),
    ParameterSpec(
        "max_relation_rate",
        100.0,
        "Flood limit per relations_in pair (token bucket on the stamps)",
        unit="Hz",
        value_range=(0.1, 1e6),
    ),
    ParameterSpec(
        "rate_burst",
        0.5,
        "Burst allowed above the flood limits, in seconds' worth of messages (at least 2)",
        unit="s",
        value_range=(0.001, 60.0),
    ),
    ParameterSpec(
        "time_jump_threshold",
        1.0,
        "A stamp this much older than the newest is a time jump (bag loop): the store is "
        "reset with a warning; smaller steps back are refused as out of order",
        unit="s",
        value_range=(0.001, 1e6),
    ),
    ParameterSpec(
        "max_observation_delay",
        0.5,
        "Observations older than the newest odometry by more than this are refused (stale)",
        unit="s",
        value_range=(0.0001, 1e6),
    ),
    ParameterSpec(
        "diagnostics_period",
        1.0,
        "Period of the /diagnostics message",
        unit="s",
        value_range=(0.05, 3600.0),
    ),
    ParameterSpec(
        "log_throttle_period",
        5.0,
        "At most one log line per refusal reason in this period",
        unit="s",
        value_range=(0.0, 3600.0),
    ),
)

_SPECS = {spec.name: spec for spec in PARAMETERS}

#: Parameters applied to the Estimator's config on a run-time change (name -> config field).
_LIVE_CONFIG = {
    "output_frame": "output_frame",
    "gate_probability": "gate_probability",
    "recovery": "recovery",
    "recovery_probability": "recovery_probability",
    "recovery_span": "recovery_span",
    "recovery_min_beacons": "recovery_min_beacons",
    "odometry_covariance": "odometry_covariance",
    "motion_noise": "motion_noise",
    "motion_noise_floor": "motion_noise_floor",
    "max_odometry_rate": "max_odometry_rate",
    "max_observation_rate": "max_observation_rate",
    "max_relation_rate": "max_relation_rate",
    "rate_burst": "burst",
    "time_jump_threshold": "time_jump",
    "max_observation_delay": "max_observation_delay",
}


def parameters_markdown(specs: Sequence[ParameterSpec] = PARAMETERS) -> str:
    """The parameter table as Markdown (name, type, default, unit, range, description), for the
    README; a test can compare the README's table with this text."""
    rows = [
        "| parameter | type | default | unit | range | description |",
        "|---|---|---|---|---|---|",
    ]
    for spec in specs:
        rng = f"[{spec.value_range[0]}, {spec.value_range[1]}]" if spec.value_range else ""
        default = f"`{json.dumps(spec.default)}`"
        rows.append(
            f"| `{spec.name}` | {spec.ros_type} | {default} | {spec.unit} | {rng} "
            f"| {spec.description} |"
        )
    return "\n".join(rows) + "\n"


def _check_value(spec: ParameterSpec, value: Any) -> str | None:
    """Errors rclpy does not catch itself (for dynamic typing and the custom checks)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "must be finite"
    if spec.check is not None:
        return spec.check(value)
    return None


def _normalized(name: str, value: Any) -> Any:
    spec = _SPECS[name]
    if spec.type_name == "string_array":
        return _string_list(value)
    if spec.type_name == "double_array":
        return _float_list(value)
    return value


#: Depth of the input subscriptions. SensorDataQoS's best effort and volatility, but deeper
#: than its 5: a store update that takes several ms (a keyframe re-solve on odometry) must not
#: drop the observations that arrive meanwhile (50 = 100 ms at 500 observations/s).
INPUT_DEPTH = 50


def input_qos() -> QoSProfile:
    """QoS of every input subscription: best effort (reliable and best-effort publishers both
    connect), volatile, keep last INPUT_DEPTH."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=INPUT_DEPTH,
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


def _reliable(depth: int) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


# --------------------------------------------------------------------------------------------
# the node


class EstimatorNode(Node):
    """Translates topics into :class:`Estimator` calls and its answers into topics."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, spec.descriptor())
        # Initial values (defaults or params-file overrides) go through the same checks.
        errors = [
            f"{spec.name}: {err}"
            for spec in PARAMETERS
            if (err := _check_value(spec, self.get_parameter(spec.name).value)) is not None
        ]
        if errors:
            raise ValueError("invalid estimator parameters: " + "; ".join(errors))
        self.dim = int(self.param("dimension"))
        self.base_frame = self.param("base_frame")
        self.odom_frame = self.param("odom_frame")
        self._default_cov = default_covariance(
            self.param("default_observation_covariance"), self.dim
        )
        self._relations = parse_relation_pairs(self.param("relations"))
        self._throttle = float(self.param("log_throttle_period"))
        self.estimator = Estimator(self._config())

        self.map_file = self.param("map_file")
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

        # bookkeeping for diagnostics and logs
        self._arrivals: Counter[str] = Counter()
        self._arrivals_prev: Counter[str] = Counter()
        self._diag_time = time.monotonic()
        self._last_accept_wall: float | None = None
        self._rejected_prev = 0
        self._last_log: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()
        self._last_pub_stamp = 0.0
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
        on_obs, on_rel = self._on_observation, self._on_relation
        self.create_subscription(
            Odometry,
            "observations",
            guard("observation", lambda data: on_obs(read_odometry(data))),
            sensor,
            raw=True,
        )
        self.create_subscription(
            Odometry,
            "relations_in",
            guard("relation", lambda data: on_rel(read_odometry(data))),
            sensor,
            raw=True,
        )
        self._pub_beacons = self.create_publisher(Odometry, "beacons", _reliable(100))
        self._pub_relations = self.create_publisher(Odometry, "relations", _reliable(20))
        self._pub_markers = self.create_publisher(MarkerArray, "beacon_markers", _reliable(2))
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", _reliable(10))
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
        return _normalized(name, self.get_parameter(name).value)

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
                return _normalized(name, overrides[name])
            return self.param(name)

        return EstimatorConfig(
            dim=self.dim,
            base_frame=self.base_frame,
            odom_frame=self.odom_frame,
            output_frame=get("output_frame"),
            sensor_mounts=self._sensor_mounts(),
            odometry_covariance=get("odometry_covariance"),
            motion_noise=tuple(get("motion_noise")),
            motion_noise_floor=float(get("motion_noise_floor")),
            gate_probability=float(get("gate_probability")),
            max_odometry_rate=float(get("max_odometry_rate")),
            max_observation_rate=float(get("max_observation_rate")),
            max_relation_rate=float(get("max_relation_rate")),
            burst=float(get("rate_burst")),
            time_jump=float(get("time_jump_threshold")),
            max_observation_delay=float(get("max_observation_delay")),
            window=int(self.param("store_window")),
            window_resolve_iterations=int(self.param("store_resolve_iterations")) or None,
            recovery=bool(get("recovery")),
            recovery_probability=float(get("recovery_probability")),
            recovery_span=float(get("recovery_span")),
            recovery_min_beacons=int(get("recovery_min_beacons")),
        )

    def _on_set_parameters(self, params: Sequence[Parameter]) -> SetParametersResult:
        """Validate every changed parameter, then apply them all (or none)."""
        changes: dict[str, Any] = {}
        for p in params:
            spec = _SPECS.get(p.name)
            if spec is None:
                continue
            err = _check_value(spec, p.value)
            if err is not None:
                return SetParametersResult(successful=False, reason=f"{p.name}: {err}")
            changes[p.name] = p.value
        live = {_LIVE_CONFIG[n]: _normalized(n, v) for n, v in changes.items() if n in _LIVE_CONFIG}
        if live:
            try:
                new = self._config(changes)
                new.validate()
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            self.estimator.set_config(**{k: getattr(new, k) for k in live})
        if "relations" in changes:
            self._relations = parse_relation_pairs(changes["relations"])
        if "default_observation_covariance" in changes:
            self._default_cov = default_covariance(
                changes["default_observation_covariance"], self.dim
            )
        if "log_throttle_period" in changes:
            self._throttle = float(changes["log_throttle_period"])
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
        self._last_accept_wall = time.monotonic()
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
            pose, kind = conv.pose_with_covariance_to_transform(pwc, self.dim)
        except conv.InvalidMessage as exc:
            if exc.reason != "unknown_covariance":
                return self._refuse(what, exc.reason, exc.detail)
            try:
                pose, kind = conv.parse_pose(pwc.pose, self.dim), "unknown"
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
            rel = conv.odometry_to_relation(msg, self.dim, self._default_cov)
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
            rel = conv.odometry_to_relation(msg, self.dim, self._default_cov)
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

    # -- outputs ---------------------------------------------------------------------------

    def _out_stamp(self) -> float:
        """The newest accepted stamp, never older than the last one published."""
        s = self.estimator.stamp
        if s is not None and s > self._last_pub_stamp:
            self._last_pub_stamp = s
        return self._last_pub_stamp

    def _publish_beacon(self, beacon: str | None) -> None:
        if beacon is None:
            return
        try:
            ut = self.estimator.estimate(beacon)
        except ValueError:
            return  # not related to output_frame (yet)
        # serialized here (the message conv.fill_odometry would fill, see odometry_bytes)
        frame = self.estimator.config.publish_frame
        self._pub_beacons.publish(odometry_bytes(frame, beacon, self._out_stamp(), ut))

    def _plan_round(self) -> None:
        """Plan the next round of periodic publishing (one 1 / publish_rate period): every
        beacon is queued and the period split into ticks enough for TICK_BUDGET_S of beacon
        messages each at the measured cost, plus one (capped at MAX_TICK_RATE); the timer's
        period becomes period / ticks."""
        self._queue = deque(self.estimator.beacons)
        if len(self._periodic) > len(self._queue):  # beacons dropped (reset): forget them
            names = set(self._queue)
            self._periodic = {b: v for b, v in self._periodic.items() if b in names}
        per_tick = max(1, int(TICK_BUDGET_S / self._beacon_cost_s))
        max_ticks = max(1, int(MAX_TICK_RATE / self._publish_rate))
        ticks = min(math.ceil(len(self._queue) / per_tick) + 1, max_ticks)
        self._ticks_left = ticks
        self._round_estimates = []
        self._round_markers = self._pub_markers.get_subscription_count() > 0
        period_ns = round(1e9 / (self._publish_rate * ticks))
        if ticks != self._ticks_per_round or self._publish_timer.timer_period_ns != period_ns:
            self._ticks_per_round = ticks
            self._publish_timer.timer_period_ns = period_ns

    def _publish_tick(self) -> None:
        """One tick of the periodic publishing: beacons from the round's queue for about
        TICK_BUDGET_S (at least one); once the round's ticks are used up and the queue is
        empty, the relations and the markers, which completes the round. Every beacon is
        published once per round and a round lasts 1 / publish_rate, so each beacon goes out
        at publish_rate; when the messages got dearer than planned, the round finishes in a
        few extra ticks (the next one is planned with the new cost) rather than in one long
        callback."""
        if self._ticks_left <= 0 and not self._queue:
            self._plan_round()
        self._ticks_left -= 1
        stamp = self._out_stamp()
        frame = self.estimator.config.publish_frame
        key = (self.estimator.version, stamp, frame)
        queue = self._queue
        t0 = time.perf_counter()
        n = 0
        while queue and (n == 0 or time.perf_counter() - t0 < TICK_BUDGET_S):
            beacon = queue.popleft()
            n += 1
            cached = self._periodic.get(beacon)
            if cached is None or cached[0] != key:
                try:
                    ut = self.estimator.estimate(beacon)
                except ValueError:
                    continue  # not related to output_frame (yet)
                cached = (key, odometry_bytes(frame, beacon, stamp, ut), ut)
                self._periodic[beacon] = cached  # unchanged since: republish this one
            self._pub_beacons.publish(cached[1])
            if self._round_markers:
                self._round_estimates.append((beacon, cached[2]))
        if n:
            cost = (time.perf_counter() - t0) / n
            self._beacon_cost_s += 0.2 * (cost - self._beacon_cost_s)
        if self._ticks_left > 0 or queue:
            return
        self._ticks_left = 0  # the round is complete: the next tick plans a new one
        for a, b in self._relations:
            try:
                ut = self.estimator.relation(a, b)
            except ValueError as exc:
                self._log_refusal("relation query", "relation_unavailable", f"{a}:{b}: {exc}")
                continue
            msg = Odometry()
            conv.fill_odometry(msg, a, b, stamp, ut)
            self._pub_relations.publish(msg)
        if self._round_markers:
            self._pub_markers.publish(
                conv.beacon_markers(frame, stamp, self._round_estimates, MarkerArray, Marker)
            )

    def diagnostics_values(self) -> dict[str, str]:
        """The key/values of the /diagnostics status (also used by tests)."""
        now = time.monotonic()
        dt = max(now - self._diag_time, 1e-9)
        est = self.estimator
        values: dict[str, str] = {}
        for topic in ("odometry", "observations", "relations_in"):
            rate = (self._arrivals[topic] - self._arrivals_prev[topic]) / dt
            values[f"{topic}_rate_hz"] = f"{rate:.3f}"
            values[f"{topic}_received"] = str(self._arrivals[topic])
        for kind in ("odometry", "observation", "relation"):
            values[f"accepted.{kind}"] = str(est.accepted[kind])
        for reason, n in sorted(est.rejected.items()):
            values[f"rejected.{reason}"] = str(n)
        values["rejected_total"] = str(sum(est.rejected.values()))
        for name, n in sorted(est.warnings.items()):
            values[f"warnings.{name}"] = str(n)
        values["beacons_tracked"] = str(len(est.beacons))
        values["beacons"] = ",".join(est.beacons)
        age = -1.0 if self._last_accept_wall is None else now - self._last_accept_wall
        values["last_update_age_s"] = f"{age:.3f}"
        values["last_update_stamp"] = "" if est.stamp is None else f"{est.stamp:.9f}"
        return values

    def _publish_diagnostics(self) -> None:
        values = self.diagnostics_values()
        self._arrivals_prev = Counter(self._arrivals)
        self._diag_time = time.monotonic()
        total = int(values["rejected_total"])
        new = total - self._rejected_prev
        self._rejected_prev = total
        status = DiagnosticStatus()
        status.name = f"{self.get_name()}: estimator"
        status.hardware_id = self.get_fully_qualified_name()
        if new > 0:
            status.level = DiagnosticStatus.WARN
            status.message = f"{new} input(s) refused since the last report"
        else:
            status.level = DiagnosticStatus.OK
            status.message = f"{values['beacons_tracked']} beacon(s) tracked"
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [status]
        self._pub_diag.publish(arr)

    # -- services --------------------------------------------------------------------------

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        n = len(self.estimator.beacons)
        self.estimator.reset()
        self.get_logger().warning(f"store reset by ~/reset ({n} beacon(s) dropped)")
        response.success = True
        response.message = f"reset: {n} beacon(s) dropped"
        return response

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if not self.map_file:
            response.success = False
            response.message = "map_file is not set"
            return response
        try:
            self.estimator.save(self.map_file)
        except (OSError, ValueError) as exc:
            response.success = False
            response.message = f"save failed: {exc}"
            return response
        response.success = True
        response.message = f"saved {len(self.estimator.beacons)} beacon(s) to {self.map_file}"
        return response

    def save_on_shutdown(self) -> None:
        """Save the store to map_file (if set); called after the executor has stopped."""
        if not self.map_file:
            return
        try:
            self.estimator.save(self.map_file)
            print(
                f"estimator: saved {len(self.estimator.beacons)} beacon(s) to {self.map_file}",
                file=sys.stderr,
            )
        except (OSError, ValueError) as exc:
            print(f"estimator: could not save {self.map_file}: {exc}", file=sys.stderr)


_STOP_REQUESTED = threading.Event()


def _install_signal_handlers() -> None:
    """SIGINT and SIGTERM both end in a clean shutdown with exit code 0.

    Installed before ``rclpy.init``: rclpy's own C handler (SignalHandlerOptions.ALL) shuts
    the context down, which wakes the executor, and then chains to this Python handler, which
    only makes sure of the shutdown. It neither raises KeyboardInterrupt in the middle of the
    cleanup nor lets SIGTERM kill the process.
    """

    def _handler(signum: int, frame: Any) -> None:
        _STOP_REQUESTED.set()  # also covers a signal that lands before rclpy.init
        rclpy.try_shutdown()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


#: Environment switch for the executor: ``events`` (default, rclpy's C++ EventsExecutor) or
#: ``single_threaded`` (rclpy's SingleThreadedExecutor, e.g. on an rclpy without
#: ``rclpy.experimental``, or to rule the executor out when debugging).
EXECUTOR_ENV = "ORASIS_EXECUTOR"
EXECUTORS = ("events", "single_threaded")

#: Longest time one EventsExecutor.spin_once call waits for work. Its spin() cannot be used:
#: in rclpy 7.1.6 and 9.1.2 (as tried here) it ran no timers and did not return when a signal
#: shut the context down (the process then hung, later spinning at full CPU); short slices
#: return to Python, where the loop sees the shutdown.
SPIN_SLICE_S = 0.1


def make_executor(choice: str | None = None):
    """The executor named by ``choice`` (default: ``$ORASIS_EXECUTOR``, else ``events``).

    ``events`` falls back to the SingleThreadedExecutor (with a message on stderr) when this
    rclpy has no EventsExecutor. Raises ValueError for an unknown name.
    """
    if choice is None:
        choice = os.environ.get(EXECUTOR_ENV, "") or "events"
    if choice not in EXECUTORS:
        raise ValueError(f"{EXECUTOR_ENV}={choice!r}: must be one of {', '.join(EXECUTORS)}")
    if choice == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            print(
                "estimator: rclpy has no EventsExecutor, using SingleThreadedExecutor",
                file=sys.stderr,
            )
        else:
            return EventsExecutor()
    return SingleThreadedExecutor()


def spin(executor) -> None:
    """Run callbacks until a signal (or anything else) shuts the context down (the
    EventsExecutor in SPIN_SLICE_S slices, see there)."""
    if isinstance(executor, SingleThreadedExecutor):
        executor.spin()
        return
    while rclpy.ok() and not _STOP_REQUESTED.is_set():
        executor.spin_once(timeout_sec=SPIN_SLICE_S)


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``estimator`` executable. Returns 0 on SIGINT/SIGTERM."""
    _install_signal_handlers()
    rclpy.init(args=list(args) if args is not None else sys.argv)
    node: EstimatorNode | None = None
    executor = None
    code = 0
    try:
        if not _STOP_REQUESTED.is_set():
            # The executor first: a signal that lands while the (slower) node is being built
            # then only interrupts the node's construction, handled below as a clean stop.
            executor = make_executor()
            node = EstimatorNode()
            executor.add_node(node)
            node.get_logger().info(f"spinning on {type(executor).__name__}")
            spin(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if not rclpy.ok():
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
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.save_on_shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
