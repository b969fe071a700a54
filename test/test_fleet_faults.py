"""Fleet faults at library level (``estimation.fleet``, ``fleet_sync``, ``fleet_log``): a
robot's stream reordered or with gaps builds the same map; a silent robot left out and back
later, a flush before a partition heals and a reading placed late all end, by a rebuild from
the measurement log, in the map of one estimator fed everything in order, bit for bit; sync
requests between estimators that each hold a part converge them to the same map; the log
file round-trips and a bad one is refused, left as it is."""

from __future__ import annotations

import dataclasses
import functools
import struct

import numpy as np
import pytest

from orasis_uncertainty.estimation.fleet import (
    FleetEstimator,
    FleetInputError,
    FleetLogFull,
    LandmarkReading,
    Odometry,
    RobotReading,
)
from orasis_uncertainty.estimation.fleet_log import (
    FleetLogFileError,
    load_fleet_log,
    save_fleet_log,
)
from orasis_uncertainty.estimation.fleet_sync import (
    SyncPlanner,
    announcement,
    range_count,
    subtract,
)
from orasis_uncertainty.estimation.fleet_wire import (
    SyncMessage,
    WireFormatError,
    decode_batch,
    decode_sync,
    encode_sync,
)
from orasis_uncertainty.simulation.fleet_scene import FleetSceneConfig, simulate_fleet

ROBOTS = (1, 2, 3)


@functools.cache
def _scene():
    return simulate_fleet(FleetSceneConfig(duration=20.0))


def _config():
    return _scene().fleet_config(ROBOTS, solve_period=4.0, keep_solved_map=True)


def _fed(measurements, **kw) -> FleetEstimator:
    est = FleetEstimator(_config())
    for m in measurements:
        est.add(m, **kw)
    return est


def _state(est: FleetEstimator):
    """The whole map, bit for bit: landmarks, joint covariance, every robot's keyframes."""
    names, mean, cov = est.landmark_map()
    kfs = [est.keyframes(r) for r in ROBOTS]
    return names, mean, cov, kfs, est.counts()["accepted"], est.store.frames()


def _assert_same(a, b):
    assert a[0] == b[0] and a[4] == b[4] and a[5] == b[5]
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    for (ta, pa), (tb, pb) in zip(a[3], b[3], strict=True):
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(pa, pb)


@functools.cache
def _reference():
    return _state(_fed(_scene().measurements))


def test_a_robots_stream_reordered_builds_the_same_map_without_a_rebuild():
    """Every robot's stream shuffled within windows of 30 measurements, the robots
    interleaved at random (seed 11): the contiguous-prefix watermark applies the same
    measurements in the same order, so the map is the same bit for bit."""
    rng = np.random.default_rng(11)
    queues = {}
    for r in ROBOTS:
        mine = [m for m in _scene().measurements if m.robot == r]
        shuffled = []
        for i in range(0, len(mine), 30):
            window = mine[i : i + 30]
            shuffled += [window[k] for k in rng.permutation(len(window))]
        queues[r] = shuffled
    order = []
    while any(queues.values()):
        r = int(rng.choice([k for k, q in queues.items() if q]))
        order.append(queues[r].pop(0))
    est = _fed(order)
    assert est.rebuilds == 0
    _assert_same(_state(est), _reference())


def test_a_gap_in_a_stream_holds_the_map_back_until_it_is_filled():
    ms = _scene().measurements
    two = [m for m in ms if m.robot == 2]
    gap = {(m.robot, m.seq) for m in two[40:90]}
    est = _fed([m for m in ms if (m.robot, m.seq) not in gap])
    assert est.held_ranges(2) == [(0, 39), (90, two[-1].seq)]
    assert est.next_seq(2) == two[-1].seq + 1
    held_back = est.counts()["pending"]
    assert held_back > 0 and est.rebuilds == 0
    for m in two[40:90]:
        est.add(m)
    assert est.rebuilds == 0 and est.counts()["pending"] < held_back
    _assert_same(_state(est), _reference())


