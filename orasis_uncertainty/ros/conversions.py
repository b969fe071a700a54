"""ROS message <-> core conversions: the only module that knows message layouts.

Conventions (see shared docs/conventions.md):

- ``PoseWithCovariance.covariance`` is a row-major 6x6 float64[36] in the order
  (x, y, z, rot X, rot Y, rot Z) about the *parent's fixed axes*: the Smith-Cheeseman
  ("parent-frame") convention. The core's covariance is the right perturbation
  ``T = mean . Exp(xi)``; the map between the two is :meth:`UncertainTransform.from_parent_cov`
  and :meth:`UncertainTransform.parent_cov` (never re-derived here).
- In 2D only the (x, y, yaw) block is read: flat indices 0, 1, 5, 6, 7, 11, 30, 31, 35. The
  z, roll and pitch rows are ignored and written as 0; the 6x6 is never inverted whole.
- Classification of a covariance (:func:`parse_covariance`):
  invalid (non-finite anywhere in the 36 values, non-symmetric or non-PSD measured block) ->
  :class:`InvalidMessage` with a machine reason; all zeros -> ``"unknown"`` (a configured
  default applies, the caller warns); a diagonal entry >= :data:`NOT_MEASURED_VARIANCE`, or
  -1, marks that axis as "not measured" -> ``"partial"`` (information form in the core, zero
  information on those axes); otherwise ``"full"``.
- A quaternion is (x, y, z, w); |q| must be within 1e-3 of 1 and q != 0 (reason
  ``"bad_quaternion"``); it is not renormalized beyond the tolerance the core accepts.
- Limits (refused with their own reason, never repaired): a position coordinate beyond
  :data:`MAX_COORDINATE` (``"out_of_range"``); a measured covariance block whose smallest
  eigenvalue is below :data:`MIN_VARIANCE` or whose condition number exceeds
  :data:`MAX_CONDITION` (``"ill_conditioned"``); in 2D an orientation tilted (roll / pitch)
  by more than ``max_tilt`` radians (``"not_planar"``; default :data:`DEFAULT_MAX_TILT`, a
  larger value keeps only the yaw); frame names that fail
  :func:`~orasis_uncertainty.estimation.estimator.frame_name_error` (``"bad_frame_name"``).
- nav_msgs/Odometry is "the uncertain relation header.frame_id -> child_frame_id" (its pose
  is child_frame_id expressed in header.frame_id); the twist is ignored.

Per-message paths avoid numpy re-validation beyond one finiteness check, one symmetry check
and one eigen-decomposition of the measured block; index arrays are built at import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, overload

import numpy as np

from orasis_uncertainty.estimation.estimator import frame_name_error, short_name
from orasis_uncertainty.geometry import so3
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "NOT_MEASURED_VARIANCE",
    "InvalidMessage",
    "MessageRelation",
    "ParsedCovariance",
    "beacon_markers",
    "fill_odometry",
    "fill_pose",
    "odometry_to_relation",
    "parse_covariance",
    "parse_pose",
    "pose_stamped_to_relation",
    "pose_with_covariance_to_transform",
    "position_covariances_36",
    "position_ellipse",
    "seconds_to_stamp",
    "stamp_to_seconds",
    "transform_to_covariance",
]

#: A diagonal variance at or above this value (or exactly -1) marks a "not measured" axis.
NOT_MEASURED_VARIANCE = 1.0e6
#: Largest accepted |coordinate| of a position [m].
MAX_COORDINATE = 1.0e6
#: Smallest accepted eigenvalue of a measured covariance block [m^2 or rad^2].
MIN_VARIANCE = 1.0e-12
#: Largest accepted condition number (largest / smallest eigenvalue) of a measured block.
MAX_CONDITION = 1.0e12
#: Default largest roll / pitch tilt of a 2D pose [rad] (beyond it: "not_planar").
DEFAULT_MAX_TILT = 0.05

#: Rows/columns of (x, y, yaw) inside the ROS 6x6.
IDX_2D = np.array([0, 1, 5], dtype=np.intp)
#: Flat indices of the (x, y, yaw) block in the row-major 36-vector: 0, 1, 5, 6, 7, 11, 30, 31, 35.
FLAT_2D = (IDX_2D[:, None] * 6 + IDX_2D[None, :]).ravel()
_DIAG_2D = np.array([0, 7, 35], dtype=np.intp)
_FLAT_2D_LIST = tuple(int(i) for i in FLAT_2D)
_DIAG_3D = np.arange(6, dtype=np.intp) * 7

_SYM_RTOL = 1e-9
_PSD_RTOL = 1e-9
_ATOL = 1e-12
_QUAT_TOL = 1e-3

#: Machine reasons an input can be refused for (also the diagnostics keys).
REASONS = (
    "non_finite",
    "bad_covariance",
    "bad_quaternion",
    "empty_frame",
    "zero_stamp",
    "no_information",
    "out_of_range",
    "ill_conditioned",
    "not_planar",
    "bad_frame_name",
    "bad_message",
    "bad_stamp",
)


class InvalidMessage(ValueError):
    """A message that cannot be turned into an uncertain relation.

    ``reason`` is a short machine key (one of :data:`REASONS`) for diagnostics counting;
    the message text names the field and the defect.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True, slots=True)
