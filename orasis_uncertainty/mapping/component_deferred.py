"""A window re-solve of a dense component taken off the caller's path: solved on a copy of
the component (now, or on a worker thread), the component's own updates since recorded and
replayed onto the solved copy, and the result handed over at a fixed point (the join).

Why: one Gauss-Newton re-solve of a sliding window costs O((frames + window)^3) (5-15 ms
at 100 beacons) and blocked every observation queued behind the odometry message that made
the keyframe. Deferred, the component keeps answering from its filter state (every update
merged at once, as between re-solves) while the re-solve runs; at the join (the store's next
re-solve, or anything that needs more than the filter updates: a marginalization, a
join of components, a change of gauge, a snapshot, a copy) the component takes the solved
copy with every update since replayed on it, in the same order. The store joins at the
next launch of a re-solve (``resolve_every`` keyframes later) or at the window's close, so a
worker has that many odometry periods for the solve and the replay; a deferred close is
taken over (its keyframes marginalized) at the same point.

Determinism: the result is the solve of the state at the launch followed by the recorded
updates in order, whoever runs which part: the worker replays the updates recorded so far
after its solve, and the join replays the rest. It does not depend on the timing of the
thread, so ``deferred`` (solved at the launch, replayed at the join, no thread) and
``background`` (worker thread) give bitwise the same answers (test_store_window_deferred.py).
The answers differ from ``inline`` by where the relinearization lands: the updates between
a keyframe and the next are merged by the filter at the old linearization and then again at
the re-solved one at the join (not twice as information: the replay starts from the solved
state, which does not contain them).

Recorded (replayable) operations: filter updates, new frames (``augment``) and moves of a
frame that is not the anchor (``advance``). Every other change of the component joins
first (``StochasticMap.settle``).
"""

from __future__ import annotations

import threading
import weakref
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

__all__ = ["PendingSolve", "solve_executor"]

#: s a background worker waits for the next recorded operation before it leaves the rest to
#: the join (a bound on the wait at interpreter exit for a solve never joined)
IDLE_RETURN = 5.0
#: s between a waiting worker's checks that its component still exists (a solve whose
#: component was dropped unjoined frees the one thread this soon)
OWNER_CHECK = 0.1

_EXECUTOR: list[ThreadPoolExecutor] = []
_EXECUTOR_LOCK = threading.Lock()


def solve_executor() -> ThreadPoolExecutor:
    """The process's one worker thread for background re-solves (created on first use)."""
    with _EXECUTOR_LOCK:
        if not _EXECUTOR:
            _EXECUTOR.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="orasis-solve"))
        return _EXECUTOR[0]


def replay(comp: Any, op: tuple) -> None:
    """Apply one recorded operation to ``comp`` (a component without a pending solve)."""
    kind = op[0]
    if kind == "update":
        _, f, sa, sb, max_iter, tol = op
        comp.filter_update(f, sa, sb, None, max_iter, tol)
    elif kind == "augment":
        _, node, sk, G, N, Trel, point = op
        comp.augment(node, sk, G, N, Trel, point)
    elif kind == "advance":
        _, s, M, Q = op
        comp.advance(s, M, Q)
    else:  # pragma: no cover (the three kinds above are all that is recorded)
        raise AssertionError(f"unknown recorded operation {kind!r}")


