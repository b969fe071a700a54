"""Monte Carlo consistency of the estimator in the simulated world: joint NEES against truth.

One run feeds a seeded :class:`~orasis_uncertainty.simulation.simulator.Simulation` (or its
3D counterpart) into an :class:`~orasis_uncertainty.estimation.estimator.Estimator`: every
odometry step through ``Estimator.odometry`` with its reported covariance, every reading
through ``Estimator.observe``. At the end two normalized estimation errors squared are taken
against the simulator's truth, each from the store's *joint* covariance of all beacons
(``TransformStore.joint_relations``):

- *absolute*: every estimated beacon jointly, relative to the odometry frame;
- *relative*: every other beacon relative to the first one, jointly (full-pose first beacon:
  D_b0,bi; position-only first beacon: the position differences p_i - p_0 in odom
  coordinates).

The beacons of one run share the robot's errors, so only the joint statistic of a run is a
chi-square variable (with the run's joint dof); runs are independent, so the sum over runs is
chi-square with the summed dof, and its two-sided band gives the test (per-beacon sums are
not chi-square and have a wider spread). Errors are right perturbations, Log(mean^-1 truth),
or translation differences for position-only beacons.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np

from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.models.reading_model import RangeBearingModel
from orasis_uncertainty.simulation.simulator import SimConfig, Simulation
from orasis_uncertainty.simulation.spatial import Simulation3D, SpatialConfig
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "Case",
    "ConsistencySummary",
    "RunNees",
    "chi2_band",
    "joint_nees",
    "relative_joint_nees",
    "run_case",
    "run_once",
    "summarize",
]


@dataclass(frozen=True)
class RunNees:
    """Joint NEES of one run (absolute and relative) with their degrees of freedom."""

    absolute: float
    absolute_dof: int
    relative: float
    relative_dof: int
    readings: int


@dataclass(frozen=True)
class ConsistencySummary:
    """Sum of joint NEES over runs, per dof, with the two-sided chi-square band per dof."""

    statistic: str
    nees_per_dof: float
    band: tuple[float, float]
    dof: int
    runs: int

    @property
    def inside(self) -> bool:
        return self.band[0] <= self.nees_per_dof <= self.band[1]


def chi2_band(dof: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided ``confidence`` band of chi2(dof) / dof."""
    tail = 0.5 * (1.0 - confidence)
    return chi2_quantile(tail, dof) / dof, chi2_quantile(1.0 - tail, dof) / dof


def _error(mean: SE2 | SE3, truth: SE2 | SE3, point: bool) -> np.ndarray:
    if point:
        return np.asarray(truth.translation, dtype=float) - np.asarray(mean.translation)
    return np.asarray((mean.inverse() @ truth).log(), dtype=float)


def _nees(err: np.ndarray, cov: np.ndarray) -> float:
    return float(err @ np.linalg.solve(cov, err))


def joint_nees(
    store: TransformStore, reference: str, truth: dict[str, SE2 | SE3]
) -> tuple[float, int]:
    """Joint NEES of D_reference,f for every f in ``truth`` (true D_reference,f), and its dof."""
    frames = list(truth)
    means, cov = store.joint_relations(reference, frames)
    err = np.concatenate(
        [_error(m, truth[f], store.is_point(f)) for f, m in zip(frames, means, strict=True)]
    )
    return _nees(err, cov), err.size


def relative_joint_nees(
    store: TransformStore, odom: str, truth_in_odom: dict[str, SE2 | SE3]
) -> tuple[float, int]:
    """Joint NEES of every beacon relative to the first one (module docstring) and its dof."""
    frames = list(truth_in_odom)
    first, others = frames[0], frames[1:]
    if not others:
        return 0.0, 0
    if not store.is_point(first):
        t0 = truth_in_odom[first]
        return joint_nees(store, first, {f: t0.inverse() @ truth_in_odom[f] for f in others})
    means, cov = store.joint_relations(odom, frames)
    sizes = [
        m.translation.size if store.is_point(f) else np.size(m.log())
        for f, m in zip(frames, means, strict=True)
    ]
    d = means[0].translation.size
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    errs = []
    rows = []
    e0 = _error(means[0], truth_in_odom[first], True)
    for i, f in enumerate(others, start=1):
        ei = _error(means[i], truth_in_odom[f], True) if store.is_point(f) else None
        if ei is None:  # a full pose: its translation error in odom coordinates
            ei = np.asarray(truth_in_odom[f].translation) - np.asarray(means[i].translation)
            rot = np.asarray(means[i].rotation)
        else:
            rot = np.eye(d)
        J = np.zeros((d, offsets[-1]))
        J[:, offsets[i] : offsets[i] + d] = rot  # right perturbation -> odom coordinates
        J[:, :d] -= np.eye(d)
        rows.append(J)
        errs.append(ei - e0)
    J = np.vstack(rows)
    err = np.concatenate(errs)
    return _nees(err, J @ cov @ J.T), err.size