class ParsedCovariance:
    """A validated covariance block in the parent (ROS) convention.

    ``kind`` is ``"full"``, ``"partial"`` or ``"unknown"`` (all zeros). ``block`` is the
    (3, 3) or (6, 6) parent-frame covariance; for ``"partial"`` the rows/columns of the
    not-measured axes are zeroed and ``measured`` (bool, per axis) says which ones are used.
    """

    kind: str
    block: np.ndarray
    measured: np.ndarray


@dataclass(frozen=True, slots=True)
class MessageRelation:
    """An uncertain relation D_parent,child read from a message (stamp in float seconds)."""

    parent: str
    child: str
    stamp: float
    transform: UncertainTransform
    covariance_kind: str  # "full" | "partial" | "unknown" (the default was applied)


# --------------------------------------------------------------------------------------------
# messages -> core


def stamp_to_seconds(stamp) -> float:
    """builtin_interfaces/Time -> float seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(t: float, stamp) -> None:
    """Write float seconds ``t`` (>= 0) into a builtin_interfaces/Time in place."""
    sec = math.floor(t)
    nsec = round((t - sec) * 1e9)
    if nsec >= 1_000_000_000:
        sec += 1
        nsec -= 1_000_000_000
    stamp.sec = int(sec)
    stamp.nanosec = nsec


def parse_covariance(values, dim: int) -> ParsedCovariance:
    """Classify and extract the covariance of a ROS message (36 values, row-major).

    ``dim`` is 2 (the (x, y, yaw) block) or 3 (the whole 6x6). Raises
    :class:`InvalidMessage` with reason ``"non_finite"`` or ``"bad_covariance"``.
    """
    flat = np.asarray(values, dtype=np.float64)
    if flat.shape != (36,):
        raise InvalidMessage("bad_covariance", f"expected 36 values, got shape {flat.shape}")
    if not np.isfinite(flat).all():
        raise InvalidMessage("non_finite", "covariance contains NaN or inf")
    block = flat[FLAT_2D].reshape(3, 3) if dim == 2 else flat.reshape(6, 6)
    diag = block.diagonal()
    if not block.any():
        return ParsedCovariance("unknown", block, np.ones(block.shape[0], dtype=bool))
    not_measured = (diag >= NOT_MEASURED_VARIANCE) | (diag == -1.0)
    if not_measured.any():
        measured = ~not_measured
        if not measured.any():
            raise InvalidMessage("no_information", "every axis is marked 'not measured'")
        block = block.copy()
        block[not_measured, :] = 0.0
        block[:, not_measured] = 0.0
        kind = "partial"
    else:
        measured = np.ones(block.shape[0], dtype=bool)
        kind = "full"
    scale = float(np.abs(block).max())
    if float(np.abs(block - block.T).max()) > _SYM_RTOL * scale + _ATOL:
        raise InvalidMessage("bad_covariance", "covariance is not symmetric")
    sub = block[np.ix_(measured, measured)] if kind == "partial" else block
    eig = np.linalg.eigvalsh(sub)
    if eig[0] < -(_PSD_RTOL * abs(eig[-1]) + _ATOL):
        raise InvalidMessage(
            "bad_covariance", f"covariance is not positive semi-definite (eigenvalue {eig[0]:.3g})"
        )
    if kind == "partial" and eig[0] <= _PSD_RTOL * abs(eig[-1]) + _ATOL:
        # The information form needs the inverse of the measured block.
        raise InvalidMessage("bad_covariance", "measured block of a partial covariance is singular")
    if kind == "full" and eig[0] <= 0.0:
        return ParsedCovariance(kind, block, measured)  # PSD but singular: the core decides
    if eig[0] < MIN_VARIANCE or eig[-1] > MAX_CONDITION * eig[0]:
        raise InvalidMessage(
            "ill_conditioned",
            f"covariance eigenvalues {eig[0]:.3g} .. {eig[-1]:.3g} (need >= {MIN_VARIANCE:g}, "
            f"condition <= {MAX_CONDITION:g})",
        )
    return ParsedCovariance(kind, block, measured)


def _tilt_cos(qx: float, qy: float, n2: float) -> float:
    """cos of the angle between the rotated and the parent z axis (R[2, 2])."""
    return 1.0 - 2.0 * (qx * qx + qy * qy) / n2


@overload
def parse_pose(pose: Any, dim: Literal[2], max_tilt: float = ...) -> SE2: ...
@overload
def parse_pose(pose: Any, dim: Literal[3], max_tilt: float = ...) -> SE3: ...
@overload
def parse_pose(pose: Any, dim: int, max_tilt: float = ...) -> SE2 | SE3: ...
def parse_pose(pose: Any, dim: int, max_tilt: float = DEFAULT_MAX_TILT) -> SE2 | SE3:
    """geometry_msgs/Pose -> SE2 (yaw of the quaternion) or SE3.

    Raises :class:`InvalidMessage` (``"non_finite"``, ``"bad_quaternion"``,
    ``"out_of_range"``, in 2D ``"not_planar"`` for a tilt beyond ``max_tilt`` [rad]).
    """
    p = pose.position
    o = pose.orientation
    x, y, z = p.x, p.y, p.z
    qx, qy, qz, qw = o.x, o.y, o.z, o.w
    if not all(map(math.isfinite, (x, y, z, qx, qy, qz, qw))):
        raise InvalidMessage("non_finite", "pose contains NaN or inf")
    if max(abs(x), abs(y), abs(z)) > MAX_COORDINATE:
        raise InvalidMessage(
            "out_of_range", f"position beyond {MAX_COORDINATE:g} m ({x:.3g}, {y:.3g}, {z:.3g})"
        )
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if n == 0.0:
        raise InvalidMessage("bad_quaternion", "quaternion is zero")
    if abs(n - 1.0) > _QUAT_TOL:
        raise InvalidMessage("bad_quaternion", f"quaternion is not normalized (|q| = {n:.6g})")
    if dim == 2 and _tilt_cos(qx, qy, n * n) < math.cos(min(max_tilt, math.pi)):
        tilt = math.acos(max(-1.0, min(1.0, _tilt_cos(qx, qy, n * n))))
        raise InvalidMessage(
            "not_planar", f"2D pose tilted by {tilt:.3g} rad (roll / pitch; max_tilt {max_tilt:g})"
        )
    if dim == 2:
        # yaw of R = Rz(yaw) Ry(pitch) Rx(roll) (REP 103), from the quaternion directly
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        return SE2(x, y, yaw)
    # Already validated above: the unchecked constructor avoids a second validation pass.
    R = so3.from_quaternion(np.array([qx / n, qy / n, qz / n, qw / n]))
    return SE3.unchecked(R, np.array([x, y, z]))


def pose_with_covariance_to_transform(
    pwc, dim: int, default_cov: np.ndarray | None = None, max_tilt: float = DEFAULT_MAX_TILT
) -> tuple[UncertainTransform, str]:
    """geometry_msgs/PoseWithCovariance -> (UncertainTransform, covariance kind).

    ``default_cov`` (parent convention, (3, 3) or (6, 6)) replaces an all-zero covariance;
    without it an all-zero covariance raises ``InvalidMessage("unknown_covariance")``.
    A partial covariance becomes an information-form transform whose parent-frame information
    is zero on the not-measured axes (:meth:`UncertainTransform.from_parent_information`).
    """
    fast = _pwc_to_transform_2d(pwc, max_tilt) if dim == 2 else _pwc_to_transform_3d(pwc)
    if fast is not None:
        return fast
    mean = parse_pose(pwc.pose, dim, max_tilt)
    flat = np.asarray(pwc.covariance, dtype=np.float64)
    if flat.shape == (36,) and np.isfinite(flat).all():
        # Fast path for the common case (finite, no zero block, no "not measured" axis): the
        # symmetry and PSD checks are the core's own (same tolerances), mapped to our reason.
        block = flat[FLAT_2D].reshape(3, 3) if dim == 2 else flat.reshape(6, 6)
        diag = block.diagonal()
        if block.any() and not ((diag >= NOT_MEASURED_VARIANCE) | (diag == -1.0)).any():
            parse_covariance(flat, dim)  # the conditioning limits (raises)
            try:
                return UncertainTransform.from_parent_cov(mean, block), "full"
            except ValueError as exc:
                raise InvalidMessage("bad_covariance", str(exc)) from None
    parsed = parse_covariance(flat, dim)  # raises, or "unknown" / "partial" (full: above)
    if parsed.kind == "unknown":
        if default_cov is None:
            raise InvalidMessage("unknown_covariance", "all-zero covariance and no default")
        return UncertainTransform.from_parent_cov(mean, default_cov), "unknown"
    m = parsed.measured
    info_parent = np.zeros_like(parsed.block)
    sub = np.linalg.inv(parsed.block[np.ix_(m, m)])  # non-singular: checked by parse_covariance
    info_parent[np.ix_(m, m)] = 0.5 * (sub + sub.T)
    return UncertainTransform.from_parent_information(mean, info_parent), "partial"


def _clearly_valid_pose(pose) -> tuple[float, ...] | None:
    """(x, y, z, qx, qy, qz, qw) of a geometry_msgs/Pose whose values are finite and whose
    quaternion is unit well inside the general path's tolerance; None otherwise (near the
    boundary the general path decides)."""
    p = pose.position
    o = pose.orientation
    x, y, z = p.x, p.y, p.z
    qx, qy, qz, qw = o.x, o.y, o.z, o.w
    n2 = qx * qx + qy * qy + qz * qz + qw * qw
    if not (math.isfinite(x + y + z + n2) and abs(math.sqrt(n2) - 1.0) <= 0.5 * _QUAT_TOL):
        return None
    if max(abs(x), abs(y), abs(z)) > 0.5 * MAX_COORDINATE:
        return None
    return x, y, z, qx, qy, qz, qw


def _well_conditioned_diagonal(diag: list[float]) -> bool:
    """The diagonal of a measured block clearly inside the conditioning limits (the general
    path decides near them); with the fast paths' Cholesky pivots above 1e-6 of their
    diagonal, the block's eigenvalues are then within the limits too."""
    lo, hi = min(diag), max(diag)
    return lo >= 1e6 * MIN_VARIANCE and hi <= 1e-8 * MAX_CONDITION * lo


