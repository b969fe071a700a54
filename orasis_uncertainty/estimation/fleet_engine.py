"""The fleet node's estimator side, without ROS: what a fleet node does with its robot's
inputs and the fleet's messages (``ros.fleet_node`` translates; docs/fleet.md).

:class:`FleetEngine` holds the node's :class:`~.fleet.FleetEstimator`, its outbox of own
inputs, its sync planner and the node's policy (when to number its own measurements, which
robots to wait for, when to rebuild a stale map). It takes *operations* (:meth:`own`,
:meth:`batch`, :meth:`sync`, :meth:`announce`, :meth:`housekeeping`, :meth:`flush`,
:meth:`save`, :meth:`shutdown_save`, and reads of the estimator) whose arguments and results
are plain values (measurements, bytes, numbers), and reports what the node must do through
one callable ``emit(kind, *payload)``:

- ``("own", record)``: an own measurement, numbered and accepted, to send (its wire record);
- ``("sync", kind, data)``: a sync message to publish (``kind``: announce, request, answer);
- ``("beacons", stamp, names, means, covs)``: the map of a periodic solve to publish
  (means (L, 2) m, covariances (L, 2, 2) m^2, in the world frame);
- ``("refuse", reason, detail)``: an input refused (the node counts and logs it);
- ``("log", text)``: an information line for the node's log.

:func:`serve` runs an engine in a child process (``multiprocessing``, spawn context), fed by
the node over a pipe: each message ``(op, call_id, args)``; each answer a list of outputs,
then the engine's :meth:`FleetEngine.values` and, for a call, ``("reply", call_id, ok,
value)``. The child runs the housekeeping and the announcements on its own clock and sends
its outputs at most every ``OUTPUT_PERIOD`` s (a reply at once). It ignores SIGINT and SIGTERM
(the node stops it: it saves, then sends ``stop``) and ends when the pipe closes (the node
gone), so it never outlives the node. It runs under SCHED_BATCH (:func:`batch_scheduling`),
so that the node's messages waking it do not preempt the node.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

from orasis_uncertainty.estimation.fleet import (
    FleetConfig,
    FleetEstimator,
    FleetInputError,
    FleetLogFull,
    Measurement,
)
from orasis_uncertainty.estimation.fleet_log import load_fleet_log, save_fleet_log
from orasis_uncertainty.estimation.fleet_outbox import FleetOutbox
from orasis_uncertainty.estimation.fleet_sync import SyncPlanner, announcement
from orasis_uncertainty.estimation.fleet_wire import (
    SyncMessage,
    WireFormatError,
    canonical,
    decode_batch,
    decode_sync,
    encode_record,
    encode_sync,
)

__all__ = [
    "HOUSEKEEPING_PERIOD",
    "OUTPUT_PERIOD",
    "EngineSettings",
    "FleetEngine",
    "batch_scheduling",
    "serve",
]

#: the longest time [s] the child keeps its outputs and a changed values snapshot before
#: sending them (a reply goes at once)
OUTPUT_PERIOD = 0.05

#: the period [s] of the engine's housekeeping in the child (the node's timer's, otherwise)
HOUSEKEEPING_PERIOD = 0.1

#: the share of ``max_log`` at which the engine logs that the log is filling up (once)
LOG_FILL_WARNING = 0.9

Emit = Callable[..., None]


@dataclasses.dataclass(frozen=True)
class EngineSettings:
    """The node parameters the engine uses (names and units as the node's parameters)."""

    robot: int
    config: FleetConfig
    log_file: str = ""
    reorder_delay: float = 0.5
    max_batch: int = 500
    max_sync: int = 5000
    sync_retry: float = 2.0
    silent_after: float = 10.0
    rebuild_delay: float = 1.0
    join_wait: float = 2.0
    #: the period [s] of announcements made by :func:`serve` itself (0: none)
    announce_period: float = 1.0
    #: keep (sender, first seq, records, time.monotonic()) of every ingested batch (benches)
    record_applied: bool = False


class FleetEngine:
    """One fleet node's estimator and policy (see the module docstring). Not thread-safe:
    the node calls it from one thread at a time."""

    def __init__(self, settings: EngineSettings, emit: Emit) -> None:
        """Load ``log_file`` if it exists (ValueError naming the file if it is refused or
        cannot be read; the file is left as it is)."""
        self.settings = s = settings
        self.robot = int(s.robot)
        self._emit = emit
        self.est = self._load_log(s.config, s.log_file)
        self.outbox = FleetOutbox(float(s.reorder_delay))
        self.next_seq = self.est.next_seq(self.robot)
        last_own = self.est.measurement(self.robot, self.next_seq - 1)
        if last_own is not None:  # restarted from the log: its stream goes on after that
            self.outbox.released_until = float(last_own.stamp)
        self._started = time.monotonic()
        self._joined = False
        self._heard_announcement = False
        self._warned_log_fill = False
        self._announced_next = 0  # one past the highest id of this robot others announced
        self._last_heard = dict.fromkeys(s.config.robots, self._started)
        self._last_late = self._started
        self.sync_planner = SyncPlanner(
            self.robot, int(s.max_sync), float(s.sync_retry), int(s.max_batch)
        )
        self.traffic: Counter[str] = Counter()
        self.applied: list[tuple[int, int, int, float]] | None = [] if s.record_applied else None

    def _load_log(self, config: FleetConfig, log_file: str) -> FleetEstimator:
        if not log_file:
            return FleetEstimator(config)
        tmp = log_file + ".tmp"
        if os.path.isfile(tmp):  # a save cut short: the file itself is the last whole one
            os.remove(tmp)
        if not os.path.exists(log_file):
            return FleetEstimator(config)
        try:
            est = load_fleet_log(log_file, config)
        except OSError as exc:
            raise ValueError(f"log_file {log_file}: {exc}") from None
        self._emit("log", f"loaded {est.log_size} measurements from {log_file} "
                   f"({est.rebuilds} rebuilds)")  # fmt: skip
        return est

    def _refuse(self, reason: str, detail: str) -> None:
        self._emit("refuse", reason, detail)

    # -- own inputs ------------------------------------------------------------------------

    def own(self, m: Measurement) -> None:
        """Hold one own input (its seq is set at release); refused ``late`` if its stamp is
        behind what was released."""
        if not self.outbox.push(m):
            return self._refuse("late", f"stamp {m.stamp} is behind the released stream")
        if self._joined:
            self._release(flush=False)

    def _join(self) -> None:
        """Start numbering own measurements: after the ids of this robot held here and those
        the others announced (a node restarted without its whole log goes on after them)."""
        if self._joined:
            return
        self._joined = True
        self.next_seq = max(self.next_seq, self.est.next_seq(self.robot), self._announced_next)
        self._emit("log", f"robot {self.robot} numbers its measurements from {self.next_seq}")

    def _release(self, flush: bool, send: bool = True) -> None:
        """Number the due own measurements, apply the accepted ones, emit them to send."""
        if not self._joined:
            return
        for m in self.outbox.release(flush=flush):
            numbered = canonical(dataclasses.replace(m, seq=self.next_seq))
            try:
                self.est.add(numbered, apply=False)
            except FleetLogFull as exc:
                self._refuse("log_full", str(exc))
                continue
            except FleetInputError as exc:
                self._refuse("bad_input", str(exc))
                continue
            self.next_seq += 1
            if send:
                self._emit("own", encode_record(numbered))
        self._last_heard[self.robot] = time.monotonic()
        self._warn_log_fill()
        self._apply()

    def flush(self) -> None:
        """Release every held own input (the end of a run)."""
        self._join()
        self._release(flush=True)

    # -- the others' batches ---------------------------------------------------------------

    def batch(self, data: bytes) -> None:
        """Decode a batch of the fleet topic and ingest it."""
        try:
            sender, measurements = decode_batch(data)
        except WireFormatError as exc:
            self.traffic["batches_refused"] += 1
            return self._refuse(f"wire_{exc.reason}", exc.detail)
        if sender == self.robot:
            self.traffic["own_batches"] += 1
            return
        self.traffic["batches_received"] += 1
        self.traffic["bytes_received"] += len(data)
        self._ingest(sender, measurements)

    def _ingest(self, sender: int, measurements: Sequence[Measurement]) -> None:
        """Give decoded measurements to the estimator, then apply what is due."""
        est = self.est
        late = est.late_arrivals
        now = time.monotonic()
        heard = set()
        for m in measurements:
            try:
                if est.add(m, apply=False):
                    heard.add(int(m.robot))
            except FleetLogFull as exc:
                self._refuse("log_full", str(exc))
            except FleetInputError as exc:
                self._refuse("bad_measurement", f"robot {sender}: {exc}")
        for r in heard:
            self._last_heard[r] = now
        self._warn_log_fill()
        back = heard - est.waiting
        if back and self.settings.silent_after > 0:  # a silent robot is back: wait for it
            est.set_waiting(est.waiting | back)
        if est.late_arrivals != late:
            self._last_late = now
        self._apply()
        if self.applied is not None and measurements:
            seq0 = int(measurements[0].seq)
            self.applied.append((int(sender), seq0, len(measurements), time.monotonic()))

    def _warn_log_fill(self) -> None:
        """Log once when the measurement log passes LOG_FILL_WARNING of ``max_log`` (at the
        cap new measurements are refused, ``log_full``)."""
        cap = self.est.config.max_log
        if not self._warned_log_fill and self.est.log_size >= LOG_FILL_WARNING * cap:
            self._warned_log_fill = True
            self._emit(
                "log",
                f"the measurement log holds {self.est.log_size} of max_log = {cap} "
                "measurements; at the cap new ones are refused (log_full)",
            )

    def _apply(self) -> None:
        """Apply what the watermark allows (a stale map waits for its rebuild)."""
        self.est.apply_due(rebuild=False)
        self._after_update()

    # -- sync ------------------------------------------------------------------------------

    def _publish_sync(self, message: SyncMessage) -> None:
        self._emit("sync", message.kind, encode_sync(message))

    def announce(self) -> None:
        """Announce the ids held."""
        self._publish_sync(announcement(self.est, self.robot))

    def sync(self, data: bytes) -> None:
        """Take one message of the sync topic: ingest an answer, ask for what an
        announcement tells this node lacks, answer a request addressed to it."""
        try:
            message = decode_sync(data)
            if message.kind == "answer":
                if message.sender == self.robot:
                    return  # our own answer coming back
                sender, measurements = decode_batch(message.batch)
        except WireFormatError as exc:
            self.traffic["sync_refused"] += 1
            return self._refuse(f"sync_{exc.reason}", exc.detail)
        if message.sender == self.robot:
            return  # our own announcement or request
        self.traffic["sync_bytes_received"] += len(data)
        if message.kind == "answer":
            self.traffic["sync_answers_received"] += 1
            return self._ingest(sender, measurements)
        if message.kind == "announce":
            self._heard_announcement = True
            for robot, _first, last in message.ranges:
                if robot == self.robot:
                    self._announced_next = max(self._announced_next, last + 1)
            request = self.sync_planner.wanted(self.est, message, time.monotonic())
            if request is not None:
                self._publish_sync(request)
            return
        for answer in self.sync_planner.answer(self.est, message):
            self._publish_sync(answer)

    def housekeeping(self) -> None:
        """Join (see join_wait); leave silent robots out of the watermark; rebuild a stale
        map rebuild_delay after the last late arrival."""
        s, est = self.settings, self.est
        now = time.monotonic()
        waited = now - self._started
        if not self._joined and (
            (waited >= s.join_wait and self._heard_announcement) or waited >= 10.0 * s.join_wait
        ):
            self._join()
            self._release(flush=False)
        if s.silent_after > 0:
            waiting = {self.robot} | {
                r for r, t in self._last_heard.items() if now - t < s.silent_after
            }
            if waiting != set(est.waiting):
                gone = sorted(set(est.waiting) - waiting)
                if gone:
                    self._emit("log", f"not waiting for silent robots {gone}")
                est.set_waiting(waiting)
                self._apply()
        if est.stale and now - self._last_late >= s.rebuild_delay:
            est.rebuild()
            self._after_update()

    # -- outputs ---------------------------------------------------------------------------

    def _after_update(self) -> None:
        """Emit the map of every periodic solve not published yet, oldest first."""
        for stamp, names, means, cov in self.est.take_solved_maps():
            self._emit("beacons", stamp, list(names), means, cov)

    def values(self) -> dict[str, Any]:
        """The diagnostics of the estimator and the engine: counts as strings, ``traffic``
        (a dict), ``held`` and ``next_seq``."""
        est = self.est
        counts = est.counts()
        values: dict[str, Any] = {f"accepted_{k}": str(v) for k, v in counts["accepted"].items()}
        values.update({f"rejected_{k}": str(v) for k, v in counts["rejected"].items()})
        values["duplicates"] = str(counts["duplicates"])
        values["solves"] = str(counts["solves"])
        values["pending"] = str(counts["pending"])
        values["log_size"] = str(est.log_size)
        values["rebuilds"] = str(est.rebuilds)
        values["checkpoints"] = str(len(est.checkpoint_stamps))
        start = est.last_rebuild_from
        values["last_rebuild_from"] = "log start" if start is None else f"{start:.3f}"
        values["late_arrivals"] = str(est.late_arrivals)
        values["stale"] = str(est.stale).lower()
        values["waiting_for"] = ",".join(str(r) for r in sorted(est.waiting))
        values["landmarks"] = str(len(est.landmarks))
        values["held"] = str(len(self.outbox))
        values["next_seq"] = str(self.next_seq)
        values["traffic"] = dict(self.traffic)
        return values

    # -- the log file ----------------------------------------------------------------------

    def save(self) -> tuple[int, int]:
        """Write the log to ``log_file``: (bytes written, measurements held); OSError if it
        cannot be written, ValueError without a log_file."""
        if not self.settings.log_file:
            raise ValueError("log_file is not set")
        return save_fleet_log(self.settings.log_file, self.est), self.est.log_size

    def shutdown_save(self) -> None:
        """Release the held own inputs into the log (not sent) and save it, if log_file is
        set (OSError if it cannot be written)."""
        if not self.settings.log_file:
            return
        self._join()
        self._release(flush=True, send=False)
        self.save()

    # -- reads -----------------------------------------------------------------------------

    def est_get(self, name: str) -> tuple[bool, Any]:
        """(True, None) if the estimator's ``name`` is callable, else (False, its value)."""
        value = getattr(self.est, name)
        return (True, None) if callable(value) else (False, value)

    def est_call(self, name: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        """The estimator's method ``name`` called with ``args`` and ``kwargs``."""
        return getattr(self.est, name)(*args, **kwargs)

    def applied_times(self) -> list[tuple[int, int, int, float]]:
        """(sender, first seq, records, time.monotonic()) of every ingested batch, if
        recorded (``record_applied``)."""
        return list(self.applied or [])


#: the operations the node may send to a served engine
OPERATIONS = frozenset(
    {
        "own",
        "batch",
        "sync",
        "announce",
        "housekeeping",
        "flush",
        "save",
        "shutdown_save",
        "est_get",
        "est_call",
        "applied_times",
        "values",
    }
)


def batch_scheduling() -> bool:
    """Put this process under the SCHED_BATCH policy (Linux; no privilege needed): the same
    share of the CPU as before, but its wake-ups (a message from the node) do not preempt the
    node's process on a busy core. False where the policy does not exist."""
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_BATCH"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except OSError:
        return False
    return True


def _picklable_error(exc: BaseException) -> BaseException:
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")
    return exc


class _Server:
    """The loop of :func:`serve`: one engine, its clock, its pending outputs."""

    def __init__(self, conn: Any, settings: EngineSettings) -> None:
        self.conn = conn
        self.settings = settings
        self.outputs: list[tuple[Any, ...]] = []
        self.engine = FleetEngine(settings, self.emit)
        self.dirty = False  # the values changed since they were last sent
        now = time.monotonic()
        self.flush_at = math.inf  # when the pending outputs and values go out
        self.next_housekeeping = now + HOUSEKEEPING_PERIOD
        self.next_announce = (
            now + settings.announce_period if settings.announce_period > 0 else math.inf
        )

    def emit(self, *output: Any) -> None:
        self.outputs.append(output)

    def run(self, op: str, args: tuple[Any, ...], call_id: int | None) -> tuple[bool, Any]:
        """One operation; (ok, its value or its error). A job's error (no caller) is counted."""
        self.dirty = True
        try:
            if op not in OPERATIONS:
                raise ValueError(f"unknown operation {op!r}")
            return True, getattr(self.engine, op)(*args)
        except Exception as exc:
            if call_id is None:
                self.emit("refuse", "internal_error", f"{type(exc).__name__}: {exc}")
            return False, _picklable_error(exc)

    def send(self, extra: Sequence[tuple[Any, ...]] = ()) -> bool:
        """Send the pending outputs, the values and ``extra``; False if the pipe closed."""
        message = [*self.outputs, ("values", self.engine.values()), *extra]
        self.outputs, self.dirty, self.flush_at = [], False, math.inf
        try:
            self.conn.send(message)
        except (EOFError, OSError):
            return False
        return True

    def timers(self, now: float) -> None:
        """Run the housekeeping and the announcement when due; note when to send."""
        if now >= self.next_housekeeping:
            self.run("housekeeping", (), None)
            self.next_housekeeping = now + HOUSEKEEPING_PERIOD
        if now >= self.next_announce:
            self.run("announce", (), None)
            self.next_announce = now + self.settings.announce_period
        if (self.outputs or self.dirty) and self.flush_at == math.inf:
            self.flush_at = now + OUTPUT_PERIOD

    def loop(self) -> None:
        """Until ``stop`` or the pipe closes."""
        while True:
            now = time.monotonic()
            self.timers(now)
            if self.flush_at <= now:
                if not self.send():
                    return
                continue
            wait = min(self.next_housekeeping, self.next_announce, self.flush_at) - now
            try:
                if not self.conn.poll(max(0.0, wait)):
                    continue
                op, call_id, args = self.conn.recv()
            except (EOFError, OSError):
                return  # the node is gone
            if op == "stop":
                self.send([("reply", call_id, True, None)])
                return
            ok, value = self.run(op, args, call_id)
            if call_id is not None and not self.send([("reply", call_id, ok, value)]):
                return


def serve(conn: Any, settings: EngineSettings) -> None:
    """The child process: an engine of ``settings`` fed over ``conn`` (a
    multiprocessing Connection) until ``stop`` or until the pipe closes. First message sent:
    ``[("ready", values)]`` or ``[("error", message)]`` (the log file refused). It runs the
    engine's housekeeping every ``HOUSEKEEPING_PERIOD`` s and its announcement every
    ``announce_period`` s itself, and sends its outputs at most every ``OUTPUT_PERIOD`` s
    (a reply at once, after the outputs before it), so that the node is woken rarely."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)  # the node stops this process, not a signal
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    batch_scheduling()
    try:
        server = _Server(conn, settings)
    except ValueError as exc:
        conn.send([("error", str(exc))])
        return
    conn.send([*server.outputs, ("ready", server.engine.values())])
    server.outputs = []
    server.loop()
