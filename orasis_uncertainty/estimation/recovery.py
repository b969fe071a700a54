"""The estimator's recovery from unmodelled motion (a wheel slip, a kidnap).

:class:`Recovery` is a base of :class:`~.estimator.Estimator`: gated observations are kept as
candidates (:class:`GatedReading`), carried along with the odometry, and re-applied after one
extra process-noise step of the base when they agree on one base offset (the joint
compatibility test; the rules and costs are in the :mod:`.estimator` docstring). The state it
reads and writes (``_pending``, ``_accepted_seq``, the store) is made by
``Estimator._new_epoch``.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable

import numpy as np

from orasis_uncertainty.estimation.config import EstimatorConfig, Outcome
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.store import RelationResult, TransformStore
from orasis_uncertainty.uncertainty.statistics import chi2_quantile
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = ["RECOVERY_MAX_READINGS", "GatedReading", "Recovery", "is_point"]

#: At most this many gated observations are kept for a recovery (the newest ones): bounds the
#: cost of the joint test (one copy of the store and a few updates per pass) and of carrying
#: them along with the odometry.
RECOVERY_MAX_READINGS = 8

#: Name of the trial frame of the joint compatibility test (only in a copy of the store).
_TRIAL_FRAME = "__recovery_trial__"

#: Standard deviations of the (diffuse) prior of the base-pose offset in the joint test, per
#: translation axis [m] and rotation axis [rad]. The prior is centred on the previous pass's
#: estimate, so its pull on the test statistic is of the order of (offset sigma / prior
#: sigma)^2, i.e. ~1e-4 for a 0.1 m / 0.01 rad well-determined offset: the test is that of a
#: free offset.
_TRIAL_SIGMA_T = 10.0
_TRIAL_SIGMA_R = 1.0

#: Passes of the joint test (each relinearizes every reading at the previous pass's offset).
_TRIAL_PASSES = 3


class GatedReading:
    """A gated observation kept as a recovery candidate: D_base,beacon at the base pose of its
    time, and ``motion`` = D_base_then,base_now accumulated from the odometry since (None
    while the base has not moved)."""

    __slots__ = ("beacon", "motion", "relation", "seq", "stamp")

    def __init__(self, beacon: str, relation: UncertainTransform, stamp: float, seq: int) -> None:
        self.beacon = beacon
        self.relation = relation
        self.stamp = stamp
        self.seq = seq  # accepted observations before it (Estimator._accepted_seq)
        self.motion: UncertainTransform | None = None


def is_point(ut: UncertainTransform, dim: int) -> bool:
    """A position-only relation: information form with exactly zero rotation rows."""
    if not ut.is_partial:
        return False
    return not np.any(np.asarray(ut.information)[dim:, :])


class Recovery:
    """Recovery candidates and the joint compatibility test (a base class: the state is the
    estimator's)."""

    config: EstimatorConfig
    store: TransformStore
    accepted: Counter[str]
    warnings: Counter[str]
    version: int
    _pending: list[GatedReading]
    _accepted_seq: int
    reject: Callable[..., Outcome]
    _store_add: Callable[..., RelationResult]
    _gated: Callable[..., Outcome]
    _commit_time: Callable[..., None]

    def _prune_pending(self, stamp: float) -> None:
        """Forget candidates older than ``recovery_span`` before ``stamp`` (and all but the
        newest ``RECOVERY_MAX_READINGS``)."""
        oldest = stamp - self.config.recovery_span
        pending = [g for g in self._pending if g.stamp >= oldest]
        self._pending = pending[-RECOVERY_MAX_READINGS:]

    def _carry_pending(self, increment: UncertainTransform, stamp: float) -> None:
        """The base moved by ``increment``: extend every candidate's motion since its time."""
        self._prune_pending(stamp)
        for g in self._pending:
            if g.motion is None:
                g.motion = increment
            else:
                g.motion = g.motion.compound(increment, method="first_order")

    def _carried(self, g: GatedReading) -> UncertainTransform:
        """A candidate as a relation from the current base: D_now,beacon = M^-1 o D_then,beacon
        (first order; the odometry noise of M is added to the reading's, i.e. treated as
        independent of the base's current error: the conservative side)."""
        z = g.relation
        if g.motion is None:
            return z
        out = g.motion.inverse().compound(z, method="first_order")
        d = self.config.dim
        if is_point(z, d):  # keep a point a point (clear round-off in the rotation rows)
            info = np.zeros_like(np.asarray(out.information))
            info[:d, :d] = np.asarray(out.information)[:d, :d]
            info[:d, :d] = 0.5 * (info[:d, :d] + info[:d, :d].T)
            out = UncertainTransform.from_information(out.mean, info)
        return out

    def _joint_test(
        self,
        readings: list[tuple[str, UncertainTransform]],
        start: SE2 | SE3,
        bound: float = math.inf,
    ) -> tuple[float, int, UncertainTransform] | None:
        """One pass of the joint compatibility test in a copy of the store.

        A trial frame X = base o Exp(offset), offset ~ N(Log(start), diffuse), takes every
        reading ungated; the sum of their sequential squared innovations is the joint
        squared innovation of all readings (chain rule of the Gaussian likelihood), which,
        with the offset's prior diffuse, is the squared residual after the best offset (the
        store's joint covariance of the map, correlations included). Returns (chi^2, summed
        reading dof, D_base,X after the readings) or None if a reading does not update or the
        partial sum exceeds ``bound`` (the sum only grows)."""
        cfg = self.config
        trial = self.store.copy()
        n = 3 if cfg.dim == 2 else 6
        d = cfg.dim
        prior = np.empty(n)
        prior[:d] = _TRIAL_SIGMA_T**2
        prior[d:] = _TRIAL_SIGMA_R**2
        trial.add_relation(
            cfg.base_frame, _TRIAL_FRAME, UncertainTransform(start, np.diag(prior)), gate=False
        )
        chi2 = 0.0
        dof = 0
        for beacon, z in readings:
            r = trial.add_relation(_TRIAL_FRAME, beacon, z, gate=False)
            if r.kind != "update" or not math.isfinite(r.distance2):
                return None
            chi2 += float(r.distance2)
            dof += int(r.dof)
            if chi2 > bound:
                return None
        return chi2, dof, trial.relation(cfg.base_frame, _TRIAL_FRAME)

    def _compatible(
        self, readings: list[tuple[str, UncertainTransform]]
    ) -> tuple[float, float, int, UncertainTransform] | None:
        """The joint compatibility test of ``readings``: (chi^2, threshold, dof, offset
        D_base,X) if they agree on one base offset, else None. The first pass linearizes at
        the current base, later ones at the previous pass's offset (up to ``_TRIAL_PASSES``,
        until the offset moves by less than 1 % of its standard deviation); a later pass
        stops as soon as its partial sum exceeds the threshold."""
        cfg = self.config
        start = SE2.identity() if cfg.dim == 2 else SE3.identity()
        first = self._joint_test(readings, start)
        if first is None:
            return None
        chi2, reading_dof, offset = first
        dof = reading_dof - (3 if cfg.dim == 2 else 6)
        if dof < 1:
            return None
        threshold = chi2_quantile(cfg.recovery_probability, dof)
        for _ in range(_TRIAL_PASSES - 1):
            step = (start.inverse() @ offset.mean).log()
            if float(step @ np.linalg.solve(offset.cov, step)) < 1e-4:
                break
            start = offset.mean
            again = self._joint_test(readings, start, threshold)
            if again is None:
                return None
            chi2, _, offset = again
        return (chi2, threshold, dof, offset) if chi2 <= threshold else None

    def _try_recovery(self, key: tuple, stamp: float, reset: bool) -> Outcome | None:
        """Recover from unmodelled motion if gated candidates agree (:mod:`.estimator`).

        Candidate sets: all kept candidates (the most evidence), else those gated since the
        last accepted observation (an older candidate, gated by chance or before a slip that
        came between, breaks the premise of one offset since the oldest reading, while the
        observations accepted until the slip agreed with the estimate). A set needs
        ``recovery_min_beacons`` distinct beacons and a residual of at least one dof; it
        passes if its squared residual after the best offset is within
        ``chi2_quantile(recovery_probability, sum(dof) - pose dof)``. Consecutive tests while
        nothing is accepted are of nested sets (each a superset of the previous one until
        the span or ``RECOVERY_MAX_READINGS`` drops old candidates), so readings that do not
        agree are not given one chance per reading to agree by chance.

        Admission: the base takes one unmodelled-motion step ``N(d, d d^T + P)`` (d, P: the
        offset's posterior mean and covariance; the covariance is the offset's posterior
        second moment, so the old pose lies within one standard deviation of the step along
        d, and the step's mean relinearizes the updates at the joint optimum, as the IEKF
        relinearizes at its iterate; linearized at the old pose a 0.3 rad offset leaves ~0.2 m
        of second-order error at 4.5 m, beyond the gate of 5 cm readings). Then every
        candidate (the passing set first, then any older ones) is re-applied through the
        normal gated update. Returns the outcome of the current observation, or None.
        """
        cfg = self.config
        pending = self._pending
        if len({g.beacon for g in pending}) < cfg.recovery_min_beacons:
            return None
        store = self.store
        if any(not store.has_frame(g.beacon) for g in pending):
            return None
        readings = [(g.beacon, self._carried(g)) for g in pending]
        used = len(readings)
        current = used - 1  # the current observation is the newest candidate
        test = self._compatible(readings)
        if test is None:
            first = next(i for i, g in enumerate(pending) if g.seq == self._accepted_seq)
            recent = {g.beacon for g in pending[first:]}
            if first == 0 or len(recent) < cfg.recovery_min_beacons:
                return None
            test = self._compatible(readings[first:])
            if test is None:
                return None
            used = len(readings) - first
            readings = readings[first:] + readings[:first]
            current = used - 1
        chi2, threshold, dof, offset = test
        delta = offset.mean.log()
        Q = np.outer(delta, delta) + offset.cov
        Q = 0.5 * (Q + Q.T)
        self._pending = []
        self.version += 1
        self.warnings["recovery"] += 1
        admitted = 0
        results = {}
        try:
            store.advance(cfg.base_frame, UncertainTransform(offset.mean, Q), stamp=stamp)
            for n, (beacon, z) in enumerate(readings):
                results[n] = self._store_add(cfg.base_frame, beacon, z, stamp)
                admitted += bool(results[n].accepted)
        except ValueError as exc:
            return self.reject("store_error", f"recovery: {exc}")
        last = results[current]
        beacon = readings[current][0]
        if not last.accepted:
            self.warnings["recovered_observation"] += admitted
            return self._gated(last, beacon, reset)
        self.warnings["recovered_observation"] += admitted - 1
        self._commit_time(key, stamp)
        self.accepted["observation"] += 1
        self._accepted_seq += 1
        detail = (
            f"{used} of {len(pending)} gated readings agree on one base offset (chi^2 "
            f"{chi2:.3g} <= {threshold:.3g}, dof {dof}; offset "
            f"{np.array2string(delta, precision=3)}); {admitted} of {len(pending)} re-applied"
        )
        d2 = float(last.distance2)
        return Outcome(True, "recovery", detail, beacon, None if math.isnan(d2) else d2, reset)