def _is_float64_36(flat: object) -> bool:
    """The covariance field as rosidl gives it (a float64 numpy array of 36)."""
    return isinstance(flat, np.ndarray) and flat.shape == (36,) and flat.dtype == np.float64


def _pwc_to_transform_2d(pwc, max_tilt: float) -> tuple[UncertainTransform, str] | None:
    """Scalar fast path of :func:`pose_with_covariance_to_transform` for 2D: a valid pose
    with a full covariance, or with only the yaw marked "not measured" (a position-only
    observation). Returns None for anything else, and near every decision boundary of the
    general path (which then decides, and raises the errors): the same decisions; values
    equal to round-off (the 3x3 rotations written out)."""
    values = _clearly_valid_pose(pwc.pose)
    if values is None:
        return None
    x, y, _z, qx, qy, qz, qw = values
    tilt_limit = math.cos(0.5 * min(max_tilt, math.pi))
    if (qx != 0.0 or qy != 0.0) and _tilt_cos(qx, qy, qx * qx + qy * qy + qz * qz + qw * qw) < (
        tilt_limit
    ):
        return None  # near or beyond the tilt limit: the general path decides
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    if yaw == -math.pi:
        yaw = math.pi  # SE2's range is (-pi, pi]
    flat = pwc.covariance
    if not _is_float64_36(flat):
        return None
    v = flat.tolist()
    if not math.isfinite(sum(v)):
        return None
    c00, c01, c02, c10, c11, c12, c20, c21, c22 = (v[i] for i in _FLAT_2D_LIST)
    if c00 >= NOT_MEASURED_VARIANCE or c11 >= NOT_MEASURED_VARIANCE or c00 <= 0 or c11 <= 0:
        return None
    mean = SE2.unchecked(x, y, yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    if c22 >= NOT_MEASURED_VARIANCE or c22 == -1.0:  # position-only
        if not _well_conditioned_diagonal([c00, c11]):
            return None
        scale = max(abs(c00), abs(c01), abs(c10), abs(c11))
        if abs(c01 - c10) > _SYM_RTOL * scale + _ATOL:
            return None
        # eigenvalues of the measured 2x2 block (eigvalsh reads its lower triangle)
        mid, rad = 0.5 * (c00 + c11), math.hypot(0.5 * (c00 - c11), c10)
        lo, hi = mid - rad, mid + rad
        if not lo > 2.0 * (_PSD_RTOL * abs(hi) + _ATOL):
            return None
        det = c00 * c11 - c01 * c10
        a, d = c11 / det, c00 / det
        b = -0.5 * (c01 + c10) / det  # symmetrized inverse
        # right information = R^T info_parent R (the yaw row and column stay zero)
        cs = c * s
        r00 = a * c * c + 2.0 * b * cs + d * s * s
        r01 = (d - a) * cs + b * (c * c - s * s)
        r11 = a * s * s - 2.0 * b * cs + d * c * c
        info = np.array([r00, r01, 0.0, r01, r11, 0.0, 0.0, 0.0, 0.0]).reshape(3, 3)
        return UncertainTransform.unchecked(mean, None, info), "partial"
    if c22 <= 0 or not _well_conditioned_diagonal([c00, c11, c22]):
        return None
    scale = max(map(abs, (c00, c01, c02, c10, c11, c12, c20, c21, c22)))
    tol = _SYM_RTOL * scale + _ATOL
    if abs(c01 - c10) > tol or abs(c02 - c20) > tol or abs(c12 - c21) > tol:
        return None
    # positive definite (Cholesky of the lower triangle, pivots well above zero): then
    # the general path's PSD check passes
    p11 = c11 - c10 * c10 / c00
    if not p11 > 1e-6 * c11:
        return None
    l21 = (c21 - c20 * c10 / c00) / p11  # (L21 / L11)
    p22 = c22 - c20 * c20 / c00 - l21 * l21 * p11
    if not p22 > 1e-6 * c22:
        return None
    # right covariance = B^T sym(C) B, B = diag(R, 1)
    a, b, d = c00, 0.5 * (c01 + c10), c11
    e0, e1 = 0.5 * (c02 + c20), 0.5 * (c12 + c21)
    cs = c * s
    r00 = a * c * c + 2.0 * b * cs + d * s * s
    r01 = (d - a) * cs + b * (c * c - s * s)
    r11 = a * s * s - 2.0 * b * cs + d * c * c
    r02 = c * e0 + s * e1
    r12 = c * e1 - s * e0
    C = np.array([r00, r01, r02, r01, r11, r12, r02, r12, c22]).reshape(3, 3)
    return UncertainTransform.unchecked(mean, C), "full"


_T_IDX_3D = np.array([0, 1, 2, 6, 7, 8, 12, 13, 14], dtype=np.intp)


def _pwc_to_transform_3d(pwc) -> tuple[UncertainTransform, str] | None:
    """Fast path of :func:`pose_with_covariance_to_transform` for 3D (full covariance, or
    the three rotation axes "not measured"), with the rules of the general path; None for
    anything else and near its decision boundaries (it decides then)."""
    values = _clearly_valid_pose(pwc.pose)
    if values is None:
        return None
    x, y, z, qx, qy, qz, qw = values
    flat = pwc.covariance
    if not _is_float64_36(flat):
        return None
    if not np.isfinite(flat).all():
        return None
    diag = flat[::7].tolist()
    nm = [v >= NOT_MEASURED_VARIANCE or v == -1.0 for v in diag]
    if any(nm[:3]) or min(diag[:3]) <= 0.0:
        return None
    position_only = all(nm[3:])
    if not position_only and (any(nm[3:]) or min(diag[3:]) <= 0.0):
        return None
    if not _well_conditioned_diagonal(diag[:3] if position_only else diag):
        return None
    # rotation of the normalized quaternion (as so3.from_quaternion)
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    a, b, c, w = qx / n, qy / n, qz / n, qw / n
    xx, yy, zz = a * a, b * b, c * c
    xy, xz, yz = a * b, a * c, b * c
    wx, wy, wz = w * a, w * b, w * c
    R = np.array(
        [
            1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy),
            2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx),
            2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy),
        ]
    ).reshape(3, 3)  # fmt: skip
    mean = SE3.unchecked(R, np.array([x, y, z]))
    if position_only:
        Ct = flat[_T_IDX_3D].reshape(3, 3)
        scale = float(np.abs(Ct).max())
        if float(np.abs(Ct - Ct.T).max()) > _SYM_RTOL * scale + _ATOL:
            return None
        eig = np.linalg.eigvalsh(Ct)
        if not eig[0] > 2.0 * (_PSD_RTOL * abs(eig[-1]) + _ATOL):
            return None
        Lt = np.linalg.inv(Ct)
        Lt = 0.5 * (Lt + Lt.T)
        info = np.zeros((6, 6))
        Lr = R.T @ Lt @ R
        info[:3, :3] = 0.5 * (Lr + Lr.T)
        return UncertainTransform.unchecked(mean, None, info), "partial"
    C = flat.reshape(6, 6)
    scale = float(np.abs(C).max())
    if float(np.abs(C - C.T).max()) > _SYM_RTOL * scale + _ATOL:
        return None
    try:
        np.linalg.cholesky(C)  # positive definite: the general PSD check passes
    except np.linalg.LinAlgError:
        return None
    B = np.zeros((6, 6))
    B[:3, :3] = R
    B[3:, 3:] = R
    Cr = B.T @ (0.5 * (C + C.T)) @ B
    Cr += Cr.T
    Cr *= 0.5
    return UncertainTransform.unchecked(mean, Cr), "full"


