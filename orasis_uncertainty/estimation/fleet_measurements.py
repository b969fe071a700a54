"""The fleet's measurements (no ROS): each with its stable id ``(robot, seq)``.

A robot numbers its measurements ``0, 1, 2, ...`` in stamp order (non-decreasing stamps); the
fleet estimator (:mod:`.fleet`), its wire format (:mod:`.fleet_wire`) and its log share these
types. Arrays are numpy float64; covariances in the parent (ROS) convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orasis_uncertainty.errors import OrasisValueError

__all__ = ["FleetInputError", "LandmarkReading", "Measurement", "Odometry", "RobotReading"]


class FleetInputError(OrasisValueError):
    """A fleet measurement refused as bad input (the estimator is unchanged)."""


@dataclass(frozen=True)
class Odometry:
    """Robot ``robot``'s base in its odometry frame at ``stamp`` [s]: ``pose`` (x, y, theta)
    and its covariance ``cov`` (3, 3) in the parent (ROS) convention, cumulative since the
    odometry frame's origin."""

    robot: int
    seq: int
    stamp: float
    pose: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True)
class LandmarkReading:
    """Robot ``robot`` reads landmark ``landmark`` at ``point`` (x, y) [m] in its base frame at
    ``stamp``, with covariance ``cov`` (2, 2) (the sensor's, at the measured point)."""

    robot: int
    seq: int
    stamp: float
    landmark: str
    point: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True)
class RobotReading:
    """Robot ``robot`` reads robot ``observed``'s base origin at ``point`` (x, y) [m] in its
    own base frame at ``stamp``, with covariance ``cov`` (2, 2)."""

    robot: int
    seq: int
    stamp: float
    observed: int
    point: np.ndarray
    cov: np.ndarray


Measurement = Odometry | LandmarkReading | RobotReading
