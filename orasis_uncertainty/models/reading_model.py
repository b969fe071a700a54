"""Reading models: how the noise of a beacon reading depends on the reading itself.

A sensor that measures range and bearing (and elevation, in 3D) and reports the beacon as a
Cartesian point must give that point a covariance, J diag(sigma_r^2, sigma_b^2[, sigma_e^2])
J^T with J = d p / d (r, b[, e]). When sigma_r grows with the range (sigma_r = a + b r), the
covariance a sensor reports is computed at the *measured* range: a reading that came out short
gets a smaller covariance, hence more weight, than one that came out long. That is a bias
averaging does not remove (the more readings, the smaller the covariance, the same bias), and
an estimator that weighs such readings as given ends overconfident. The cure is to evaluate
the noise law at the estimator's *prediction* of the reading, which does not depend on the
reading's own noise: :class:`RangeBearingModel` does that
(:meth:`RangeBearingModel.point_covariance` at the predicted point).

Which model applies:

- ``"as_given"`` (the default, no model object): the message's covariance is used as it is.
  Right for sensors whose noise does not depend on the reading (a fixed Cartesian sigma, a
  pose from a motion-capture system) or whose covariance was already computed at a
  prediction.
- ``"range_bearing"`` (:class:`RangeBearingModel`): the sensor measures range, bearing (and
  elevation) with sigma_r = range_sigma0 + range_sigma_slope r, bearing_sigma and
  elevation_sigma; the translation covariance of the reading is replaced by the law evaluated
  at the predicted point in the sensor frame (at the measured point when the beacon is not
  known yet: there is no prediction). A full-pose reading keeps its rotation covariance and
  loses any translation-rotation cross terms (the law says the translation noise is the range
  sensor's alone).

Conventions: the point is in the sensor (parent) frame, metres; bearing = atan2(y, x) in
radians; elevation = asin(z / r). First order: the neglected terms are of relative size
sigma_b^2 (below 1e-3 for sigma_b below 0.03 rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "COEFFICIENTS_PER_FRAME",
    "READING_MODELS",
    "RangeBearingModel",
    "range_bearing_elevation_to_point",
    "reading_models_from_lists",
]

#: Names of the reading models (node parameter ``reading_models``).
READING_MODELS = ("as_given", "range_bearing")

#: Ranges below this (m) are treated as this (the bearing of a point at the origin is
#: undefined; the covariance there is the range floor's, isotropic).
_MIN_RANGE = 1e-9


@dataclass(frozen=True)
class RangeBearingModel:
    """Range-bearing(-elevation) noise law sigma_r = range_sigma0 + range_sigma_slope r.

    ``range_sigma0`` [m], ``range_sigma_slope`` [m per m], ``bearing_sigma`` [rad],
    ``elevation_sigma`` [rad] (3D only; defaults to ``bearing_sigma`` when None).
    """

    range_sigma0: float
    range_sigma_slope: float
    bearing_sigma: float
    elevation_sigma: float | None = None

    def __post_init__(self) -> None:
        for name in ("range_sigma0", "range_sigma_slope", "bearing_sigma", "elevation_sigma"):
            value = getattr(self, name)
            if value is None and name == "elevation_sigma":
                continue
            if isinstance(value, bool) or not isinstance(value, float | int):
                raise ValueError(f"RangeBearingModel.{name}: must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"RangeBearingModel.{name}: must be finite and >= 0, got {value}")
        if not self.range_sigma0 > 0.0:
            raise ValueError("RangeBearingModel.range_sigma0: must be > 0 (the range floor)")
        if not self.bearing_sigma > 0.0:
            raise ValueError("RangeBearingModel.bearing_sigma: must be > 0")
        if self.elevation_sigma is not None and not self.elevation_sigma > 0.0:
            raise ValueError("RangeBearingModel.elevation_sigma: must be > 0")

    @property
    def elevation(self) -> float:
        """The elevation sigma in use (``bearing_sigma`` when not given)."""
        return self.bearing_sigma if self.elevation_sigma is None else self.elevation_sigma

    def range_sigma(self, r: np.ndarray | float) -> np.ndarray:
        return self.range_sigma0 + self.range_sigma_slope * np.asarray(r, dtype=float)

    def planar_covariances(self, points: np.ndarray) -> np.ndarray:
        """(N, 2, 2) covariances of 2D readings of ``points`` (N, 2), as point_covariance."""
        p = np.asarray(points, dtype=float)
        r = np.maximum(np.hypot(p[:, 0], p[:, 1]), _MIN_RANGE)
        u = p / r[:, None]
        n = np.stack([-u[:, 1], u[:, 0]], axis=1)
        radial = np.asarray(self.range_sigma(r)) ** 2
        tangential = (r * self.bearing_sigma) ** 2
        return radial[:, None, None] * (u[:, :, None] * u[:, None, :]) + tangential[
            :, None, None
        ] * (n[:, :, None] * n[:, None, :])

    def point_covariance(self, point: np.ndarray) -> np.ndarray:
        """(d, d) covariance of a reading of ``point`` (d = 2 or 3, sensor frame), first order.

        J diag(sigma_r(r)^2, sigma_b^2[, sigma_e^2]) J^T at the range, bearing (and
        elevation) of ``point``: evaluate it at the predicted point, not the measured one.
        """
        p = np.asarray(point, dtype=float)
        if p.shape not in ((2,), (3,)) or not np.all(np.isfinite(p)):
            raise ValueError(f"point_covariance: need a finite 2- or 3-vector, got {point!r}")
        r = max(float(np.linalg.norm(p)), _MIN_RANGE)
        sr2 = float(self.range_sigma(r)) ** 2
        sb2 = self.bearing_sigma**2
        if p.size == 2:
            u = p / r  # radial direction; the bearing moves the point along its normal
            n = np.array([-u[1], u[0]])
            return sr2 * np.outer(u, u) + r * r * sb2 * np.outer(n, n)
        u = p / r
        horizontal = math.hypot(p[0], p[1])
        if horizontal < 1e-12 * r:  # straight up or down: the elevation error is horizontal,
            flat = np.diag([1.0, 1.0, 0.0])  # in a direction the azimuth no longer defines
            return sr2 * np.outer(u, u) + r * r * self.elevation**2 * flat
        cb, sb = p[0] / horizontal, p[1] / horizontal
        ce, se = horizontal / r, p[2] / r
        azimuth = np.array([-sb, cb, 0.0])  # d p / d b = r ce azimuth
        up = np.array([-se * cb, -se * sb, ce])  # d p / d e = r up
        return (
            sr2 * np.outer(u, u)
            + (r * ce) ** 2 * sb2 * np.outer(azimuth, azimuth)
            + r * r * self.elevation**2 * np.outer(up, up)
        )


def range_bearing_elevation_to_point(
    r: float, bearing: float, elevation: float, model: RangeBearingModel
) -> tuple[np.ndarray, np.ndarray]:
    """Point (3,) of a 3D reading and its covariance (3, 3) at that reading (first order)."""
    values = (r, bearing, elevation)
    if not all(math.isfinite(v) for v in values):
        raise ValueError("range_bearing_elevation_to_point: non-finite reading")
    if r < 0.0:
        raise ValueError("range_bearing_elevation_to_point: negative range")
    ce = math.cos(elevation)
    point = r * np.array([ce * math.cos(bearing), ce * math.sin(bearing), math.sin(elevation)])
    return point, model.point_covariance(point)


#: Coefficients per frame in :func:`reading_models_from_lists`: range_sigma0 [m],
#: range_sigma_slope [m per m], bearing_sigma [rad], elevation_sigma [rad].
COEFFICIENTS_PER_FRAME = 4


def reading_models_from_lists(
    frames: list[str] | tuple[str, ...],
    models: list[str] | tuple[str, ...],
    coefficients: list[float] | tuple[float, ...],
) -> dict[str, RangeBearingModel]:
    """The per-frame models of three parallel lists (the node's ``reading_model_*`` parameters).

    ``frames[i]`` reads with ``models[i]`` (one of :data:`READING_MODELS`);
    ``coefficients[4 i : 4 i + 4]`` are its range_sigma0 [m], range_sigma_slope [m/m],
    bearing_sigma [rad] and elevation_sigma [rad] (unused in 2D and by ``"as_given"``). Frames
    with ``"as_given"`` are left out of the result (that is the default). ValueError names
    the first inconsistency.
    """
    frames, models, coefficients = list(frames), list(models), list(coefficients)
    if len(models) != len(frames):
        raise ValueError(
            f"reading_models: need one model per reading_model_frames entry ({len(frames)}), "
            f"got {len(models)}"
        )
    if len(set(frames)) != len(frames):
        raise ValueError("reading_model_frames: frames must be distinct")
    if len(coefficients) != COEFFICIENTS_PER_FRAME * len(frames):
        raise ValueError(
            f"reading_model_coefficients: need {COEFFICIENTS_PER_FRAME} values per frame "
            f"({COEFFICIENTS_PER_FRAME * len(frames)}), got {len(coefficients)}"
        )
    out = {}
    for i, (frame, name) in enumerate(zip(frames, models, strict=True)):
        if name not in READING_MODELS:
            raise ValueError(
                f"reading_models[{i}]: {name!r} is not one of {', '.join(READING_MODELS)}"
            )
        if name == "as_given":
            continue
        a, b, sb, se = coefficients[COEFFICIENTS_PER_FRAME * i : COEFFICIENTS_PER_FRAME * (i + 1)]
        try:
            out[frame] = RangeBearingModel(float(a), float(b), float(sb), float(se))
        except ValueError as exc:
            raise ValueError(f"reading_model_coefficients of {frame!r}: {exc}") from None
    return out