def _check_frame(name: str, what: str) -> str:
    if not name:
        raise InvalidMessage("empty_frame", f"{what} is empty")
    if (err := frame_name_error(name)) is not None:
        raise InvalidMessage("bad_frame_name", f"{what} {short_name(name)} {err}")
    return name


def _check_stamp(stamp) -> float:
    if not 0 <= stamp.nanosec < 1_000_000_000:
        raise InvalidMessage("bad_stamp", f"header.stamp.nanosec {stamp.nanosec} not in [0, 1e9)")
    t = stamp_to_seconds(stamp)
    if t == 0.0:
        raise InvalidMessage("zero_stamp", "header.stamp is zero (not set)")
    if t < 0.0:
        raise InvalidMessage("bad_stamp", f"header.stamp is negative ({t:.9f} s)")
    return t


def odometry_to_relation(
    msg, dim: int, default_cov: np.ndarray | None = None, max_tilt: float = DEFAULT_MAX_TILT
) -> MessageRelation:
    """nav_msgs/Odometry -> the relation header.frame_id -> child_frame_id (twist ignored)."""
    parent = _check_frame(msg.header.frame_id, "header.frame_id")
    child = _check_frame(msg.child_frame_id, "child_frame_id")
    stamp = _check_stamp(msg.header.stamp)
    ut, kind = pose_with_covariance_to_transform(msg.pose, dim, default_cov, max_tilt)
    return MessageRelation(parent, child, stamp, ut, kind)


