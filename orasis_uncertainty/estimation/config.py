"""The estimator's settings and answers: :class:`EstimatorConfig`, :class:`Outcome`, the refusal
reasons, and the motion-noise model of odometry increments (no ROS).

The rules these settings drive are in the docstring of :mod:`.estimator`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.store_core import WINDOW_RESOLVE_MODES
from orasis_uncertainty.models.reading_model import RangeBearingModel
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "ODOMETRY_COVARIANCE_MODES",
    "REJECT_REASONS",
    "EstimatorConfig",
    "Outcome",
    "motion_noise_covariance",
    "pose_dim",
]

#: Reasons the estimator itself refuses an input for (conversions add message-level ones).
REJECT_REASONS = (
    "unknown_frame",
    "frame_conflict",
    "self_relation",
    "wrong_dimension",
    "out_of_order",
    "stale",
    "rate_limited",
    "gated",
    "store_error",
    "bad_stamp",
    "bad_frame_name",
    "too_many_beacons",
    "too_many_frames",
    "too_many_relation_pairs",
)

ODOMETRY_COVARIANCE_MODES = ("difference", "motion_model")


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of an :class:`Estimator` (the node maps its ROS parameters onto these).

    ``motion_noise`` = (a1, a2, a3, a4): per odometry increment of translation d [m] and
    rotation angle a [rad], variance of each translation axis ``a1 d + a2 a`` [m^2] and of
    each rotation axis ``a3 d + a4 a`` [rad^2], plus ``motion_noise_floor`` on every axis
    (right perturbation of the increment). Used when ``odometry_covariance ==
    "motion_model"``, and as the fallback when an odometry message has no usable covariance.
    ``sensor_mounts`` maps a sensor frame to D_base,sensor (an UncertainTransform).
    ``reading_models`` maps an observing frame (``base_frame`` or a sensor frame) to the noise
    law of its readings (:class:`~orasis_uncertainty.models.reading_model.RangeBearingModel`):
    the translation covariance of each reading is then that law evaluated at the *predicted*
    reading (see :meth:`Estimator.observe`); a frame without an entry takes readings' covariances
    as given (``models.reading_model`` says when each applies).
    ``gate_probability`` >= 1 disables gating. ``window``: the store's sliding-window
    smoothing (``TransformStore(window=...)``): base poses that observed something are kept
    as keyframes and every ``window`` keyframes the window is re-solved by Gauss-Newton and
    marginalized (against the EKF's linearization overconfidence); 0 = plain iterated EKF.
    ``window_resolve_iterations``: the store's setting of that name (None: every keyframe
    re-solves the window to convergence; 1: one Gauss-Newton step per keyframe, which makes
    windows of a few hundred keyframes affordable; the closing solve of a window converges
    either way). Defaults 50 and 1, the node's (docs/node.md says how they were chosen):
    with 50 beacons and odometry at 20 Hz the node is no slower than with window 10
    re-solved to convergence, and on MRCLAM dataset 6 the estimates end closer to the batch
    optimum; the MRCLAM replay uses 200 and 1. ``window_resolve``: where the window's
    re-solves run (``TransformStore.window_resolve``): ``"inline"`` (default: in the
    odometry call that makes the keyframe), ``"deferred"`` (on a copy, handed over with the
    observations since replayed onto it at the next odometry) or ``"background"`` (the same
    on a worker thread, so that observations are not held up by the re-solve; bitwise the
    same answers as ``"deferred"``, whatever the timing). ``window_resolve_every``: the
    store's ``resolve_every``, keyframes between two re-solves of the open window (default
    5, the node's: at 500 observations/s with odometry at 50 Hz and 100 beacons it cuts a
    third of the CPU per observation against 1, every keyframe, and on MRCLAM dataset 6
    with window 50 the landmarks end as close to the batch optimum, docs/node.md; the
    MRCLAM replay keeps 1);
    in the deferred modes a re-solve is handed over when the next one is launched, so it
    has that many odometry periods to run.

    Time policy and limits (:mod:`.estimator` docstring): ``time_jump_threshold`` [s],
    ``time_jump_evidence``
    (inputs that must agree before a jump is believed), ``max_stamp_lead`` [s] (how far
    ahead of the clock a stamp may be), ``max_beacons``, ``max_frames``,
    ``max_relation_pairs``.

    Recovery from unmodelled motion (see the :mod:`.estimator` docstring): ``recovery`` switches it;
    ``recovery_probability`` is the probability of the chi-square joint compatibility test
    (default the gate's 0.997: a set of readings that does agree on one base offset is
    refused as often as a single consistent reading is gated); ``recovery_span`` [s] how long
    a gated observation stays a candidate (the test includes the odometry noise over that
    time, so the span changes how much evidence is pooled, not the test's false-acceptance
    probability); ``recovery_min_beacons`` the distinct beacons the evidence must cover
    (default 3: with position-only beacons in 2D, the fewest for which the agreement does
    not hinge on any one beacon, since any two of them still over-determine the 3-dof
    correction).
    """

    dim: int = 2
    base_frame: str = "base_link"
    odom_frame: str = "odom"
    output_frame: str = ""
    sensor_mounts: dict[str, UncertainTransform] = field(default_factory=dict)
    reading_models: dict[str, RangeBearingModel] = field(default_factory=dict)
    odometry_covariance: str = "difference"
    motion_noise: tuple[float, float, float, float] = (0.01, 0.001, 0.001, 0.01)
    motion_noise_floor: float = 1e-9
    gate_probability: float = 0.997
    max_odometry_rate: float = 500.0
    max_observation_rate: float = 100.0
    max_relation_rate: float = 100.0
    rate_burst: float = 0.5
    time_jump_threshold: float = 1.0
    time_jump_evidence: int = 3
    max_stamp_lead: float = 1.0
    max_observation_delay: float = 0.5
    max_beacons: int = 1000
    max_frames: int = 2000
    max_relation_pairs: int = 1000
    method: str | None = None
    window: int = 50
    window_resolve_iterations: int | None = 1
    window_resolve: str = "inline"
    window_resolve_every: int = 5
    recovery: bool = True
    recovery_probability: float = 0.997
    recovery_span: float = 5.0
    recovery_min_beacons: int = 3

    def validate(self) -> None:
        """Raise ValueError naming the first unusable setting."""
        if self.dim not in (2, 3):
            raise ValueError(f"dim: must be 2 or 3, got {self.dim}")
        for name in ("base_frame", "odom_frame"):
            if not getattr(self, name):
                raise ValueError(f"{name}: must not be empty")
        if self.base_frame == self.odom_frame:
            raise ValueError("base_frame and odom_frame must differ")
        if self.odometry_covariance not in ODOMETRY_COVARIANCE_MODES:
            raise ValueError(
                f"odometry_covariance: must be one of {ODOMETRY_COVARIANCE_MODES}, "
                f"got {self.odometry_covariance!r}"
            )
        if len(self.motion_noise) != 4 or any(
            not math.isfinite(v) or v < 0 for v in self.motion_noise
        ):
            raise ValueError(f"motion_noise: need 4 finite values >= 0, got {self.motion_noise}")
        for name in (
            "motion_noise_floor",
            "max_odometry_rate",
            "max_observation_rate",
            "max_relation_rate",
            "rate_burst",
            "time_jump_threshold",
            "max_stamp_lead",
            "max_observation_delay",
        ):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: must be finite and > 0, got {v}")
        for name in ("time_jump_evidence", "max_beacons", "max_frames", "max_relation_pairs"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: must be an int >= 1, got {v!r}")
        if not isinstance(self.window, int) or isinstance(self.window, bool) or self.window < 0:
            raise ValueError(f"window: must be an int >= 0, got {self.window!r}")
        k = self.window_resolve_iterations
        if k is not None and (not isinstance(k, int) or isinstance(k, bool) or k < 1):
            raise ValueError(f"window_resolve_iterations: must be an int >= 1 or None, got {k!r}")
        e = self.window_resolve_every
        if not isinstance(e, int) or isinstance(e, bool) or e < 1:
            raise ValueError(f"window_resolve_every: must be an int >= 1, got {e!r}")
        if self.window_resolve not in WINDOW_RESOLVE_MODES:
            raise ValueError(
                f"window_resolve: must be one of {', '.join(WINDOW_RESOLVE_MODES)}, "
                f"got {self.window_resolve!r}"
            )
        if not self.gate_probability > 0.0:
            raise ValueError(f"gate_probability: must be > 0, got {self.gate_probability}")
        if not isinstance(self.recovery, bool):
            raise ValueError(f"recovery: must be a bool, got {self.recovery!r}")
        p = self.recovery_probability
        if isinstance(p, bool) or not isinstance(p, float | int) or not 0.0 < p < 1.0:
            raise ValueError(f"recovery_probability: must lie in (0, 1), got {p!r}")
        span = self.recovery_span
        if isinstance(span, bool) or not isinstance(span, float | int):
            raise ValueError(f"recovery_span: must be a number, got {span!r}")
        if not math.isfinite(span) or span <= 0:
            raise ValueError(f"recovery_span: must be finite and > 0, got {span!r}")
        n = self.recovery_min_beacons
        if not isinstance(n, int) or isinstance(n, bool) or n < 2:
            raise ValueError(f"recovery_min_beacons: must be an int >= 2, got {n!r}")
        for frame, mount in self.sensor_mounts.items():
            if not frame or frame in (self.base_frame, self.odom_frame):
                raise ValueError(f"sensor_mounts: bad sensor frame name {frame!r}")
            if pose_dim(mount.mean) != self.dim:
                raise ValueError(f"sensor_mounts[{frame!r}]: mount is not {self.dim}D")
        for frame, model in self.reading_models.items():
            if frame != self.base_frame and frame not in self.sensor_mounts:
                raise ValueError(
                    f"reading_models: frame {frame!r} is neither base_frame nor a sensor frame"
                )
            if not isinstance(model, RangeBearingModel):
                raise ValueError(
                    f"reading_models[{frame!r}]: expected a RangeBearingModel, "
                    f"got {type(model).__name__}"
                )

    @property
    def publish_frame(self) -> str:
        """The frame beacon estimates are expressed in (output_frame, else base_frame)."""
        return self.output_frame or self.base_frame


@dataclass(frozen=True, slots=True)
class Outcome:
    """What happened to one input.

    ``accepted``: it changed the store. ``reason``: the machine key when refused (also set to a
    warning key, e.g. ``"time_jump"``, on an accepted input). ``beacon``: the beacon an
    accepted observation touched. ``distance``: squared Mahalanobis distance when gated or
    checked against the store. ``reset``: the store was reset (time jump) before this input.
    """

    accepted: bool
    reason: str | None = None
    detail: str = ""
    beacon: str | None = None
    distance: float | None = None
    reset: bool = False


def pose_dim(pose: SE2 | SE3) -> int:
    """2 for an SE2 pose, 3 for an SE3 one."""
    return 2 if isinstance(pose, SE2) else 3


def motion_noise_covariance(
    increment: SE2 | SE3, noise: tuple[float, float, float, float], floor: float
) -> np.ndarray:
    """Diagonal right-perturbation covariance of an odometry increment (see EstimatorConfig)."""
    a1, a2, a3, a4 = noise
    if isinstance(increment, SE2):
        d = math.hypot(increment.x, increment.y)
        a = abs(increment.theta)
        vt = a1 * d + a2 * a + floor
        vr = a3 * d + a4 * a + floor
        return np.diag([vt, vt, vr])
    xi = increment.log()
    d = float(np.linalg.norm(increment.translation))
    a = float(np.linalg.norm(xi[3:]))
    vt = a1 * d + a2 * a + floor
    vr = a3 * d + a4 * a + floor
    return np.diag([vt, vt, vt, vr, vr, vr])