def test_a_flush_before_a_partition_heals_is_rebuilt_to_the_same_map():
    """Robot 3's stream stops half way (a partition); the map is queried (a flush); then the
    rest arrives: older than what was applied, it marks the map stale, and the rebuild from
    the log gives the map of everything fed in order."""
    ms = _scene().measurements
    three = [m for m in ms if m.robot == 3]
    cut = {(m.robot, m.seq) for m in three[len(three) // 2 :]}
    est = _fed([m for m in ms if (m.robot, m.seq) not in cut])
    est.landmark_map()  # applies everything buffered, past robot 3's odometry
    assert not est.stale
    for m in three[len(three) // 2 :]:
        est.add(m, apply=False)
    assert est.stale
    est.apply_due()
    assert est.rebuilds == 1 and not est.stale
    _assert_same(_state(est), _reference())


def _solves_one_at_a_time() -> dict[float, tuple]:
    """The map of every periodic solve of an estimator fed the scene one measurement at a
    time (each solve taken as it is made), then flushed."""
    est = FleetEstimator(_config())
    out: dict[float, tuple] = {}
    for m in [*_scene().measurements, None]:
        if m is None:
            est.flush()
        else:
            est.add(m)
        for stamp, *solved in est.take_solved_maps():
            assert stamp not in out
            out[stamp] = tuple(solved)
    return out


def _assert_same_solves(got: list[tuple], want: dict[float, tuple]) -> None:
    assert [m[0] for m in got] == sorted(want)
    for stamp, names, means, covs in got:
        assert names == want[stamp][0]
        np.testing.assert_array_equal(means, want[stamp][1])
        np.testing.assert_array_equal(covs, want[stamp][2])


def test_a_backlog_applied_at_once_gives_the_map_of_every_solve_none_skipped():
    """Everything buffered first, then applied in one go (a node joining late, a worker
    catching up): one map per periodic solve, the same as when fed one at a time."""
    want = _solves_one_at_a_time()
    assert len(want) >= 3
    est = _fed(_scene().measurements, apply=False)
    assert est.take_solved_maps() == []
    est.flush()
    _assert_same_solves(est.take_solved_maps(), want)
    assert est.take_solved_maps() == []


def test_a_rebuild_gives_the_solves_not_taken_yet_or_else_its_latest_again():
    ms = _scene().measurements
    three = [m for m in ms if m.robot == 3]
    cut = {(m.robot, m.seq) for m in three[len(three) // 2 :]}
    est = _fed([m for m in ms if (m.robot, m.seq) not in cut])
    est.landmark_map()  # a flush past robot 3's odometry
    taken = est.take_solved_maps()
    assert taken
    for m in three[len(three) // 2 :]:
        est.add(m, apply=False)
    est.apply_due()  # the rebuild: its replay solves at every period again
    assert est.rebuilds == 1
    again = est.take_solved_maps()
    # nothing newer than what was taken: the rebuilt map's latest solve, once
    assert len(again) == 1 and again[0][0] <= taken[-1][0]
    want = _solves_one_at_a_time()
    _assert_same_solves(again, {again[0][0]: want[again[0][0]]})
    # a rebuild that reaches solves never taken gives each of them once: robot 3 left out
    # after a third of its stream while robots 1 and 2 go on to 12.5 s, then the rest of all
    later = {(m.robot, m.seq) for m in ms if m.stamp >= (6.5 if m.robot == 3 else 12.5)}
    est = FleetEstimator(_config())
    est.set_waiting({1, 2})
    for m in ms:
        if (m.robot, m.seq) not in later:
            est.add(m)
    first = est.take_solved_maps()
    assert [m[0] for m in first] == [t for t in sorted(want) if t < 12.5]
    est.set_waiting(ROBOTS)
    for m in ms:
        if (m.robot, m.seq) in later:
            est.add(m, apply=False)
    assert est.stale
    est.apply_due()
    assert est.rebuilds == 1
    rest = est.take_solved_maps()
    assert rest and rest[0][0] > first[-1][0]
    est.flush()
    rest += est.take_solved_maps()
    _assert_same_solves(rest, {t: want[t] for t in want if t > first[-1][0]})


def test_an_engine_joining_after_several_solve_periods_publishes_every_solve():
    """A fleet node's engine holds its own inputs until it joins; the others' batches and its
    own backlog then cover several solve periods in one application: it emits one beacons
    map per solve, oldest first."""
    from orasis_uncertainty.estimation.fleet_engine import EngineSettings, FleetEngine
    from orasis_uncertainty.estimation.fleet_wire import encode_batch

    emitted: list[tuple] = []
    settings = EngineSettings(robot=1, config=_config(), reorder_delay=0.0, join_wait=1e9)
    engine = FleetEngine(settings, lambda *out: emitted.append(out))
    for r in (2, 3):
        mine = [m for m in _scene().measurements if m.robot == r]
        for i in range(0, len(mine), 50):
            engine.batch(encode_batch(r, mine[i : i + 50]))
    for m in _scene().measurements:
        if m.robot == 1:
            engine.own(dataclasses.replace(m, seq=0))
    assert not [e for e in emitted if e[0] == "beacons"]  # not joined: nothing applied
    engine.flush()
    beacons = [e[1:] for e in emitted if e[0] == "beacons"]
    want = _solves_one_at_a_time()
    del want[max(want)]  # made by the estimator's end-of-run flush only (past the watermark)
    assert len(want) >= 3
    _assert_same_solves(beacons, want)


def test_an_engine_warns_once_as_the_log_fills_and_refuses_past_the_cap_as_log_full():
    """max_log 100: one log line when 90 measurements are held, then the others' and the
    node's own measurements past the cap are refused, reason log_full, the log at 100."""
    from orasis_uncertainty.estimation.fleet_engine import EngineSettings, FleetEngine
    from orasis_uncertainty.estimation.fleet_wire import encode_batch

    emitted: list[tuple] = []
    config = dataclasses.replace(_config(), max_log=100)
    settings = EngineSettings(robot=1, config=config, reorder_delay=0.0, join_wait=1e9)
    engine = FleetEngine(settings, lambda *out: emitted.append(out))
    two = [m for m in _scene().measurements if m.robot == 2]
    for i in range(0, 95, 5):
        engine.batch(encode_batch(2, two[i : i + 5]))
    warnings = [e for e in emitted if e[0] == "log" and "max_log" in e[1]]
    assert len(warnings) == 1 and "90 of max_log = 100" in warnings[0][1]  # at batch 18
    engine.batch(encode_batch(2, two[95:110]))
    for m in [m for m in _scene().measurements if m.robot == 1][:3]:
        engine.own(dataclasses.replace(m, seq=0))
    engine.flush()
    assert engine.est.log_size == 100
    refused = [e[1] for e in emitted if e[0] == "refuse"]
    assert refused and set(refused) == {"log_full"}
    assert len([e for e in emitted if e[0] == "log" and "max_log" in e[1]]) == 1


def test_a_silent_robot_left_out_then_back_ends_in_the_same_map():
    """Robot 2 drops out after a third of its stream: the watermark is set to wait for robots
    1 and 3 only, so their map goes on (solves made); robot 2 comes back with the rest of its
    stream: a rebuild (once, with the caller's policy) gives the map of everything."""
    ms = _scene().measurements
    two = [m for m in ms if m.robot == 2]
    cut = len(two) // 3
    later = {(m.robot, m.seq) for m in two[cut:]}
    est = FleetEstimator(_config())
    for m in ms:
        if (m.robot, m.seq) not in later:
            est.add(m)
    solves_waiting = est.solves
    est.set_waiting({1, 3})
    est.apply_due()
    assert est.solves > solves_waiting  # the others' map goes on without robot 2
    est.set_waiting(ROBOTS)
    for m in two[cut:]:
        est.add(m, apply=False)
        est.apply_due(rebuild=False)
    assert est.stale and est.rebuilds == 0
    est.apply_due()
    assert est.rebuilds == 1
    _assert_same(_state(est), _reference())


def test_a_rebuild_starts_from_the_newest_checkpoint_before_the_late_arrival_bit_for_bit():
    """Checkpoints every 4 s of data (4 kept): robot 3 left out after 6.5 s while the others
    go on; its rest then arrives late. The rebuild starts from the newest checkpoint before
    6.5 s, drops those after it, and ends in the map of everything fed in order, bit for
    bit, as a replay of the whole log does; a late arrival before every checkpoint kept
    replays the whole log."""
    ms = _scene().measurements
    config = dataclasses.replace(_config(), checkpoint_period=4.0, max_checkpoints=4)
    later = {(m.robot, m.seq) for m in ms if m.robot == 3 and m.stamp >= 6.5}
    est = FleetEstimator(config)
    est.set_waiting({1, 2})
    for m in ms:
        if (m.robot, m.seq) not in later:
            est.add(m)
    kept = est.checkpoint_stamps
    assert len(kept) == 4 and kept[0] < 6.5 < kept[-1]
    est.set_waiting(ROBOTS)
    for m in ms:
        if (m.robot, m.seq) in later:
            est.add(m, apply=False)
    assert est.stale and all(t < 6.5 for t in est.checkpoint_stamps)
    est.apply_due()
    assert est.last_rebuild_from is not None and est.last_rebuild_from < 6.5
    reference = FleetEstimator(config)
    for m in ms:
        reference.add(m)
    _assert_same(_state(est), _state(reference))
    est.rebuild(full=True)
    assert est.last_rebuild_from is None
    _assert_same(_state(est), _state(reference))
    # every checkpoint is after this one's stamp: a full replay
    first = next(m for m in ms if m.robot == 1 and m.stamp > 1.0)
    est = FleetEstimator(config)
    for m in ms:
        if m is not first:
            est.add(m)
    est.landmark_map()
    est.add(first)
    assert est.rebuilds == 1 and est.last_rebuild_from is None
    _assert_same(_state(est), _state(reference))


def test_a_reading_beyond_its_robots_odometry_is_placed_once_the_odometry_comes():
    """Robot 1's readings of robot 2 after robot 2's odometry stops are counted late at a
    flush; robot 2's later odometry, newer than anything applied, still marks the map stale,
    and the rebuild places them."""
    ms = _scene().measurements
    rr = [m for m in ms if isinstance(m, RobotReading) and m.robot == 1 and m.observed == 2]
    t = rr[len(rr) // 2].stamp
    cut = {(m.robot, m.seq) for m in ms if m.robot == 2 and m.stamp >= t - 0.05}
    est = _fed([m for m in ms if (m.robot, m.seq) not in cut])
    est.flush()
    assert est.counts()["rejected"].get("late", 0) > 0
    for m in ms:
        if (m.robot, m.seq) in cut:
            est.add(m)
    assert est.rebuilds >= 1
    _assert_same(_state(est), _reference())
    assert "late" not in est.counts()["rejected"]


def test_the_log_keeps_measurements_in_wire_form_and_uses_them_as_decoded():
    """A covariance whose lower triangle differs (below the symmetry tolerance) is used as
    the wire carries it (its upper part), so a map from raw measurements and one from the
    wire's are the same; the log answers by id."""
    ms = _scene().measurements
    skewed = []
    for m in ms:
        cov = np.array(m.cov, dtype=float)
        cov[1, 0] += 1e-13 * abs(cov[0, 0])
        skewed.append(dataclasses.replace(m, cov=cov))
    _assert_same(_state(_fed(skewed)), _reference())
    est = _fed(ms)
    first = ms[0]
    got = est.measurement(first.robot, first.seq)
    assert got is not None and got.stamp == first.stamp
    assert est.measurement(1, 10**6) is None
    assert est.received_by_robot[1] == sum(m.robot == 1 for m in ms)


def test_out_of_order_stamps_a_full_log_and_bad_waiting_sets_are_refused_unchanged():
    ms = _scene().measurements
    est = _fed(ms[:200])
    before = est.counts(), est.log_size
    one = [m for m in ms[:200] if m.robot == 1]
    last = one[-1]
    after_gap = dataclasses.replace(last, seq=last.seq + 1, stamp=last.stamp - 1.0)
    with pytest.raises(FleetInputError, match="stamp order"):
        est.add(after_gap)
    with pytest.raises(FleetInputError):
        est.set_waiting({1, 9})
    assert (est.counts(), est.log_size) == before
    small = FleetEstimator(dataclasses.replace(_config(), max_log=5))
    for m in ms[:5]:
        small.add(m)
    with pytest.raises(FleetLogFull):
        small.add(ms[5])
    assert small.log_size == 5
    assert small.add(ms[0]) is False  # a duplicate is still recognized


def test_range_arithmetic():
    assert subtract([(0, 9)], [(2, 3), (5, 5)]) == [(0, 1), (4, 4), (6, 9)]
    assert subtract([(0, 9), (20, 29)], [(0, 25)]) == [(26, 29)]
    assert subtract([(0, 4)], []) == [(0, 4)]
    assert subtract([(3, 4)], [(0, 9)]) == []
    assert range_count([(0, 9), (20, 20)]) == 11


def test_sync_messages_round_trip_and_bad_ones_are_refused_by_reason():
    msg = SyncMessage("request", 2, 3, ((1, 0, 99), (3, 5, 5)))
    data = encode_sync(msg)
    assert len(data) == 10 + 2 * 10
    assert decode_sync(data) == msg
    bad = {
        "truncated": data[:-1],
        "trailing_bytes": data + b"\x00",
        "bad_magic": b"XX" + data[2:],
        "bad_version": data[:2] + b"\x07" + data[3:],
        "unknown_kind": data[:3] + b"\x05" + data[4:],
        "bad_range": data[:10] + struct.pack("<HII", 1, 9, 3) + data[20:],
    }
    answer = SyncMessage("answer", 3, 2, (), b"batch bytes")
    assert decode_sync(encode_sync(answer)) == answer
    bad["bad_count"] = encode_sync(answer)[:8] + b"\x01\x00" + encode_sync(answer)[10:]
    for reason, raw in bad.items():
        with pytest.raises(WireFormatError) as info:
            decode_sync(raw)
        assert info.value.reason == reason


def _sync_round(nodes: dict[int, FleetEstimator], planners: dict[int, SyncPlanner], now: float):
    """Every node announces; every other node asks for what it lacks and gets the answer
    (through the wire's bytes)."""
    for sender, est in nodes.items():
        heard = decode_sync(encode_sync(announcement(est, sender)))
        for r, other in nodes.items():
            if r == sender:
                continue
            request = planners[r].wanted(other, heard, now)
            if request is None:
                continue
            for answer in planners[sender].answer(est, decode_sync(encode_sync(request))):
                _robot, measurements = decode_batch(decode_sync(encode_sync(answer)).batch)
                for m in measurements:
                    other.add(m, apply=False)
            other.apply_due()


def test_sync_requests_converge_a_partitioned_fleet_to_the_same_map():
    """Three estimators, each holding its own robot's stream and a different part of the
    others' (a partition, a dropout: robot 2's estimator lost its own first half, as a node
    restarted without its log); sync rounds (requests of at most 400 ids) give each every
    measurement, once, and the same map as one estimator fed everything in order."""
    ms = _scene().measurements
    rng = np.random.default_rng(2)
    holds = {
        1: lambda m: m.robot == 1 or (m.robot == 2 and m.seq < 200) or rng.random() < 0.3,
        2: lambda m: (m.robot == 2 and m.seq >= 150) or (m.robot == 3 and m.seq < 100),
        3: lambda m: m.robot == 3 or (m.robot == 1 and m.stamp < 8.0),
    }
    nodes = {r: _fed([m for m in ms if keep(m)], apply=False) for r, keep in holds.items()}
    planners = {r: SyncPlanner(r, max_request=400, retry=1.0, max_batch=100) for r in nodes}
    for k in range(20):
        _sync_round(nodes, planners, now=2.0 * k)
        if all(est.log_size == len(ms) for est in nodes.values()):
            break
    assert all(est.log_size == len(ms) for est in nodes.values())
    for est in nodes.values():
        for r in ROBOTS:
            assert est.held_ranges(r) == [(0, est.next_seq(r) - 1)]
        _assert_same(_state(est), _reference())


def test_a_request_is_not_repeated_within_its_retry_and_answers_are_bounded():
    ms = _scene().measurements
    full = _fed(ms, apply=False)
    empty = FleetEstimator(_config())
    planner = SyncPlanner(1, max_request=50, retry=5.0, max_batch=20)
    heard = announcement(full, 2)
    assert planner.wanted(empty, heard, now=0.0) is None  # live batches may be on their way
    first = planner.wanted(empty, heard, now=5.0)
    assert first is not None and range_count([(a, b) for _r, a, b in first.ranges]) == 50
    second = planner.wanted(empty, heard, now=6.0)  # the next 50, not the first again
    assert second is not None and second.ranges[0][1] == first.ranges[-1][2] + 1
    answerer = SyncPlanner(2, max_request=50, retry=5.0, max_batch=20)
    batches = answerer.answer(full, first)
    assert [len(decode_batch(b.batch)[1]) for b in batches] == [20, 20, 10]
    assert {(b.kind, b.sender, b.target) for b in batches} == {("answer", 2, 1)}
    assert answerer.answer(full, dataclasses.replace(first, target=3)) == []
    again = planner.wanted(empty, heard, now=11.0)  # retry passed, nothing arrived
    assert again is not None and again.ranges[0] == first.ranges[0]


def test_the_log_file_round_trips_and_a_bad_file_is_refused_untouched(tmp_path):
    ms = _scene().measurements
    est = _fed([m for m in ms if not (m.robot == 2 and 40 <= m.seq < 60)])
    path = tmp_path / "fleet.log"
    size = save_fleet_log(path, est)
    assert path.stat().st_size == size and not (tmp_path / "fleet.log.tmp").exists()
    back = load_fleet_log(path, _config())
    assert back.held_ranges(2) == est.held_ranges(2) and back.log_size == est.log_size
    _assert_same(_state(back), _state(est))
    data = path.read_bytes()
    bad = {
        "short": data[:3],
        "magic": b"XXLOG" + data[5:],
        "version": data[:5] + b"\x09" + data[6:],
        "fleet": data[:8] + struct.pack("<H", 7) + data[10:],
        "cut": data[:-5],
        "batch": data[:14] + b"ZZ" + data[16:],
    }
    for what, raw in bad.items():
        f = tmp_path / f"{what}.log"
        f.write_bytes(raw)
        with pytest.raises(FleetLogFileError, match=str(f)):
            load_fleet_log(f, _config())
        assert f.read_bytes() == raw, what
    # a reused id with another value inside the file: refused by the estimator's check
    odo = next(m for m in ms if isinstance(m, Odometry) and m.robot == 1)
    lm = next(m for m in ms if isinstance(m, LandmarkReading) and m.robot == 1)
    twice = FleetEstimator(_config())
    twice.add(odo)
    f = tmp_path / "reused.log"
    raw = bytearray(_log_with(twice, dataclasses.replace(lm, seq=odo.seq)))
    f.write_bytes(raw)
    with pytest.raises(FleetLogFileError, match="reused"):
        load_fleet_log(f, _config())


def _log_with(est: FleetEstimator, extra) -> bytes:
    """``est``'s log file bytes with one more batch holding ``extra``."""
    from orasis_uncertainty.estimation.fleet_log import log_bytes
    from orasis_uncertainty.estimation.fleet_wire import encode_batch

    batch = encode_batch(extra.robot, [extra])
    return log_bytes(est) + struct.pack("<I", len(batch)) + batch


def test_the_decoded_odometry_is_bounded_behind_the_application_front():
    """Only the odometry from the last message at or before the last applied stamp on is
    kept decoded (dropped in chunks of 256 messages; the rest is in the log), the trajectory
    is read from the log, and a late arrival older than what was dropped still rebuilds to
    the same map."""
    from orasis_uncertainty.simulation.fleet_scene import FleetSceneConfig, simulate_fleet

    scene = simulate_fleet(FleetSceneConfig(duration=45.0, landmarks=3))
    config = scene.fleet_config(ROBOTS, solve_period=30.0)
    ms = scene.measurements
    whole = FleetEstimator(config)
    for m in ms:
        whole.add(m)
    odometry = sum(isinstance(m, Odometry) and m.robot == 1 for m in ms)
    kept = whole.decoded_odometry(1)
    assert kept < 256 + 20 < odometry  # 451 messages of robot 1, the front near the end
    held = [m for m in ms if not (m.robot == 3 and 100 <= m.seq < 110)]
    late = FleetEstimator(config)
    for m in held:
        late.add(m)
    late.flush()  # everything applied: robot 3's gap is far behind the front
    for m in ms:
        if m.robot == 3 and 100 <= m.seq < 110:
            late.add(m)
    assert late.rebuilds == 1
    for r in ROBOTS:
        for a, b in zip(whole.trajectory(r), late.trajectory(r), strict=True):
            np.testing.assert_array_equal(a, b)
    a, b = whole.landmark_map(), late.landmark_map()
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
