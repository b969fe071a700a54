"""The estimator's time policy: per-stream stamp order, time jumps and flood protection.

:class:`TimePolicy` is a base of :class:`~.estimator.Estimator` holding the stamp rules of
the :mod:`.estimator` docstring (bad stamps, evidence of a time jump, out of order, the token
bucket per stream); the state it reads and writes (``_stream_stamps``, ``_buckets``,
``_newest``, ``_jump_evidence``, ``_kinds``) is made by ``Estimator._new_epoch``. Cost: a few
dict look-ups per input; nothing grows with the map.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable

from orasis_uncertainty.estimation.config import EstimatorConfig, Outcome

__all__ = ["PASSED", "TimePolicy", "TokenBucket"]

#: The outcome of a passed stamp check (immutable, so one shared instance).
PASSED = Outcome(True)


class TokenBucket:
    """Token bucket on stamps: ``rate`` tokens/s, capacity ``cap``."""

    __slots__ = ("cap", "last", "rate", "tokens")

    def __init__(self, rate: float, cap: float) -> None:
        self.rate = rate
        self.cap = cap
        self.tokens = cap
        self.last: float | None = None

    def peek(self, stamp: float) -> bool:
        """Whether a token is available at ``stamp`` (does not take it)."""
        tokens = self.tokens
        if self.last is not None and stamp > self.last:
            tokens = min(self.cap, tokens + (stamp - self.last) * self.rate)
        return tokens >= 1.0

    def take(self, stamp: float) -> None:
        if self.last is not None and stamp > self.last:
            self.tokens = min(self.cap, self.tokens + (stamp - self.last) * self.rate)
        if self.last is None or stamp > self.last:
            self.last = stamp
        self.tokens -= 1.0


class TimePolicy:
    """The stamp checks of an estimator's inputs (a base class: the state is the estimator's)."""

    config: EstimatorConfig
    rejected: Counter[str]
    warnings: Counter[str]
    clock: Callable[[], float | None] | None
    version: int
    last_update: float | None
    _stream_stamps: dict[tuple, float]
    _buckets: dict[tuple, TokenBucket]
    _newest: float | None
    _jump_evidence: list[tuple[str, float, bool]]
    _kinds: set[str]
    reject: Callable[..., Outcome]
    _new_epoch: Callable[..., None]

    def _now(self) -> float | None:
        clock = self.clock
        return None if clock is None else clock()

    def _check_time(self, key: tuple, stamp: float, strict: bool) -> Outcome:
        """Stamp rules for one stream (:mod:`.estimator` docstring): bad stamps, time jumps
        (evidence, reset), out of order, flood."""
        cfg = self.config
        if not math.isfinite(stamp):
            return self.reject("non_finite", "stamp is not finite")
        if stamp < 0.0:
            return self.reject("bad_stamp", f"stamp {stamp:.9f} is negative")
        now = self._now()
        if now is not None and stamp > now + cfg.max_stamp_lead:
            return self.reject("bad_stamp", f"stamp {stamp - now:.3g} s ahead of the clock")
        reset = leap = False
        newest = self._newest
        last = self._stream_stamps.get(key)
        if newest is not None and abs(stamp - newest) > cfg.time_jump_threshold:
            ahead = stamp > newest
            vouched = ahead and now is not None and stamp >= now - cfg.time_jump_threshold
            # evidence of a jump back: the input's own stream went back (a queue lagging
            # under overload is late, never older than its stream's last input)
            evidence = ahead or (last is not None and stamp < last)
            if not vouched and not (evidence and self._believe_jump(key[0], stamp, ahead)):
                gap = stamp - newest
                return self.reject(
                    "bad_stamp",
                    f"stamp {gap:+.3g} s from the newest input; a time jump needs "
                    f"{cfg.time_jump_evidence} agreeing inputs",
                )
            if ahead:
                self.warnings["time_leap"] += 1
                leap = True
            else:
                self.warnings["time_jump"] += 1
                self._new_epoch()
                reset = True
                last = None
        if last is not None and (stamp < last or (strict and stamp == last)):
            return self.reject("out_of_order", f"stamp {stamp:.9f} after {last:.9f}")
        bucket = self._bucket(key)
        if not bucket.peek(stamp):
            return self.reject("rate_limited", f"{key[0]} faster than {bucket.rate:g} Hz")
        if reset:
            return Outcome(True, "time_jump", reset=True)
        return Outcome(True, "time_leap") if leap else PASSED

    def _believe_jump(self, kind: str, stamp: float, ahead: bool) -> bool:
        """Add one input to the evidence of a time jump; True once it is enough (module
        docstring), which also clears it."""
        cfg = self.config
        evidence = self._jump_evidence
        if evidence and (
            evidence[0][2] != ahead or abs(stamp - evidence[0][1]) > cfg.time_jump_threshold
        ):
            evidence.clear()  # not the same new timeline: start over
        evidence.append((kind, stamp, ahead))
        del evidence[: -4 * cfg.time_jump_evidence]  # bounded under a one-kind flood
        kinds_needed = 2 if len(self._kinds) > 1 else 1
        if (
            len(evidence) >= cfg.time_jump_evidence
            and len({k for k, _, _ in evidence}) >= kinds_needed
        ):
            evidence.clear()
            return True
        return False

    def _bucket(self, key: tuple) -> TokenBucket:
        """The flood bucket of a stream (a new one is kept only once an input is accepted)."""
        bucket = self._buckets.get(key)
        if bucket is None:
            rate = {
                "odometry": self.config.max_odometry_rate,
                "observation": self.config.max_observation_rate,
            }.get(key[0], self.config.max_relation_rate)
            bucket = TokenBucket(rate, max(2.0, rate * self.config.rate_burst))
        return bucket

    def _commit_time(self, key: tuple, stamp: float) -> None:
        self.version += 1
        bucket = self._buckets.get(key)
        if bucket is None:
            bucket = self._buckets[key] = self._bucket(key)
        bucket.take(stamp)
        self._stream_stamps[key] = stamp
        self._kinds.add(key[0])
        if self._jump_evidence:
            self._jump_evidence.clear()  # the old timeline is alive
        if self._newest is None or stamp > self._newest:
            self._newest = stamp
        if self.last_update is None or stamp > self.last_update:
            self.last_update = stamp
