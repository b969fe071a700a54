"""The estimator's time policy, name rules and limits: no single input can reset the
store or move its time, hostile names never reach the store, and refused inputs leave nothing
behind."""

from __future__ import annotations

import numpy as np
import pytest
from test_estimator import assert_refused, make, snapshot, ut2

from orasis_uncertainty.estimation.estimator import MAX_FRAME_NAME, frame_name_error

ODO_COV = np.eye(3) * 1e-6


def running(**kw):
    """An estimator with odometry at 100.0-101.0 s and beacons B and C observed."""
    est = make(time_jump_threshold=1.0, **kw)
    est.odometry(ut2(0, 0, 0, ODO_COV), 100.0)
    assert est.observe("base_link", "B", ut2(1, 1, 0), 100.0).accepted
    assert est.observe("base_link", "C", ut2(2, 1, 0), 100.0).accepted
    est.odometry(ut2(0.1, 0, 0, 2 * ODO_COV), 101.0)
    return est


@pytest.mark.parametrize("stamp", [-5.0, 1e-9 * 3, 101.0 - 2.0**20, 2.0**31 - 1])
def test_one_message_with_a_far_stamp_is_refused_and_the_map_kept(stamp):
    est = running()
    before = snapshot(est)
    assert_refused(est, est.observe("base_link", "B", ut2(1, 1, 0), stamp), "bad_stamp", before)
    assert est.rejected["bad_stamp"] == 1
    # the next normal messages go on as before: no reset, nothing lost
    assert est.odometry(ut2(0.2, 0, 0, 3 * ODO_COV), 101.1).accepted
    assert est.observe("base_link", "B", ut2(0.9, 1, 0), 101.1).accepted
    assert est.beacons == ["B", "C"]
    assert est.warnings["time_jump"] == 0
    assert est.warnings["reset"] == 0


def test_a_far_future_stamp_is_refused_against_the_clock():
    est = running()
    est.clock = lambda: 101.2
    before = snapshot(est)
    out = est.observe("base_link", "B", ut2(1, 1, 0), 2.0**31 - 1)
    assert_refused(est, out, "bad_stamp", before)
    assert "ahead of the clock" in out.detail
    # within max_stamp_lead of the clock: fine
    assert est.odometry(ut2(0.2, 0, 0, 3 * ODO_COV), 101.9).accepted
    # a clock without time yet (no /clock under use_sim_time) disables the check
    est.clock = lambda: None
    assert est.odometry(ut2(0.3, 0, 0, 4 * ODO_COV), 150.0).reason == "bad_stamp"


def test_a_jump_back_needs_agreeing_inputs_of_two_kinds():
    est = running()
    before = snapshot(est)
    # three old observations (one kind) while odometry is in use: not enough
    for k in range(5):
        out = est.observe("base_link", "B", ut2(1, 1, 0), 10.0 + 0.01 * k)
        assert_refused(est, out, "bad_stamp", before)
    # odometry agreeing with them completes the evidence: a bag loop, the store is reset
    out = est.odometry(ut2(0, 0, 0, ODO_COV), 10.06)
    assert out.accepted and out.reset and out.reason == "time_jump"
    assert est.beacons == []
    assert est.warnings["time_jump"] == 1


def test_an_accepted_input_on_the_old_timeline_clears_the_evidence():
    est = running()
    est.odometry(ut2(0, 0, 0, ODO_COV), 10.0)  # evidence 1
    est.observe("base_link", "B", ut2(1, 1, 0), 10.01)  # evidence 2
    assert est.odometry(ut2(0.2, 0, 0, 3 * ODO_COV), 101.1).accepted  # the old timeline lives
    assert est.odometry(ut2(0, 0, 0, ODO_COV), 10.02).reason == "bad_stamp"  # evidence 1 again
    assert est.beacons == ["B", "C"]
    assert est.warnings["time_jump"] == 0


