"""Sync requests between fleet nodes: what a node asks for and what it answers (no ROS).

Each node announces, every announce period, the ids it holds (per robot, inclusive seq
ranges; :func:`announcement`). A node that reads an announcement asks its sender for the ids
it lacks (:meth:`SyncPlanner.wanted`: the announced ranges minus those it holds and those it
asked for within ``retry`` s, at most ``max_request`` ids); the sender answers with those
measurements, each answer one ordinary batch (:meth:`SyncPlanner.answer`). Every node keeps every
measurement it holds (the estimator's log), so any node can answer for any robot, a robot's
own earlier measurements included (a node that restarted without its log gets them back).
Ids are asked for only ``retry`` s after they were first announced (the live batches have had
that long to arrive), and a lost request or answer is asked for again ``retry`` s later.
Duplicates are idempotent by id in the estimator, so an answer that crosses a live batch
counts nothing twice.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from orasis_uncertainty.estimation.fleet import FleetEstimator, FleetInputError
from orasis_uncertainty.estimation.fleet_wire import (
    EVERY_NODE,
    MAX_RECORDS,
    SyncMessage,
    encode_records,
)

__all__ = [
    "MAX_ANNOUNCED_RANGES",
    "SyncPlanner",
    "announcement",
    "range_count",
    "subtract",
]

#: Most ranges announced per robot (the first ones, lowest ids first): a log with more gaps
#: than that announces the rest at a later round, once the first gaps are filled.
MAX_ANNOUNCED_RANGES = 64

Ranges = list[tuple[int, int]]


def subtract(a: Sequence[tuple[int, int]], b: Sequence[tuple[int, int]]) -> Ranges:
    """The ids of the sorted, disjoint inclusive ranges ``a`` that are not in ``b`` (sorted,
    disjoint), as ranges. Cost: linear in the ranges."""
    out: Ranges = []
    j = 0
    for first, last in a:
        lo = first
        while j < len(b) and b[j][1] < lo:
            j += 1
        k = j
        while k < len(b) and b[k][0] <= last:
            if b[k][0] > lo:
                out.append((lo, b[k][0] - 1))
            lo = max(lo, b[k][1] + 1)
            k += 1
        if lo <= last:
            out.append((lo, last))
    return out


def range_count(ranges: Sequence[tuple[int, int]]) -> int:
    """How many ids the ranges hold."""
    return sum(last - first + 1 for first, last in ranges)


def _merge(ranges: Sequence[tuple[int, int]]) -> Ranges:
    out: Ranges = []
    for first, last in sorted(ranges):
        if out and first <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], last))
        else:
            out.append((first, last))
    return out


def announcement(est: FleetEstimator, sender: int) -> SyncMessage:
    """The announcement of what ``est`` holds: per robot its held ranges (at most
    :data:`MAX_ANNOUNCED_RANGES`)."""
    ranges = []
    for r in est.config.robots:
        for first, last in est.held_ranges(r)[:MAX_ANNOUNCED_RANGES]:
            ranges.append((int(r), first, last))
    return SyncMessage("announce", int(sender), EVERY_NODE, tuple(ranges))


class SyncPlanner:
    """A node's side of sync: the requests it sends and the answers it gives.

    ``max_request``: most ids asked for in one request and sent in one answer; ``retry`` [s]:
    ids asked for are not asked for again before that (the answer is on its way);
    ``max_batch``: most records per answer batch.
    """

    def __init__(self, robot: int, max_request: int, retry: float, max_batch: int) -> None:
        if not (max_request >= 1 and max_batch >= 1 and math.isfinite(retry) and retry >= 0):
            raise FleetInputError(
                f"sync: max_request {max_request}, max_batch {max_batch} must be >= 1 and "
                f"retry {retry} finite and >= 0"
            )
        self.robot = int(robot)
        self.max_request = int(max_request)
        self.retry = float(retry)
        self.max_batch = min(int(max_batch), MAX_RECORDS)
        self._asked: dict[int, list[tuple[float, int, int]]] = {}  # robot -> (time, first, last)
        #: per announcer, its announcements (time, ranges by robot) of the last ``retry`` s
        #: and the newest one before
        self._heard: dict[int, list[tuple[float, dict[int, Ranges]]]] = {}

    def wanted(self, est: FleetEstimator, announced: SyncMessage, now: float) -> SyncMessage | None:
        """The request to send to the announcer: the ids it held ``retry`` s before ``now``
        [s] (its newest announcement at least that old: what it sends live has had that long
        to arrive) that ``est`` lacks and that were not asked for within ``retry`` s, at most
        ``max_request`` (lowest ids first); None if there are none. The ids are noted as asked
        for at ``now``."""
        if announced.kind != "announce" or announced.sender == self.robot:
            return None
        fresh: dict[int, Ranges] = {}
        for robot, first, last in announced.ranges:
            if robot in est.received_by_robot:  # ids of a robot outside the fleet are ignored
                fresh.setdefault(int(robot), []).append((int(first), int(last)))
        history = self._heard.setdefault(int(announced.sender), [])
        history.append((now, fresh))
        old = [k for k, (t, _r) in enumerate(history) if now - t >= self.retry]
        if not old:
            return None
        del history[: old[-1]]
        by_robot = history[0][1]
        budget = self.max_request
        out: list[tuple[int, int, int]] = []
        for robot in sorted(by_robot):
            if budget <= 0:
                break
            asked = [(a, b) for t, a, b in self._asked.get(robot, []) if now - t < self.retry]
            self._asked[robot] = [e for e in self._asked.get(robot, []) if now - e[0] < self.retry]
            lack = subtract(_merge(by_robot[robot]), est.held_ranges(robot))
            lack = subtract(lack, _merge(asked))
            for first, last in lack:
                if budget <= 0:
                    break
                last = min(last, first + budget - 1)
                out.append((robot, first, last))
                self._asked[robot].append((now, first, last))
                budget -= last - first + 1
        if not out:
            return None
        return SyncMessage("request", self.robot, int(announced.sender), tuple(out))

    def answer(self, est: FleetEstimator, request: SyncMessage) -> list[SyncMessage]:
        """The answers to a request addressed to this node: the measurements it holds of the
        ranges asked for (at most ``max_request``), in batches of ``max_batch`` records of
        one robot each; [] for a request to another node."""
        if request.kind != "request" or request.target != self.robot:
            return []
        budget = self.max_request
        batches: list[SyncMessage] = []
        for robot, first, last in request.ranges:
            if budget <= 0 or robot not in est.received_by_robot:
                continue
            records = est.records(robot, first, min(last, first + budget - 1))
            budget -= len(records)
            for i in range(0, len(records), self.max_batch):
                batch = encode_records(robot, records[i : i + self.max_batch])
                batches.append(SyncMessage("answer", self.robot, request.sender, (), batch))
        return batches