def pose_stamped_to_relation(
    msg,
    child: str,
    dim: int,
    default_cov: np.ndarray | None = None,
    max_tilt: float = DEFAULT_MAX_TILT,
) -> MessageRelation:
    """geometry_msgs/PoseWithCovarianceStamped -> header.frame_id -> ``child`` (it has no child)."""
    parent = _check_frame(msg.header.frame_id, "header.frame_id")
    stamp = _check_stamp(msg.header.stamp)
    ut, kind = pose_with_covariance_to_transform(msg.pose, dim, default_cov, max_tilt)
    return MessageRelation(parent, child, stamp, ut, kind)


# --------------------------------------------------------------------------------------------
# core -> messages


def _partial_parent_cov(Lp: np.ndarray) -> np.ndarray:
    """Parent-frame covariance to publish for a singular parent information ``Lp``.

    Unknown *axes* (zero row and column of ``Lp``, e.g. the orientation of a position-only
    beacon) get :data:`NOT_MEASURED_VARIANCE` on the diagonal and zeros elsewhere; the others
    the inverse of their (regular) block. If the unknown directions are not axes, the
    eigen-directions without information get NOT_MEASURED_VARIANCE instead.
    """
    n = Lp.shape[0]
    scale = float(np.abs(Lp).max())
    tol = 1e-12 * max(scale, 1e-300)
    unknown = np.abs(Lp).max(axis=1) <= tol
    cov = np.zeros((n, n))
    if unknown.any():
        known = ~unknown
        sub = Lp[np.ix_(known, known)]
        w = np.linalg.eigvalsh(sub)
        if w[0] > 1e-12 * w[-1]:
            inv = np.linalg.inv(sub)
            cov[np.ix_(known, known)] = 0.5 * (inv + inv.T)
            cov[unknown, unknown] = NOT_MEASURED_VARIANCE
            return cov
    w, V = np.linalg.eigh(Lp)
    none = w <= 1e-12 * max(float(w[-1]), 1e-300)
    inv = np.where(none, NOT_MEASURED_VARIANCE, 1.0 / np.where(none, 1.0, w))
    cov = (V * inv) @ V.T
    return 0.5 * (cov + cov.T)


