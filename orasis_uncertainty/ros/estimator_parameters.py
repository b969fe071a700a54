"""The ``estimator`` node's parameters: one :class:`ParameterSpec` per parameter (name,
default, description, unit, range, check) in :data:`PARAMETERS`, from which the node declares
them, ``config/estimator.yaml`` is written and docs/node.md's table is generated
(:func:`parameters_markdown`); the checks the ROS ranges cannot express; the normalization
of array values (rclpy hands over ``array.array`` for double arrays at run time).
"""

from __future__ import annotations

import array
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
)

from orasis_uncertainty.estimation.estimator import (
    RECOVERY_MAX_READINGS,
    frame_name_error,
)
from orasis_uncertainty.models.reading_model import COEFFICIENTS_PER_FRAME, READING_MODELS
from orasis_uncertainty.ros import conversions as conv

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
    """Return an error for an unusable tf frame id (estimator.frame_name_error: ROS-style
    names, no leading '/', at most MAX_FRAME_NAME characters)."""
    if not isinstance(value, str):
        return "must be a string"
    if value == "":
        return None if allow_empty else "must not be empty"
    if value.startswith("/"):
        return "must not start with '/' (tf2 frame ids are relative)"
    return frame_name_error(value)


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
    arrays = list | tuple | np.ndarray | array.array  # array.array: rclpy's run-time value
    if isinstance(value, arrays) and len(value) == 0:
        return ()
    if isinstance(value, arrays) and all(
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


def _string_choices_error(options: tuple[str, ...]) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        items = _string_list(value)
        if items is None:
            return "must be a string array"
        bad = [v for v in items if v not in options]
        return f"{bad[0]!r} is not one of {', '.join(options)}" if bad else None

    return check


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
    """One declared parameter: the row the docs/node.md table is generated from.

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
        "dim",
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
        "window",
        50,
        "Sliding-window smoothing of the store: base poses that observed something are kept as "
        "keyframes, re-solved by Gauss-Newton and marginalized after this many (against the "
        "filter's linearization overconfidence); 0 = plain iterated EKF; longer windows end "
        "nearer the optimum after long stretches without beacons and cost more per keyframe "
        "(docs/node.md, 'Sliding window'; fixed at start)",
        unit="keyframes",
        value_range=(0, 1000),
        read_only=True,
    ),
    ParameterSpec(
        "window_resolve_iterations",
        1,
        "Gauss-Newton iterations of the window's re-solve at each keyframe: 0 = to "
        "convergence; 1 = one step per keyframe, which makes windows of a few hundred "
        "keyframes affordable (the window's closing solve converges either way; fixed at start)",
        unit="iterations",
        value_range=(0, 100),
        read_only=True,
    ),
    ParameterSpec(
        "window_resolve",
        "inline",
        "Where the window's re-solves run: 'inline' (in the odometry callback that makes the "
        "keyframe: observations queued behind it wait for the solve), 'background' (on a "
        "worker thread, the observations since replayed onto its result, which is taken over "
        "at the next odometry message; answers bitwise the same whatever the timing, so "
        "lock-step runs stay reproducible; the node then shortens Python's thread switch "
        "interval to 0.5 ms) or 'deferred' (the same schedule without a thread) (docs/node.md, "
        "'Sliding window'; fixed at start)",
        check=_choice("inline", "deferred", "background"),
        read_only=True,
    ),
    ParameterSpec(
        "window_resolve_every",
        5,
        "Keyframes between two re-solves of the open window (1: at every keyframe; 5 cuts "
        "the node's CPU per observation by about a third at 500 observations/s with odometry at "
        "50 Hz and 100 beacons, docs/node.md, 'Sliding window'); with window_resolve "
        "'background' a "
        "re-solve is taken over when the next one starts, so it has this many odometry "
        "periods to run (the window's close is not spaced out; fixed at start)",
        unit="keyframes",
        value_range=(1, 1000),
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
        "reading_model_frames",
        [],
        "Observing frames (base_frame or sensor frames) whose readings follow a noise law "
        "(reading_models); readings of other frames keep their covariance as given (fixed at "
        "start)",
        check=_sensor_frames_error,
        dynamic_typing=True,
        type_name="string_array",
        read_only=True,
    ),
    ParameterSpec(
        "reading_models",
        [],
        "Noise law of each reading_model_frames entry: 'range_bearing' (sigma_r = a + b r, "
        "sigma_bearing, sigma_elevation, evaluated at the predicted reading: for sensors that "
        "report covariances computed at the measurement) or 'as_given' (fixed at start)",
        check=_string_choices_error(READING_MODELS),
        dynamic_typing=True,
        type_name="string_array",
        read_only=True,
    ),
    ParameterSpec(
        "reading_model_coefficients",
        [],
        "4 values per reading_model_frames entry: range sigma at zero range a [m], its growth "
        "b [m per m], bearing sigma [rad], elevation sigma [rad, 3D] (fixed at start)",
        unit="m, m/m, rad, rad",
        check=_floats_error(multiple=COEFFICIENTS_PER_FRAME),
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
        "Time policy: a stamp farther than this from the newest accepted one (either way) is "
        "refused as bad_stamp, and is evidence of a time jump when it is ahead or older than "
        "the last input of its own stream; the jump is believed once "
        "time_jump_evidence such inputs agree (same direction, within this of each other, "
        "nothing accepted on the old timeline in between; from two input kinds when more "
        "than one is in use): back (a bag loop) resets the store with a warning, ahead (a "
        "silence) goes on; /clock going back under use_sim_time resets at once; a jump ahead "
        "to within this of the clock needs no evidence; smaller steps back are out of order, "
        "so one message, or queues lagging under overload, cannot reset the store",
        unit="s",
        value_range=(0.001, 1e6),
    ),
    ParameterSpec(
        "time_jump_evidence",
        3,
        "Inputs that must agree on a time jump before it is believed (see time_jump_threshold)",
        unit="inputs",
        value_range=(1, 1000),
    ),
    ParameterSpec(
        "max_stamp_lead",
        1.0,
        "Inputs stamped more than this ahead of the node's clock (wall time, or /clock under "
        "use_sim_time once it runs) and negative stamps are refused as bad_stamp",
        unit="s",
        value_range=(0.001, 1e6),
    ),
    ParameterSpec(
        "max_tilt",
        conv.DEFAULT_MAX_TILT,
        "2D only: an orientation tilted (roll / pitch) more than this is refused as "
        "not_planar; 3.2 or more keeps the yaw of any orientation",
        unit="rad",
        value_range=(0.0, 3.2),
    ),
    ParameterSpec(
        "max_beacons",
        1000,
        "Most beacons tracked; observations of new beacons beyond it are refused "
        "(too_many_beacons; the store's memory grows with the square of the beacons)",
        unit="beacons",
        value_range=(1, 100000),
    ),
    ParameterSpec(
        "max_frames",
        2000,
        "Most frames in the store (robot frames, beacons, related frames); inputs adding more "
        "are refused (too_many_frames)",
        unit="frames",
        value_range=(3, 200000),
    ),
    ParameterSpec(
        "max_relation_pairs",
        1000,
        "Most entries of `relations`, and most distinct relations_in pairs tracked (beyond: "
        "too_many_relation_pairs)",
        unit="pairs",
        value_range=(1, 100000),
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

SPECS = {spec.name: spec for spec in PARAMETERS}

#: Parameters applied to the Estimator's config on a run-time change (name -> config field).
LIVE_CONFIG = {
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
    "rate_burst": "rate_burst",
    "time_jump_threshold": "time_jump_threshold",
    "time_jump_evidence": "time_jump_evidence",
    "max_stamp_lead": "max_stamp_lead",
    "max_beacons": "max_beacons",
    "max_frames": "max_frames",
    "max_relation_pairs": "max_relation_pairs",
    "max_observation_delay": "max_observation_delay",
}


#: Deprecated parameter names (kept for one release, with a warning) -> the current name.
DEPRECATED_ALIASES = {
    "store_resolve_iterations": "window_resolve_iterations",
    "store_window": "window",
    "dimension": "dim",
}


def parameters_markdown(specs: Sequence[ParameterSpec] = PARAMETERS) -> str:
    """The parameter table as Markdown (name, type, default, unit, range, description), for the
    reference in docs/node.md; a test compares that table with this text."""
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


def check_value(spec: ParameterSpec, value: Any) -> str | None:
    """Errors rclpy does not catch itself (for dynamic typing and the custom checks)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "must be finite"
    if spec.check is not None:
        return spec.check(value)
    return None


def normalized(name: str, value: Any) -> Any:
    spec = SPECS[name]
    if spec.type_name == "string_array":
        return _string_list(value)
    if spec.type_name == "double_array":
        return _float_list(value)
    return value
