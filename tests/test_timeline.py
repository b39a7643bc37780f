"""What a bag says ran (preflow_ros/bags/timeline.py), on a small real MCAP bag written by the recorder: the
decisions and holds in the order the node sent them, each decision's committed prefix, and which decision's
point ran at each executed tick (a late chunk: the previous one runs on; nothing covering: a hold)."""
from __future__ import annotations

import bag_helpers as bh
import numpy as np
import pytest

from preflow_ros.bags.layout import BagError
from preflow_ros.bags.reader import read_episode
from preflow_ros.bags.timeline import executed_schedule, read_timeline
from preflow_ros.bags.writer import EpisodeRecorder
from preflow_ros.interface import conversions

DT = int(bh.CONTROL_DT * 1e9)
T0 = 10 * DT
RUN = {"checkpoint": {"config": {"action_low": -1.0, "action_high": 1.0}}, "params": {}}
FIRST = np.array([[0.5, 0.1], [0.4, 0.2], [0.3, 0.3]])    # decision 0, answering the state at T0
SECOND = np.array([[0.3, 0.3], [0.9, -0.9], [0.8, -0.8]])  # decision 1 at T0 + 2 dt: starts with what runs then


def write_bag(directory, executed: list, committed: bool = True):
    """Decision 0, a watchdog hold, decision 1; then the applied actions, one per tick from T0."""
    rec = EpisodeRecorder(directory, RUN)
    rec.start_episode({"episode": 0, "seed": 0, "task": "synthetic", "stamp_ns": T0})
    start = {"event": "start", "episode": 0, "seed": 0, "task": "synthetic", "stamp_ns": T0, "dt_ns": DT}
    rec.write("episode/event", conversions.event_msg(start), 1)
    log = 2
    for i, (stamp, chunk) in enumerate(((T0, FIRST), (T0 + 2 * DT, SECOND))):
        rec.write("observation", bh.observation_msg(np.full(3, i, dtype=np.float64), stamp), log)
        rec.write("action_chunk", bh.chunk_msg(chunk, stamp), log + 1)
        if committed:
            rec.write("policy/committed", bh.multiarray_msg(chunk[:1] * (i > 0), ["step", "action"]), log + 2)
        if i == 0:
            from std_msgs.msg import String

            rec.write("policy/hold", String(data=f'{{"reason": "watchdog", "stamp_ns": {T0}}}'), log + 3)
        log += 10
    for k, action in enumerate(executed):
        rec.write("executed_action", conversions.joint_state_msg(["a0", "a1"], action, [], T0 + k * DT), log + k)
    rec.end_episode({"success": False, "return": 0.0, "length": len(executed), "reason": "truncated"})
    return next(directory.glob("episode_*.mcap"))


def test_the_timeline_is_the_order_the_node_sent_in_with_each_prefix(tmp_path):
    ep = read_episode(write_bag(tmp_path / "bag", [np.zeros(2)]))
    timeline = read_timeline(ep)
    assert [(s.decision, s.reason, s.stamp_ns) for s in timeline.sent] == [(0, "", T0), (None, "watchdog", T0),
                                                                            (1, "", T0 + 2 * DT)]
    assert timeline.has_committed and timeline.start["seed"] == 0 and timeline.start["dt_ns"] == DT
    assert timeline.sent[0].committed.shape == (1, 2) and not timeline.sent[0].committed.any()
    np.testing.assert_array_equal(timeline.sent[2].committed, SECOND[:1].astype(np.float32))
    assert [h.reason for h in timeline.holds] == ["watchdog"]
    bare = read_timeline(read_episode(write_bag(tmp_path / "old", [np.zeros(2)], committed=False)))
    assert not bare.has_committed and all(s.committed is None for s in bare.sent)  # a bag from before


def test_each_tick_ran_the_newest_chunk_whose_point_it_applied_or_held(tmp_path):
    # tick 0: decision 0 not there yet (the robot held); ticks 1, 2: decision 0 (decision 1's point at tick 2 is
    # the same value: its committed prefix); tick 3: decision 1 was late, decision 0 has no point then: held;
    # tick 4: decision 1's point 2; tick 5: nothing covers it: held
    applied = [np.zeros(2), FIRST[1], FIRST[2], np.zeros(2), SECOND[2], np.zeros(2)]
    schedule = executed_schedule(read_episode(write_bag(tmp_path / "bag", applied)), DT)
    assert schedule.problem is None and schedule.stamps_ns == [T0 + k * DT for k in range(6)]
    assert schedule.sources == [None, (0, 1), (1, 0), None, (1, 2), None] and schedule.hold_ticks == 3


def test_an_applied_action_no_chunk_explains_is_reported_not_guessed(tmp_path):
    schedule = executed_schedule(read_episode(write_bag(tmp_path / "bag", [np.zeros(2), np.full(2, 0.7)])), DT)
    assert schedule.problem and "tick 1" in schedule.problem and not schedule.sources
    ep = read_episode(write_bag(tmp_path / "none", []))
    assert "no executed_action" in executed_schedule(ep, DT).problem


def test_a_prefix_record_missing_for_a_decision_is_a_damaged_bag(tmp_path):
    ep = read_episode(write_bag(tmp_path / "bag", [np.zeros(2)]))
    ep.chunks, ep.chunk_log_ns, ep.chunk_stamp_ns = ep.chunks[:1], ep.chunk_log_ns[:1], ep.chunk_stamp_ns[:1]
    with pytest.raises(BagError, match="2 policy/committed records for 1 decisions"):
        read_timeline(ep)