def _to_parent_frame_2d(M: np.ndarray, c: float, s: float) -> tuple[float, ...]:
    """Entries (00, 01, 11, 02, 12, 22) of B sym(M) B^T, B = diag(R(theta), 1) with c, s =
    cos, sin theta: a right-perturbation covariance or information of SE(2) in the parent
    frame (ROS convention), written out."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = M.tolist()
    a, b, d = m00, 0.5 * (m01 + m10), m11
    e0, e1 = 0.5 * (m02 + m20), 0.5 * (m12 + m21)
    cs = c * s
    return (
        a * c * c - 2.0 * b * cs + d * s * s,
        (a - d) * cs + b * (c * c - s * s),
        a * s * s + 2.0 * b * cs + d * c * c,
        c * e0 - s * e1,
        s * e0 + c * e1,
        m22,
    )


def _covariance_36_2d(ut: UncertainTransform) -> np.ndarray | None:
    """Scalar fast path of :func:`transform_to_covariance` for SE(2): a full covariance, or
    an information form whose only unknown axis is the yaw (a position-only beacon). None
    for anything else and near the general path's decision boundaries (it decides then);
    values equal to round-off."""
    mean = ut.mean
    assert isinstance(mean, SE2)  # the caller dispatches on the group
    th = mean.theta
    c, s = math.cos(th), math.sin(th)
    M = ut._cov
    if M is not None:  # parent covariance = B sym(C) B^T
        v00, v01, v11, v02, v12, m22 = _to_parent_frame_2d(M, c, s)
        row0 = [v00, v01, 0.0, 0.0, 0.0, v02, v01, v11, 0.0, 0.0, 0.0, v12]
        return np.array([*row0, *_ZEROS_18, v02, v12, 0.0, 0.0, 0.0, m22])
    L = ut._info
    assert L is not None  # no covariance: the information is set
    v00, v01, v11, v02, v12, m22 = _to_parent_frame_2d(L, c, s)  # B sym(L) B^T
    scale = max(abs(v00), abs(v01), abs(v11), abs(v02), abs(v12), abs(m22))
    tol = 1e-12 * max(scale, 1e-300)
    if max(abs(v02), abs(v12), abs(m22)) > 0.5 * tol:
        return None  # the yaw is not (clearly) the only unknown axis
    if max(abs(v00), abs(v01)) <= 2.0 * tol or max(abs(v01), abs(v11)) <= 2.0 * tol:
        return None
    mid, rad = 0.5 * (v00 + v11), math.hypot(0.5 * (v00 - v11), v01)
    lo, hi = mid - rad, mid + rad
    if not lo > 2e-12 * hi:
        return None
    det = v00 * v11 - v01 * v01
    i00, i01, i11 = v11 / det, -v01 / det, v00 / det
    row0 = [i00, i01, 0.0, 0.0, 0.0, 0.0, i01, i11, 0.0, 0.0, 0.0, 0.0]
    return np.array([*row0, *_ZEROS_18, 0.0, 0.0, 0.0, 0.0, 0.0, NOT_MEASURED_VARIANCE])


_ZEROS_18 = [0.0] * 18


def _position_only_36_3d(ut: UncertainTransform) -> np.ndarray | None:
    """:func:`transform_to_covariance` of a 3D transform whose information is exactly zero on
    the rotation rows and columns (a position-only beacon): the inverse of the parent-frame
    position information, 1e6 on the rotation diagonal. None otherwise and near the general
    path's rank decision."""
    L = ut._info
    if L is None or L[3:, :].any() or L[:, 3:].any():
        return None
    R = ut.mean.rotation
    Lt = R @ L[:3, :3] @ R.T
    Lt = 0.5 * (Lt + Lt.T)
    w = np.linalg.eigvalsh(Lt)
    if not w[0] > 2e-12 * w[-1]:
        return None
    inv = np.linalg.inv(Lt)
    out = np.zeros((6, 6))
    out[:3, :3] = 0.5 * (inv + inv.T)
    out[3, 3] = out[4, 4] = out[5, 5] = NOT_MEASURED_VARIANCE
    return out.reshape(36)