def test_overload_with_a_lagging_observation_queue_never_resets():
    # odometry at 20 Hz is current; the observation queue is 1.5 s behind (older than the
    # jump threshold): its messages are refused, never taken for a time jump
    est = running()
    t = 101.0
    for step in range(1, 200):
        t = 101.0 + 0.05 * step
        assert est.odometry(ut2(0.1, 0, 0, (2 + step) * ODO_COV), t).accepted
        for _ in range(5):
            out = est.observe("base_link", "B", ut2(1, 1, 0), t - 1.5)
            assert not out.accepted
    assert est.warnings["time_jump"] == 0
    assert est.beacons == ["B", "C"]
    assert est.observe("base_link", "B", ut2(0.9, 1, 0), t).accepted


def test_a_lagging_odometry_queue_never_resets():
    est = running()
    for step in range(1, 100):
        t = 101.0 + 0.05 * step
        assert est.observe("base_link", "C", ut2(2, 1, 0), t).accepted
        est.odometry(ut2(0.1, 0, 0, (2 + step) * ODO_COV), t - 1.5)
    assert est.warnings["time_jump"] == 0
    assert est.beacons == ["B", "C"]


def test_lagging_streams_with_old_hostile_inputs_never_reset():
    # after a stall the odometry queue lags 4.5 s behind the observations while a hostile
    # publisher sends observations of a known beacon stamped to agree with it: the lagging
    # odometry is refused but is no evidence (its own stream never goes back), so one
    # hostile kind alone cannot make the jump believed
    est = running()
    est.clock = lambda: 106.0
    assert est.observe("base_link", "C", ut2(2, 1, 0), 106.0).accepted  # the clock vouches
    for k in range(20):
        t = 101.5 + 0.01 * k
        assert est.odometry(ut2(0.1, 0, 0, (3 + k) * ODO_COV), t).reason == "bad_stamp"
        assert est.observe("base_link", "C", ut2(2, 1, 0), t + 0.005).reason == "bad_stamp"
    assert est.warnings["time_jump"] == 0
    assert est.beacons == ["B", "C"]


def test_an_old_input_on_a_new_stream_is_no_evidence():
    est = running()
    for k in range(10):
        assert est.observe("base_link", f"N{k}", ut2(1, 1, 0), 10.0 + 0.01 * k).reason == (
            "bad_stamp"
        )
        assert est.add_relation("B", f"R{k}", ut2(1, 0, 0), 10.0 + 0.01 * k).reason == "bad_stamp"
    assert est.warnings["time_jump"] == 0
    assert est.beacons == ["B", "C"]


def test_a_jump_ahead_is_believed_on_evidence_or_when_the_clock_vouches():
    est = running()
    assert est.odometry(ut2(0.1, 0, 0, 2 * ODO_COV), 200.0).reason == "bad_stamp"
    assert est.observe("base_link", "B", ut2(1, 1, 0), 200.01).reason == "bad_stamp"
    out = est.odometry(ut2(0.1, 0, 0, 2 * ODO_COV), 200.02)
    assert out.accepted and out.reason == "time_leap" and not out.reset
    assert est.beacons == ["B", "C"]
    # with a clock: a stamp near the clock after a silence is accepted at once
    est.clock = lambda: 300.0
    assert est.odometry(ut2(0.1, 0, 0, 2 * ODO_COV), 299.9).accepted
    assert est.beacons == ["B", "C"]


def test_only_one_input_kind_in_use_needs_only_that_kind():
    est = make(time_jump_threshold=1.0)
    for k in range(3):
        est.odometry(ut2(0.1 * k, 0, 0, ODO_COV), 100.0 + k * 0.1)
    assert est.odometry(ut2(0, 0, 0, ODO_COV), 10.0).reason == "bad_stamp"
    assert est.odometry(ut2(0, 0, 0, ODO_COV), 10.1).reason == "bad_stamp"
    assert est.odometry(ut2(0, 0, 0, ODO_COV), 10.2).reset


def test_clock_jumped_resets_at_once():
    est = running()
    est.clock_jumped()
    assert est.beacons == []
    assert est.warnings["time_jump"] == 1
    assert est.odometry(ut2(0, 0, 0, ODO_COV), 5.0).accepted