def run_once(
    simulation,
    duration: float,
    estimator_config: EstimatorConfig,
    odometry: Callable[[Any], UncertainTransform],
) -> RunNees:
    """Feed ``duration`` s of ``simulation`` into a new estimator; the run's joint NEES.

    ``odometry(step)`` turns a simulation step into the pose message (an UncertainTransform
    of the base in odom) the estimator takes; readings come as ``step.observations`` whose
    ``transform()`` is D_base,beacon.
    """
    est = Estimator(estimator_config)
    cfg = estimator_config
    readings = 0
    steps = round(duration * simulation.config.rate)
    for _ in range(steps):
        step = simulation.step()
        est.odometry(odometry(step), step.stamp)
        for ob in step.observations:
            est.observe(cfg.base_frame, ob.beacon, ob.transform(), step.stamp)
            readings += 1
    truth_all = simulation.beacon_truth_in_odom()
    seen = [b for b in simulation.beacon_names if est.store.has_frame(b)]
    truth = {b: truth_all[b] for b in seen}
    absolute, absolute_dof = joint_nees(est.store, cfg.odom_frame, truth)
    relative, relative_dof = relative_joint_nees(est.store, cfg.odom_frame, truth)
    return RunNees(absolute, absolute_dof, relative, relative_dof, readings)


def summarize(runs: Iterable[RunNees], confidence: float = 0.95) -> list[ConsistencySummary]:
    """The relative and absolute summaries of independent runs (sum of NEES / sum of dof)."""
    runs = list(runs)
    out = []
    for name in ("relative", "absolute"):
        total = sum(getattr(r, name) for r in runs)
        dof = sum(getattr(r, f"{name}_dof") for r in runs)
        out.append(
            ConsistencySummary(name, total / dof, chi2_band(dof, confidence), dof, len(runs))
        )
    return out


@dataclass(frozen=True)
class Case:
    """One scene of a consistency study: the simulator's defaults, changed as named.

    ``sensor_scale`` / ``motion_scale`` multiply the standard deviations of the readings
    (range_sigma0, range_sigma_slope, bearing_sigma, yaw_sigma, elevation_sigma) and of the
    motion (the k_* variance rates are multiplied by the square). ``reading_model``:
    ``"range_bearing"`` gives the estimator the simulator's noise law for the base frame's
    readings, ``"as_given"`` takes the readings' covariances as the simulator reports them.
    """

    dim: int = 2
    full_pose_fraction: float = 0.0
    observation_rate: float = 4.0
    sensor_scale: float = 1.0
    motion_scale: float = 1.0
    reading_model: str = "range_bearing"

    def label(self) -> str:
        kind = (
            "full-pose"
            if self.full_pose_fraction >= 1.0
            else (
                "position-only"
                if self.full_pose_fraction <= 0.0
                else f"{self.full_pose_fraction:g} full"
            )
        )
        return (
            f"{self.dim}D {kind} {self.observation_rate:g} Hz sensor x{self.sensor_scale:g} "
            f"motion x{self.motion_scale:g} {self.reading_model}"
        )

    def sim_config(self, seed: int) -> SimConfig:
        d = SimConfig()
        s, m2 = self.sensor_scale, self.motion_scale**2
        return replace(
            d,
            seed=seed,
            full_pose_fraction=self.full_pose_fraction,
            observation_rate=self.observation_rate,
            range_sigma0=d.range_sigma0 * s,
            range_sigma_slope=d.range_sigma_slope * s,
            bearing_sigma=d.bearing_sigma * s,
            yaw_sigma=d.yaw_sigma * s,
            k_along=d.k_along * m2,
            k_lateral=d.k_lateral * m2,
            k_turn=d.k_turn * m2,
            k_drift=d.k_drift * m2,
        )

    def simulation(self, seed: int) -> Simulation | Simulation3D:
        if self.dim == 2:
            return Simulation(self.sim_config(seed))
        spatial = SpatialConfig()
        spatial = replace(spatial, elevation_sigma=spatial.elevation_sigma * self.sensor_scale)
        return Simulation3D(self.sim_config(seed), spatial)

    def estimator_config(self, simulation: Simulation | Simulation3D) -> EstimatorConfig:
        c = simulation.config
        models = {}
        if self.reading_model == "range_bearing":
            elevation = (
                cast(Simulation3D, simulation).spatial.elevation_sigma if self.dim == 3 else None
            )
            models[c.base_frame] = RangeBearingModel(
                c.range_sigma0, c.range_sigma_slope, c.bearing_sigma, elevation
            )
        elif self.reading_model != "as_given":
            raise ValueError(
                f"reading_model: 'range_bearing' or 'as_given', not {self.reading_model!r}"
            )
        return EstimatorConfig(
            dim=self.dim,
            base_frame=c.base_frame,
            odom_frame=c.odom_frame,
            output_frame=c.odom_frame,
            reading_models=models,
        )


def run_case(case: Case, seeds: Iterable[int], duration: float) -> list[RunNees]:
    """One run of ``duration`` s per seed (each seed its own scene and noise)."""
    out = []
    for seed in seeds:
        sim = case.simulation(seed)
        out.append(
            run_once(sim, duration, case.estimator_config(sim), lambda s: s.odometry_transform())
        )
    return out