def transform_to_covariance(ut: UncertainTransform) -> np.ndarray:
    """The ROS 36-vector (parent convention) of ``ut``.

    A partial transform (information form) is written with :data:`NOT_MEASURED_VARIANCE` along
    the directions without information (for unknown *axes*, e.g. a position-only beacon: 1e6
    on their diagonal, zeros in their rows and columns) and the covariance of the informative
    part elsewhere.
    """
    if type(ut.mean) is SE2:
        fast = _covariance_36_2d(ut)
        if fast is not None:
            return fast
    elif ut.is_partial:
        fast = _position_only_36_3d(ut)
        if fast is not None:
            return fast
    out = np.zeros(36)
    dof = 3 if isinstance(ut.mean, SE2) else 6
    cov = _partial_parent_cov(ut.parent_information()) if ut.is_partial else ut.parent_cov()
    if dof == 3:
        out[FLAT_2D] = cov.ravel()
    else:
        out[:] = cov.ravel()
    return out


def position_covariances_36(cov: np.ndarray) -> np.ndarray:
    """The ROS 36-vectors (L, 36) of L position-only 2D beacons with position covariances
    ``cov`` (L, 2, 2) [m^2] in the parent frame (symmetrized) and yaw 0: what
    :func:`transform_to_covariance` writes for each (the position block, the yaw
    :data:`NOT_MEASURED_VARIANCE`), to round-off, vectorized."""
    c = np.asarray(cov, dtype=float)
    out = np.zeros((c.shape[0], 36))
    out[:, 0] = c[:, 0, 0]
    out[:, 1] = out[:, 6] = 0.5 * (c[:, 0, 1] + c[:, 1, 0])
    out[:, 7] = c[:, 1, 1]
    out[:, 35] = NOT_MEASURED_VARIANCE
    return out


def fill_pose(mean: SE2 | SE3, pose) -> None:
    """Write an SE2 / SE3 mean into a geometry_msgs/Pose in place (2D: z = 0, yaw only)."""
    if isinstance(mean, SE2):
        pose.position.x = float(mean.x)
        pose.position.y = float(mean.y)
        pose.position.z = 0.0
        half = 0.5 * float(mean.theta)
        pose.orientation.x = 0.0
        pose.orientation.y = 0.0
        pose.orientation.z = math.sin(half)
        pose.orientation.w = math.cos(half)
        return
    t = mean.translation
    q = mean.quaternion()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in t)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (
        float(v) for v in q
    )