class PendingSolve:
    """One deferred batch solve of a component (see the module docstring).

    ``clone`` is a copy of the component's state at the launch (its covariance is written
    by the solve); ``ops`` the operations the component recorded since. ``background``
    runs the solve and the replay of the operations recorded so far on
    :func:`solve_executor`'s thread; otherwise the solve runs at once and the replay at the
    join."""

    def __init__(
        self,
        clone: Any,
        factors: list,
        iterations: int,
        tolerance: float,
        capped: bool,
        hidden: list[int] | None,
        background: bool,
        owner: Any = None,
    ) -> None:
        self.clone = clone
        #: the component the solve is for (weakly: a worker whose component is gone stops)
        self._owner = weakref.ref(owner) if owner is not None else None
        self.ops: list[tuple] = []
        self.capped = capped
        self._args = (factors, iterations, tolerance, capped, hidden)
        self._lock = threading.Lock()
        self._recorded = threading.Condition(self._lock)  # an op recorded, or the join
        self._joining = False
        self._replayed = 0  # ops already replayed onto the clone
        self._future: Future | None = None
        self._report: Any = None
        self._error: BaseException | None = None
        if background:
            self._future = solve_executor().submit(self._run)
        else:
            self._solve()

    def _solve(self) -> None:
        factors, iterations, tolerance, capped, hidden = self._args
        try:
            self._report = self.clone.batch_solve(
                factors, iterations, tolerance, capped=capped, hidden=hidden, gil_free=True
            )
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            self._error = exc  # e.g. a singular window: the join keeps the filter state

    def record(self, op: tuple) -> None:
        """Note one operation of the component (replayed onto the clone in this order)."""
        with self._recorded:
            self.ops.append(op)
            self._recorded.notify()

    def _run(self) -> None:
        """The worker: solve, then replay each operation as the component records it, until
        the join (which then has only the last few left to replay on the caller's thread),
        until none came for ``IDLE_RETURN`` s, or until its component is gone.
        Any failure is kept for the join, which then leaves the component's filter state as
        it is (a worker never raises into the caller's thread)."""
        self._solve()
        if self._error is not None:
            return
        try:
            while True:
                with self._recorded:
                    waited = 0.0
                    while not self._joining and self._replayed >= len(self.ops):
                        if waited >= IDLE_RETURN or self._abandoned():
                            return  # the join (if any) replays the rest
                        self._recorded.wait(OWNER_CHECK)
                        waited += OWNER_CHECK
                    if self._joining:
                        return
                    op = self.ops[self._replayed]
                replay(self.clone, op)
                self._replayed += 1
        except Exception as exc:  # kept for the join (see the docstring)
            self._error = exc

    def _abandoned(self) -> bool:
        """The component is gone (dropped unjoined), or the interpreter is shutting down."""
        if self._owner is not None and self._owner() is None:
            return True
        return bool(getattr(threading, "_SHUTTING_DOWN", False))

    def join(self, comp: Any) -> bool:
        """Wait for the solve, replay the rest of the operations onto the clone and hand its
        state to ``comp``. False (``comp`` left as it is: its filter state) when the solve
        failed."""
        with self._recorded:
            self._joining = True
            self._recorded.notify()
        if self._future is not None:
            self._future.result()
        if self._error is not None:
            comp.dirty = True
            return False
        clone = self.clone
        for op in self.ops[self._replayed :]:
            replay(clone, op)
        comp.T, comp.P, comp.point = clone.T, clone.P, clone.point
        comp.nodes, comp.slot = clone.nodes, clone.slot
        comp.updates_since_normalize = clone.updates_since_normalize
        cache = getattr(clone, "_prior_info_cache", None)
        if cache is not None:
            comp._prior_info_cache = cache
        if self.capped and not self._report.converged:
            comp.dirty = True  # as a capped inline solve: the next solve continues
        return True


def clone_for_solve(comp: Any) -> Any:
    """A component of the same class holding a copy of ``comp``'s frames, poses and batch
    history (its covariance is left zero: the solve writes it)."""
    n = comp.size
    c = type(comp)(comp.g, capacity=max(1, n))
    c.nodes = list(comp.nodes)
    c.slot = dict(comp.slot)
    c.point[:n] = comp.point[:n]
    c.T[:n] = comp.T[:n]
    c.anchor = comp.anchor
    c.prior_mode = comp.prior_mode
    c.prior_nodes = list(comp.prior_nodes)
    c.prior_T = comp.prior_T  # replaced, never written in place, while a solve is pending
    c.prior_P = comp.prior_P
    c.factors = list(comp.factors)
    c.history_gen = comp.history_gen
    c.dirty = True
    c.updates_since_normalize = comp.updates_since_normalize
    cache = getattr(comp, "_prior_info_cache", None)
    if cache is not None:
        c._prior_info_cache = cache
    return c