@pytest.mark.parametrize(
    "name",
    [
        "a\x00b",
        "\x00keyframe:3",  # the store's internal keyframe names
        "__recovery_trial__",
        "tab\there",
        "new\nline",
        "a,b",
        "with space",
        "/absolute",
        "trailing/",
        "a//b",
        "x" * (MAX_FRAME_NAME + 1),
        "x" * 4_000_000,
        "caf\u00e9",
    ],
)
def test_a_bad_frame_name_is_refused_and_reaches_nothing(name):
    est = running()
    before = snapshot(est)
    out = est.observe("base_link", name, ut2(1, 2, 0), 101.05)
    assert_refused(est, out, "bad_frame_name", before)
    assert len(out.detail) < 200
    assert_refused(est, est.add_relation("B", name, ut2(1, 0, 0), 101.05), "bad_frame_name", before)
    assert_refused(est, est.add_relation(name, "B", ut2(1, 0, 0), 101.05), "bad_frame_name", before)
    assert est.rejected["bad_frame_name"] == 3


@pytest.mark.parametrize("name", ["B", "beacon_7", "robot1/base_link", "7", "a_b/c_d/e"])
def test_ros_style_frame_names_pass(name):
    assert frame_name_error(name) is None


def test_beyond_max_beacons_is_refused():
    est = make(max_beacons=3)
    est.odometry(ut2(0, 0, 0, ODO_COV), 1.0)
    for k in range(3):
        assert est.observe("base_link", f"b{k}", ut2(1 + k, 0, 0), 1.0).accepted
    before = snapshot(est)
    out = est.observe("base_link", "b3", ut2(5, 0, 0), 1.01)
    assert_refused(est, out, "too_many_beacons", before)
    assert est.observe("base_link", "b1", ut2(2, 0, 0), 1.02).accepted  # known ones go on


def test_beyond_max_frames_is_refused():
    est = make(max_frames=4)  # odom, base_link, + 2
    est.odometry(ut2(0, 0, 0, ODO_COV), 1.0)
    assert est.observe("base_link", "b0", ut2(1, 0, 0), 1.0).accepted
    assert est.add_relation("b0", "s0", ut2(1, 0, 0), 1.0).accepted
    before = snapshot(est)
    assert_refused(est, est.add_relation("b0", "s1", ut2(1, 0, 0), 1.01), "too_many_frames", before)
    assert_refused(
        est, est.observe("base_link", "b1", ut2(1, 0, 0), 1.01), "too_many_frames", before
    )


def test_beyond_max_relation_pairs_is_refused():
    est = make(max_relation_pairs=2)
    est.odometry(ut2(0, 0, 0, ODO_COV), 1.0)
    assert est.observe("base_link", "b0", ut2(1, 0, 0), 1.0).accepted
    assert est.add_relation("b0", "s0", ut2(1, 0, 0), 1.0).accepted
    assert est.add_relation("b0", "s1", ut2(1, 1, 0), 1.0).accepted
    before = snapshot(est)
    assert_refused(
        est, est.add_relation("s0", "s1", ut2(0, 1, 0), 1.01), "too_many_relation_pairs", before
    )
    assert est.add_relation("b0", "s0", ut2(1, 0, 0), 1.02).accepted  # a known pair goes on


@pytest.mark.slow
def test_refused_inputs_with_new_names_leave_no_state_behind():
    est = running()
    est.odometry(ut2(0.2, 0, 0, 3 * ODO_COV), 102.0)
    buckets, streams = dict(est._buckets), dict(est._stream_stamps)
    before = snapshot(est)
    for k in range(30_000):
        # stale (older than the odometry by more than max_observation_delay)
        assert est.observe("base_link", f"n{k}", ut2(1, 1, 0), 101.2).reason == "stale"
    for k in range(300):
        est.observe("base_link", f"g{k}", ut2(1, 1, 0), 50.0)  # bad stamps
    assert snapshot(est) == before
    assert est._buckets.keys() == buckets.keys()
    assert est._stream_stamps == streams
    assert len(est._jump_evidence) <= 4 * est.config.time_jump_evidence


@pytest.mark.parametrize(
    "bad",
    [
        {"time_jump_evidence": 0},
        {"max_stamp_lead": 0.0},
        {"max_beacons": 0},
        {"max_frames": True},
        {"max_relation_pairs": 1.5},
    ],
)
def test_bad_limits_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        make(**bad)