def fill_odometry(msg, parent: str, child: str, stamp: float, ut: UncertainTransform) -> None:
    """Write the relation D_parent,child = ``ut`` into a nav_msgs/Odometry in place."""
    msg.header.frame_id = parent
    seconds_to_stamp(stamp, msg.header.stamp)
    msg.child_frame_id = child
    fill_pose(ut.mean, msg.pose.pose)
    msg.pose.covariance = transform_to_covariance(ut)


# --------------------------------------------------------------------------------------------
# markers


_K95 = {2: chi2_quantile(0.95, 2), 3: chi2_quantile(0.95, 3)}


def position_ellipse(cov: np.ndarray, probability: float = 0.95):
    """Semi-axes and axes of the ``probability`` region of a 2x2 or 3x3 position covariance.

    Returns (semi_axes (n,), rotation (n, n) with det +1 whose columns are the axes).
    """
    n = cov.shape[0]
    k = _K95[n] if probability == 0.95 else chi2_quantile(probability, n)
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    w = np.clip(w, 0.0, None)
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    return np.sqrt(k * w), V


def beacon_markers(
    frame: str,
    stamp: float,
    beacons: list[tuple[str, UncertainTransform]],
    marker_array_cls,
    marker_cls,
    namespace: str = "beacons",
):
    """A visualization_msgs/MarkerArray: per beacon a mean (small sphere), its 95 % position
    ellipse (2D: flat cylinder) or ellipsoid (3D: sphere) and a text marker with its name.

    Positions and the ellipse come from the parent-convention covariance (position block
    expressed in ``frame``). Message classes are passed in so this module imports no rclpy.
    A beacon whose position is not measured gets no ellipse.
    """
    arr = marker_array_cls()
    markers = []
    clear = marker_cls()
    clear.action = marker_cls.DELETEALL
    markers.append(clear)
    for i, (name, ut) in enumerate(beacons):
        dof = 3 if isinstance(ut.mean, SE2) else 6
        npos = 2 if dof == 3 else 3
        cov36 = transform_to_covariance(ut)
        cov = cov36.reshape(6, 6)[:npos, :npos] if npos == 3 else cov36[[0, 1, 6, 7]].reshape(2, 2)
        if isinstance(ut.mean, SE2):
            pos = (float(ut.mean.x), float(ut.mean.y), 0.0)
        else:
            pos = tuple(float(v) for v in ut.mean.translation)
        for j, kind in enumerate(("mean", "ellipse", "name")):
            m = marker_cls()
            m.header.frame_id = frame
            seconds_to_stamp(stamp, m.header.stamp)
            m.ns = namespace
            m.id = 3 * i + j
            m.action = marker_cls.ADD
            m.pose.position.x, m.pose.position.y, m.pose.position.z = pos
            m.pose.orientation.w = 1.0
            m.color.a = 1.0
            if kind == "mean":
                m.type = marker_cls.SPHERE
                m.scale.x = m.scale.y = m.scale.z = 0.05
                m.color.r, m.color.g, m.color.b = 1.0, 0.2, 0.2
            elif kind == "ellipse":
                if (np.diag(cov) >= NOT_MEASURED_VARIANCE).any():
                    continue
                semi, V = position_ellipse(cov)
                if npos == 2:
                    m.type = marker_cls.CYLINDER
                    m.scale.x, m.scale.y = 2.0 * float(semi[0]), 2.0 * float(semi[1])
                    m.scale.z = 0.01
                    ang = math.atan2(V[1, 0], V[0, 0])
                    m.pose.orientation.z = math.sin(0.5 * ang)
                    m.pose.orientation.w = math.cos(0.5 * ang)
                else:
                    m.type = marker_cls.SPHERE
                    m.scale.x, m.scale.y, m.scale.z = (2.0 * float(s) for s in semi)
                    q = so3.to_quaternion(V)
                    (
                        m.pose.orientation.x,
                        m.pose.orientation.y,
                        m.pose.orientation.z,
                        m.pose.orientation.w,
                    ) = (float(v) for v in q)
                m.color.r, m.color.g, m.color.b, m.color.a = 0.2, 0.4, 1.0, 0.4
            else:
                m.type = marker_cls.TEXT_VIEW_FACING
                m.text = name
                m.scale.z = 0.15
                m.pose.position.z = pos[2] + 0.15
                m.color.r = m.color.g = m.color.b = 1.0
            markers.append(m)
    arr.markers = markers
    return arr
